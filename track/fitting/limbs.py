"""A limb in a wrong basin: the per-subtree check of model-aided tracking and its local search.

The whole-body loss gate (aided.py: marker RMS and support) does not see one limb fitted in a wrong
basin (a forearm twisted by half a turn, an arm folded onto the body): the rest of the body holds
the residual down, the limb's markers go unidentified (or swap labels) and its joints are wrong for
as long as the take lasts.  The symptom is local and cheap to test every frame: a model marker that
got no point while an unclaimed point passes the method's joint-distance test for it
(``| ||x - J_j|| - d_mj | <= tol``: the point sits where that marker can be, around its joint, but
far from where the fitted limb puts it).  A joint whose markers show it for ``frames`` frames in a
row has its subtree searched again: a grid over the joint's rotations (and those of its
``levels`` nearest ancestors, each searched on its own), the rest of the body held by its
identified markers; the best candidates are refined by a short ICP on the subtree, and the result
is taken only if it explains more of the subtree's markers (one-to-one within ``match_mm``) than
the current pose.  Works for any joint tree.

Not here: the per-frame flow (aided.py), the start search without any pose (start.py).
"""

from __future__ import annotations

import time
from collections.abc import Generator
from dataclasses import dataclass

import numpy as np
from cagecap.track.fitting.compiled import FrameSolver
from cagecap.track.fitting.globalfit import SolveConfig
from cagecap.track.fitting.kinematics import Kinematics
from scipy.optimize import linear_sum_assignment


# Named, typed gates (duplicates pairs these configs by shape: fields with defaults, each its own setting)
@dataclass(frozen=True)
class LimbConfig:
    """Gates of the per-subtree check.

    ``tol_mm``: joint-distance tolerance for an unclaimed point to be a missing marker's;
    ``far_mm``: the point must be at least this far from the fitted marker (nearer, the plain
    identification would have had it); ``frames``: consecutive frames with the symptom before the
    subtree is searched; ``levels``: ancestors of the marker's joint searched too (a twist often
    sits one joint up); ``grid``: grid points per rotation (``grid3`` for joints with 3 rotations);
    ``candidates``: best grid poses refined; ``passes``: descents of the subtree per candidate;
    ``cap_mm``: a marker's distance to its nearest point is capped at this in the grid cost; ``gates_mm``: the
    refinement's ICP gates; ``match_mm``: a
    marker is explained by a point this close (one-to-one); ``solve``: the refinement's fit;
    ``units``: units of work (one grid or one ICP, about a millisecond) of a pending search per frame
    (also when replaying: a replay spreads the search over the same frames as the live tracker; live,
    the frame's deadline stops it earlier); ``settle_frames``: for this many frames after the start
    search found the actor (the end of finding it: a limb whose points were not yet reconstructed on
    the start frame is put right here) a search gets ``settle_units`` per frame, within the frame's
    deadline; ``min_explained``: a searched pose must explain at least this many of the subtree's
    markers (all of a smaller subtree) to replace the fit (a limb without its points on a frame
    took another limb's point and swung 850 mm off); ``max_share``: a joint whose subtree carries more than
    this share of the markers is not searched (that is the body: the whole-body loss gate's).
    """

    tol_mm: float = 8.0
    far_mm: float = 30.0
    frames: int = 1
    levels: int = 1
    grid: int = 9
    grid3: int = 7
    candidates: int = 4
    passes: int = 2
    cap_mm: float = 60.0
    gates_mm: tuple[float, ...] = (80.0, 40.0, 20.0)
    match_mm: float = 10.0
    solve: SolveConfig = SolveConfig(iterations=6, prior=1.0, tol_mm=0.1)
    units: int = 3
    settle_frames: int = 20
    min_explained: int = 3
    settle_units: int = 100_000
    max_share: float = 0.5


