"""The global per-frame tracking algorithm (docs/algorithms.md §5): 2D blobs in, labelled 3D markers out.

Per frame, for the tracks alive at t (all state in arrays, one row per track):

1. **2D fast path.** Each track's blob in every camera is predicted with the four-frame window
   (its own 2D history where it has one, else the projection of its predicted 3D position) and
   linked to the nearest blob in the search region (track.ptv, one assignment over all cameras);
   the track is re-triangulated from the linked blobs, observations with a reprojection error
   above the bound are dropped, and the result must lie near the 3D prediction.
2. **Binocular / new reconstruction** from the blobs nobody claimed (track.reconstruct), 2-camera
   points allowed.
3. **3D tracking** of tracks still unlinked against those new points with the 3D window, then again
   with regions enlarged by ``search_scale``.
4. **Prediction**: tracks still missing continue at constant velocity, flagged predicted, for at most
   ``max_gap_frames``; then they end.

New markers are acquired in any frame: a new point with >= ``min_cameras`` cameras starts a track at
once; with ``min_cameras: 2`` a 2-camera point starts a tentative track that is published after
``confirm_frames`` frames in a row (ghosts do not persist and never become tracks).  Ids are stable
and never reused.

Not here: frame assembly (track.assembly), the process and its sockets (track.service).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from cagecap.core.cameras import CameraSet
from cagecap.core.wire import MARKER_NEW, MARKER_PREDICTED, MARKER_TWO_CAMERA
from cagecap.track import ptv
from cagecap.track.config import TrackerConfig
from cagecap.track.correspondence import DENSE_MAX, nearest, reconstruct
from cagecap.track.frame_blobs import FrameBlobs, Points, gather
from cagecap.track.reconstruct import refine_with_normal
from cagecap.track.triangulate import prior_from_normal, prior_step
from scipy.spatial import cKDTree

_CAM_OFFSET_PX = 1.0e5   # separates cameras in one KD tree: no search region spans two cameras
_FAST_RELINK_FRAMES = 2  # tracks missing longer than this are re-found in 3D only
_STATIC_PX = 0.5         # an unclaimed blob this close to last frame's is the same (a static reflection)
_AMBIGUITY_RATIO = 2.0   # a lost track takes a point only when it is this much closer than any other
_ON_TRACK_PX = 2.0       # an unclaimed blob this close to a linked track's reprojection is a view of it


@dataclass(frozen=True)
class TrackFrame:
    """One frame's published markers (K of them).

    ids (K,) int64, X (K, 3) mm, residual (K,) px RMS reprojection error (-1 when predicted),
    residual_mm (K,) the same as a distance to the rays at the marker's depth, cameras (C, K) bool,
    flags (K,) uint8 (FLAG_*).
    """

    ids: np.ndarray
    X: np.ndarray
    residual: np.ndarray
    residual_mm: np.ndarray
    cameras: np.ndarray
    flags: np.ndarray

    @property
    def n_cameras(self) -> np.ndarray:
        return self.cameras.sum(axis=0)

    @property
    def measured(self) -> np.ndarray:
        return (self.flags & MARKER_PREDICTED) == 0


class Tracker:
    """Stateful tracker over frames: ``step(xn)`` with per-camera (N_c, 2) normalised blobs."""

    def __init__(self, cams: CameraSet, cfg: TrackerConfig):
        self.cams = cams
        self.cfg = cfg
        C = cams.n
        self.next_id = 1
        self.ids = np.zeros(0, np.int64)
        self.hist = np.zeros((0, 3, 3))       # (T, 3, 3) mm at t-2, t-1, t (NaN unknown; predicted kept)
        self.hist2 = np.zeros((0, C, 3, 2))   # (T, C, 3, 2) undistorted px of the track's blob per camera
        self.vel = np.zeros((0, 3))           # (T, 3) mm/frame at the last measurement
        self.vel_ok = np.zeros(0, bool)       # vel was measured (not a just-born track)
        self.missing = np.zeros(0, np.int64)  # frames since the last measurement
        self.age = np.zeros(0, np.int64)      # measured frames
        self.confirmed = np.zeros(0, bool)
        self.frames = 0
        self._prep: tuple | None = None  # prepare()'s result for the next step
        self._duds: np.ndarray | None = None  # last frame's unclaimed blobs (cameras apart), if they explained nothing

    @property
    def n_tracks(self) -> int:
        return int(self.ids.size)

    # ------------------------------------------------------------------ prediction
    def _predict(self) -> tuple[np.ndarray, np.ndarray]:
        """(T, 3) predicted mm, (T,) bool own motion known."""
        pred, own = ptv.predict(self.hist, correlation_radius=self.cfg.correlation_radius_mm)
        # across gaps, and just after one, constant velocity from the last measurement
        gap = (self.missing > 0) | (~own & self.vel_ok)
        if np.count_nonzero(gap):
            pred[gap] = self.hist[gap, 2] + self.vel[gap]
        return pred, own & (self.missing == 0)

    def prepare(self) -> None:
        """Compute what the next :meth:`step` needs from the tracks alone (predictions, 2D search
        regions, 3D gates) now, e.g. while waiting for the next frame's packets: the step then
        has less to do once they are there.  Optional; the state must not change in between."""
        self._prep = self._prepare()

    def _prepare(self) -> tuple:
        """(key, (T, 3) predicted mm, (T,) own motion known, (C, T, 2) predicted undistorted px of the
        2D fast path (NaN: not looked for), (T,) its px radii, (T,) 3D link gates mm)."""
        cfg = self.cfg
        pred, own = self._predict()
        grow = 1.0 + 0.25 * self.missing  # prediction error grows with the gap
        limit = cfg.search_3d_mm * np.where(own, 1.0, np.where(self.missing > 0, grow, cfg.search_scale))
        # after a gap of a few frames the prediction has drifted: such tracks are found again
        # only in 3D, where ambiguity between lost neighbours can be seen
        fast = np.where((self.missing <= _FAST_RELINK_FRAMES)[:, None], pred, np.nan)
        q, radius = self._fast_regions(fast, own)
        return (self.frames, self.n_tracks), pred, own, q, radius, limit

    # ------------------------------------------------------------------ the frame
    def step(self, xn: list[np.ndarray] | FrameBlobs,
             doubtful: list[np.ndarray] | np.ndarray | None = None) -> TrackFrame:
        """Per-camera (N_c, 2) normalised blobs of one frame (or its :class:`FrameBlobs`) -> the
        frame's :class:`TrackFrame`.

        ``doubtful`` (per camera (N_c,) bool, or flat (n,) bool, e.g. elongated blobs that may be
        two merged markers) marks blobs a track uses only when it has fewer than three other views.
        """
        cams, cfg = self.cams, self.cfg
        C, T = cams.n, self.n_tracks
        # all cameras' blobs in flat arrays, built once (every stage gathers from them)
        fb = xn if isinstance(xn, FrameBlobs) else FrameBlobs.of(xn, cams)
        prep = self._prep if self._prep is not None and self._prep[0] == (self.frames, T) else self._prepare()
        self._prep = None
        _, pred, own, q, radius, limit = prep
        obs = np.full((C, T), -1, np.int64)
        if T:
            obs = self._fast_path(fb, q, radius)
            if doubtful is not None:
                obs = _drop_doubtful(fb, obs, doubtful)
        X, obs, res, normal = refine_with_normal(cams, cfg, fb, obs)
        support = (obs >= 0).sum(axis=0)
        jump = np.linalg.norm(X - pred, axis=1)
        # (comparisons with NaN are False and raise no warning)
        linked = (support >= 2) & (jump <= limit) & cams.in_volume(X)
        # two views fix depth poorly and have no redundancy against a wrong blob: hold them
        # closer to the prediction
        linked &= (support >= 3) | ((jump <= cfg.two_camera_jump_mm) & (res <= cfg.two_camera_residual_px))
        # a 2-camera link continues a track only near its prediction: a drifting prediction
        # would too easily meet an epipolar-consistent pair of other markers' blobs
        linked &= (support >= 3) | (cfg.two_camera & (own | (self.missing > 0)))
        obs[:, ~linked] = -1
        # two-view points of tracks in motion: fused with the prediction (depth is their weak axis)
        two = linked & (support == 2) & own
        if np.count_nonzero(two) and cfg.prior_sigma_mm > 0:
            if normal is not None:  # the fit's normal matrices: one 3x3 solve per point
                w = (cfg.blob_sigma_px / cfg.prior_sigma_mm) ** 2
                X[two] = prior_from_normal(normal[two], X[two], pred[two], w)
            else:
                X[two] = self._with_prior(fb, obs[:, two], X[two], pred[two])
        avail = np.ones(fb.n, bool)
        claimed = fb.index(obs[:, linked])
        avail[claimed[claimed < fb.n]] = False
        # 2: binocular and new reconstruction from the unclaimed blobs
        unl = np.flatnonzero(~linked)
        near = None
        if cfg.min_cameras > 2:
            r_near = cfg.search_3d_mm * cfg.search_scale * (1.0 + 0.25 * self.missing[unl])
            near = (pred[unl], r_near)
        left = fb.up_flat[:fb.n][avail]
        left[:, 0] += fb.cam[avail] * _CAM_OFFSET_PX  # cameras apart: one nearest-point search for all
        # blobs that sat unclaimed and explained nothing last frame (static reflections, lone
        # views) are paired again only with fresh ones: their own pairs found nothing then
        fresh = None if np.count_nonzero(self.missing[unl] == 0) else self._fresh_leftovers(left, avail)
        if fresh is not None and np.count_nonzero(fresh):
            fresh = self._not_on_linked(fb, fresh, X[linked])
        if fresh is not None and not np.count_nonzero(fresh):
            new = Points.empty(C)  # the same unexplained blobs as last frame
        else:
            new = reconstruct(cams, cfg, fb, avail, min_support=2 if cfg.two_camera else cfg.min_cameras,
                              near=near, fresh=fresh)
        self._duds = left if new.X.shape[0] == 0 else None
        new = self._drop_duplicates(new, X[linked])
        # 3: 3D tracking of the unlinked tracks against the new points, then with enlarged regions
        taken = np.zeros(new.X.shape[0], bool)
        if unl.size and new.X.shape[0]:
            # the region grows with the gap (prediction error grows with it), but slowly: a lost
            # marker must not be handed a neighbour's point
            base = cfg.search_3d_mm * (1.0 + 0.25 * self.missing[unl])
            # enlarged regions are for tracks whose motion is unknown: a track with a measured
            # velocity is predicted to a few mm, and a neighbour 40 mm away is not it
            wide = base * np.where(own[unl], 1.0, cfg.search_scale)
            for radius in (base, wide):
                todo = unl[~linked[unl]]
                free = np.flatnonzero(~taken)
                if todo.size == 0 or free.size == 0:
                    break
                r = radius[np.searchsorted(unl, todo)]
                # tracks back from a gap only take points of >= 3 cameras (see the fast path)
                a = ptv.match(pred[todo], new.X[free], r)
                weak = (a >= 0) & (self.missing[todo] > 0)
                weak[weak] = new.support[free[a[weak]]] < 3
                a[weak] = -1
                # a two-view point continues a track only as close as in the fast path
                two_v = (a >= 0)
                two_v[two_v] = new.support[free[a[two_v]]] < 3
                bad_res = np.zeros_like(two_v)
                bad_res[two_v] = new.residual[free[a[two_v]]] > cfg.two_camera_residual_px
                a[bad_res] = -1
                two_v &= ~bad_res
                if two_v.any():
                    d2 = np.linalg.norm(new.X[free[a[two_v]]] - pred[todo[two_v]], axis=1)
                    a[np.flatnonzero(two_v)[d2 > 2.0 * cfg.two_camera_jump_mm]] = -1
                a = self._unambiguous(a, todo, free, pred, new.X)
                hit = a >= 0
                tr, pt = todo[hit], free[a[hit]]
                X[tr], obs[:, tr], res[tr] = new.X[pt], new.obs[:, pt], new.residual[pt]
                linked[tr] = True
                taken[pt] = True
        # 4: what is still missing is predicted (or ends); new points start tracks
        self._update(X, obs, res, linked, fb)
        return self._births_and_output(new, taken, fb)

    def _fresh_leftovers(self, left: np.ndarray, avail: np.ndarray) -> np.ndarray | None:
        """(n,) bool: available blobs (``left``, their (K, 2) px with cameras apart) not within 0.5 px
        of an unclaimed blob that explained nothing last frame (None: no such record, all fresh)."""
        before = self._duds
        if before is None:
            return None
        out = np.zeros(avail.size, bool)
        if left.shape[0] and before.shape[0]:
            out[avail] = nearest(left, before)[0] > _STATIC_PX
        else:
            out[avail] = True
        return out

    def _not_on_linked(self, fb: FrameBlobs, fresh: np.ndarray, X_linked: np.ndarray) -> np.ndarray:
        """(n,) fresh blobs -> those farther than ``_ON_TRACK_PX`` from every linked track's
        reprojection in their camera.  The others are views of tracked markers the fast path did
        not take (merged, doubtful or outlying): a point seeded by one lies on that marker's ray,
        where a second marker would have merged with it; they are paired only with fresh blobs."""
        idx = np.flatnonzero(fresh)
        if X_linked.shape[0] == 0:
            return fresh
        uv, z = _project_px(self.cams, X_linked)  # (C, L, 2)
        d = uv[fb.cam[idx]] - fb.up_flat[idx][:, None, :]  # (F, L, 2)
        on = ((d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]) <= _ON_TRACK_PX ** 2).any(axis=1)
        out = fresh.copy()
        out[idx[on]] = False
        return out

    def _unambiguous(self, a: np.ndarray, todo: np.ndarray, free: np.ndarray, pred: np.ndarray,
                     Xn: np.ndarray) -> np.ndarray:
        """Refuse a relink after a gap when another lost track expects that point almost as well.

        A fragment (a new id) is better than an identity switch."""
        gap = np.flatnonzero((a >= 0) & (self.missing[todo] > 0))
        if gap.size == 0 or todo.size < 2:
            return a
        P = Xn[free[a[gap]]]
        D = np.linalg.norm(P[:, None, :] - pred[todo][None, :, :], axis=2)
        mine = D[np.arange(gap.size), gap].copy()
        D[np.arange(gap.size), gap] = np.inf
        amb = D.min(axis=1) < _AMBIGUITY_RATIO * mine
        out = a.copy()
        out[gap[amb]] = -1
        return out

    def _with_prior(self, fb: FrameBlobs, obs: np.ndarray, X: np.ndarray, pred: np.ndarray) -> np.ndarray:
        """Two-view points: least squares with the predicted position as a prior (sigma_blob / sigma_pred)^2."""
        x, mask = gather(fb, obs)
        w = (self.cfg.blob_sigma_px / self.cfg.prior_sigma_mm) ** 2
        # one Gauss-Newton step from the two-view optimum: the added term is quadratic
        return prior_step(self.cams.P, self.cams.f, x, mask, X, pred, w)

    def _fast_regions(self, pred: np.ndarray, own: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(T, 3) predictions -> (C, T, 2) undistorted px where each track's blob is looked for in
        each camera (NaN: not looked for), (T,) search radii px."""
        cams, cfg = self.cams, self.cfg
        C, T = cams.n, pred.shape[0]
        proj, z = _project_px(cams, pred)  # (C, T, 2) undistorted px
        # the track's own 2D window wins where it has two measured frames in that camera
        p2, own2 = ptv.predict_window(self.hist2.reshape(T * C, 3, 2))
        p2 = p2.reshape(T, C, 2).transpose(1, 0, 2)
        own2 = own2.reshape(T, C).T & (self.missing == 0)[None, :]
        q = np.where(own2[..., None], p2, proj)
        q[~(z > 0)] = np.nan
        grow = np.minimum(1.0 + 0.25 * self.missing, cfg.search_scale)
        radius = cfg.search_2d_px * np.where(own, 1.0, np.where(self.missing > 0, grow, cfg.search_scale))
        return q, radius

    def _fast_path(self, fb: FrameBlobs, q: np.ndarray, radius: np.ndarray) -> np.ndarray:
        """(C, T, 2) predicted px, (T,) radii (:meth:`_fast_regions`) -> (C, T) blob index per camera
        (-1 none): one assignment, all cameras."""
        C, T = q.shape[:2]
        if fb.n == 0:
            return np.full((C, T), -1, np.int64)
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
            pts[:, 0] += fb.cam * _CAM_OFFSET_PX
            qq = (q + np.stack([np.arange(C) * _CAM_OFFSET_PX, np.zeros(C)], 1)[:, None, :]).reshape(C * T, 2)
            a = ptv.match(qq, pts, np.tile(radius, C), tree=cKDTree(pts), exclusive=True)
        a = a.reshape(C, T)
        return np.where(a >= 0, a - offs[:C, None], -1)

    def _drop_duplicates(self, new: Points, X_linked: np.ndarray) -> Points:
        """New points closer than half the 3D search radius to a linked track are that track seen again."""
        if new.X.shape[0] == 0 or X_linked.shape[0] == 0:
            return new
        d, _ = nearest(new.X, X_linked)
        keep = d > 0.5 * self.cfg.search_3d_mm
        return Points(new.X[keep], new.obs[:, keep], new.residual[keep])

    def _update(self, X: np.ndarray, obs: np.ndarray, res: np.ndarray, linked: np.ndarray, fb: FrameBlobs) -> None:
        cfg = self.cfg
        T = self.n_tracks
        if T == 0:
            self._res, self._obs, self._linked = res, obs, linked
            return
        gap = ~linked
        newpos = np.where(linked[:, None], X, self.hist[:, 2] + self.vel)
        fresh = linked & (self.missing == 0)
        vel = np.where(fresh[:, None], X - self.hist[:, 2], self.vel)
        self.vel_ok = self.vel_ok | fresh
        refound = linked & (self.missing > 0)
        hist = ptv.roll(self.hist, newpos)
        hist[refound, :2] = np.nan  # the window restarts after a gap (predicted positions are not data)
        self.hist = hist
        self.vel = np.where(np.isfinite(vel), vel, 0.0)
        C = self.cams.n
        px = fb.up_flat[fb.index(obs).T]  # (T, C, 2), NaN where none
        self.hist2 = ptv.roll(self.hist2.reshape(T * C, 3, 2), px.reshape(T * C, 2)).reshape(T, C, 3, 2)
        self.missing = np.where(linked, 0, self.missing + 1)
        self.age = self.age + linked
        self.confirmed = self.confirmed | (self.age >= cfg.confirm_frames)
        self._res, self._obs, self._linked = res, obs, linked
        keep = (self.missing <= cfg.max_gap_frames) & (self.confirmed | ~gap)
        if np.count_nonzero(keep) < keep.size:
            self._select(keep)

    def _select(self, keep: np.ndarray) -> None:
        self.ids, self.hist, self.hist2 = self.ids[keep], self.hist[keep], self.hist2[keep]
        self.vel, self.missing, self.age = self.vel[keep], self.missing[keep], self.age[keep]
        self.vel_ok = self.vel_ok[keep]
        self.confirmed = self.confirmed[keep]
        self._res, self._obs, self._linked = self._res[keep], self._obs[:, keep], self._linked[keep]

    def _births_and_output(self, new: Points, taken: np.ndarray, fb: FrameBlobs) -> TrackFrame:
        cfg = self.cfg
        free = ~taken
        sup = new.support
        start_now = free & (sup >= cfg.min_cameras)
        tentative = free & (sup == 2) & (cfg.min_cameras <= 2) & cfg.two_camera
        born = np.flatnonzero(start_now | tentative)
        n = born.size
        old = self.ids.size
        if n:
            Xb = new.X[born]
            ids = np.arange(self.next_id, self.next_id + n, dtype=np.int64)
            self.next_id += n
            px = np.full((n, self.cams.n, 3, 2), np.nan)
            px[:, :, 2] = fb.up_flat[fb.index(new.obs[:, born]).T]
            hist = np.full((n, 3, 3), np.nan)
            hist[:, 2] = Xb
            self.ids = np.concatenate([self.ids, ids])
            self.hist = np.concatenate([self.hist, hist])
            self.hist2 = np.concatenate([self.hist2, px])
            self.vel = np.concatenate([self.vel, np.zeros((n, 3))])
            self.vel_ok = np.concatenate([self.vel_ok, np.zeros(n, bool)])
            self.missing = np.concatenate([self.missing, np.zeros(n, np.int64)])
            self.age = np.concatenate([self.age, np.ones(n, np.int64)])
            conf = start_now[born] | (cfg.confirm_frames <= 1)
            self.confirmed = np.concatenate([self.confirmed, conf])
            self._res = np.concatenate([self._res, new.residual[born]])
            self._obs = np.concatenate([self._obs, new.obs[:, born]], axis=1)
            self._linked = np.concatenate([self._linked, np.ones(n, bool)])
        self.frames += 1
        show = self.confirmed
        measured = self._linked
        seen = self._obs >= 0
        two = np.where(seen.sum(axis=0) == 2, MARKER_TWO_CAMERA, 0)
        flags = np.where(measured, two, MARKER_PREDICTED).astype(np.uint8)
        flags[old:] |= MARKER_NEW
        if np.count_nonzero(show) < show.size:
            flags, measured, seen = flags[show], measured[show], seen[:, show]
            res_px = np.where(measured, self._res[show], -1.0)
            ids, Xs = self.ids[show], self.hist[show, 2]
        else:
            res_px = np.where(measured, self._res, -1.0)
            ids, Xs = self.ids.copy(), self.hist[:, 2].copy()
        cm = seen & measured[None, :]
        # the residual as a distance at the marker's depth: mean of depth / focal length over its cameras
        z = Xs @ self.cams.P[:, 2, :3].T + self.cams.P[:, 2, 3]  # (K, C) depth mm
        mm_per_px = np.where(cm, z.T / self.cams.f.mean(axis=1)[:, None], 0.0).sum(axis=0) / np.maximum(1, cm.sum(0))
        res_mm = np.where(res_px >= 0, res_px * mm_per_px, -1.0)
        return TrackFrame(ids=ids, X=Xs, residual=res_px, residual_mm=res_mm, cameras=cm, flags=flags)


def _drop_doubtful(fb: FrameBlobs, obs: np.ndarray, doubtful: list[np.ndarray] | np.ndarray) -> np.ndarray:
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
    bad = flat[fb.index(obs)]
    sound = ((obs >= 0) & ~bad).sum(axis=0)
    drop = bad & (sound >= 2)[None, :]
    return np.where(drop, -1, obs)


def _project_px(cams: CameraSet, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T, 3) mm -> (C, T, 2) undistorted px, (C, T) depth."""
    Xc = cams.camera_coords(X)
    z = Xc[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = Xc[..., :2] / z[..., None] * cams.f[:, None, :] + cams.c[:, None, :]
    return uv, z
