"""Model-aided tracking (docs/algorithms.md §8): the actor model helps label, complete and correct each frame.

:class:`ModelAidedTracker` is called once per frame by the tracker with that frame's 3D markers
(tracker ids, positions, camera support, flags) and the 2D observations no 3D marker used
(normalised image coordinates per camera).  Per frame:

1. Predict the pose (constant velocity of the pose vector) and from it every model marker.
2. Identification: a tracker id already bound to a model marker keeps it while it stays near the
   prediction; anonymous points are matched to the missing markers (Hungarian on the distance to the
   predicted marker, gated by the method's joint-distance test ``| ||x - J|| - d | <= tol``).
3. Skeleton fit from the previous frame's pose (globalfit.solve_points on the 3D marker model).
4. Monocular reconstruction for markers still missing: an unused 2D observation's ray is
   intersected with the sphere of radius marker-joint distance around the fitted joint, in the cameras
   that pass the visibility test (joint->marker vs joint->camera angle < 90 deg) and the occlusion
   test (the segment marker->camera misses the body's cylinders and head sphere); the intersection
   nearest the predicted marker wins.
5. Position correction: markers seen by fewer than three cameras that sit farther from their joint
   than the model allows are pulled onto the sphere.
6. Markers still missing get the fitted skeleton's estimate, flagged as such.

Not here: reconstruction and tracking themselves (track.tracking), building the model (build.py).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from cagecap.core.wire import MARKER_CORRECTED, MARKER_IDENTIFIED
from cagecap.track.fitting.globalfit import SolveConfig, solve_points
from cagecap.track.fitting.kinematics import Kinematics
from cagecap.track.fitting.model import ActorModel
from scipy.optimize import linear_sum_assignment

SRC_MISSING = 0      # no position
SRC_TRACKED = 1      # a tracker point (its id bound to this marker)
SRC_MONOCULAR = 2    # one camera's ray intersected with the model sphere
SRC_ESTIMATED = 3    # the fitted skeleton's estimate (no measurement)


@dataclass(frozen=True)
class AidedConfig:
    """Gates (mm) and solver settings of the model-aided steps.

    ``gate_mm``: a point farther than this from its marker's prediction is not that marker.
    ``joint_tol_mm``: joint-distance test tolerance (identification, correction); ``recover_tol_mm``
    the tighter one when a lost segment's markers are identified by joint distance alone.
    ``mono_gate_mm``: a monocular intersection must be this close to the fitted marker.
    ``bad_fit_mm``: a bound point farther than this from the fitted skeleton's marker is unbound.
    ``estimate_missing``: output the skeleton's estimate for markers no camera saw.
    ``min_fit_markers``: fewer identified markers than this: no fit, the pose is held.
    ``init_every_frames``: while there is no start pose, search for one every this many frames.
    """

    gate_mm: float = 45.0
    joint_tol_mm: float = 20.0
    mono_gate_mm: float = 20.0
    correct_tol_mm: float = 4.0
    recover_tol_mm: float = 6.0
    bad_fit_mm: float = 10.0
    estimate_missing: bool = True
    min_fit_markers: int = 6
    init_every_frames: int = 3
    solve: SolveConfig = SolveConfig(iterations=3, prior=5.0, tol_mm=0.1)


@dataclass(frozen=True)
class AidedFrame:
    """Model-order result of one frame: X (M, 3) mm (NaN = missing), source (M,) SRC_*, flags (M,)
    uint8, track_id (M,) the tracker id bound to each marker (-1 none), pose (P,), joints (J, 3) mm,
    fit_rms_mm of the skeleton fit."""

    X: np.ndarray
    source: np.ndarray
    flags: np.ndarray
    track_id: np.ndarray
    pose: np.ndarray
    joints: np.ndarray
    fit_rms_mm: float
    mono_camera: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # (M,) camera or -1

    @property
    def measured(self) -> np.ndarray:
        return (self.source == SRC_TRACKED) | (self.source == SRC_MONOCULAR)


@dataclass
class _State:
    q: np.ndarray | None = None
    q_prev: np.ndarray | None = None
    bound: dict[int, int] = field(default_factory=dict)  # tracker id -> marker
    frames_waiting: int = 0                               # frames without a start pose


class ModelAidedTracker:
    """Per-frame model-aided labelling, completion and skeleton fit for one actor model.

    ``centres`` (C, 3) mm and ``rotations`` (C, 3, 3) (world -> camera) of the rig's cameras are
    needed for the visibility/occlusion tests and monocular reconstruction; without them those
    steps are skipped.
    """

    def __init__(self, model: ActorModel, centres: np.ndarray | None = None, rotations: np.ndarray | None = None,
                 config: AidedConfig = AidedConfig()):
        self.model = model
        self.kin = Kinematics(model.skeleton)
        self.config = config
        self.centres = None if centres is None else np.asarray(centres, dtype=np.float64).reshape(-1, 3)
        self.rotations = None if rotations is None else np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
        self.state = _State()
        self.labels = model.labels
        self._mj = model.marker_joint
        self._off = model.marker_offset
        self._dist = model.marker_distance
        self._w = np.clip(model.marker_weight, 0.2, 1.0)
        self._normal = _marker_normals(model)
        self._pose_R: np.ndarray | None = None
        self._pose_t: np.ndarray | None = None

    def reset(self) -> None:
        self.state = _State()

    # ------------------------------------------------------------------ the frame
    def process(self, ids: np.ndarray, X: np.ndarray, n_cameras: np.ndarray | None = None,
                unused: list[np.ndarray] | None = None) -> AidedFrame:
        """One frame: tracker ids (K,), X (K, 3) mm, cameras per point (K,), unused normalised 2D
        observations per camera [(N_c, 2)] -> :class:`AidedFrame` in model marker order."""
        cfg, st = self.config, self.state
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        X = np.asarray(X, dtype=np.float64).reshape(-1, 3)
        ncam = np.full(ids.size, 3) if n_cameras is None else np.asarray(n_cameras).reshape(-1)
        M = self.model.n_markers
        if st.q is None:
            return self._first(ids, X, ncam)
        q_pred = st.q if st.q_prev is None else st.q + (st.q - st.q_prev)
        q_pred = np.clip(q_pred, self.kin.skeleton.lower, self.kin.skeleton.upper)
        Xp, Jp = self._markers(q_pred)
        assign = self._identify(ids, X, Xp, Jp)                 # (M,) index into the points or -1
        obs = np.full((M, 3), np.nan)
        hit = assign >= 0
        obs[hit] = X[assign[hit]]
        flags = np.zeros(M, np.uint8)
        q, rms = self._fit(q_pred, obs, st.q)
        Xf, Jf = self._markers(q)
        # a bound point the fitted skeleton does not explain is a wrong binding: drop it and refit
        bad = hit & (np.linalg.norm(obs - Xf, axis=1) > cfg.bad_fit_mm)
        if bad.any():
            obs[bad] = np.nan
            assign[bad] = -1
            hit &= ~bad
            q, rms = self._fit(q_pred, obs, st.q)
            Xf, Jf = self._markers(q)
        source = np.where(hit, SRC_TRACKED, SRC_MISSING).astype(np.int8)
        mono_cam = np.full(M, -1, np.int64)
        if unused is not None and self.centres is not None:
            mono, mono_cam = self._monocular(np.flatnonzero(~hit), Xf, Jf, unused)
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
        newly = hit & np.array([int(t) not in st.bound for t in track_id]) if hit.any() else hit
        flags[newly] |= MARKER_IDENTIFIED
        st.bound = {int(t): m for m, t in enumerate(track_id) if t >= 0}
        st.q_prev, st.q = st.q, q
        return AidedFrame(obs, source, flags, track_id, q.copy(), Jf, rms, mono_cam)

    # ------------------------------------------------------------------ steps
    def _markers(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        R, t, _, _ = self.kin.forward(q[None])
        self._pose_R, self._pose_t = R[0], t[0]  # reused by the occlusion test of this frame
        X = (R[0, self._mj] @ self._off[:, :, None])[..., 0] + t[0, self._mj]
        return X, t[0]

    def _fit(self, q0: np.ndarray, obs: np.ndarray, q_ref: np.ndarray | None,
             solve: SolveConfig | None = None) -> tuple[np.ndarray, float]:
        if np.sum(np.all(np.isfinite(obs), axis=1)) < self.config.min_fit_markers:
            return q0, float("nan")
        q, rms = solve_points(self.kin, q0[None], obs[None], self._mj, self._off, self._w,
                              q_ref=None if q_ref is None else q0[None], config=solve or self.config.solve)
        return q[0], float(rms[0])

    def _identify(self, ids: np.ndarray, X: np.ndarray, Xp: np.ndarray, Jp: np.ndarray) -> np.ndarray:
        """-> (M,) point index per model marker (-1 none)."""
        cfg, st = self.config, self.state
        M, K = self.model.n_markers, ids.size
        assign = np.full(M, -1, np.int64)
        if K == 0:
            return assign
        free = np.ones(K, bool)
        for k, tid in enumerate(ids.tolist()):
            m = st.bound.get(tid)
            if m is not None and np.linalg.norm(X[k] - Xp[m]) <= cfg.gate_mm:
                if assign[m] < 0 or np.linalg.norm(X[k] - Xp[m]) < np.linalg.norm(X[assign[m]] - Xp[m]):
                    if assign[m] >= 0:
                        free[assign[m]] = True
                    assign[m] = k
                    free[k] = False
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
        pts = np.flatnonzero(~taken & np.array([st.bound.get(t) is None for t in ids.tolist()]))
        lost_seg = np.array([not np.any(assign[self._mj == j] >= 0) for j in self._mj])
        miss = np.flatnonzero((assign < 0) & lost_seg)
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

    def _first(self, ids: np.ndarray, X: np.ndarray, ncam: np.ndarray) -> AidedFrame:
        """No pose yet: identify the cloud against the model by fitting from the rest pose placed
        at the cloud (a few restarts over the heading), then continue normally."""
        M = self.model.n_markers
        skel = self.kin.skeleton
        empty = AidedFrame(np.full((M, 3), np.nan), np.zeros(M, np.int8), np.zeros(M, np.uint8),
                           np.full(M, -1, np.int64), np.full(skel.n_params, np.nan),
                           np.full((skel.n_joints, 3), np.nan), float("nan"), np.full(M, -1, np.int64))
        if ids.size < self.config.min_fit_markers:
            return empty
        st = self.state
        st.frames_waiting += 1
        if (st.frames_waiting - 1) % self.config.init_every_frames:
            return empty  # the start search is costly: not on every frame while it fails
        best: tuple[float, np.ndarray, np.ndarray] | None = None
        init = SolveConfig(iterations=12, prior=1.0, tol_mm=0.05)
        starts = []
        for yaw in np.radians(np.arange(0, 360, 30)):
            # nearest-point association and fit with a shrinking gate (ICP with a skeleton)
            q = self._icp(_place(skel, X, yaw), X, init, (400.0, 250.0, 150.0, 100.0, 60.0, 40.0, 40.0, 40.0))
            starts.append((self._cloud_cost(q, X), q))
        starts.sort(key=lambda e: e[0])
        for _, q in starts[:3]:  # the per-limb start search from the best headings
            q = self._relocate_limbs(q, X, init)
            cost = self._cloud_cost(q, X)
            if best is None or cost < best[0]:
                Xp, _ = self._markers(q)
                r, c = linear_sum_assignment(np.linalg.norm(X[:, None] - Xp[None], axis=2))
                best = (cost, q, np.stack([r, c]))
            if cost < 5.0:
                break
        if best is None or best[0] > 15.0:
            return empty  # no confident start: try again next frame
        _, q, rc = best
        self.state.q = q
        Xp, _ = self._markers(q)
        # bind only what the start pose explains well; the rest is identified in later frames
        self.state.bound = {int(ids[r]): int(c) for r, c in rc.T if np.linalg.norm(X[r] - Xp[c]) < 10.0}
        self.state.q_prev = None
        out = self.process(ids, X, ncam, None)
        self.state.q_prev = self.state.q  # no velocity yet
        return out

    def _median_fit(self, q: np.ndarray, X: np.ndarray, sub: np.ndarray) -> float:
        """Median distance of the ``sub`` markers to their (one-to-one) points: robust to a marker
        that no camera saw."""
        Xp, _ = self._markers(q)
        D = np.linalg.norm(Xp[sub][:, None] - X[None], axis=2)
        r, c = linear_sum_assignment(D)
        return float(np.median(D[r, c])) if r.size else float("inf")

    def _cloud_cost(self, q: np.ndarray, X: np.ndarray) -> float:
        """Mean distance (capped at 100 mm) of the points to their markers (one-to-one)."""
        Xp, _ = self._markers(q)
        D = np.linalg.norm(X[:, None] - Xp[None], axis=2)
        r, c = linear_sum_assignment(D)
        return float(np.mean(np.minimum(D[r, c], 100.0)))

    def _icp(self, q: np.ndarray, X: np.ndarray, solve: SolveConfig, gates: tuple[float, ...],
             only: np.ndarray | None = None) -> np.ndarray:
        """Alternate nearest-point association (Hungarian) and fit with a shrinking gate; ``only``
        (M,) bool restricts the association to some markers (the others are held by the prior)."""
        M = self.model.n_markers
        sel = np.arange(M) if only is None else np.flatnonzero(only)
        for gate in gates:
            Xp, _ = self._markers(q)
            D = np.linalg.norm(X[:, None] - Xp[sel][None], axis=2)
            r, c = linear_sum_assignment(D)
            obs = np.full((M, 3), np.nan)
            keep = D[r, c] < gate
            obs[sel[c[keep]]] = X[r[keep]]
            if only is not None:
                if keep.sum() < 2:
                    break
                q, _ = solve_points(self.kin, q[None], obs[None], self._mj, self._off, self._w, config=solve)
                q = q[0]
            else:
                q, _ = self._fit(q, obs, None, solve)
        return q

    def _relocate_limbs(self, q: np.ndarray, X: np.ndarray, solve: SolveConfig) -> np.ndarray:
        """Start search for limbs the ICP left in a wrong basin (an arm raised while the rest pose has
        it down): for each joint whose subtree's markers sit far from the points, try a grid of its
        first two rotations and keep the best, then refine everything."""
        kin, sk = self.kin, self.kin.skeleton
        for j in range(1, sk.n_joints):
            rots = [i for i in range(sk.param_slice(sk.joint_names[j]).start,
                                     sk.param_slice(sk.joint_names[j]).stop) if kin.dof_rot[i]]
            sub = kin.ancestors[self._mj, j]                   # markers in j's subtree
            if len(rots) < 2 or sub.sum() < 3:
                continue
            def cost(qq: np.ndarray, sub: np.ndarray = sub) -> float:
                # one point per marker: a limb folded onto its neighbour must not look good
                Xp, _ = self._markers(qq)
                D = np.minimum(np.linalg.norm(Xp[sub][:, None] - X[None], axis=2), 100.0)
                r, c = linear_sum_assignment(D)
                return float(D[r, c].sum() + 100.0 * (D.shape[0] - r.size)) / D.shape[0]
            c0 = cost(q)
            if self._median_fit(q, X, sub) < 15.0:
                continue  # most of the subtree's markers sit on points: not a wrong basin
            # a grid over the joint's rotations (all three for a leaf like the head, whose heading
            # only its own markers fix; else the first two); the best few candidates and the
            # current pose are each refined on the subtree (ICP), the lowest cost wins
            axes = rots if sk.children(j).size == 0 else rots[:2]
            n = 7 if len(axes) == 3 else 9
            grids = [np.linspace(max(sk.lower[i], -np.pi), min(sk.upper[i], np.pi), n) for i in axes]
            vals = np.stack(np.meshgrid(*grids, indexing="ij"), axis=-1).reshape(-1, len(axes))
            Q = np.repeat(q[None], len(vals), axis=0)
            Q[:, axes] = vals
            Rb, tb, _, _ = kin.forward(Q)                      # all candidates in one batch
            ms = np.flatnonzero(sub)
            Xs = (Rb[:, self._mj[ms]] @ self._off[ms][..., None])[..., 0] + tb[:, self._mj[ms]]
            Db = np.minimum(np.linalg.norm(Xs[:, :, None] - X[None, None], axis=3), 100.0)  # (n, s, K)
            cands = []
            for k in range(len(vals)):
                r, c = linear_sum_assignment(Db[k])
                cands.append((float(Db[k][r, c].sum() + 100.0 * (len(ms) - r.size)) / len(ms), Q[k]))
            cands.sort(key=lambda e: e[0])
            best = (c0, q)
            for _, qq in [(c0, q)] + cands[:4]:
                qr = self._icp(qq, X, solve, (60.0, 40.0, 25.0), sub)
                c = cost(qr)
                if c < best[0] - 1e-9:
                    best = (c, qr)
            q = best[1]
        return self._icp(q, X, solve, (40.0, 25.0))

    def _monocular(self, missing: np.ndarray, Xf: np.ndarray, Jf: np.ndarray, unused: list[np.ndarray]
                   ) -> tuple[np.ndarray, np.ndarray]:
        """(k,) missing markers -> (M, 3) mm ray/sphere intersections (NaN where none), (M,) a camera
        that saw each (-1 none)."""
        cfg = self.config
        M = self.model.n_markers
        out = np.full((M, 3), np.nan)
        cam_of = np.full(M, -1, np.int64)
        if missing.size == 0 or self.centres is None or self.rotations is None:
            return out, cam_of
        cams = [c for c in range(len(unused)) if unused[c].shape[0]]
        if not cams:
            return out, cam_of
        vis = self.visible(Xf[missing], Jf[self._mj[missing]], missing, cams)      # (k, c)
        acc = np.zeros((missing.size, 3))
        cnt = np.zeros(missing.size)
        for ci, c in enumerate(cams):
            sel = np.flatnonzero(vis[:, ci])
            if sel.size == 0:
                continue
            xn = unused[c]
            d = np.hstack([xn, np.ones((xn.shape[0], 1))]) @ self.rotations[c]  # R^T [x, y, 1]
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            o = self.centres[c]
            ms = missing[sel]
            J = Jf[self._mj[ms]]                                                    # (s, 3)
            # ray o + l d against sphere |p - J| = r: l^2 - 2 l d.(J - o) + |J - o|^2 - r^2 = 0
            oc = J - o                                                              # (s, 3)
            b = oc @ d.T                                                            # (s, n)
            disc = b * b - (np.sum(oc * oc, axis=1) - self._dist[ms] ** 2)[:, None]
            with np.errstate(invalid="ignore"):
                root = np.sqrt(disc)
            cand = []
            for lam in (b - root, b + root):
                P = o + lam[..., None] * d[None]                                    # (s, n, 3)
                cand.append(P)
            P = np.stack(cand, axis=2)                                              # (s, n, 2, 3)
            err = np.linalg.norm(P - Xf[ms][:, None, None, :], axis=3)
            err = np.where(np.isfinite(err), err, np.inf)
            flat = err.reshape(sel.size, -1)
            if flat.shape[1] == 0:
                continue
            # one observation for one marker: greedy by error
            order = np.argsort(flat.min(axis=1))
            used = np.zeros(xn.shape[0], bool)
            for s in order:
                e = flat[s].copy()
                e[np.repeat(used, 2)] = np.inf
                k = int(np.argmin(e))
                if e[k] <= cfg.mono_gate_mm:
                    used[k // 2] = True
                    acc[sel[s]] += P[s, k // 2, k % 2]
                    cnt[sel[s]] += 1
                    cam_of[ms[s]] = c
        got = cnt > 0
        out[missing[got]] = acc[got] / cnt[got, None]
        return out, cam_of

    def visible(self, Xm: np.ndarray, Jm: np.ndarray, markers: np.ndarray, cams: list[int]) -> np.ndarray:
        """(k, 3) marker and (k, 3) joint positions -> (k, len(cams)) bool: the visibility test (angle
        joint->marker vs joint->camera < 90 deg) and the occlusion test (the body's cylinders and head
        sphere do not cut the segment marker->camera)."""
        if self.centres is None:
            return np.ones((Xm.shape[0], len(cams)), bool)
        C = self.centres[cams]                                                      # (c, 3)
        # facing: the method's joint -> marker direction, measured from the nearest point of the
        # marker's bone (for a marker far down a long bone, the joint itself lies along the bone)
        if self._pose_R is None:
            return np.zeros((Xm.shape[0], len(cams)), bool)
        n = (self._pose_R[self._mj[markers]] @ self._normal[markers][:, :, None])[..., 0]
        facing = np.einsum("ki,kci->kc", n, C[None] - Xm[:, None]) > 0
        return facing & ~self._occluded(Xm, C, markers)

    def _occluded(self, Xm: np.ndarray, C: np.ndarray, markers: np.ndarray) -> np.ndarray:
        """(k, 3), (c, 3) -> (k, c) bool: a body part other than the marker's own cuts marker->camera."""
        m = self.model
        R, t = self._pose_R, self._pose_t  # the fitted pose of this frame (set by _markers)
        if R is None or t is None:
            return np.zeros((Xm.shape[0], C.shape[0]), bool)
        A = np.einsum("sij,sj->si", R[m.capsule_joint], m.capsule_a) + t[m.capsule_joint]
        B = np.einsum("sij,sj->si", R[m.capsule_joint], m.capsule_b) + t[m.capsule_joint]
        k = Xm.shape[0]
        # start the sight line a little off the marker so the part it is stuck on does not hide it
        d = C[None] - Xm[:, None]                                                   # (k, c, 3)
        L = np.linalg.norm(d, axis=2, keepdims=True)
        P0 = Xm[:, None] + d / L * 25.0
        dist = _segment_distance(P0[:, :, None], C[None, :, None], A[None, None], B[None, None])  # (k, c, s)
        own = m.capsule_joint[None, :] == self._mj[markers][:, None]                         # (k, s)
        hit = (dist < m.capsule_radius[None, None]) & ~own[:, None, :]
        occ = hit.any(axis=2)
        if m.sphere_joint.size:
            S = np.einsum("hij,hj->hi", R[m.sphere_joint], m.sphere_centre) + t[m.sphere_joint]
            ds = _point_segment(S[None, None], P0[:, :, None], C[None, :, None])            # (k, c, h)
            own_s = m.sphere_joint[None, :] == self._mj[markers][:, None]
            occ |= ((ds < m.sphere_radius[None, None]) & ~own_s[:, None, :]).any(axis=2)
        return occ.reshape(k, C.shape[0])


