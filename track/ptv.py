"""The four-frame sliding window of particle tracking velocimetry (Malik, Dracos & Papantoniou 1993).

Works for 2D (px) and 3D (mm) points alike, on whole arrays of tracks: a track's history holds
its positions at frames t-2, t-1, t (NaN where unknown); :func:`predict` gives p(t+1) from the own
displacement (plus the change of displacement, i.e. acceleration, when three frames exist), from
the mean displacement of correlated neighbours, or a default; :func:`match` links predictions to
the candidates of frame t+1 inside a search region, resolving several candidates by the smoothest
acceleration (optionally by looking one frame further, to t+2, as the original method does) and
conflicts between tracks with a greedy global assignment.

Not here: what the points are (track.tracking decides), reconstruction.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from cagecap.core.cameras import finite_rows

if TYPE_CHECKING:
    from scipy.spatial import cKDTree


def kdtree(points: np.ndarray) -> Any:
    """A scipy ``cKDTree`` of (N, D) points.  scipy.spatial is imported on the first tree (0.2-0.6 s here):
    with its compiled kernels the tracker builds one only for crowded frames, so a replay's start-up never
    pays it; a live tracker imports it when it starts (track.pipeline.FramePipeline)."""
    from scipy.spatial import cKDTree

    return cKDTree(points)

MAX_CANDIDATES = 4  # candidates per track considered in a search region
_DENSE_CANDIDATES = 4096  # up to this many track-point distances, a distance array instead of a KD tree


def predict(hist: np.ndarray, default: np.ndarray | None = None,
            correlation_radius: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(T, 3, D) positions at t-2, t-1, t -> (T, D) predicted p(t+1), (T,) bool "own motion known".

    Tracks without a predecessor take the mean displacement of neighbours within
    ``correlation_radius`` that have one, else ``default`` (D,) (zero when None).
    Tracks with no position at t give NaN.
    """
    T, _, D = hist.shape
    out, own = predict_window(hist)
    p2 = hist[:, 2]
    orphan = ~own & finite_rows(p2)
    if np.count_nonzero(orphan):
        disp = np.zeros((int(orphan.sum()), D))
        if default is not None:
            disp[:] = np.asarray(default, dtype=np.float64)
        if correlation_radius > 0 and np.count_nonzero(own):
            v = p2[own] - hist[own, 1]
            d = np.linalg.norm(p2[orphan][:, None, :] - p2[own][None, :, :], axis=2)
            near = d <= correlation_radius
            n = near.sum(axis=1)
            has = n > 0
            if np.count_nonzero(has):
                disp[has] = (near[has].astype(np.float64) @ v) / n[has][:, None]
        out[orphan] = p2[orphan] + disp
    return out, own


