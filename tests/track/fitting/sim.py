"""Truth-derived stand-in for the tracker's per-frame output, for the skeleton tests and bench.

From a synthetic take: per frame, which cameras see each marker (the take's visibility with a
fraction of marker-camera views removed at random), 3D points with noise for markers seen by >= 2
cameras under tracker-like ids (a marker that was lost comes back under a new id), and the 2D
observations of markers seen by exactly one camera (normalised coordinates with noise): what a
tracker without the model would leave unused.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class SimFrames:
    markers: np.ndarray      # (F, M, 3) truth mm
    joints: np.ndarray       # (F, J, 3) truth mm
    views: np.ndarray        # (F, C, M) bool after occlusion
    ids: list[np.ndarray]    # per frame (K,)
    X: list[np.ndarray]      # per frame (K, 3)
    ncam: list[np.ndarray]   # per frame (K,)
    truth_index: list[np.ndarray]  # per frame (K,) marker index of each point
    unused: list[list[np.ndarray]]  # per frame, per camera (N, 2) normalised
    centres: np.ndarray      # (C, 3)
    rotations: np.ndarray    # (C, 3, 3)


def simulate(take, n_frames: int, occlude: float = 0.2, noise_mm: float = 0.5, noise_px: float = 0.3,
             seed: int = 0) -> SimFrames:
    rng = np.random.default_rng(seed)
    C = len(take.cameras)
    Xt = take.range_arrays("markers", take.start_frame, n_frames)
    Jt = take.range_arrays("joints", take.start_frame, n_frames)
    F, M, _ = Xt.shape
    vis = np.stack([[take.visible(c, take.start_frame + f) for c in range(C)] for f in range(F)])
    views = vis & (rng.random(vis.shape) >= occlude)
    models = [c.model for c in take.cameras]
    centres = np.stack([m.center for m in models])
    rotations = np.stack([m.R for m in models])
    next_id = 1
    cur = np.full(M, -1)
    ids, Xs, nc, ti, unused = [], [], [], [], []
    for f in range(F):
        n = views[f].sum(axis=0)
        seen = n >= 2
        new = seen & (cur < 0)
        cur[new] = np.arange(next_id, next_id + new.sum())
        next_id += int(new.sum())
        cur[~seen] = -1
        idx = np.flatnonzero(seen)
        ids.append(cur[idx].copy())
        Xs.append(Xt[f, idx] + rng.normal(0, noise_mm, (idx.size, 3)))
        nc.append(n[idx])
        ti.append(idx)
        per_cam = []
        for c in range(C):
            one = np.flatnonzero(views[f, c] & (n == 1))
            Xc = Xt[f, one] @ rotations[c].T + models[c].t
            xn = Xc[:, :2] / Xc[:, 2:3]
            xn = xn + rng.normal(0, noise_px / models[c].K[0, 0], xn.shape)
            per_cam.append(xn)
        unused.append(per_cam)
    return SimFrames(Xt, Jt, views, ids, Xs, nc, ti, unused, centres, rotations)