def _marker_normals(model: ActorModel) -> np.ndarray:
    """(M, 3) unit outward directions of the markers in their joint frames: from the closest point
    of the segment's bone (joint origin -> child joint; the head: the head sphere's centre)."""
    sk = model.skeleton
    out = np.zeros((model.n_markers, 3))
    for m in range(model.n_markers):
        j = int(model.marker_joint[m])
        o = model.marker_offset[m]
        sph = np.flatnonzero(model.sphere_joint == j)
        kids = sk.children(j)
        if sph.size:
            base = model.sphere_centre[sph[0]]
        elif kids.size:
            b = sk.offsets[kids].mean(axis=0)
            t = float(np.clip(o @ b / max(b @ b, 1e-12), 0.0, 1.0))
            base = t * b
        else:
            base = np.zeros(3)
        v = o - base
        out[m] = v / max(np.linalg.norm(v), 1e-9)
    return out


def _place(skel, X: np.ndarray, yaw: float) -> np.ndarray:
    """The rest pose with the root at the cloud's centroid, turned by ``yaw`` about Z."""
    q = skel.zero_params()
    root = skel.joints[0]
    sl = skel.param_slice(root.name)
    rest = skel.positions(q)
    c = X.mean(axis=0) - rest.mean(axis=0)
    for k, dof in enumerate(root.dofs):
        if dof[0] == "t":
            q[sl.start + k] = c["xyz".index(dof[1])]
        elif dof == "rz":
            q[sl.start + k] = yaw
    return q