def predict_window(hist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`predict` for tracks that need no correlation or default (the 2D windows): (T, 3, D)
    -> (T, D) p(t+1) where the own displacement is known (NaN elsewhere), (T,) bool known.

    The same numbers as :func:`predict` in those rows, in half the array operations (a point's
    coordinates are NaN together, so the first one tells)."""
    p0, p1, p2 = hist[:, 0], hist[:, 1], hist[:, 2]
    v = p2 - p1
    acc = v - (p1 - p0)
    cv = p2 + v  # constant velocity
    ca = p2 + (v + acc)  # constant acceleration, where three frames exist
    out = np.where(np.isnan(ca), cv, ca)
    return out, ~np.isnan(cv[:, 0])


def greedy_assign(rows: np.ndarray, cols: np.ndarray, cost: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Edges (E,) row ids, (E,) col ids, (E,) cost -> the accepted (K,) rows and (K,) cols.

    Each round accepts every edge that is the cheapest of both its row and its column, then
    removes those rows and columns; this is the greedy (nearly optimal for well separated
    points) one-to-one assignment, done in array operations.
    """
    rows = np.asarray(rows, dtype=np.int64)
    cols = np.asarray(cols, dtype=np.int64)
    cost = np.asarray(cost, dtype=np.float64)
    if rows.size == 0:
        return rows, cols
    # an edge alone in its row and its column is accepted in the first round and touches no
    # other: take those at once (the common case: all of them), loop over the rest
    nr, nc = np.bincount(rows), np.bincount(cols)
    alone = (nr[rows] == 1) & (nc[cols] == 1)
    if np.count_nonzero(alone) == alone.size:
        return rows, cols
    out_r: list[np.ndarray] = [rows[alone]]
    out_c: list[np.ndarray] = [cols[alone]]
    rows, cols, cost = rows[~alone], cols[~alone], cost[~alone]
    done_r, done_c = np.zeros(nr.size, bool), np.zeros(nc.size, bool)
    while rows.size:
        # each row's cheapest edge and each column's (ties broken by the other id: deterministic)
        by_r = np.lexsort((cols, cost, rows))
        by_c = np.lexsort((rows, cost, cols))
        take = np.zeros(rows.size, bool)
        take[by_r[_run_starts(rows[by_r])]] = True
        best_c = np.zeros(rows.size, bool)
        best_c[by_c[_run_starts(cols[by_c])]] = True
        take &= best_c
        ar, ac = rows[take], cols[take]
        out_r.append(ar)
        out_c.append(ac)
        done_r[ar], done_c[ac] = True, True
        keep = ~done_r[rows] & ~done_c[cols]
        rows, cols, cost = rows[keep], cols[keep], cost[keep]
    if not out_r:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(out_r), np.concatenate(out_c)


def candidates(pred: np.ndarray, points: np.ndarray, radius: float | np.ndarray,
               tree: cKDTree | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(T, D) predictions, (M, D) points -> edges (E,) track, (E,) point, (E,) distance within radius."""
    T = pred.shape[0]
    if T == 0 or points.shape[0] == 0:
        z = np.zeros(0, np.int64)
        return z, z, np.zeros(0)
    ok = finite_rows(pred)
    k = min(MAX_CANDIDATES, points.shape[0])
    if tree is None and T * points.shape[0] <= _DENSE_CANDIDATES:
        # few tracks and points (the 3D search for lost tracks): a distance array and a sort per
        # row cost less than building a KD tree; the same candidates, nearest first
        diff = np.where(ok[:, None], pred, 0.0)[:, None, :] - points[None, :, :]
        d = np.sqrt((diff * diff).sum(axis=2))
        idx = np.argsort(d, axis=1, kind="stable")[:, :k]
        dist = np.take_along_axis(d, idx, axis=1)
        lim = np.broadcast_to(np.asarray(radius, dtype=np.float64), (T,))[:, None]
        good = (dist <= lim) & ok[:, None]
        tr = np.broadcast_to(np.arange(T)[:, None], (T, k))
        return tr[good], idx[good], dist[good]
    if tree is None:
        tree = kdtree(points)
    rmax = float(np.max(radius))
    q = np.where(ok[:, None], pred, 0.0)
    dist, idx = tree.query(q, k=k, distance_upper_bound=rmax)
    dist = dist.reshape(T, k)
    idx = idx.reshape(T, k)
    lim = np.broadcast_to(np.asarray(radius, dtype=np.float64), (T,))[:, None]
    good = np.isfinite(dist) & (dist <= lim) & ok[:, None]
    tr = np.broadcast_to(np.arange(T)[:, None], (T, k))
    return tr[good], idx[good], dist[good]


def match(pred: np.ndarray, points: np.ndarray, radius: float | np.ndarray,
          last: np.ndarray | None = None, next_points: np.ndarray | None = None,
          tree: cKDTree | None = None, exclusive: bool = False) -> np.ndarray:
    """(T, D) predictions, (M, D) candidates of t+1 -> (T,) index of the linked candidate or -1.

    One candidate in the search region is taken; with several, the smoothest acceleration wins
    (the distance to the constant-acceleration prediction); with ``last`` (T, D) positions at t and
    ``next_points`` (K, D) of frame t+2, candidates whose own t+2 region holds exactly one point are
    preferred, as in the original four-frame method.  Conflicts: greedy global assignment; with
    ``exclusive`` a candidate that is the nearest one of several tracks is given to none of them.
    """
    tr, pt, dist = candidates(pred, points, radius, tree)
    return match_edges(pred, points, radius, tr, pt, dist, last, next_points, exclusive)


def match_edges(pred: np.ndarray, points: np.ndarray, radius: float | np.ndarray, tr: np.ndarray, pt: np.ndarray,
                dist: np.ndarray, last: np.ndarray | None = None, next_points: np.ndarray | None = None,
                exclusive: bool = False) -> np.ndarray:
    """:func:`match` from the candidate edges (E,) track, (E,) point, (E,) distance -> (T,) index or -1."""
    T = pred.shape[0]
    out = np.full(T, -1, dtype=np.int64)
    if tr.size == 0:
        return out
    cost = dist.copy()
    if next_points is not None and last is not None and next_points.shape[0]:
        # look one frame further: p(t+2) = c + (c - p_t) + (c - pred) (the acceleration carries on)
        c = points[pt]
        p2 = c + (c - last[tr]) + (c - pred[tr])
        r = np.broadcast_to(np.asarray(radius, dtype=np.float64), (T,))[tr]
        counts = kdtree(next_points).query_ball_point(p2, r, return_length=True)
        n_per_track = np.bincount(tr, minlength=T)
        ambiguous = n_per_track[tr] > 1
        # unique continuation first; within each class the smoothest acceleration
        cost = cost + np.where(ambiguous & (counts != 1), 1e6, 0.0)
    # an edge alone in its row and its column is taken and can be nobody else's nearest: only the
    # others go through the assignment rounds and the ambiguity test
    nr, nc = np.bincount(tr), np.bincount(pt)
    alone = (nr[tr] == 1) & (nc[pt] == 1)
    if np.count_nonzero(alone) == tr.size:
        out[tr] = pt
        return out
    out[tr[alone]] = pt[alone]
    rest = ~alone
    tr, pt, cost, dist = tr[rest], pt[rest], cost[rest], dist[rest]
    r_sel, c_sel = greedy_assign(tr, pt, cost)
    out[r_sel] = c_sel
    # a candidate of one track only cannot be the nearest of two
    if exclusive and nc.max() > 1:
        # a candidate that is the nearest of two or more tracks is ambiguous (two markers merged
        # into one blob): unless it is clearly one track's (a third of the other's distance, the
        # case of a marker simply hidden behind another) nobody gets it
        order = np.lexsort((cost, tr))
        first = order[_run_starts(tr[order])]
        fp, fc = pt[first], dist[first]
        o2 = np.lexsort((fc, fp))
        fp, fc = fp[o2], fc[o2]
        start = _run_starts(fp)
        d1 = np.full(points.shape[0], np.inf)
        d2 = np.full(points.shape[0], np.inf)
        d1[fp[start]] = fc[start]
        second = np.flatnonzero(~start & np.concatenate(([False], start[:-1])))  # the second entry of each run
        d2[fp[second]] = fc[second]
        got = out >= 0
        blob = out[got]
        unclear = np.isfinite(d2[blob]) & (d1[blob] * 3.0 > d2[blob])
        idx = np.flatnonzero(got)[unclear]
        out[idx] = -1
    return out


def _run_starts(a: np.ndarray) -> np.ndarray:
    """(E,) sorted keys -> (E,) bool: first entry of each run of equal keys (np.r_ costs more)."""
    out = np.empty(a.size, bool)
    if a.size:
        out[0] = True
        np.not_equal(a[1:], a[:-1], out=out[1:])
    return out


def roll(hist: np.ndarray, new: np.ndarray) -> np.ndarray:
    """(T, 3, D) history, (T, D) positions at t+1 (NaN = none) -> the history shifted by one frame."""
    out = np.empty_like(hist)
    out[:, :2] = hist[:, 1:]
    out[:, 2] = new
    return out
