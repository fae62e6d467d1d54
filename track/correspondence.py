"""Correspondence: which 2D blobs of C cameras belong to one marker (the new-marker search).

:func:`reconstruct` finds them: epipolar search (a candidate in camera j lies within
``epipolar_px`` of the epipolar line of a blob of camera i), triangulation of every candidate
pair, reprojection into all other cameras where the nearest blob within ``reprojection_px``
joins the point, re-triangulation from all its blobs with outlier rejection
(track.reconstruct.refine), then a greedy one-blob-one-marker selection that prefers points with
more cameras and lower residuals.  The guard ``min_support`` (>= 3 cameras, or 2 for the
binocular step) keeps false correspondences out.  Any number of cameras works; all inner work
is array code.

Not here: the triangulation formulas (track.triangulate), the refinement with outlier rejection
(track.reconstruct), tracking over time (track.tracking).
"""

from __future__ import annotations

import numpy as np
from cagecap.core.cameras import CameraSet
from cagecap.track import kernels
from cagecap.track.config import TrackerConfig
from cagecap.track.frame_blobs import FrameBlobs, Points, gather
from cagecap.track.ptv import kdtree
from cagecap.track.reconstruct import final_is_screen, refine, refine_settled
from cagecap.track.triangulate import constants_of, dlt_linear

_BIG_N = 400  # above this many blobs, candidate pairs are built per primary camera (memory)
DENSE_MAX = 200_000  # up to this many query-point distances a brute-force array beats KD trees


