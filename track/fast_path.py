"""The 2D fast path of the tracker (docs/algorithms.md §5, step 1): each track's blob predicted in
every camera and linked to the nearest blob in its search region, one assignment over all cameras;
and which of the blobs it left are worth pairing again (static reflections, views of linked markers).

Not here: what follows the link (re-triangulation and gates, track.tracking).
"""

from __future__ import annotations

import numpy as np
from cagecap.core.cameras import CameraSet
from cagecap.track import kernels, ptv
from cagecap.track.config import TrackerConfig
from cagecap.track.correspondence import DENSE_MAX, nearest
from cagecap.track.frame_blobs import FrameBlobs

CAM_OFFSET_PX = 1.0e5  # separates cameras in one KD tree: no search region spans two cameras
STATIC_PX = 0.5         # an unclaimed blob this close to last frame's is the same (a static reflection)
ON_TRACK_PX = 2.0       # an unclaimed blob this close to a linked track's reprojection is a view of it


def fast_regions(cams: CameraSet, cfg: TrackerConfig, pred: np.ndarray, own: np.ndarray, hist2: np.ndarray,
                 missing: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T, 3) predictions, (T,) own motion known, (T, C, 3, 2) the tracks' 2D windows px, (T,) frames
    missing -> (C, T, 2) undistorted px where each track's blob is looked for in each camera (NaN:
    not looked for), (T,) search radii px."""
    if kernels.ready():  # the same, in one compiled call
        return kernels.fast_regions(cams, cfg, pred, own, hist2, missing)
    C, T = cams.n, pred.shape[0]
    proj, z = project_px(cams, pred)  # (C, T, 2) undistorted px
    # the track's own 2D window wins where it has two measured frames in that camera
    p2, own2 = ptv.predict_window(hist2.reshape(T * C, 3, 2))
    p2 = p2.reshape(T, C, 2).transpose(1, 0, 2)
    own2 = own2.reshape(T, C).T & (missing == 0)[None, :]
    q = np.where(own2[..., None], p2, proj)
    q[~(z > 0)] = np.nan
    grow = np.minimum(1.0 + 0.25 * missing, cfg.search_scale)
    radius = cfg.search_2d_px * np.where(own, 1.0, np.where(missing > 0, grow, cfg.search_scale))
    return q, radius

def fast_path(fb: FrameBlobs, q: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """(C, T, 2) predicted px, (T,) radii (:func:`fast_regions`) -> (C, T) blob index per camera
    (-1 none): one assignment, all cameras."""
    C, T = q.shape[:2]
    if fb.n == 0:
        return np.full((C, T), -1, np.int64)
    if kernels.ready():  # the same assignment, in one compiled call
        return kernels.fast_match(q, radius, fb.up_flat, fb.offs, fb.n, ptv.MAX_CANDIDATES)
    offs = fb.offs
    pad = fb.pad_up
    N = pad.shape[1]
    if C * T * N <= DENSE_MAX:
        # one (C, T, N) distance array: cheaper than building and querying a KD tree
        dx = q[:, :, None, 0] - pad[:, None, :, 0]
        dy = q[:, :, None, 1] - pad[:, None, :, 1]
        d2 = dx * dx + dy * dy
        k = np.flatnonzero(d2 <= (radius * radius)[None, :, None])
        rows, n_i = np.divmod(k, N)  # rows = c * T + t
        c_i = rows // T
        cols, dist = offs[c_i] + n_i, np.sqrt(d2.reshape(-1)[k])
        if rows.size and np.bincount(rows).max() > ptv.MAX_CANDIDATES:
            # the nearest few per track and camera, as the KD-tree query gives them
            order = np.lexsort((dist, rows))
            rows, cols, dist = rows[order], cols[order], dist[order]
            start = np.flatnonzero(np.r_[True, rows[1:] != rows[:-1]])
            rank = np.arange(rows.size) - np.repeat(start, np.diff(np.r_[start, rows.size]))
            keep = rank < ptv.MAX_CANDIDATES
            rows, cols, dist = rows[keep], cols[keep], dist[keep]
        a = ptv.match_edges(q.reshape(C * T, 2), np.zeros((fb.n, 2)), np.tile(radius, C),
                            rows, cols, dist, exclusive=True)
    else:
        pts = fb.up_flat[:fb.n].copy()
        pts[:, 0] += fb.cam * CAM_OFFSET_PX
        qq = (q + np.stack([np.arange(C) * CAM_OFFSET_PX, np.zeros(C)], 1)[:, None, :]).reshape(C * T, 2)
        a = ptv.match(qq, pts, np.tile(radius, C), tree=ptv.kdtree(pts), exclusive=True)
    a = a.reshape(C, T)
    return np.where(a >= 0, a - offs[:C, None], -1)


def drop_doubtful(fb: FrameBlobs, obs: np.ndarray, doubtful: list[np.ndarray] | np.ndarray) -> np.ndarray:
    """(C, T) blob indices -> the same without doubtful blobs where >= 2 sound views remain.

    ``doubtful``: per camera (N_c,) bool (an empty array: none of that camera's blobs), or flat (n,)."""
    flat = np.zeros(fb.n + 1, bool)
    sizes = fb.sizes
    if isinstance(doubtful, np.ndarray):
        flat[:fb.n] = doubtful
    elif all(d.size == n for d, n in zip(doubtful, sizes)):
        if fb.n:
            np.concatenate(doubtful, out=flat[:fb.n])
    else:
        for k, d in enumerate(doubtful):
            if d.size == sizes[k]:
                flat[fb.offs[k]:fb.offs[k + 1]] = d
    if not np.count_nonzero(flat):
        return obs
    if kernels.ready():
        return kernels.drop_doubtful(flat, obs, fb.offs)
    bad = flat[fb.index(obs)]
    sound = ((obs >= 0) & ~bad).sum(axis=0)
    drop = bad & (sound >= 2)[None, :]
    return np.where(drop, -1, obs)


def project_px(cams: CameraSet, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T, 3) mm -> (C, T, 2) undistorted px, (C, T) depth."""
    Xc = cams.camera_coords(X)
    z = Xc[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = Xc[..., :2] / z[..., None] * cams.f[:, None, :] + cams.c[:, None, :]
    return uv, z


def fresh_leftovers(left: np.ndarray, avail: np.ndarray, before: np.ndarray | None) -> np.ndarray | None:
    """(n,) bool: available blobs (``left``, their (K, 2) px with cameras apart) not within 0.5 px
    of an unclaimed blob that explained nothing last frame (``before``; None: no such record,
    all fresh)."""
    if before is None:
        return None
    out = np.zeros(avail.size, bool)
    if left.shape[0] and before.shape[0]:
        out[avail] = kernels.far_from(left, before, STATIC_PX) if kernels.ready() else \
            nearest(left, before)[0] > STATIC_PX
    else:
        out[avail] = True
    return out

def not_on_linked(cams: CameraSet, fb: FrameBlobs, fresh: np.ndarray, X_linked: np.ndarray) -> np.ndarray:
    """(n,) fresh blobs -> those farther than ``ON_TRACK_PX`` from every linked track's
    reprojection in their camera.  The others are views of tracked markers the fast path did
    not take (merged, doubtful or outlying): a point seeded by one lies on that marker's ray,
    where a second marker would have merged with it; they are paired only with fresh blobs."""
    idx = np.flatnonzero(fresh)
    if X_linked.shape[0] == 0:
        return fresh
    if kernels.ready():
        return kernels.on_tracks(cams, fb, fresh, X_linked, ON_TRACK_PX)
    uv, z = project_px(cams, X_linked)  # (C, L, 2)
    d = uv[fb.cam[idx]] - fb.up_flat[idx][:, None, :]  # (F, L, 2)
    on = ((d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]) <= ON_TRACK_PX ** 2).any(axis=1)
    out = fresh.copy()
    out[idx[on]] = False
    return out
