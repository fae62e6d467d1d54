// The cagecap dashboard: camera tiles, the 3D view, session controls, recordings and replays.
// Plain JS, no build step.  The token (if the server needs one) comes from the URL fragment
// (#token=...) and is kept in sessionStorage; it is sent as "Authorization: Bearer" on every call
// and as the WebSocket subprotocol "bearer.<token>".
"use strict";

const CAUSES = ["device", "host", "detect", "network", "late"];
const token = (() => {
  const m = location.hash.match(/token=([^&]+)/);
  if (m) { sessionStorage.setItem("cagecap-token", decodeURIComponent(m[1])); history.replaceState(null, "", location.pathname); }
  return sessionStorage.getItem("cagecap-token");
})();
const $ = (sel) => document.querySelector(sel);
const scene = new SceneView($("#scene"));
const tiles = new Map();
let status = null;
let jobsWatched = new Set();

async function api(method, path, body) {
  const headers = {};
  if (token) headers.Authorization = `Bearer ${token}`;
  if (body !== undefined) headers["Content-Type"] = "application/json";
  const r = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
  if (!r.ok) {
    let detail = `${r.status} ${r.statusText}`;
    try { const j = await r.json(); detail = formatDetail(j.detail) || detail; } catch (e) { /* not JSON */ }
    const err = new Error(detail); err.status = r.status; throw err;
  }
  return r;
}

function formatDetail(d) {
  if (Array.isArray(d)) return d.map((e) => `${(e.loc || []).slice(1).join(".")}: ${e.msg}`).join("; ");
  return d;
}

function say(text, kind) {
  const m = $("#message");
  m.textContent = text || ""; m.className = text ? `show ${kind || ""}` : "";
  if (text && kind === "info") setTimeout(() => { if (m.textContent === text) say(""); }, 4000);
}

function fmtNum(v, digits) { return v === null || v === undefined ? "–" : Number(v).toFixed(digits); }
function fmtBytes(b) { const u = ["B", "kB", "MB", "GB"]; let i = 0; while (b >= 1000 && i < 3) { b /= 1000; i++; } return `${b.toFixed(i ? 1 : 0)} ${u[i]}`; }
function fmtAge(s) { return s === null || s === undefined ? "–" : s < 1 ? `${Math.round(s * 1000)} ms` : `${s.toFixed(1)} s`; }

// -- camera tiles ---------------------------------------------------------------------------------
function tileFor(cam) {
  let t = tiles.get(cam.id);
  if (t) return t;
  const el = document.createElement("div");
  el.className = "tile"; el.dataset.camera = cam.id;
  el.innerHTML = `<div class="preview"><img alt="preview of ${cam.id}"><div class="noimg">no preview yet</div></div>
    <div class="head"><span>${cam.id}</span><span class="cam-state"></span></div>
    <dl><dt>fps</dt><dt>frames</dt><dt>blobs</dt><dd data-k="fps"></dd><dd data-k="frames"></dd><dd data-k="blobs"></dd>
        <dt>detect ms</dt><dt>last frame</dt><dt>temp</dt><dd data-k="detect"></dd><dd data-k="age"></dd><dd data-k="temp"></dd></dl>
    <div class="drops">${CAUSES.map((c) => `<div class="drop" data-cause="${c}"><span>0</span><small>${c}</small></div>`).join("")}</div>
    <form class="detector" title="detector threshold (DN), applied live"><label>threshold
      <input type="number" min="0" max="65535" step="1" name="threshold"></label></form>`;
  $("#cameras").appendChild(el);
  const thr = el.querySelector('input[name="threshold"]');
  el.querySelector("form.detector").addEventListener("submit", (e) => e.preventDefault());
  thr.addEventListener("change", async () => {
    try {
      const r = await api("PUT", `/api/cameras/${encodeURIComponent(cam.id)}/detector`, { threshold: Number(thr.value) });
      const d = await r.json(); say(`${cam.id}: threshold ${d.detector.threshold}`, "info");
    } catch (err) { say(`${cam.id} detector: ${err.message}`); }
  });
  t = { el, img: el.querySelector("img"), busy: false, url: null, lastOk: 0, retryAt: 0, running: false };
  tiles.set(cam.id, t);
  return t;
}

