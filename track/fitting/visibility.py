"""Sight tests of model-aided tracking (docs/algorithms.md §8): which cameras can see a marker, and monocular
reconstruction of a marker from one camera's ray and the model.

- Visibility: the angle between the marker's outward normal (from its bone) and the direction to the
  camera must be below 90 deg.
- Occlusion: the sight line marker -> camera must miss the body's cylinders (one per segment) and
  head sphere, other than the marker's own part.
- Monocular reconstruction: an unused 2D observation's ray is intersected with the sphere of radius
  marker-joint distance around the fitted joint; the intersection nearest the fitted marker wins.

Not here: the per-frame flow (aided.py).
"""

from __future__ import annotations

import numpy as np
from cagecap.track.fitting import compiled
from cagecap.track.fitting.model import ActorModel


class Sight:
    """Visibility / occlusion tests and monocular reconstruction for one model and rig.

    ``centres`` (C, 3) mm, ``rotations`` (C, 3, 3) world -> camera; ``set_pose(R, t)`` gives the
    fitted joint frames of the frame, R (J, 3, 3), t (J, 3) mm, before the tests run."""

    def __init__(self, model: ActorModel, centres: np.ndarray, rotations: np.ndarray, mono_gate_mm: float):
        self.model = model
        self.centres = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
        self.rotations = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
        self.mono_gate_mm = float(mono_gate_mm)
        self._mj = model.marker_joint
        self._dist = model.marker_distance
        self._normal = marker_normals(model)
        self.pose_R: np.ndarray | None = None
        self.pose_t: np.ndarray | None = None

    def set_pose(self, R: np.ndarray, t: np.ndarray) -> None:
        self.pose_R, self.pose_t = R, t

    def monocular(self, missing: np.ndarray, Xf: np.ndarray, Jf: np.ndarray, unused: list[np.ndarray]
                   ) -> tuple[np.ndarray, np.ndarray]:
        """(k,) missing markers -> (M, 3) mm ray/sphere intersections (NaN where none), (M,) a camera
        that saw each (-1 none)."""
        M = self.model.n_markers
        out = np.full((M, 3), np.nan)
        cam_of = np.full(M, -1, np.int64)
        if missing.size == 0 or self.centres is None or self.rotations is None:
            return out, cam_of
        cams = [c for c in range(len(unused)) if unused[c].shape[0]]
        if not cams:
            return out, cam_of
        vis = self.visible(Xf[missing], Jf[self._mj[missing]], missing, cams)      # (k, c)
        ca = np.array(cams, np.int64)
        allc = compiled.mono_all(self.centres[ca], self.rotations[ca], np.concatenate([unused[c] for c in cams]),
                                 np.concatenate([[0], np.cumsum([unused[c].shape[0] for c in cams])]), vis,
                                 Jf[self._mj[missing]], self._dist[missing], Xf[missing], self.mono_gate_mm)
        if allc is not None:  # every camera's intersections in one compiled call
            acc, cnt, which = allc
            got = cnt > 0
            out[missing[got]] = acc[got] / cnt[got, None]
            cam_of[missing[got]] = ca[which[got]]
            return out, cam_of
        acc = np.zeros((missing.size, 3))
        cnt = np.zeros(missing.size)
        for ci, c in enumerate(cams):
            sel = np.flatnonzero(vis[:, ci])
            if sel.size == 0:
                continue
            xn = unused[c]
            d = np.hstack([xn, np.ones((xn.shape[0], 1))]) @ self.rotations[c]  # R^T [x, y, 1]
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            o = self.centres[c]
            ms = missing[sel]
            J = Jf[self._mj[ms]]                                                    # (s, 3)
            fast = compiled.mono_camera(o, d, J, self._dist[ms], Xf[ms], self.mono_gate_mm)
            if fast is not None:  # the same intersections and greedy choice, compiled
                hit = np.isfinite(fast[1])
                acc[sel[hit]] += fast[0][hit]
                cnt[sel[hit]] += 1
                cam_of[ms[hit]] = c
                continue
            # ray o + l d against sphere |p - J| = r: l^2 - 2 l d.(J - o) + |J - o|^2 - r^2 = 0
            oc = J - o                                                              # (s, 3)
            b = oc @ d.T                                                            # (s, n)
            disc = b * b - (np.sum(oc * oc, axis=1) - self._dist[ms] ** 2)[:, None]
            with np.errstate(invalid="ignore"):
                root = np.sqrt(disc)
            cand = []
            for lam in (b - root, b + root):
                P = o + lam[..., None] * d[None]                                    # (s, n, 3)
                cand.append(P)
            P = np.stack(cand, axis=2)                                              # (s, n, 2, 3)
            err = np.linalg.norm(P - Xf[ms][:, None, None, :], axis=3)
            err = np.where(np.isfinite(err), err, np.inf)
            flat = err.reshape(sel.size, -1)
            if flat.shape[1] == 0:
                continue
            # one observation for one marker: greedy by error
            order = np.argsort(flat.min(axis=1))
            used = np.zeros(xn.shape[0], bool)
            for s in order:
                e = flat[s].copy()
                e[np.repeat(used, 2)] = np.inf
                k = int(np.argmin(e))
                if e[k] <= self.mono_gate_mm:
                    used[k // 2] = True
                    acc[sel[s]] += P[s, k // 2, k % 2]
                    cnt[sel[s]] += 1
                    cam_of[ms[s]] = c
        got = cnt > 0
        out[missing[got]] = acc[got] / cnt[got, None]
        return out, cam_of

    def visible(self, Xm: np.ndarray, Jm: np.ndarray, markers: np.ndarray, cams: list[int]) -> np.ndarray:
        """(k, 3) marker and (k, 3) joint positions -> (k, len(cams)) bool: the visibility test (angle
        joint->marker vs joint->camera < 90 deg) and the occlusion test (the body's cylinders and head
        sphere do not cut the segment marker->camera)."""
        if self.centres is None:
            return np.ones((Xm.shape[0], len(cams)), bool)
        C = self.centres[cams]                                                      # (c, 3)
        # facing: the method's joint -> marker direction, measured from the nearest point of the
        # marker's bone (for a marker far down a long bone, the joint itself lies along the bone)
        if self.pose_R is None:
            return np.zeros((Xm.shape[0], len(cams)), bool)
        n = (self.pose_R[self._mj[markers]] @ self._normal[markers][:, :, None])[..., 0]
        facing = np.einsum("ki,kci->kc", n, C[None] - Xm[:, None]) > 0
        return facing & ~self._occluded(Xm, C, markers)

    def _occluded(self, Xm: np.ndarray, C: np.ndarray, markers: np.ndarray) -> np.ndarray:
        """(k, 3), (c, 3) -> (k, c) bool: a body part other than the marker's own cuts marker->camera."""
        m = self.model
        R, t = self.pose_R, self.pose_t  # the fitted pose of this frame (set by _markers)
        if R is None or t is None:
            return np.zeros((Xm.shape[0], C.shape[0]), bool)
        A = np.einsum("sij,sj->si", R[m.capsule_joint], m.capsule_a) + t[m.capsule_joint]
        B = np.einsum("sij,sj->si", R[m.capsule_joint], m.capsule_b) + t[m.capsule_joint]
        k = Xm.shape[0]
        # start the sight line a little off the marker so the part it is stuck on does not hide it
        d = C[None] - Xm[:, None]                                                   # (k, c, 3)
        L = np.linalg.norm(d, axis=2, keepdims=True)
        P0 = Xm[:, None] + d / L * 25.0
        dist = _segment_distance(P0[:, :, None], C[None, :, None], A[None, None], B[None, None])  # (k, c, s)
        own = m.capsule_joint[None, :] == self._mj[markers][:, None]                         # (k, s)
        hit = (dist < m.capsule_radius[None, None]) & ~own[:, None, :]
        occ = hit.any(axis=2)
        if m.sphere_joint.size:
            S = np.einsum("hij,hj->hi", R[m.sphere_joint], m.sphere_centre) + t[m.sphere_joint]
            ds = _point_segment(S[None, None], P0[:, :, None], C[None, :, None])            # (k, c, h)
            own_s = m.sphere_joint[None, :] == self._mj[markers][:, None]
            occ |= ((ds < m.sphere_radius[None, None]) & ~own_s[:, None, :]).any(axis=2)
        return occ.reshape(k, C.shape[0])



def marker_normals(model: ActorModel) -> np.ndarray:
    """(M, 3) unit outward directions of the markers in their joint frames: from the closest point
    of the segment's bone (joint origin -> child joint; the head: the head sphere's centre)."""
    sk = model.skeleton
    out = np.zeros((model.n_markers, 3))
    for m in range(model.n_markers):
        j = int(model.marker_joint[m])
        o = model.marker_offset[m]
        sph = np.flatnonzero(model.sphere_joint == j)
        kids = sk.children(j)
        if sph.size:
            base = model.sphere_centre[sph[0]]
        elif kids.size:
            b = sk.offsets[kids].mean(axis=0)
            t = float(np.clip(o @ b / max(b @ b, 1e-12), 0.0, 1.0))
            base = t * b
        else:
            base = np.zeros(3)
        v = o - base
        out[m] = v / max(np.linalg.norm(v), 1e-9)
    return out



def _point_segment(P: np.ndarray, A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Broadcast distance from points P to segments AB."""
    ab = B - A
    t = np.clip(np.sum((P - A) * ab, axis=-1) / np.maximum(np.sum(ab * ab, axis=-1), 1e-12), 0, 1)
    return np.linalg.norm(P - (A + t[..., None] * ab), axis=-1)


def _segment_distance(P0: np.ndarray, P1: np.ndarray, Q0: np.ndarray, Q1: np.ndarray) -> np.ndarray:
    """Broadcast closest distance between segments P0P1 and Q0Q1 (clamped parameters)."""
    u, v, w = P1 - P0, Q1 - Q0, P0 - Q0
    a = np.sum(u * u, axis=-1)
    b = np.sum(u * v, axis=-1)
    c = np.sum(v * v, axis=-1)
    d = np.sum(u * w, axis=-1)
    e = np.sum(v * w, axis=-1)
    den = np.maximum(a * c - b * b, 1e-12)
    s = np.clip((b * e - c * d) / den, 0, 1)
    t = np.clip((b * s + e) / np.maximum(c, 1e-12), 0, 1)
    s = np.clip((b * t - d) / np.maximum(a, 1e-12), 0, 1)
    return np.linalg.norm(w + s[..., None] * u - t[..., None] * v, axis=-1)
