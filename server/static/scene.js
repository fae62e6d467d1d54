// The 3D view: a hand-written perspective projection on a 2D canvas (no WebGL, no libraries).
// World in mm, right-handed, Z up (docs/conventions.md).  Drag to orbit, wheel to zoom.
"use strict";

class SceneView {
  constructor(canvas) {
    this.canvas = canvas;
    this.ctx = canvas.getContext("2d");
    this.yaw = -0.9; this.pitch = 0.45; this.dist = 9000;
    this.target = [0, 0, 1000];
    this.volume = null; this.cameras = []; this.frame = null;
    this.dirty = true;
    let drag = null;
    canvas.addEventListener("pointerdown", (e) => { drag = [e.clientX, e.clientY]; canvas.setPointerCapture(e.pointerId); });
    canvas.addEventListener("pointerup", () => { drag = null; });
    canvas.addEventListener("pointermove", (e) => {
      if (!drag) return;
      this.yaw -= (e.clientX - drag[0]) * 0.008;
      this.pitch = Math.max(-0.2, Math.min(1.5, this.pitch + (e.clientY - drag[1]) * 0.008));
      drag = [e.clientX, e.clientY]; this.dirty = true;
    });
    canvas.addEventListener("wheel", (e) => {
      e.preventDefault();
      this.dist = Math.max(1500, Math.min(40000, this.dist * Math.exp(e.deltaY * 0.001))); this.dirty = true;
    }, { passive: false });
    const loop = () => { if (this.dirty) this.draw(); requestAnimationFrame(loop); };
    requestAnimationFrame(loop);
  }

