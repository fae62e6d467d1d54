"""The global per-frame tracking algorithm (docs/algorithms.md §5): 2D blobs in, labelled 3D markers out.

Per frame, for the tracks alive at t (all state in arrays, one row per track):

1. **2D fast path.** Each track's blob in every camera is predicted with the four-frame window
   (its own 2D history where it has one, else the projection of its predicted 3D position) and
   linked to the nearest blob in the search region (track.ptv, one assignment over all cameras);
   the track is re-triangulated from the linked blobs, observations with a reprojection error
   above the bound are dropped, and the result must lie near the 3D prediction.
2. **Binocular / new reconstruction** from the blobs nobody claimed (track.correspondence), 2 cameras allowed.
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

from collections import Counter
from dataclasses import dataclass

import numpy as np
from cagecap.core.cameras import CameraSet
from cagecap.core.wire import MARKER_NEW, MARKER_PREDICTED, MARKER_PROVISIONAL, MARKER_TWO_CAMERA
from cagecap.track import compiled_state, kernels, ptv, relink
from cagecap.track.config import TrackerConfig
from cagecap.track.correspondence import nearest, reconstruct
from cagecap.track.fast_path import (
    CAM_OFFSET_PX,
    drop_doubtful,
    fast_path,
    fast_regions,
    fresh_leftovers,
    not_on_linked,
)
from cagecap.track.frame_blobs import FrameBlobs, Points, gather
from cagecap.track.identity import EARLY_FRAMES, DecisionLag, RigidGroups
from cagecap.track.reconstruct import refine_with_normal
from cagecap.track.triangulate import prior_from_normal, prior_step

_FAST_RELINK_FRAMES = 2  # tracks missing longer than this are re-found in 3D only
_CHECK_JUMP_MM = 4.0    # a fast-path link this far off its prediction is checked against the rigid group ...
_CHECK_JUMP_SHARE = 2.0  # ... and this many times off the track's usual prediction error
_GROUP_SAMPLE_HZ = 30.0  # rigid group statistics sampled this often
_COMPETE_WINDOWS = 2     # a lost track competes for re-links (without taking any) this many re-link windows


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
    """Stateful tracker over frames: ``step(xn)`` with per-camera (N_c, 2) normalised blobs.

    ``step`` returns the frame at once (flagged ``MARKER_PROVISIONAL`` with a decision lag > 0);
    :meth:`pop_final` gives the frames whose identities are final, ``decision_lag_frames`` later,
    with glitches and short gaps bridged (:class:`~cagecap.track.identity.DecisionLag`); :meth:`flush`
    the rest at the end.  ``fps`` converts ``relink_window_s`` to frames."""

    def __init__(self, cams: CameraSet, cfg: TrackerConfig, fps: float = 100.0):
        self.cams = cams
        self.cfg = cfg
        C = cams.n
        self.lag = DecisionLag(cfg.decision_lag_frames)
        self.groups = RigidGroups()
        self.fps = float(fps)
        self.relink_frames = max(cfg.max_gap_frames, int(round(cfg.relink_window_s * fps)))
        # the rigid groups are sampled about 30 times a second (weighted by the frames a sample stands for)
        self.sample_every = max(1, int(round(fps / _GROUP_SAMPLE_HZ)))
        self.last_X = np.zeros((0, 3))          # (T, 3) mm at the last measurement
        self.need = np.zeros(0, np.int64)       # measured frames a track needs to be published
        self.orphan = np.zeros(0, np.int64)     # markers of its cluster that ended: they may come back as other ids
        self.relinks: Counter[int] = Counter()  # id -> times found again after a gap
        self.glitches: Counter[int] = Counter()  # id -> one-frame spikes stepped over
        self.refused = 0                        # re-links refused as ambiguous (a new id instead)
        self.births_after_start = 0             # ids started after the first frame
        self.born = np.zeros(0, np.int64)       # frame a track started
        self.next_id = 1
        self.ids = np.zeros(0, np.int64)
        self.hist = np.zeros((0, 3, 3))       # (T, 3, 3) mm at t-2, t-1, t (NaN unknown; predicted kept)
        self.hist2 = np.zeros((0, C, 3, 2))   # (T, C, 3, 2) undistorted px of the track's blob per camera
        self.vel = np.zeros((0, 3))           # (T, 3) mm/frame at the last measurement
        self.vel_ok = np.zeros(0, bool)       # vel was measured (not a just-born track)
        self.missing = np.zeros(0, np.int64)  # frames since the last measurement
        self.err = np.zeros(0)                # mm the track's usual distance from its prediction (running mean)
        self.off = np.zeros(0, bool)          # its last link was off its prediction (by more than the check)
        self.age = np.zeros(0, np.int64)      # measured frames
        self.confirmed = np.zeros(0, bool)
        self.frames = 0
        self._prep: tuple | None = None  # prepare()'s result for the next step
        self._duds: np.ndarray | None = None  # last frame's unclaimed blobs (cameras apart), if they explained nothing
        self._depth: tuple[np.ndarray, np.ndarray] | None = None  # the cameras' depth rows (_depth_rows)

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
        if kernels.ready():  # the same, in one compiled call (track.jit_state.predict)
            pred, own, limit, fast = compiled_state.predict(self, _FAST_RELINK_FRAMES)
        else:
            pred, own = self._predict()
            grow = 1.0 + 0.25 * self.missing  # prediction error grows with the gap
            limit = cfg.search_3d_mm * np.where(own, 1.0, np.where(self.missing > 0, grow, cfg.search_scale))
            # after a gap of a few frames the prediction has drifted: such tracks are found again only in 3D,
            # where ambiguity between lost neighbours can be seen; and a track seen once has no motion yet: its
            # next point is chosen in 3D, by its neighbours' motion (with two cameras only, whose points are
            # half ghosts, it keeps the 2D path)
            fast = np.where(((self.missing <= _FAST_RELINK_FRAMES) & (own | self.vel_ok | (cfg.min_cameras < 3))
                             )[:, None], pred, np.nan)
        q, radius = fast_regions(self.cams, self.cfg, fast, own, self.hist2, self.missing)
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
            obs = fast_path(fb, q, radius)
            if doubtful is not None:
                obs = drop_doubtful(fb, obs, doubtful)
        X, obs, res, normal = refine_with_normal(cams, cfg, fb, obs)
        if kernels.ready():  # the same gates, in one compiled call (track.jit_state.link_gates)
            linked, support, back = compiled_state.gates(self, X, obs, res, pred, limit, own, _CHECK_JUMP_MM,
                                                         _CHECK_JUMP_SHARE)
        else:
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
            # found again after a gap, or off its prediction: its rigid group must agree
            # (two-view points: their depth is too loose for the group, they are held near the prediction)
            check = np.maximum(_CHECK_JUMP_MM, _CHECK_JUMP_SHARE * self.err)  # (a fast limb is predicted less well)
            back = np.flatnonzero(linked & (support >= 3) & ((self.missing > 0) | ~(jump <= check)))
        if back.size:
            ref = linked & (self.missing == 0)
            gap = self.missing[back] > 0
            off, back = back[~gap], back[gap]
            if off.size:
                linked[off] = relink.rigid_ok(self, off, X[off], X, ref)
            if back.size:
                linked[back] = relink.gap_link_ok(self, back, X[back], X, ref, pred)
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
            # (tracks past the predicted gap are found by their group, from points of >= 3 cameras)
            act = unl[self.missing[unl] <= cfg.max_gap_frames]
            r_near = cfg.search_3d_mm * cfg.search_scale * (1.0 + 0.25 * self.missing[act])
            near = (pred[act], r_near)
        left = fb.up_flat[:fb.n][avail]
        left[:, 0] += fb.cam[avail] * CAM_OFFSET_PX  # cameras apart: one nearest-point search for all
        # blobs that sat unclaimed and explained nothing last frame (static reflections, lone
        # views) are paired again only with fresh ones: their own pairs found nothing then
        fresh = None if np.count_nonzero(self.missing[unl] == 0) else fresh_leftovers(left, avail, self._duds)
        if fresh is not None and np.count_nonzero(fresh):
            fresh = not_on_linked(self.cams, fb, fresh, X[linked])
        if fresh is not None and not np.count_nonzero(fresh):
            new = Points.empty(C)  # the same unexplained blobs as last frame
        else:
            new = reconstruct(cams, cfg, fb, avail, min_support=2 if cfg.two_camera else cfg.min_cameras,
                              near=near, fresh=fresh)
        self._duds = left if new.X.shape[0] == 0 else None
        new = self._drop_duplicates(new, X[linked])
        # 3: 3D tracking of the unlinked tracks against the new points (track.relink): the tracks with a
        # past first, then what the glitch and group rules find, then the tracks seen once (a new id must not
        # take the point of a marker that came back)
        taken = np.zeros(new.X.shape[0], bool)
        young = unl[~self.vel_ok[unl] & (self.missing[unl] == 0) & (cfg.min_cameras >= 3)]
        if unl.size and new.X.shape[0]:
            relink.link_3d(self, np.setdiff1d(unl, young), pred, own, new, taken, X, obs, res, linked)
        if unl.size:
            relink.skip_glitch(self, new, taken, X, obs, res, linked)
        if unl.size and np.count_nonzero(~taken):
            relink.relink_by_group(self, new, taken, X, obs, res, linked, pred)
        if young.size:
            young = relink.drop_spike_births(self, young, linked)
        if young.size and np.count_nonzero(~taken):
            pred = pred.copy()
            voted = relink.vote(self, young, pred, new.X, X, linked)
            relink.link_3d(self, young, pred, own, new, taken, X, obs, res, linked, voted)
        # a new point near a track lost just now may be that marker's one-frame spike: held a frame
        lost = np.flatnonzero(~linked & self.confirmed & (self.missing <= 1))
        # 4: what is still missing is predicted (or ends); new points start tracks
        self._update(X, obs, res, linked, fb, pred, own)
        return self._births_and_output(new, taken, fb, pred[lost])

    def pop_final(self) -> list[TrackFrame]:
        """The frames that became final since the last call (oldest first)."""
        return self.lag.pop()

    def flush(self) -> list[TrackFrame]:
        """At the end of a take: every frame still pending, final now."""
        return self.lag.flush()

    def identity_stats(self) -> dict[int, dict[str, int]]:
        """id -> {relinks, bridged, glitches}, for the ids that had any."""
        ids = set(self.relinks) | set(self.lag.bridged) | set(self.glitches)
        return {i: {"relinks": self.relinks[i], "bridged": self.lag.bridged[i], "glitches": self.glitches[i]}
                for i in sorted(ids)}

    def _with_prior(self, fb: FrameBlobs, obs: np.ndarray, X: np.ndarray, pred: np.ndarray) -> np.ndarray:
        """Two-view points: least squares with the predicted position as a prior (sigma_blob / sigma_pred)^2."""
        x, mask = gather(fb, obs)
        w = (self.cfg.blob_sigma_px / self.cfg.prior_sigma_mm) ** 2
        # one Gauss-Newton step from the two-view optimum: the added term is quadratic
        return prior_step(self.cams.P, self.cams.f, x, mask, X, pred, w)

    def _drop_duplicates(self, new: Points, X_linked: np.ndarray) -> Points:
        """New points closer than half the 3D search radius to a linked track are that track seen again."""
        if new.X.shape[0] == 0 or X_linked.shape[0] == 0:
            return new
        d, _ = nearest(new.X, X_linked)
        keep = d > 0.5 * self.cfg.search_3d_mm
        return Points(new.X[keep], new.obs[:, keep], new.residual[keep])

    def _update(self, X: np.ndarray, obs: np.ndarray, res: np.ndarray, linked: np.ndarray, fb: FrameBlobs,
                pred: np.ndarray, own: np.ndarray) -> None:
        """The state one frame on; the rigid groups learn from points of >= 3 views on the track's own
        prediction only (not a spike, not a loose two-view depth)."""
        cfg = self.cfg
        T = self.n_tracks
        if T == 0:
            self._res, self._obs, self._linked = res, obs, linked
            return
        refound = linked & (self.missing > 0)
        back = np.flatnonzero(refound)
        for r in back.tolist():  # counted; a gap within the lag is bridged
            self.relinks[int(self.ids[r])] += 1
            self.lag.bridge_gap(int(self.ids[r]), int(self.missing[r]), self.last_X[r], X[r])
        if self.lag.lag:  # a point off the prediction after which the track found nothing was a guess
            guess = np.flatnonzero(self.off & ~linked & (self.missing == 0))
            if guess.size:
                self.lag.retract(self.ids[guess])
        if kernels.ready():  # the same, in one compiled call (track.jit_state.advance)
            keep = self._advance_compiled(X, obs, linked, fb, pred, own, back)
        else:
            keep = self._advance(X, obs, linked, fb, pred, own, back, refound)
        self._res, self._obs, self._linked = res, obs, linked
        if np.count_nonzero(keep) < keep.size:
            # kept for the re-link window when a rigid group can find them again, and as long again as
            # competitors only: a marker back after a longer gap must not take a neighbour's id
            wait = np.flatnonzero(~keep & self.confirmed & (self.missing <= _COMPETE_WINDOWS * self.relink_frames))
            if wait.size:  # (a track of the take's first frames lost before it learned a group: by their distances)
                need = np.where(self.born[wait] < cfg.rigid_min_frames, EARLY_FRAMES, cfg.rigid_min_frames)
                keep[wait] = (self.groups.n[wait] >= need[:, None]).any(axis=1)
            if np.count_nonzero(keep) < keep.size:
                self._select(keep)

    def _advance_compiled(self, X: np.ndarray, obs: np.ndarray, linked: np.ndarray, fb: FrameBlobs, pred: np.ndarray,
                          own: np.ndarray, back: np.ndarray) -> np.ndarray:
        """:meth:`_advance` by track.jit_state.advance -> (T,) keep."""
        fresh = linked & (self.missing == 0) if back.size else None
        clean, keep = compiled_state.advance(self, X, obs, linked, fb, pred, own, 2 * _CHECK_JUMP_MM, _CHECK_JUMP_MM,
                                             _CHECK_JUMP_SHARE)
        if fresh is not None:
            self._group_velocity(back, fresh, self.vel)
        self._learn(X, clean)
        return keep

    def _group_velocity(self, back: np.ndarray, fresh: np.ndarray, vel: np.ndarray) -> None:
        """A marker found again (``back``) moves on with its rigid group (its own velocity is old): ``vel``
        (T, 3) of those rows set to the mean of their partners measured in both frames (``fresh``)."""
        cfg = self.cfg
        part, _ = self.groups.partners(back, fresh, cfg.rigid_min_frames, cfg.rigid_std_mm)
        k = part.sum(axis=1)
        with np.errstate(invalid="ignore"):
            v = (part.astype(np.float64) @ np.nan_to_num(vel * fresh[:, None])) / k[:, None]
        vel[back[k > 0]] = v[k > 0]

    def _learn(self, X: np.ndarray, clean: np.ndarray) -> None:
        """The rigid groups sampled (every ``sample_every`` frames) from the clean, confirmed points."""
        if self.frames % self.sample_every == 0:
            cfg = self.cfg
            self.groups.update(X, clean & self.confirmed, float(self.sample_every), cfg.rigid_min_frames,
                               cfg.rigid_tolerance_mm)

    def _advance(self, X: np.ndarray, obs: np.ndarray, linked: np.ndarray, fb: FrameBlobs, pred: np.ndarray,
                 own: np.ndarray, back: np.ndarray, refound: np.ndarray) -> np.ndarray:
        """The state's arrays one frame on (see track.jit_state.advance) -> (T,) keep."""
        cfg = self.cfg
        T = self.n_tracks
        gap = ~linked
        jump = np.linalg.norm(X - pred, axis=1)
        clean = linked & own & ((obs >= 0).sum(axis=0) >= 3) & (jump <= 2 * _CHECK_JUMP_MM)
        self.off = linked & ~(jump <= np.maximum(_CHECK_JUMP_MM, _CHECK_JUMP_SHARE * self.err))
        self.err = np.where(clean, 0.9 * self.err + 0.1 * np.where(clean, jump, 0.0), self.err)
        # past the predicted gap a lost track waits where it was (for its rigid group to find it)
        coast = np.where((self.missing < cfg.max_gap_frames)[:, None], self.vel, 0.0)
        newpos = np.where(linked[:, None], X, self.hist[:, 2] + coast)
        fresh = linked & (self.missing == 0)
        vel = np.where(fresh[:, None], X - self.hist[:, 2], self.vel)
        if back.size:
            self._group_velocity(back, fresh, vel)
        self.vel_ok = self.vel_ok | fresh
        self.last_X = np.where(linked[:, None], X, self.last_X)
        hist = ptv.roll(self.hist, newpos)
        hist[refound, :2] = np.nan  # the window restarts after a gap (predicted positions are not data)
        self.hist = hist
        self.vel = np.where(np.isfinite(vel), vel, 0.0)
        C = self.cams.n
        px = fb.up_flat[fb.index(obs).T]  # (T, C, 2), NaN where none
        self.hist2 = ptv.roll(self.hist2.reshape(T * C, 3, 2), px.reshape(T * C, 2)).reshape(T, C, 3, 2)
        self.missing = np.where(linked, 0, self.missing + 1)
        self.age = self.age + linked
        self.confirmed = self.confirmed | (self.age >= self.need)
        self._learn(X, clean)
        return (self.missing <= cfg.max_gap_frames) & (self.confirmed | ~gap)

    def _select(self, keep: np.ndarray) -> None:
        self.orphan = self.orphan[keep] + self.groups.select(keep)
        self.last_X, self.need, self.born = self.last_X[keep], self.need[keep], self.born[keep]
        self.ids, self.hist, self.hist2 = self.ids[keep], self.hist[keep], self.hist2[keep]
        self.vel, self.missing, self.age, self.err = self.vel[keep], self.missing[keep], self.age[keep], self.err[keep]
        self.off = self.off[keep]
        self.vel_ok = self.vel_ok[keep]
        self.confirmed = self.confirmed[keep]
        self._res, self._obs, self._linked = self._res[keep], self._obs[:, keep], self._linked[keep]

    def _births_and_output(self, new: Points, taken: np.ndarray, fb: FrameBlobs, lost_pred: np.ndarray) -> TrackFrame:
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
            need = np.where(start_now[born], 1, cfg.confirm_frames)
            if lost_pred.shape[0] and cfg.min_cameras >= 3:  # (two-camera births are tentative anyway)
                held = nearest(Xb, lost_pred)[0] <= cfg.glitch_mm
                need[held] = np.maximum(need[held], 2)
            self.need = np.concatenate([self.need, need])
            self.orphan = np.concatenate([self.orphan, np.zeros(n, np.int64)])
            self.last_X = np.concatenate([self.last_X, Xb])
            self.born = np.concatenate([self.born, np.full(n, self.frames, np.int64)])
            self.groups.grow(n)
            ids = np.arange(self.next_id, self.next_id + n, dtype=np.int64)
            self.births_after_start += n if self.frames else 0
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
            self.err = np.concatenate([self.err, np.zeros(n)])
            self.off = np.concatenate([self.off, np.zeros(n, bool)])
            self.age = np.concatenate([self.age, np.ones(n, np.int64)])
            conf = need <= 1
            self.confirmed = np.concatenate([self.confirmed, conf])
            self._res = np.concatenate([self._res, new.residual[born]])
            self._obs = np.concatenate([self._obs, new.obs[:, born]], axis=1)
            self._linked = np.concatenate([self._linked, np.ones(n, bool)])
        self.frames += 1
        show = self.confirmed & (self.missing <= cfg.max_gap_frames)
        if kernels.ready():  # the same, in one compiled call (track.jit_state.frame_out)
            out = TrackFrame(*compiled_state.output(self, show, old, *self._depth_rows()))
        else:
            out = self._output(show, old)
        if self.lag.lag == 0:
            self.lag.push(out)
            return out
        # the pending copy may still be revised (bridged); the one returned now says it may be
        self.lag.push(TrackFrame(ids=out.ids, X=out.X.copy(), residual=out.residual.copy(),
                                 residual_mm=out.residual_mm.copy(), cameras=out.cameras.copy(),
                                 flags=out.flags.copy()))
        return TrackFrame(ids=out.ids, X=out.X, residual=out.residual, residual_mm=out.residual_mm,
                          cameras=out.cameras, flags=out.flags | MARKER_PROVISIONAL)

    def _depth_rows(self) -> tuple[np.ndarray, np.ndarray]:
        """(C, 4) the projection matrices' depth rows, (C,) mean focal lengths px (made once)."""
        if self._depth is None:
            self._depth = (np.ascontiguousarray(self.cams.P[:, 2, :], np.float64),
                           np.ascontiguousarray(self.cams.f.mean(axis=1), np.float64))
        return self._depth

    def _output(self, show: np.ndarray, old: int) -> TrackFrame:
        """The frame's published markers: the tracks with ``show`` (``old``: the first new track's row)."""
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