def _point_segment(P: np.ndarray, A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Broadcast distance from points P to segments AB."""
    ab = B - A
    t = np.clip(np.sum((P - A) * ab, axis=-1) / np.maximum(np.sum(ab * ab, axis=-1), 1e-12), 0, 1)
    return np.linalg.norm(P - (A + t[..., None] * ab), axis=-1)


def _segment_distance(P0: np.ndarray, P1: np.ndarray, Q0: np.ndarray, Q1: np.ndarray) -> np.ndarray:
    """Broadcast closest distance between segments P0P1 and Q0Q1 (clamped parameters)."""
    u, v, w = P1 - P0, Q1 - Q0, P0 - Q0
    a = np.sum(u * u, axis=-1)
    b = np.sum(u * v, axis=-1)
    c = np.sum(v * v, axis=-1)
    d = np.sum(u * w, axis=-1)
    e = np.sum(v * w, axis=-1)
    den = np.maximum(a * c - b * b, 1e-12)
    s = np.clip((b * e - c * d) / den, 0, 1)
    t = np.clip((b * s + e) / np.maximum(c, 1e-12), 0, 1)
    s = np.clip((b * t - d) / np.maximum(a, 1e-12), 0, 1)
    return np.linalg.norm(w + s[..., None] * u - t[..., None] * v, axis=-1)