function renderCameras(cams) {
  let running = 0, dropping = 0;
  for (const cam of cams) {
    const t = tileFor(cam), el = t.el;
    t.running = cam.state === "running";
    const thr = el.querySelector('input[name="threshold"]');
    if (document.activeElement !== thr && cam.detector && cam.detector.threshold !== undefined) thr.value = cam.detector.threshold;
    const st = el.querySelector(".cam-state");
    st.textContent = cam.state + (cam.remote ? " · remote" : ""); st.className = `cam-state ${cam.state}`;
    const set = (k, v) => { el.querySelector(`[data-k="${k}"]`).textContent = v; };
    set("fps", fmtNum(cam.fps, 1)); set("frames", cam.frames ?? 0); set("blobs", fmtNum(cam.blob_count, 1));
    set("detect", fmtNum(cam.detect_ms, 2)); set("age", fmtAge(cam.last_frame_age_s));
    set("temp", cam.temperature_c === null || cam.temperature_c === undefined ? "–" : `${cam.temperature_c.toFixed(1)} °C`);
    let now = false;
    for (const c of CAUSES) {
      const d = el.querySelector(`.drop[data-cause="${c}"]`);
      const n = (cam.dropped || {})[c] || 0, pm = (cam.dropped_permille || {})[c] || 0;
      d.querySelector("span").textContent = n;
      d.classList.toggle("now", pm > 0); d.classList.toggle("had", n > 0 && pm <= 0);
      d.title = `${c}: ${n} dropped, ${pm.toFixed(1)} ‰ over the last second`;
      now = now || pm > 0;
    }
    if (cam.state === "running") running++;
    if (now) dropping++;
    el.classList.toggle("bad", ["stale", "offline", "error"].includes(cam.state));
    el.classList.toggle("warn", now && cam.state === "running");
  }
  $("#cam-summary").textContent = `${running}/${cams.length} running${dropping ? `, ${dropping} dropping` : ""}`;
}

async function refreshPreview(id) {
  const t = tiles.get(id);
  if (!t || t.busy || document.hidden || !t.running || Date.now() < t.retryAt) return;
  t.busy = true;
  try {
    const r = await api("GET", `/api/cameras/${encodeURIComponent(id)}/preview.jpg?max_width=320&quality=70`);
    const url = URL.createObjectURL(await r.blob());
    t.img.onload = () => { if (t.url) URL.revokeObjectURL(t.url); t.url = url; };
    t.img.src = url;
    t.el.querySelector(".noimg").style.display = "none";
    t.lastOk = Date.now();
  } catch (e) {
    t.retryAt = Date.now() + 2000;  // back off: the worker is restarting or busy
    if (Date.now() - t.lastOk > 5000) t.el.querySelector(".noimg").style.display = "";
  } finally { t.busy = false; }
}

let previewIdx = 0;
setInterval(() => {  // round-robin: about 2 previews per camera per second for 8 cameras
  const ids = [...tiles.keys()];
  if (!ids.length) return;
  refreshPreview(ids[previewIdx++ % ids.length]);
}, 60);

// -- status, session controls ---------------------------------------------------------------------
const restartsSeen = new Map();
function renderStatus(s) {
  status = s;
  for (const p of s.processes) {  // tell the operator when the supervisor had to restart something
    const before = restartsSeen.get(p.name);
    if (before !== undefined && p.restarts > before) say(`${p.name} crashed (exit ${p.last_returncode}) and was restarted`);
    restartsSeen.set(p.name, p.restarts);
  }
  $("#rig-name").textContent = `${s.rig.name} · ${s.rig.cameras.length} cameras · ${s.rig.fps} Hz · ${s.rig.sync}`;
  const b = $("#state"); b.textContent = s.state; b.dataset.state = s.state;
  const sess = s.session;
  $("#session-info").textContent = sess ? `${sess.name}${sess.record ? " (recording)" : ""}` : (s.reason || "");
  $("#uptime").textContent = `up ${Math.floor(s.uptime_s / 60)} min`;
  const running = ["live", "recording", "starting", "stopping"].includes(s.state);
  $("#btn-start").disabled = running; $("#btn-stop").disabled = !["live", "recording"].includes(s.state);
  const tb = $("#processes tbody"); tb.innerHTML = "";
  for (const p of s.processes) {
    const tr = tb.insertRow();
    for (const v of [p.name, p.state, p.pid ?? "–", p.restarts, p.last_returncode ?? "–"]) tr.insertCell().textContent = v;
  }
}

$("#session-form").addEventListener("submit", async (e) => {
  e.preventDefault();
  const name = $("#session-name").value.trim();
  try {
    const r = await api("POST", "/api/session/start", { name, record: $("#session-record").checked });
    renderStatus(await r.json()); say(`session ${name} started`, "info");
  } catch (err) { say(`start: ${err.message}`); }
});
$("#btn-stop").addEventListener("click", async () => {
  try {
    const r = await api("POST", "/api/session/stop"); const s = await r.json();
    renderStatus(s); say(`session stopped${s.recording ? `; recorded ${s.recording.name}` : ""}`, "info");
    refreshRecordings();
  } catch (err) { say(`stop: ${err.message}`); }
});

