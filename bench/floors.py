"""The yardsticks the benches divide by: how fast this machine is right now.

The machine's speed drifts (about 2x over minutes on a shared 2-core VM), so every speed figure is
printed next to a floor measured in the same run.  The floor of the tracker benches is one batched
multi-view DLT (the homogeneous form, Hartley-Zisserman 12.2, by a batched 4x4 eigen-decomposition)
of 40 points in 8 cameras: the least any triangulating step must do.  It is kept here, outside the
product (whose linear DLT is track.triangulate.dlt_linear), so that the yardstick stays the same
across changes to the product.
"""

from __future__ import annotations

import time

import numpy as np

_DLT_SCALE_MM = 1000.0


def dlt_floor(P: np.ndarray, x: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(C, 3, 4) normalised P, (C, N, 2) normalised x, (C, N) bool -> (N, 3) mm (NaN below two views)."""
    C, N = mask.shape
    if N == 0:
        return np.zeros((0, 3))
    Ps = P.copy()
    Ps[:, :, 3] /= _DLT_SCALE_MM
    xc = np.where(mask[..., None], x, 0.0)
    rows = xc[..., None] * Ps[:, None, 2:3, :] - Ps[:, None, 0:2, :]  # (C, N, 2, 4)
    rows *= mask.astype(np.float64)[..., None, None]
    A = rows.transpose(1, 0, 2, 3).reshape(N, 2 * C, 4)
    _, vecs = np.linalg.eigh(np.matmul(A.transpose(0, 2, 1), A))
    Xh = vecs[:, :, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        X = Xh[:, :3] / Xh[:, 3:4] * _DLT_SCALE_MM
    X[mask.sum(axis=0) < 2] = np.nan
    return X


def dlt_floor_ms(repeats: int = 300) -> float:
    """Median CPU ms of :func:`dlt_floor` on 40 points in 8 cameras."""
    rng = np.random.default_rng(0)
    P = np.concatenate([np.linalg.qr(rng.normal(size=(8, 3, 3)))[0], rng.normal(0, 1, (8, 3, 1)) * 100
                        + np.array([0, 0, 4000.0])[None, :, None]], axis=2)
    x = rng.normal(0, 0.2, (8, 40, 2))
    mask = rng.random((8, 40)) < 0.6
    ts = []
    for _ in range(repeats):
        c0 = time.thread_time()
        dlt_floor(P, x, mask)
        ts.append(time.thread_time() - c0)
    return 1e3 * float(np.median(ts))