def _pair_candidates(cams: CameraSet, fb: FrameBlobs, avail: np.ndarray, eps_px: float,
                     fresh: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Epipolar candidate pairs among the available blobs ((n,) bool) -> (E,) cam_a, blob_a, cam_b,
    blob_b (cam_a < cam_b).

    With ``fresh`` ((n,) bool), only pairs with at least one fresh blob (the others were paired
    already and explained nothing)."""
    sel = np.flatnonzero(avail)
    cam_ids = fb.cam[sel]
    blob_ids = fb.slot[sel]
    N = cam_ids.size
    empty = np.zeros(0, np.int64)
    if N < 2:
        return empty, empty, empty, empty
    fr = None if fresh is None else fresh[sel]
    if fr is not None and int(fr.sum()) * N > _BIG_N * _BIG_N:
        fr = None  # the full search (a superset)
    if kernels.ready():  # the same pairs in the same order, one compiled call
        return kernels.epipolar_pairs(cams, fb, sel, eps_px, fr)
    h = fb.uph[sel]
    # every blob's epipolar line in every camera, once (N, C, 3): x_b^T F[ca, cb] x_a = 0
    fwd = (cams.F[cam_ids] @ h[:, None, :, None])[..., 0]  # line of blob a in image j
    bwd = (h[:, None, None, :] @ cams.F[:, cam_ids].transpose(1, 0, 2, 3))[..., 0, :]  # of blob b in image i
    if fr is not None:
        return _fresh_pairs(cam_ids, blob_ids, h, fwd, bwd, fr, eps_px)
    chunks = [np.arange(N)] if N <= _BIG_N else [np.flatnonzero(cam_ids == k) for k in range(cams.n)]
    out = []
    for a_idx in chunks:
        b_idx = np.arange(N)
        ca, cb = cam_ids[a_idx], cam_ids[b_idx]
        # pairs (a, b) with cam_a < cam_b only
        valid = ca[:, None] < cb[None, :]
        if not valid.any():
            continue
        lines = fwd[a_idx[:, None], cb[None, :]]  # (A, B, 3)
        hb = h[b_idx]
        num = np.abs(lines[..., 0] * hb[:, 0] + lines[..., 1] * hb[:, 1] + lines[..., 2])
        with np.errstate(invalid="ignore", divide="ignore"):
            d_ab = num / np.hypot(lines[..., 0], lines[..., 1])
            back = bwd[b_idx[None, :], ca[:, None]]  # lines of b in image a
            d_ba = num / np.hypot(back[..., 0], back[..., 1])
        good = valid & (np.maximum(d_ab, d_ba) <= eps_px)
        ia, ib = np.nonzero(good)
        out.append((a_idx[ia], b_idx[ib]))
    if not out:
        return empty, empty, empty, empty
    A = np.concatenate([o[0] for o in out])
    B = np.concatenate([o[1] for o in out])
    return cam_ids[A], blob_ids[A], cam_ids[B], blob_ids[B]


def _fresh_pairs(cam_ids: np.ndarray, blob_ids: np.ndarray, h: np.ndarray, fwd: np.ndarray, bwd: np.ndarray,
                 fresh: np.ndarray, eps_px: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_pair_candidates` for the pairs of a fresh blob only: the same test on (F, N) instead of (N, N)."""
    a_idx = np.flatnonzero(fresh)
    b_idx = np.arange(cam_ids.size)
    ca, cb = cam_ids[a_idx][:, None], cam_ids[None, :]
    first = ca < cb
    # each pair once: (fresh, any) with the fresh blob's camera first, or (any, fresh) from a stale blob
    valid = (ca != cb) & (first | ~fresh[None, :])
    lo = np.where(first, a_idx[:, None], b_idx[None, :])
    hi = np.where(first, b_idx[None, :], a_idx[:, None])
    lines = fwd[lo, cam_ids[hi]]  # (F, N, 3) line of the first blob in the second one's image
    hb = h[hi]
    num = np.abs(lines[..., 0] * hb[..., 0] + lines[..., 1] * hb[..., 1] + lines[..., 2])
    with np.errstate(invalid="ignore", divide="ignore"):
        d_ab = num / np.hypot(lines[..., 0], lines[..., 1])
        back = bwd[hi, cam_ids[lo]]
        d_ba = num / np.hypot(back[..., 0], back[..., 1])
    good = valid & (np.maximum(d_ab, d_ba) <= eps_px)
    A, B = lo[good], hi[good]
    order = np.lexsort((B, A))  # the order of the full search
    A, B = A[order], B[order]
    return cam_ids[A], blob_ids[A], cam_ids[B], blob_ids[B]


def reconstruct(cams: CameraSet, cfg: TrackerConfig, xn: list[np.ndarray] | FrameBlobs,
                avail: list[np.ndarray] | np.ndarray | None = None, min_support: int | None = None,
                near: tuple[np.ndarray, np.ndarray] | None = None,
                fresh: list[np.ndarray] | np.ndarray | None = None) -> Points:
    """Per-camera (N_c, 2) normalised blobs (or the frame's :class:`FrameBlobs`) -> new :class:`Points`.

    ``avail`` (per camera (N_c,) bool, or flat (n,) with FrameBlobs): the blobs that may be used.
    Every available blob is used by at most one point; points have >= ``min_support`` cameras
    (default ``cfg.min_cameras``) and every observation within ``cfg.reprojection_px``.  With
    ``near`` = ((U, 3) mm, (U,) mm radii), points with fewer than ``cfg.min_cameras`` cameras are
    kept only within a radius of one of those positions (the binocular step of tracking).  With
    ``fresh`` (like ``avail``), only points seeded by a pair with a fresh blob are sought.
    """
    C = cams.n
    fb = xn if isinstance(xn, FrameBlobs) else FrameBlobs.of(xn, cams)
    min_support = cfg.min_cameras if min_support is None else min_support
    av = fb.flat(avail)
    fr = None if fresh is None else fb.flat(fresh)
    ca, ba, cb, bb = _pair_candidates(cams, fb, av, cfg.epipolar_px, fr)
    E = ca.size
    if E == 0:
        return Points.empty(C)
    # two-view seeds (linear; refined after the other cameras joined)
    obs = np.full((C, E), -1, np.int64)
    obs[ca, np.arange(E)] = ba
    obs[cb, np.arange(E)] = bb
    if kernels.ready():  # the same linear DLT of each pair's two views, one compiled call
        X = kernels.seed_points(cams, fb, ca, ba, cb, bb)
    else:
        x, mask = gather(fb, obs)
        X = dlt_linear(cams.P, x, mask, constants_of(cams))
    keep = cams.in_volume(X)
    obs, X = obs[:, keep], X[keep]
    if X.shape[0] == 0:
        return Points.empty(C)
    # reprojection into every camera: the nearest available blob within the bound joins
    join_px = cfg.reprojection_px + cfg.epipolar_px  # seeds are two-view points: be generous once
    obs = _join(cams, fb, av, X, obs, join_px)
    sup = (obs >= 0).sum(axis=0)
    keep = sup >= min_support
    if near is not None and min_support < cfg.min_cameras:
        # weak (few-camera) candidates are only wanted close to where a lost track is expected
        weak = keep & (sup < cfg.min_cameras)
        if np.count_nonzero(weak):
            ok_w = np.zeros(int(weak.sum()), bool)
            if near[0].shape[0]:
                d, i = nearest(X[weak], near[0])
                ok_w = d <= near[1][np.minimum(i, near[0].shape[0] - 1)]
            keep[np.flatnonzero(weak)[~ok_w]] = False
    if not np.count_nonzero(keep):
        return Points.empty(C)
    obs = obs[:, keep]
    r = refine_settled(cams, cfg, fb, obs, final=False)
    X, obs, res, settled = r.X, r.obs, r.residual, r.settled
    ok = ((obs >= 0).sum(axis=0) >= min_support) & cams.in_volume(X)
    X, obs, res, settled = X[ok], obs[:, ok], res[ok], settled[ok]
    if X.shape[0] == 0:
        return Points.empty(C)
    before = obs.copy()  # _select takes blobs away from points in place
    sel = _select(obs, res, fb.offs, min_support)
    X, obs, res = X[sel], obs[:, sel], res[sel]
    # blobs may have been dropped from a point during selection: final re-triangulation (of
    # those points only when it would change nothing else: per-point results do not depend on
    # the batch)
    redo = (np.ones(sel.size, bool) if not final_is_screen(cfg)
            else ~(settled[sel] & (obs == before[:, sel]).all(axis=0)))
    n_redo = np.count_nonzero(redo)
    if n_redo == redo.size:
        X, obs, res = refine(cams, cfg, fb, obs)
    elif n_redo:
        X[redo], obs[:, redo], res[redo] = refine(cams, cfg, fb, obs[:, redo])
    ok = (obs >= 0).sum(axis=0) >= min_support
    return Points(X[ok], obs[:, ok], res[ok])


def _join(cams: CameraSet, fb: FrameBlobs, avail: np.ndarray, X: np.ndarray, obs: np.ndarray,
          radius_px: float) -> np.ndarray:
    """(M, 3) points, (C, M) observations -> the same with, where a camera has none, the nearest
    available blob ((n,) bool) within ``radius_px`` of the point's projection."""
    if kernels.ready():  # the same search, one compiled call
        return kernels.join_views(cams, fb, avail, X, obs, radius_px)
    proj_n = cams.camera_coords(X)
    z = proj_n[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = proj_n[..., :2] / z[..., None] * cams.f[:, None, :] + cams.c[:, None, :]
    obs = obs.copy()
    todo = (obs < 0) & (z > 0)
    pad = fb.pad_up
    if pad.shape[1] == 0:
        return obs
    if np.count_nonzero(avail) < avail.size:
        pad = pad.copy()
        gone = ~avail
        pad[fb.cam[gone], fb.slot[gone]] = np.nan
    if todo.size * pad.shape[1] <= DENSE_MAX:
        # few points (the usual case after tracking): one brute-force distance array beats a
        # KD tree per camera (its build costs more than the whole search)
        d = dense_distances(uv, pad)
        d[np.isnan(d)] = np.inf
        best = np.argmin(d, axis=2)
        dmin = d.min(axis=2)
        hit = todo & (dmin <= radius_px)
        obs[hit] = best[hit]
        return obs
    for k in range(cams.n):
        lo, hi = int(fb.offs[k]), int(fb.offs[k + 1])
        ids = np.flatnonzero(avail[lo:hi])
        if ids.size == 0 or not todo[k].any():
            continue
        d, i = kdtree(fb.up_flat[lo:hi][ids]).query(uv[k, todo[k]], k=1, distance_upper_bound=radius_px)
        hit = np.isfinite(d)
        t_idx = np.flatnonzero(todo[k])[hit]
        obs[k, t_idx] = ids[i[hit]]
    return obs


def nearest(q: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M, D) queries, (N, D) points (N >= 1) -> (M,) distance to the nearest point, (M,) its index.

    A brute-force distance array for small sets (a KD tree's build costs more than the search)."""
    if q.shape[0] * pts.shape[0] > DENSE_MAX:
        d, i = kdtree(pts).query(q, k=1)
        return d, i
    diff = q[:, None, :] - pts[None, :, :]
    d2 = (diff * diff).sum(axis=2)
    i = np.argmin(d2, axis=1)
    return np.sqrt(d2[np.arange(q.shape[0]), i]), i


def dense_distances(q: np.ndarray, pad: np.ndarray) -> np.ndarray:
    """(C, M, 2) query px, (C, N, 2) points (NaN padded) -> (C, M, N) distances px (NaN: no point)."""
    dx = q[:, :, None, 0] - pad[:, None, :, 0]
    dy = q[:, :, None, 1] - pad[:, None, :, 1]
    return np.sqrt(dx * dx + dy * dy)


def _select(obs: np.ndarray, res: np.ndarray, offsets: np.ndarray, min_support: int) -> np.ndarray:
    """(C, K) observations, (K,) residuals, (C + 1,) flat blob offsets per camera -> indices of
    points that share no blob (greedy by quality)."""
    if kernels.ready():  # the same rounds and tie rules, one compiled call
        return kernels.select_points(obs, res, offsets, min_support)
    C, K = obs.shape
    gid = np.where(obs >= 0, obs + offsets[:C, None], -1)  # global blob id per observation
    support = (gid >= 0).sum(axis=0)
    score = support * 1000.0 - np.minimum(res, 999.0)  # more cameras first, then lower residual
    alive = support >= min_support
    chosen: list[np.ndarray] = []
    used = np.zeros(int(offsets[-1]) + 1, bool)
    while np.count_nonzero(alive):
        cand = np.flatnonzero(alive)
        g = gid[:, cand]
        best_score = np.full(used.size, -np.inf)
        valid = g >= 0
        cam_idx, col = np.nonzero(valid)
        np.maximum.at(best_score, g[cam_idx, col], score[cand[col]])
        # a point wins when it is the best for every one of its blobs (ties: lowest index)
        is_best = np.ones(cand.size, bool)
        worse = score[cand[col]] < best_score[g[cam_idx, col]]
        is_best[np.unique(col[worse])] = False
        win = cand[is_best]
        # among exact ties for a blob keep only the first
        gw = gid[:, win]
        flat = gw[gw >= 0]
        owner = np.broadcast_to(np.arange(win.size), gw.shape)[gw >= 0]
        first = np.full(used.size, win.size, np.int64)
        np.minimum.at(first, flat, owner)
        lose = np.zeros(win.size, bool)
        lose[owner[first[flat] != owner]] = True
        win = win[~lose]
        if win.size == 0:
            break
        chosen.append(win)
        gw = gid[:, win]
        used[gw[gw >= 0]] = True
        alive[win] = False
        # the rest lose the blobs just taken; those left with too few cameras are out
        taken = (gid >= 0) & used[np.maximum(gid, 0)]
        taken[:, ~alive] = False  # the winners keep their blobs
        gid[taken] = -1
        obs[taken] = -1
        support = (gid >= 0).sum(axis=0)
        score = support * 1000.0 - np.minimum(res, 999.0)
        alive &= support >= min_support
    return np.concatenate(chosen) if chosen else np.zeros(0, np.int64)
