"""Temporal correlation between consecutive frames of one camera (docs/algorithms.md §3).

Expect about as many blobs as in the previous frame; when there are more, drop the extras that
are far from every blob of the previous frame (a marker moves a few px per frame; a flash or a
new reflection appears anywhere).  Blobs near a previous blob are never dropped, so a marker
that reappears next to where it was is kept.
"""

from __future__ import annotations

import numpy as np


def nearest_distance(blobs: np.ndarray, prev: np.ndarray) -> np.ndarray:
    """(N,) and (M,) BLOB_DTYPE -> (N,) px distance of each blob to its nearest previous blob (inf if M = 0)."""
    if prev.size == 0:
        return np.full(blobs.size, np.inf)
    if blobs.size == 0:
        return np.zeros(0)
    dx = blobs["x"][:, None] - prev["x"][None, :]
    dy = blobs["y"][:, None] - prev["y"][None, :]
    return np.sqrt((dx * dx + dy * dy).min(axis=1))


def correlate(blobs: np.ndarray, prev: np.ndarray, max_distance_px: float, slack: int = 0) -> np.ndarray:
    """(N,) blobs, (M,) previous blobs -> blobs without the extras beyond ``max_distance_px`` of any previous.

    Only when N > M + slack; the farthest extras go first and at most N - (M + slack) are dropped.
    Order is preserved.
    """
    expected = prev.size + slack
    if blobs.size <= expected:
        return blobs
    d = nearest_distance(blobs, prev)
    far = np.flatnonzero(d > max_distance_px)
    if far.size == 0:
        return blobs
    drop = far[np.argsort(-d[far], kind="stable")][: blobs.size - expected]
    keep = np.ones(blobs.size, dtype=bool)
    keep[drop] = False
    return blobs[keep]