class LimbCheck:
    """Per-joint symptom counters and the subtree search for one model."""

    def __init__(self, kin: Kinematics, marker_joint: np.ndarray, marker_offset: np.ndarray,
                 marker_distance: np.ndarray, marker_weight: np.ndarray, config: LimbConfig = LimbConfig()):
        self.kin = kin
        self._mj, self._off, self._dist, self._w = marker_joint, marker_offset, marker_distance, marker_weight
        self.config = config
        self._solver = FrameSolver(kin, marker_joint, marker_offset, marker_weight)
        self.count = np.zeros(kin.n_joints, np.int64)
        sk = kin.skeleton
        self._rots = [[i for i in range(sk.param_slice(n).start, sk.param_slice(n).stop) if kin.dof_rot[i]]
                      for n in sk.joint_names]
        self._grids = [self._grid(j) for j in range(kin.n_joints)]
        self._spacing = [self._grid_step(j) for j in range(kin.n_joints)]
        self.pending: Generator[None, None, tuple[np.ndarray, int, int, int] | None] | None = None
        self._sub_size = kin.ancestors[marker_joint].sum(axis=0)                    # (J,) markers below
        # a subtree with most of the body's markers is the body, not a limb: the loss gate's
        self._limb = self._sub_size <= config.max_share * marker_joint.size

    def reset(self) -> None:
        self.count[:] = 0
        self.drop()

    def _grid(self, j: int) -> np.ndarray:
        """(n, r) rotation values of joint j's grid (its rotations, within their limits)."""
        rots = self._rots[j]
        if not rots:
            return np.zeros((0, 0))
        sk = self.kin.skeleton
        n = self.config.grid3 if len(rots) >= 3 else self.config.grid
        axes = [np.linspace(max(sk.lower[i], -np.pi), min(sk.upper[i], np.pi), n, endpoint=sk.upper[i] < np.pi)
                for i in rots]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(rots))

    def _grid_step(self, j: int) -> np.ndarray:
        """(r,) rad: the spacing of joint j's grid per rotation."""
        sk, n = self.kin.skeleton, self.config.grid3 if len(self._rots[j]) >= 3 else self.config.grid
        lo = np.maximum(sk.lower[self._rots[j]], -np.pi)
        hi = np.minimum(sk.upper[self._rots[j]], np.pi)
        return np.where(hi - lo >= 2 * np.pi - 1e-9, (hi - lo) / n, (hi - lo) / max(n - 1, 1))

    def symptoms(self, X: np.ndarray, free: np.ndarray, Xf: np.ndarray, Jf: np.ndarray, hit: np.ndarray) -> np.ndarray:
        """(K, 3) mm points, (K,) bool unclaimed, (M, 3) fitted markers, (J, 3) fitted joints, (M,) bool
        identified -> the joints whose subtrees are due for a search (their counters are updated)."""
        cfg = self.config
        sick = np.zeros(self.kin.n_joints, bool)
        miss = np.flatnonzero(~hit)
        pts = X[free]
        if miss.size and pts.shape[0]:
            dj = np.linalg.norm(pts[:, None] - Jf[self._mj[miss]][None], axis=2)           # (k, m)
            dm = np.linalg.norm(pts[:, None] - Xf[miss][None], axis=2)
            ok = (np.abs(dj - self._dist[miss][None]) <= cfg.tol_mm) & (dm >= cfg.far_mm)
            n_sick = np.bincount(self._mj[miss[ok.any(axis=0)]], minlength=self.kin.n_joints)
            sick = n_sick > 0
        else:
            n_sick = np.zeros(self.kin.n_joints, np.int64)
        self.count = np.where(sick, self.count + 1, 0)
        due = np.flatnonzero((self.count >= cfg.frames) & self._limb)
        # the joint with the most markers showing it first; of those, the smallest subtree
        return due[np.lexsort((self._sub_size[due], -n_sick[due]))]

    def search(self, j: int, q: np.ndarray, X: np.ndarray, avail: np.ndarray, obs: np.ndarray,
               t_end: float = np.inf) -> tuple[np.ndarray, int, int, int] | None:
        """:meth:`search_steps` run to its end, or until the deadline ``t_end`` (perf_counter s: the
        search stops there with what it has)."""
        gen = self.search_steps(j, q, X, avail, obs)
        try:
            while True:
                next(gen)
                if time.perf_counter() > t_end:
                    gen.close()
                    return None
        except StopIteration as done:
            return done.value

    def search_steps(self, j: int, q: np.ndarray, X: np.ndarray, avail: np.ndarray, obs: np.ndarray
                     ) -> Generator[None, None, tuple[np.ndarray, int, int, int] | None]:
        """Search joint j's subtree again: (P,) pose, (K, 3) mm points, (K,) bool points the subtree
        may take (unclaimed or its own), (M, 3) mm identified points (NaN = none; the subtree's are
        ignored) -> (better pose, subtree markers explained before, after, the joint searched), or
        None if no ancestor within ``levels`` gives a pose that explains more of them.  Yields after
        every unit of work (one grid, one ICP) so that the search can be spread over frames; an
        ancestor is searched only when the joint's own search explains no more markers."""
        self.count[j] = 0
        kin, cfg = self.kin, self.config
        cand = X[avail].copy()
        obs = obs.copy()
        q = q.copy()
        if cand.shape[0] == 0:
            return None
        best: tuple[np.ndarray, int, int, int] | None = None
        a, level = j, 0
        while a > 0 and level <= cfg.levels:
            if self._rots[a]:
                sub = kin.ancestors[self._mj, a]
                before = self._explained(q, sub, cand)[0]
                got = yield from self._search_joint(a, q, cand, obs, sub)
                enough = min(cfg.min_explained, int(sub.sum()))  # one point is no evidence for a limb
                if got is not None and got[1] > before and got[1] >= enough and (
                        best is None or got[1] - before > best[2] - best[1]):
                    best = (got[0], before, got[1], a)
                if best is not None:
                    break  # the joint's own search explains more: no ancestor to try
            a, level = int(kin.parents[a]), level + 1
        return best

    def begin(self, j: int, q: np.ndarray, X: np.ndarray, avail: np.ndarray, obs: np.ndarray) -> None:
        """Start the search of joint j's subtree on this frame's points (:meth:`search_steps`), to be
        advanced over the next frames by :meth:`advance`."""
        self.pending = self.search_steps(j, q, X, avail, obs)

    def advance(self, t_end: float, units: int | None = None
                ) -> tuple[bool, tuple[np.ndarray, int, int, int] | None, int]:
        """Up to ``units`` (default the config's) units of the pending search, stopping early at
        ``t_end`` (perf_counter s) -> (whether it has ended, its result, the units it took)."""
        if self.pending is None:
            return True, None, 0
        n = 0
        try:
            while n < (self.config.units if units is None else units):
                n += 1
                next(self.pending)
                if time.perf_counter() > t_end:
                    break
        except StopIteration as done:
            self.pending = None
            return True, done.value, n
        return False, None, n

    def drop(self) -> None:
        """Forget the pending search (the pose it started from is gone)."""
        if self.pending is not None:
            self.pending.close()
        self.pending = None

    def _explained(self, q: np.ndarray, sub: np.ndarray, cand: np.ndarray) -> tuple[int, float]:
        """Subtree markers with a point within ``match_mm`` (one-to-one) and their mean distance."""
        Xs = self._solver.markers(q[None], sub)[0]
        D = np.linalg.norm(Xs[:, None] - cand[None], axis=2)
        r, c = linear_sum_assignment(D)
        d = D[r, c]
        ok = d <= self.config.match_mm
        return int(ok.sum()), float(d[ok].mean()) if ok.any() else np.inf

    def _cost_markers(self, c: int) -> np.ndarray:
        """(M,) bool: the markers that judge joint c's grid: its own segment's when it has two or more
        (the limb below may still be folded wrong), else its subtree's."""
        own = self._mj == c
        return own if own.sum() >= 2 else self.kin.ancestors[self._mj, c]

    def _grid_cost(self, Q: np.ndarray, sub: np.ndarray, cand: np.ndarray) -> np.ndarray:
        """(n, P) poses -> (n,) mean distance (capped) of the ``sub`` markers to their nearest points."""
        return self._solver.nearest_cost(Q, sub, cand, self.config.cap_mm)

    def _on_grid(self, Q: np.ndarray, c: int, sub: np.ndarray, cand: np.ndarray, top: int | None) -> np.ndarray:
        """(k, P) poses -> joint c's rotations set from its grid (its current angles among them), then
        from a finer grid (half the spacing, 3 per axis) around the best: the ``top`` best overall
        (None: the best per pose) -> (k', P)."""
        rots = self._rots[c]
        for grid in (np.vstack([self._grids[c], Q[:1, rots]]), None):
            if grid is None:  # the finer grid around each pose kept
                h = self._spacing[c] / 2
                grid = np.stack(np.meshgrid(*[np.array([-x, 0.0, x]) for x in h], indexing="ij"),
                                axis=-1).reshape(-1, len(rots))
                k, n = Q.shape[0], grid.shape[0]
                Qc = np.repeat(Q, n, axis=0)
                Qc[:, rots] += np.tile(grid, (k, 1))
            else:
                k, n = Q.shape[0], grid.shape[0]
                Qc = np.repeat(Q, n, axis=0)
                Qc[:, rots] = np.tile(grid, (k, 1))
            cost = self._grid_cost(Qc, sub, cand)
            if top is not None and grid.shape[0] > 27:
                Q = Qc[np.argsort(cost)[:top]]
            else:
                Q = Qc.reshape(k, n, -1)[np.arange(k), np.argmin(cost.reshape(k, n), axis=1)]
        return Q

    def _search_joint(self, a: int, q: np.ndarray, cand: np.ndarray, obs: np.ndarray, sub: np.ndarray
                      ) -> Generator[None, None, tuple[np.ndarray, int] | None]:
        """Grid over joint a's rotations (judged by its segment's markers), the best few each carried
        down the subtree in tree order: every joint gets its own grid (its current angles among them,
        judged by its segment's markers) and a short ICP on the segments placed so far, the rest of
        the body held by its identified markers; a last ICP on the whole subtree -> (pose, markers
        explained).  Yields after every grid and every ICP."""
        cfg, kin = self.config, self.kin
        held = np.where(sub[:, None], np.nan, obs)            # the rest of the body holds its place
        below = [c for c in np.flatnonzero(kin.ancestors[:, a]).tolist()                   # tree order
                 if c != a and self._rots[c] and kin.ancestors[self._mj, c].any()]
        out: tuple[np.ndarray, int, float] | None = None
        every = min(int(sub.sum()), cand.shape[0])
        tops = self._on_grid(q[None], a, self._cost_markers(a), cand, cfg.candidates)
        yield
        for qq in tops:
            done = self._cost_markers(a).copy()
            qq = self._icp(qq, cand, held, done, cfg.gates_mm)
            yield
            for _ in range(cfg.passes):  # a joint below is placed better once those above it are right
                for c in below:
                    qq = self._on_grid(qq[None], c, self._cost_markers(c), cand, None)[0]
                    done |= self._cost_markers(c)
                    yield
                    qq = self._icp(qq, cand, held, done, cfg.gates_mm)
                    yield
                qq = self._icp(qq, cand, held, sub, cfg.gates_mm[-1:])
                yield
                n_ok, d = self._explained(qq, sub, cand)
                better = out is None or n_ok > out[1]
                if out is None or (n_ok, -d) > (out[1], -out[2]):
                    out = (qq, n_ok, d)
                if n_ok == every or not better:
                    break  # all explained, or this pass explained no more than the last
            if out is not None and out[1] == every:
                break  # all of the subtree explained: the other candidates cannot explain more
        return None if out is None else (out[0], out[1])

    def _icp(self, q: np.ndarray, cand: np.ndarray, held: np.ndarray, which: np.ndarray,
             gates: tuple[float, ...]) -> np.ndarray:
        """Nearest-point association (one-to-one) of the ``which`` markers with a shrinking gate and a
        fit per round, the markers ``held`` (M, 3) mm holding the rest -> (P,) pose."""
        ms = np.flatnonzero(which)
        for gate in gates:
            Xp = self._solver.markers(q[None], which)[0]
            D = np.linalg.norm(Xp[:, None] - cand[None], axis=2)
            r, c = linear_sum_assignment(D)
            keep = D[r, c] < gate
            if not keep.any():
                break
            o = held.copy()
            o[ms[r[keep]]] = cand[c[keep]]
            q = self._solver.solve(q, o, q, self.config.solve)[0]
        return q