function defaultName() {
  const d = new Date(), p = (n) => String(n).padStart(2, "0");
  return `take-${d.getFullYear()}${p(d.getMonth() + 1)}${p(d.getDate())}-${p(d.getHours())}${p(d.getMinutes())}${p(d.getSeconds())}`;
}
$("#session-name").value = defaultName();

// -- recordings and replays -----------------------------------------------------------------------
async function refreshRecordings() {
  try {
    const list = await (await api("GET", "/api/sessions")).json();
    const tb = $("#recordings tbody"); tb.innerHTML = "";
    for (const s of list) {
      const tr = tb.insertRow();
      tr.insertCell().textContent = s.name + (s.in_progress ? " (recording)" : "");
      if (!s.ok) { const c = tr.insertCell(); c.colSpan = 4; c.textContent = s.error; c.className = "muted"; tr.insertCell(); continue; }
      const cams = Object.values(s.cameras);
      tr.insertCell().textContent = cams.length;
      tr.insertCell().textContent = cams.reduce((a, c) => a + c.frames, 0);
      tr.insertCell().textContent = `${s.duration_s.toFixed(1)} s`;
      tr.insertCell().textContent = fmtBytes(s.bytes);
      const btn = document.createElement("button"); btn.className = "small"; btn.textContent = "Replay";
      btn.onclick = () => replay(s.name);
      tr.insertCell().appendChild(btn);
    }
  } catch (err) { /* shown elsewhere */ }
}

async function replay(name) {
  try {
    const job = await (await api("POST", "/api/replay", { session: name })).json();
    jobsWatched.add(job.id); say(`replay of ${name} queued`, "info"); refreshJobs();
  } catch (err) { say(`replay: ${err.message}`); }
}

async function refreshJobs() {
  try {
    const jobs = await (await api("GET", "/api/jobs")).json();
    const tb = $("#jobs tbody"); tb.innerHTML = "";
    for (const j of jobs.reverse()) {
      const tr = tb.insertRow();
      tr.insertCell().textContent = j.session;
      const st = tr.insertCell(); st.textContent = j.state; if (j.error) st.title = j.error;
      tr.insertCell().innerHTML = `<div class="bar"><span style="width:${Math.round(100 * (j.progress || 0))}%"></span></div>`;
      const out = tr.insertCell();
      for (const f of j.files) {
        const a = document.createElement("a"); a.textContent = f.name; a.href = "#";
        a.onclick = async (e) => { e.preventDefault(); const r = await api("GET", f.url);
          const u = URL.createObjectURL(await r.blob()); const l = document.createElement("a"); l.href = u; l.download = f.name; l.click(); };
        out.appendChild(a);
      }
    }
  } catch (err) { /* ignore */ }
}

// -- live WebSocket ---------------------------------------------------------------------------------
function connect() {
  const proto = location.protocol === "https:" ? "wss" : "ws";
  const ws = token ? new WebSocket(`${proto}://${location.host}/ws/live`, [`bearer.${token}`])
                   : new WebSocket(`${proto}://${location.host}/ws/live`);
  ws.onmessage = (ev) => {
    const msg = JSON.parse(ev.data);
    if (msg.type === "frame") {
      scene.setFrame(msg);
      $("#scene-info").textContent = `frame ${msg.frame} · ${msg.markers.length} markers`;
    } else if (msg.type === "stats") {
      renderCameras(msg.cameras);
      if (status && msg.state !== status.state) refreshStatus();
    }
  };
  ws.onclose = () => { $("#state").textContent = "disconnected"; setTimeout(connect, 1000); };
}

async function refreshStatus() {
  try { renderStatus(await (await api("GET", "/api/status")).json()); }
  catch (err) { if (err.status === 401) say("this server needs a token: open the URL it printed (…/#token=…)"); }
}

(async function main() {
  try {
    const s = await (await api("GET", "/api/status")).json();
    renderStatus(s); scene.setRig(s.rig);
    if (s.notes && s.notes.length) {
      say(s.notes.join("; "), "info");
      const t = s.notes.find((n) => n.startsWith("tracker not started"));
      if (t) $("#scene-info").textContent = "no tracker: " + t.split(": ").slice(1).join(": ").split(";")[0];
    }
    renderCameras(await (await api("GET", "/api/cameras")).json());
  } catch (err) {
    say(err.status === 401 ? "this server needs a token: open the URL it printed (…/#token=…)" : `status: ${err.message}`);
  }
  connect(); refreshRecordings(); refreshJobs();
  setInterval(refreshStatus, 2000);
  setInterval(refreshJobs, 1500);
  setInterval(refreshRecordings, 10000);
})();