  setRig(rig) {
    if (rig.volume_mm) {
      this.volume = rig.volume_mm;
      const [lo, hi] = rig.volume_mm;
      this.target = [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, (lo[2] + hi[2]) / 2];
      this.dist = 1.3 * Math.hypot(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]);
    }
    this.cameras = (rig.camera_info || []).filter((c) => c.center_mm);
    if (this.cameras.length && !rig.volume_mm) {
      const far = Math.max(...this.cameras.map((c) => Math.hypot(c.center_mm[0], c.center_mm[1])));
      this.dist = 2.5 * far;
    }
    this.dirty = true;
  }

  setFrame(frame) { this.frame = frame; this.dirty = true; }

  _basis() {
    const cp = Math.cos(this.pitch), eye = [
      this.target[0] + this.dist * cp * Math.cos(this.yaw),
      this.target[1] + this.dist * cp * Math.sin(this.yaw),
      this.target[2] + this.dist * Math.sin(this.pitch)];
    const f = norm(sub(this.target, eye));
    const r = norm(cross(f, [0, 0, 1]));
    const u = cross(r, f);
    return { eye, f, r, u };
  }

  draw() {
    this.dirty = false;
    const c = this.canvas, dpr = window.devicePixelRatio || 1;
    const w = Math.max(1, Math.round(c.clientWidth * dpr)), h = Math.max(1, Math.round(c.clientHeight * dpr));
    if (c.width !== w || c.height !== h) { c.width = w; c.height = h; }
    const g = this.ctx, B = this._basis(), focal = 1.1 * Math.min(w, h), cx = w / 2, cy = h / 2;
    const proj = (p) => {
      const d = sub(p, B.eye), z = dot(d, B.f);
      if (z < 100) return null;
      return [cx + focal * dot(d, B.r) / z, cy - focal * dot(d, B.u) / z, z];
    };
    const line = (a, b) => { const pa = proj(a), pb = proj(b); if (!pa || !pb) return;
      g.beginPath(); g.moveTo(pa[0], pa[1]); g.lineTo(pb[0], pb[1]); g.stroke(); };
    g.fillStyle = "#0b0d10"; g.fillRect(0, 0, w, h);
    g.lineWidth = dpr;
    // floor grid every 500 mm over the volume (or 4 x 4 m)
    const [lo, hi] = this.volume || [[-2000, -2000, 0], [2000, 2000, 2500]];
    g.strokeStyle = "#222a33";
    for (let x = Math.ceil(lo[0] / 500) * 500; x <= hi[0]; x += 500) line([x, lo[1], 0], [x, hi[1], 0]);
    for (let y = Math.ceil(lo[1] / 500) * 500; y <= hi[1]; y += 500) line([lo[0], y, 0], [hi[0], y, 0]);
    if (this.volume) {  // the capture volume's vertical edges and top
      g.strokeStyle = "#2f3b4a";
      const xs = [lo[0], hi[0]], ys = [lo[1], hi[1]];
      for (const x of xs) for (const y of ys) line([x, y, lo[2]], [x, y, hi[2]]);
      for (const z of [hi[2]]) { line([lo[0], lo[1], z], [hi[0], lo[1], z]); line([hi[0], lo[1], z], [hi[0], hi[1], z]);
        line([hi[0], hi[1], z], [lo[0], hi[1], z]); line([lo[0], hi[1], z], [lo[0], lo[1], z]); }
    }
    g.lineWidth = 2 * dpr;  // axes: X red, Y green, Z blue, 500 mm
    g.strokeStyle = "#e5534b"; line([0, 0, 0], [500, 0, 0]);
    g.strokeStyle = "#57ab5a"; line([0, 0, 0], [0, 500, 0]);
    g.strokeStyle = "#539bf5"; line([0, 0, 0], [0, 0, 500]);
    g.lineWidth = dpr;
    // cameras: a dot at the centre and a 400 mm stroke along the optical axis
    g.font = `${11 * dpr}px system-ui, sans-serif`;
    for (const cam of this.cameras) {
      const p = proj(cam.center_mm); if (!p) continue;
      g.strokeStyle = "#8b95a3";
      if (cam.axis) line(cam.center_mm, add(cam.center_mm, scale(cam.axis, 400)));
      g.fillStyle = "#c9d1d9"; g.fillRect(p[0] - 3 * dpr, p[1] - 3 * dpr, 6 * dpr, 6 * dpr);
      g.fillStyle = "#8b95a3"; g.fillText(cam.id, p[0] + 5 * dpr, p[1] - 5 * dpr);
    }
    const fr = this.frame;
    let drawn = 0, bones = 0;
    if (fr) {
      if (fr.joints && fr.bones) {  // skeleton
        g.strokeStyle = "#d2a8ff"; g.lineWidth = 2.5 * dpr;
        for (const [a, b] of fr.bones) if (fr.joints[a] && fr.joints[b]) { line(fr.joints[a], fr.joints[b]); bones++; }
        g.lineWidth = dpr;
      }
      let bodies = 0;
      for (const rb of fr.rigid_bodies || []) {  // rigid bodies: their axes (X red, Y green, Z blue, 100 mm)
        g.lineWidth = 2 * dpr;
        ["#e5534b", "#57ab5a", "#539bf5"].forEach((c, k) => { g.strokeStyle = c; line(rb.origin, rb.axes[k]); });
        const p = proj(rb.origin);
        if (p) { g.fillStyle = "#c9d1d9"; g.fillText(rb.name, p[0] + 6 * dpr, p[1] + 12 * dpr); }
        g.lineWidth = dpr;
        bodies++;
      }
      this.canvas.dataset.rigidBodies = String(bodies);
      const pts = fr.markers.map((m, i) => [proj(m), i]).filter((x) => x[0]).sort((a, b) => b[0][2] - a[0][2]);
      for (const [p, i] of pts) {
        const r = Math.max(3 * dpr, Math.min(9 * dpr, focal * 25 / p[2]));
        g.fillStyle = markerColour(fr.ids && fr.ids.length ? fr.ids[i] : i);
        g.beginPath(); g.arc(p[0], p[1], r, 0, 2 * Math.PI); g.fill();
        drawn++;
      }
    }
    this.canvas.dataset.markers = String(drawn);
    this.canvas.dataset.bones = String(bones);
    this.canvas.dataset.frame = fr ? String(fr.frame) : "";
  }
}

function markerColour(id) { return `hsl(${(id * 47) % 360}, 80%, 62%)`; }
function sub(a, b) { return [a[0] - b[0], a[1] - b[1], a[2] - b[2]]; }
function add(a, b) { return [a[0] + b[0], a[1] + b[1], a[2] + b[2]]; }
function scale(a, s) { return [a[0] * s, a[1] * s, a[2] * s]; }
function dot(a, b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }
function cross(a, b) { return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]; }
function norm(a) { const n = Math.hypot(a[0], a[1], a[2]) || 1; return [a[0] / n, a[1] / n, a[2] / n]; }
