"""Generated truth for the tracker tests: a walking marker cloud seen by the synthetic 8-camera rig.

``walking_take(...)`` returns the 3D truth (F, M, 3) mm, visibility (F, C, M) and per frame and
camera the blobs (raw px, with noise, static reflections, occlusion spells and facing occlusion),
plus ``evaluate(...)``, the scoring used by the accuracy tests (recall, RMS, ghosts, switches).
bench/track.py loads this module by path for the same data.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from cagecap.core.geometry import CameraModel
from cagecap.core.rig import load_rig


@dataclass
class Take:
    cams: list[CameraModel]
    X: np.ndarray          # (F, M, 3) mm truth
    vis: np.ndarray        # (F, C, M) bool
    blobs: list[list[np.ndarray]]  # [F][C] (N, 2) raw px
    truth_id: list[list[np.ndarray]]  # [F][C] (N,) marker index of each blob, -1 = reflection
    volume: tuple
    fps: float = 100.0
    doubtful: list[list[np.ndarray]] | None = None  # [F][C] (N,) bool: merged-looking blobs


def ring_cameras(n: int, radius_mm: float = 4500.0) -> list[CameraModel]:
    K = np.array([[1050.0, 0, 639.5], [0, 1050.0, 511.5], [0, 0, 1]])
    out = []
    for k in range(n):
        a = 2 * np.pi * (k + 0.5 * (k % 2)) / n
        c = [radius_mm * np.cos(a), radius_mm * np.sin(a), 2200 + 500 * (k % 3)]
        out.append(CameraModel.look_at(K, c, [0, 0, 900], dist=[-0.06, 0.02, 0, 0, 0], image_size=(1280, 1024)))
    return out


def _body(n_markers: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Marker offsets (M, 3) mm in their segment frame, normals (M, 3), segment (M,) 0 torso 1-4 limbs."""
    seg = np.zeros(n_markers, np.int64)
    n_torso = n_markers // 2
    seg[n_torso:] = 1 + np.arange(n_markers - n_torso) % 4
    off = np.zeros((n_markers, 3))
    nrm = np.zeros((n_markers, 3))
    # torso + head: a cylinder of radius 160 mm, heights 950-1750, spread evenly so markers are >= 40 mm apart
    k = np.arange(n_torso)
    ang = k * 2.39996  # golden angle
    off[:n_torso] = np.stack([160 * np.cos(ang), 160 * np.sin(ang), 950 + 800 * (k + 0.5) / n_torso], 1)
    nrm[:n_torso] = np.stack([np.cos(ang), np.sin(ang), np.zeros(n_torso)], 1)
    # limbs: markers along a pendulum of length 850 mm, hanging from the pivot, on a 60 mm radius tube
    li = np.arange(n_markers - n_torso)
    ang_l = li * 2.1
    along = 150 + 650 * ((li // 4) % 4) / 3.0 + rng.uniform(-20, 20, li.size)
    off[n_torso:] = np.stack([60 * np.cos(ang_l), 60 * np.sin(ang_l), -along], 1)
    nrm[n_torso:] = np.stack([np.cos(ang_l), np.sin(ang_l), np.zeros(li.size)], 1)
    return off, nrm, seg


def walking_take(n_frames: int = 300, n_markers: int = 40, n_cams: int = 8, noise_px: float = 0.1,
                 reflections: int = 2, occlusion_rate: float = 0.004, seed: int = 0,
                 use_rig: bool = True) -> Take:
    rng = np.random.default_rng(seed)
    cams = load_rig("synthetic-8cam").models() if (use_rig and n_cams == 8) else ring_cameras(n_cams)
    off, nrm, seg = _body(n_markers, rng)
    t = np.arange(n_frames) / 100.0
    # root walks a circle of radius 1200 mm at 1.3 m/s, heading along the tangent
    w = 1300.0 / 1200.0
    phi = w * t
    root = np.stack([1200 * np.cos(phi), 1200 * np.sin(phi), 20 * np.sin(4 * np.pi * 0.9 * t)], 1)
    heading = phi + np.pi / 2
    pivots = np.array([[0, 0, 0], [0, 120, 1500], [0, -120, 1500], [0, 90, 950], [0, -90, 950]], float)
    phase = np.array([0, 0, np.pi, np.pi, 0])
    amp = np.array([0, 0.5, 0.5, 0.45, 0.45])
    swing = amp[None, :] * np.sin(2 * np.pi * 0.9 * t[:, None] + phase[None, :])  # (F, 5) rad about body y
    cs, sn = np.cos(swing[:, seg]), np.sin(swing[:, seg])  # (F, M)
    # swing rotates about the body-y axis (forward = body x)
    local = np.stack([cs * off[:, 0] + sn * off[:, 2], np.broadcast_to(off[:, 1], cs.shape),
                      -sn * off[:, 0] + cs * off[:, 2]], -1) + pivots[seg]
    lnrm = np.stack([cs * nrm[:, 0] + sn * nrm[:, 2], np.broadcast_to(nrm[:, 1], cs.shape),
                     -sn * nrm[:, 0] + cs * nrm[:, 2]], -1)
    ch, sh = np.cos(heading)[:, None], np.sin(heading)[:, None]

    def yaw(v: np.ndarray) -> np.ndarray:
        return np.stack([ch * v[..., 0] - sh * v[..., 1], sh * v[..., 0] + ch * v[..., 1], v[..., 2]], -1)

    X = yaw(local) + root[:, None, :]
    N = yaw(lnrm)
    C = len(cams)
    vis = np.zeros((n_frames, C, n_markers), bool)
    uv_all = np.zeros((n_frames, C, n_markers, 2))
    flat = X.reshape(-1, 3)
    for c, cam in enumerate(cams):
        uv = cam.project(flat).reshape(n_frames, n_markers, 2)
        to_cam = cam.center - X
        to_cam /= np.linalg.norm(to_cam, axis=-1, keepdims=True)
        facing = np.sum(to_cam * N, axis=-1) > 0.05
        inside = cam.in_image(uv.reshape(-1, 2), margin_px=3).reshape(n_frames, n_markers)
        # occlusion spells: a Markov chain per marker (start with occlusion_rate, 5-40 frames long)
        spell = np.zeros((n_frames, n_markers), bool)
        starts = rng.random((n_frames, n_markers)) < occlusion_rate
        for f, m in zip(*np.nonzero(starts)):
            spell[f:f + rng.integers(5, 40), m] = True
        vis[:, c] = facing & inside & ~spell
        uv_all[:, c] = uv
    blobs: list[list[np.ndarray]] = []
    truth: list[list[np.ndarray]] = []
    refl = [rng.uniform([50, 50], [1230, 974], (reflections, 2)) for _ in range(C)]
    for f in range(n_frames):
        row, trow = [], []
        for c in range(C):
            ids = np.flatnonzero(vis[f, c])
            pts = uv_all[f, c, ids] + rng.normal(0, noise_px, (ids.size, 2))
            pts = np.vstack([pts, refl[c] + rng.normal(0, noise_px, refl[c].shape)])
            tid = np.concatenate([ids, np.full(reflections, -1)])
            order = rng.permutation(tid.size)
            row.append(pts[order])
            trow.append(tid[order])
        blobs.append(row)
        truth.append(trow)
    volume = ((-2000.0, -2000.0, 0.0), (2000.0, 2000.0, 2500.0))
    return Take(cams, X, vis, blobs, truth, volume)


@dataclass
class Score:
    recall: float
    rms_mm: float
    ghosts_per_frame: float
    switches: int
    n_ids: int


def evaluate(take: Take, frames: list[tuple[np.ndarray, np.ndarray]], match_mm: float = 15.0) -> Score:
    """Per frame (ids (K,), xyz (K, 3)) -> Score against the truth (markers seen by >= 2 cameras)."""
    from scipy.optimize import linear_sum_assignment

    seen2 = take.vis.sum(axis=1) >= 2  # (F, M)
    found = 0
    errs: list[np.ndarray] = []
    ghosts = 0
    owner: dict[int, int] = {}
    switches = 0
    for f, (ids, xyz) in enumerate(frames):
        T = take.X[f]
        if xyz.shape[0] == 0:
            continue
        d = np.linalg.norm(xyz[:, None, :] - T[None, :, :], axis=2)
        r, c = linear_sum_assignment(d)
        ok = d[r, c] <= match_mm
        r, c = r[ok], c[ok]
        ghosts += xyz.shape[0] - r.size
        found += int(np.sum(seen2[f, c]))
        errs.append(d[r, c])
        for i, m in zip(ids[r], c):
            prev = owner.get(int(i))
            if prev is not None and prev != m:
                switches += 1
            owner[int(i)] = int(m)
    e = np.concatenate(errs) if errs else np.zeros(0)
    return Score(recall=found / max(1, int(seen2.sum())), rms_mm=float(np.sqrt(np.mean(e * e))) if e.size else np.inf,
                 ghosts_per_frame=ghosts / len(frames), switches=switches, n_ids=len(owner))
