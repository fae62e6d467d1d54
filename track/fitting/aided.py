"""Model-aided tracking (docs/algorithms.md §8): the actor model helps label, complete and correct each frame.

:class:`ModelAidedTracker` is called once per frame by the tracker with that frame's 3D markers
(tracker ids, positions, camera support) and the 2D observations no 3D marker used (normalised
image coordinates per camera).  Per frame:

1. Predict the pose (constant velocity of the pose vector, from the previous frame's fit) and from
   it every model marker.
2. Identification: a tracker id already bound to a model marker keeps it while it stays near the
   prediction; anonymous points are matched to the missing markers (Hungarian on the distance to the
   predicted marker, gated by the method's joint-distance test ``| ||x - J|| - d | <= tol``).
3. Skeleton fit from the prediction (globalfit.solve_points on the 3D marker model, an iteration
   cap).  A bound point the fit does not explain is unbound and the fit repeated.
4. The loss check: a fit whose residual or marker support is beyond its bound is *lost*.  Its pose
   is never carried forward: the skeleton is re-initialised from the markers that still carry labels
   (reinit.py: a closed-form pose per segment, then the joint angles); if that fails the frame has
   no pose and the actor is searched for again (start.py) a few frames later.
5. Monocular reconstruction for markers still missing (visibility.py), position correction of
   weakly supported points, and the skeleton's estimate for markers no camera saw (flagged).

Every frame has a deadline: a frame whose fit cannot start before it is published without a pose
(and counted); the optional steps after the fit are skipped when it has passed.

Not here: reconstruction and tracking themselves (track.tracking), building the model (build.py).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from cagecap.core.wire import MARKER_CORRECTED, MARKER_IDENTIFIED
from cagecap.track.fitting.compiled import FrameSolver
from cagecap.track.fitting.globalfit import SolveConfig
from cagecap.track.fitting.kinematics import Kinematics
from cagecap.track.fitting.limbs import LimbCheck, LimbConfig
from cagecap.track.fitting.mirror import MirrorCheck, MirrorConfig
from cagecap.track.fitting.model import ActorModel
from cagecap.track.fitting.reinit import ReinitConfig, reinitialise
from cagecap.track.fitting.results import (
    FIT_NONE,
    FIT_OK,
    FIT_REINIT,
    FIT_START,
    FIT_TIMEOUT,
    SRC_ESTIMATED,
    SRC_MISSING,
    SRC_MONOCULAR,
    SRC_TRACKED,
    AidedFrame,
    FitCounts,
)
from cagecap.track.fitting.start import StartConfig, StartSearch
from cagecap.track.fitting.visibility import Sight
from scipy.optimize import linear_sum_assignment


# Named, typed gates (duplicates pairs these configs by shape: fields with defaults, each its own setting)
@dataclass(frozen=True)
class AidedConfig:
    """Gates (mm), bounds and solver settings of the model-aided steps.

    ``gate_mm``: a point farther than this from its marker's prediction is not that marker.
    ``joint_tol_mm``: joint-distance test tolerance (identification); ``recover_tol_mm`` the tighter
    one when a segment that lost all its markers is identified by joint distance alone.
    ``mono_gate_mm``: a monocular intersection must be this close to the fitted marker.
    ``correct_tol_mm``: a weakly supported point farther than this beyond its joint distance is
    pulled onto the sphere.  ``bad_fit_mm``: a bound point farther than this from the fitted
    skeleton's marker is unbound.  ``estimate_missing``: output the skeleton's estimate for markers
    no camera saw.  ``min_fit_markers``: fewer identified markers than this: no fit.
    ``lost_rms_mm`` / ``lost_support``: a fit with a marker RMS above this, or fewer identified
    markers than this fraction of the model's, is lost.  ``deadline_ms``: the per-frame budget of
    the fit (the start search has its own per frame, ``start.budget_ms``).
    """

    gate_mm: float = 45.0
    joint_tol_mm: float = 20.0
    mono_gate_mm: float = 20.0
    correct_tol_mm: float = 4.0
    recover_tol_mm: float = 6.0
    bad_fit_mm: float = 10.0
    estimate_missing: bool = True
    min_fit_markers: int = 6
    lost_rms_mm: float = 6.0
    lost_support: float = 0.25
    deadline_ms: float = 40.0
    solve: SolveConfig = SolveConfig(iterations=3, prior=5.0, tol_mm=0.1)
    reinit: ReinitConfig = ReinitConfig()
    start: StartConfig = StartConfig()
    limbs: LimbConfig = LimbConfig()
    mirror: MirrorConfig = MirrorConfig()


@dataclass
class _State:
    q: np.ndarray | None = None
    q_prev: np.ndarray | None = None
    bound: dict[int, int] = field(default_factory=dict)  # tracker id -> marker
    since_start: int = 1 << 30                           # frames fitted since the start search found the actor


class ModelAidedTracker:
    """Per-frame model-aided labelling, completion and skeleton fit for one actor model (any tree).

    ``centres`` (C, 3) mm and ``rotations`` (C, 3, 3) (world -> camera) of the rig's cameras are
    needed for the visibility/occlusion tests and monocular reconstruction; without them those
    steps are skipped.
    """

    def __init__(self, model: ActorModel, centres: np.ndarray | None = None, rotations: np.ndarray | None = None,
                 config: AidedConfig = AidedConfig()):
        self.model = model
        self.kin = Kinematics(model.skeleton)
        self.config = config
        self.sight = None if centres is None or rotations is None else Sight(model, centres, rotations,
                                                                             config.mono_gate_mm)
        self.centres = None if self.sight is None else self.sight.centres
        self.state = _State()
        self.counts = FitCounts()
        self.labels = model.labels
        self._mj = model.marker_joint
        self._off = model.marker_offset
        self._dist = model.marker_distance
        self._w = np.clip(model.marker_weight, 0.2, 1.0)
        self._solver = FrameSolver(self.kin, self._mj, self._off, self._w)
        self.limbs = LimbCheck(self.kin, self._mj, self._off, self._dist, self._w, config.limbs)
        self.mirror = MirrorCheck(self.kin, self._mj, self._off, config.mirror)
        self.start = StartSearch(self.kin, self._mj, self._off, self._w, config.start, self.limbs)
        need = max(config.min_fit_markers, int(np.ceil(config.lost_support * model.n_markers)))
        self._need = min(need, model.n_markers)
        sk = model.skeleton
        # rotations free over a whole turn are kept in [-pi, pi): their prediction must not wind up
        self._wrap = self.kin.dof_rot & ((sk.upper - sk.lower) >= 2 * np.pi)

    def reset(self) -> None:
        self.state = _State()
        self.limbs.reset()

    # ------------------------------------------------------------------ the frame
    def process(self, ids: np.ndarray, X: np.ndarray, n_cameras: np.ndarray | None = None,
                unused: list[np.ndarray] | None = None) -> AidedFrame:
        """One frame: tracker ids (K,), X (K, 3) mm, cameras per point (K,), unused normalised 2D
        observations per camera [(N_c, 2)] -> :class:`AidedFrame` in model marker order."""
        t_end = time.perf_counter() + self.config.deadline_ms / 1e3
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        X = np.asarray(X, dtype=np.float64).reshape(-1, 3)
        ncam = np.full(ids.size, 3) if n_cameras is None else np.asarray(n_cameras).reshape(-1)
        st = self.state
        status = FIT_OK
        if st.q is None:
            status = self._acquire(ids, X, self.config.start.budget_ms)
            if st.q is None:
                return self._no_pose(ids, X, FIT_NONE)
            t_end = time.perf_counter() + self.config.deadline_ms / 1e3  # the search had its own budget
        q_pred = st.q if st.q_prev is None else st.q + self._wrapped(st.q - st.q_prev)
        q_pred = np.clip(q_pred, self.kin.skeleton.lower, self.kin.skeleton.upper)
        out = self._step(ids, X, ncam, unused, q_pred, status, t_end)
        if out is not None:
            return out
        if time.perf_counter() > t_end:
            return self._no_pose(ids, X, FIT_TIMEOUT)
        # lost: the diverged pose is dropped (and a limb search started from it); the labels the
        # tracker still carries re-initialise
        self.counts.lost += 1
        st.q = st.q_prev = None
        self.limbs.drop()
        if self._reinit(ids, X):
            t_end = time.perf_counter() + self.config.deadline_ms / 1e3  # the recovery's fit gets its own
            out = self._step(ids, X, ncam, unused, st.q, FIT_REINIT, t_end)  # type: ignore[arg-type]
            if out is not None:
                return out
            st.q = st.q_prev = None
        return self._no_pose(ids, X, FIT_NONE)

    def _step(self, ids: np.ndarray, X: np.ndarray, ncam: np.ndarray, unused: list[np.ndarray] | None,
              q_pred: np.ndarray, status: int, t_end: float) -> AidedFrame | None:
        """Identify, fit, check, complete, from the predicted pose -> the frame, or None when the fit
        is lost (state untouched) or the deadline passed before the fit."""
        cfg, st = self.config, self.state
        M = self.model.n_markers
        if time.perf_counter() > t_end:
            return None
        fit = self._identify_fit(ids, X, q_pred, st.bound)
        assign, hit, obs, q, rms, R, Jf, Xf = fit
        if not np.isfinite(rms) or rms > cfg.lost_rms_mm or int(hit.sum()) < self._need:
            return None
        relocated = False
        if time.perf_counter() <= t_end:
            # a limb in a wrong basin (the loss gate above cannot see one): search its subtree again
            fit, relocated = self._check_limbs(ids, X, fit, t_end)
            fit, n_swaps = self.mirror.check(X, fit, self._solver)   # mirror labels on a segment
            self.counts.label_swaps += n_swaps
            relocated |= n_swaps > 0
            assign, hit, obs, q, rms, R, Jf, Xf = fit
        flags = np.zeros(M, np.uint8)
        source = np.where(hit, SRC_TRACKED, SRC_MISSING).astype(np.int8)
        mono_cam = np.full(M, -1, np.int64)
        on_time = time.perf_counter() <= t_end      # past the deadline: the optional steps are skipped
        if on_time and unused is not None and self.sight is not None:
            self.sight.set_pose(R, Jf)
            mono, mono_cam = self.sight.monocular(np.flatnonzero(~hit), Xf, Jf, unused)
            got = np.all(np.isfinite(mono), axis=1)
            obs[got] = mono[got]
            source[got] = SRC_MONOCULAR
        # position correction of weakly supported points
        sup = np.full(M, 3)
        sup[hit] = ncam[assign[hit]]
        weak = (source == SRC_MONOCULAR) | ((source == SRC_TRACKED) & (sup < 3))
        if weak.any():
            J = Jf[self._mj]
            v = obs - J
            r = np.linalg.norm(v, axis=1)
            far = weak & (r > self._dist + cfg.correct_tol_mm)
            if far.any():
                obs[far] = J[far] + v[far] * (self._dist[far] / r[far])[:, None]
                flags[far] |= MARKER_CORRECTED
        if cfg.estimate_missing:
            est = source == SRC_MISSING
            obs[est] = Xf[est]
            source[est] = SRC_ESTIMATED
        track_id = np.where(hit, ids[np.maximum(assign, 0)], -1)
        newly = hit & (self._bound_markers(track_id, st.bound) < 0)
        flags[newly] |= MARKER_IDENTIFIED
        got_id = np.flatnonzero(track_id >= 0)
        st.bound = dict(zip(track_id[got_id].tolist(), got_id.tolist()))
        q = self._wrapped(q)
        st.q_prev, st.q = (None if status != FIT_OK or relocated else st.q), q
        if st.q_prev is not None:
            # a DOF no identified marker below it holds has no velocity: it keeps its angle, where the
            # constant-velocity prediction would swing an unseen limb on and on
            seen = self.kin.ancestors[self._mj[hit]].any(axis=0)                           # (J,)
            still = ~seen[self.kin.dof_joint]
            st.q_prev = np.where(still, q, st.q_prev)
        self.counts.fitted += 1
        st.since_start += 1
        return AidedFrame(obs, source, flags, track_id, q.copy(), Jf, rms, mono_cam, status)

    def _wrapped(self, q: np.ndarray) -> np.ndarray:
        """(P,) pose or pose difference with its full-turn rotations wrapped into [-pi, pi)."""
        out = q.copy()
        out[self._wrap] = (out[self._wrap] + np.pi) % (2 * np.pi) - np.pi
        return out

    def _identify_fit(self, ids: np.ndarray, X: np.ndarray, q_pred: np.ndarray, bound: dict[int, int]) -> tuple:
        """Identification from the predicted pose and the fit -> (assign (M,), hit (M,), obs (M, 3) mm,
        pose (P,), RMS mm, joint frames R (J, 3, 3), joints (J, 3) mm, fitted markers (M, 3) mm)."""
        M = self.model.n_markers
        Xp, Jp = self._markers(q_pred)
        assign = self._identify(ids, X, Xp, Jp, bound)           # (M,) index into the points or -1
        obs = np.full((M, 3), np.nan)
        hit = assign >= 0
        obs[hit] = X[assign[hit]]
        q, rms = self._fit(q_pred, obs)
        R, Jf = self._frames(q)
        Xf = self._marker_positions(R, Jf)
        # a bound point the fitted skeleton does not explain is a wrong binding: drop it and refit
        bad = hit & (np.linalg.norm(obs - Xf, axis=1) > self.config.bad_fit_mm)
        if bad.any():
            obs[bad] = np.nan
            assign[bad] = -1
            hit &= ~bad
            q, rms = self._fit(q_pred, obs)
            R, Jf = self._frames(q)
            Xf = self._marker_positions(R, Jf)
        return assign, hit, obs, q, rms, R, Jf, Xf

    def _check_limbs(self, ids: np.ndarray, X: np.ndarray, fit: tuple, t_end: float) -> tuple[tuple, bool]:
        """The per-subtree check (limbs.py): a joint whose subtree is due starts a search of it on
        this frame's points, spread over the next frames (``limbs.units`` units of work per frame
        in all, at most until the deadline; while the start settles, ``limbs.settle_units``), one
        search at a time.  When it ends with a better subtree pose, the subtree's angles are put
        into this frame's fit and its markers re-identified from it (their old bindings dropped);
        taken if that identifies more markers (or as many, closer) -> (the fit, whether a limb moved)."""
        lc, kin = self.config.limbs, self.kin
        moved_any = False
        hit, Xf, Jf = fit[1], fit[7], fit[6]
        free = np.ones(ids.size, bool)
        free[fit[0][hit]] = False
        due = self.limbs.symptoms(X, free, Xf, Jf, hit).tolist()
        budget = lc.settle_units if self.state.since_start < lc.settle_frames else lc.units
        while budget > 0 and time.perf_counter() <= t_end:
            if self.limbs.pending is None:
                if not due:
                    break
                j = int(due.pop(0))
                assign, hit = fit[0], fit[1]
                free = np.ones(ids.size, bool)
                free[assign[hit]] = False
                avail = free.copy()
                avail[assign[hit & kin.ancestors[self._mj, j]]] = True
                self.counts.limb_searches += 1
                self.limbs.begin(j, fit[3], X, avail, fit[2])
            ended, got, used = self.limbs.advance(t_end, budget)
            budget -= used
            if not ended or got is None:
                continue
            new = self._relocated(ids, X, fit, got)
            if new is not None:
                fit, moved_any = new, True
                top = got[3]
                due = [d for d in due if not kin.ancestors[d, top]]   # that subtree was just searched
        return fit, moved_any

    def _relocated(self, ids: np.ndarray, X: np.ndarray, fit: tuple, got: tuple) -> tuple | None:
        """A subtree search's result (its pose, found on the frame it started on) put into this
        frame's fit: the subtree's angles (relative to its parent: they carry over the frames the
        search took), its markers identified again -> the new fit, or None if it is no better."""
        assign, hit, obs, q, rms, R, Jf, Xf = fit
        found, _, _, top = got
        dofs = self.kin.ancestors[self.kin.dof_joint, top]
        moved = q.copy()
        moved[dofs] = found[dofs]
        sub_top = self.kin.ancestors[self._mj, top]
        bound = {t: m for t, m in self.state.bound.items() if not sub_top[m]}
        new = self._identify_fit(ids, X, moved, bound)
        n_new, n_old = int(new[1].sum()), int(hit.sum())
        if np.isfinite(new[4]) and new[4] <= self.config.lost_rms_mm and (
                n_new > n_old or (n_new == n_old and new[4] < rms)):
            self.counts.limb_relocations += 1
            return new
        return None

    def _no_pose(self, ids: np.ndarray, X: np.ndarray, status: int) -> AidedFrame:
        """A frame without a pose: the points whose tracker ids carry a label keep it (the tracker
        follows them), nothing is estimated."""
        M, sk = self.model.n_markers, self.kin.skeleton
        self.counts.no_pose += 1
        self.counts.timeouts += status == FIT_TIMEOUT
        obs = np.full((M, 3), np.nan)
        source = np.zeros(M, np.int8)
        track_id = np.full(M, -1, np.int64)
        bm = self._bound_markers(ids, self.state.bound)
        k = np.flatnonzero(bm >= 0)
        obs[bm[k]], source[bm[k]], track_id[bm[k]] = X[k], SRC_TRACKED, ids[k]
        return AidedFrame(obs, source, np.zeros(M, np.uint8), track_id, np.full(sk.n_params, np.nan),
                          np.full((sk.n_joints, 3), np.nan), float("nan"), np.full(M, -1, np.int64), status)

    def _acquire(self, ids: np.ndarray, X: np.ndarray, budget_ms: float) -> int:
        """No pose: from the labels still carried (re-initialisation), else a share of the start
        search (start.py, resumed frame after frame).  Sets the state's pose when found ->
        FIT_REINIT / FIT_START."""
        st = self.state
        if self._reinit(ids, X):
            return FIT_REINIT
        found = self.start.step(X, self.config.min_fit_markers, budget_ms)
        if found is None:
            return FIT_NONE
        q, binds = found
        st.q, st.q_prev = q, None
        st.bound = {int(ids[k]): m for k, m in binds.items()}
        self.counts.started += 1
        st.since_start = 0
        return FIT_START

    def _reinit(self, ids: np.ndarray, X: np.ndarray) -> bool:
        """Re-initialise the pose from the points whose tracker ids are bound to model markers."""
        st = self.state
        if not st.bound:
            return False
        M = self.model.n_markers
        obs = np.full((M, 3), np.nan)
        bm = self._bound_markers(ids, st.bound)
        obs[bm[bm >= 0]] = X[bm >= 0]
        if np.sum(np.all(np.isfinite(obs), axis=1)) < self.config.min_fit_markers:
            return False
        got = reinitialise(self.kin, self._mj, self._off, self._w, obs, None, self.config.reinit)
        if got is None or not np.isfinite(got[1]) or got[1] > self.config.lost_rms_mm:
            return False
        st.q, st.q_prev = got[0], None
        self.counts.reinitialised += 1
        return True

    # ------------------------------------------------------------------ steps
    def _frames(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self._solver.frames(q)

    def _marker_positions(self, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        return (R[self._mj] @ self._off[:, :, None])[..., 0] + t[self._mj]

    def _markers(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        R, t = self._frames(q)
        return self._marker_positions(R, t), t

    def _fit(self, q0: np.ndarray, obs: np.ndarray) -> tuple[np.ndarray, float]:
        if np.sum(np.all(np.isfinite(obs), axis=1)) < self.config.min_fit_markers:
            return q0, float("nan")
        return self._solver.solve(q0, obs, q0, self.config.solve)   # compiled once numba is loaded

    def visible(self, Xm: np.ndarray, Jm: np.ndarray, markers: np.ndarray, cams: list[int]) -> np.ndarray:
        """(k, 3) markers, (k, 3) joints -> (k, len(cams)) bool: the sight tests (visibility.py) at
        the last fitted pose."""
        if self.sight is None:
            return np.ones((Xm.shape[0], len(cams)), bool)
        if self.state.q is not None:
            self.sight.set_pose(*self._frames(self.state.q))
        return self.sight.visible(Xm, Jm, markers, cams)

    @staticmethod
    def _bound_markers(ids: np.ndarray, bound: dict[int, int]) -> np.ndarray:
        """(K,) tracker ids -> (K,) the model marker each is bound to (-1 none)."""
        out = np.full(ids.size, -1, np.int64)
        if not bound or ids.size == 0:
            return out
        keys = np.fromiter(bound.keys(), np.int64, len(bound))
        vals = np.fromiter(bound.values(), np.int64, len(bound))
        order = np.argsort(keys)
        keys, vals = keys[order], vals[order]
        pos = np.minimum(np.searchsorted(keys, ids), keys.size - 1)
        hit = keys[pos] == ids
        out[hit] = vals[pos[hit]]
        return out

    def _identify(self, ids: np.ndarray, X: np.ndarray, Xp: np.ndarray, Jp: np.ndarray, bound: dict[int, int]
                  ) -> np.ndarray:
        """-> (M,) point index per model marker (-1 none); ``bound`` tracker id -> marker."""
        cfg = self.config
        M, K = self.model.n_markers, ids.size
        assign = np.full(M, -1, np.int64)
        if K == 0:
            return assign
        free = np.ones(K, bool)
        # a bound id keeps its marker while near the prediction (the nearest of its ids, if several)
        bm = self._bound_markers(ids, bound)
        near = np.flatnonzero(bm >= 0)
        if near.size:
            d = np.linalg.norm(X[near] - Xp[bm[near]], axis=1)
            near, d = near[d <= cfg.gate_mm], d[d <= cfg.gate_mm]
            near = near[np.argsort(d, kind="stable")]
            _, first = np.unique(bm[near], return_index=True)
            keep = near[first]
            assign[bm[keep]] = keep
            free[keep] = False
        miss = np.flatnonzero(assign < 0)
        pts = np.flatnonzero(free)
        if miss.size and pts.size:
            D = np.linalg.norm(X[pts][:, None] - Xp[miss][None], axis=2)            # (p, m)
            # the method's joint-distance test: the point's distance to the marker's joint must match
            dj = np.linalg.norm(X[pts][:, None] - Jp[self._mj[miss]][None], axis=2)
            ok = (D <= cfg.gate_mm) & (np.abs(dj - self._dist[miss][None]) <= cfg.joint_tol_mm)
            if ok.any():
                C = np.where(ok, D, 1e6)
                r, c = linear_sum_assignment(C)
                good = C[r, c] < 1e6
                assign[miss[c[good]]] = pts[r[good]]
        # recovery, the method's identification by joint distance alone: markers of a segment that
        # lost all its markers (the predicted segment may be wrong) take the anonymous points whose
        # distance to the segment's joint matches; the fit that follows verifies them
        taken = np.zeros(K, bool)
        taken[assign[assign >= 0]] = True
        pts = np.flatnonzero(~taken & (bm < 0))
        seg_has = np.zeros(self.kin.n_joints, bool)
        seg_has[self._mj[assign >= 0]] = True
        miss = np.flatnonzero((assign < 0) & ~seg_has[self._mj])
        if miss.size and pts.size:
            dj = np.linalg.norm(X[pts][:, None] - Jp[self._mj[miss]][None], axis=2)
            err = np.abs(dj - self._dist[miss][None])
            ok = err <= cfg.recover_tol_mm
            if ok.any():
                C = np.where(ok, err, 1e6)
                r, c = linear_sum_assignment(C)
                good = C[r, c] < 1e6
                assign[miss[c[good]]] = pts[r[good]]
        return assign
