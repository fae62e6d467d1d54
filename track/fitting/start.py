"""Finding the actor without labels: the start search of model-aided tracking.

With no pose and no labelled markers (the first frames, or the actor lost with its labels), the
skeleton is placed at the cloud: the rest pose at the points' centroid at a number of headings,
each refined by ICP with the skeleton (nearest-point association by the Hungarian method, a fit,
a shrinking gate), the best headings then refined limb by limb (a grid over each limb's first
rotations, for a limb the ICP left in a wrong basin).  The result is accepted when the points sit
on its markers (mean one-to-one distance, capped).  The search is costly; it runs in units (one
ICP, one limb) within a per-frame budget and resumes on the next frame's points where it stopped.

Not here: re-initialising from labelled markers (reinit.py), the per-frame flow (aided.py).
"""

from __future__ import annotations

import time
from collections.abc import Generator
from dataclasses import dataclass

import numpy as np
from cagecap.track.fitting.compiled import FrameSolver
from cagecap.track.fitting.globalfit import SolveConfig
from cagecap.track.fitting.kinematics import Kinematics
from cagecap.track.fitting.limbs import LimbCheck
from scipy.optimize import linear_sum_assignment


# Named, typed gates (duplicates pairs these configs by shape: fields with defaults, each its own setting)
@dataclass(frozen=True)
class StartConfig:
    """Gates of the start search.

    ``headings``: rest-pose headings tried (about Z, evenly spaced); ``coarse_gates_mm``: the ICP's
    association gate per round (shrinking) at every heading; ``best_headings``: how many of the best
    headings get the ``fine_gates_mm`` rounds and the per-limb search; ``hopeless_mm``: when even
    the best heading's cloud cost is above this, the search gives up on this frame's points; ``cost_cap_mm``: a point's
    distance is capped at this in the cloud cost;
    ``good_mm``: a start this good ends the search; ``accept_mm``: a start worse than this is
    refused; ``limb_ok_mm``: a limb whose markers sit within this (median) of points is left alone
    (else searched again, limbs.py; the rest of the body held by its points within this);
    ``final_gates_mm``: the ICP gates of the last refinement; ``follow_gates_mm``: those that carry
    a found pose over each frame that came during the search; ``bind_mm``: only points this close to their marker
    are bound at the start;
    ``budget_ms``: the search's share of a frame (it resumes on the next frame); ``solve`` /
    ``coarse_solve``: the fits of the ICP rounds (the coarse rounds at every heading need fewer).
    """

    headings: int = 12
    coarse_gates_mm: tuple[float, ...] = (400.0, 250.0, 150.0, 100.0, 60.0, 40.0, 40.0, 40.0)
    fine_gates_mm: tuple[float, ...] = ()
    best_headings: int = 3
    hopeless_mm: float = 40.0
    cost_cap_mm: float = 100.0
    good_mm: float = 5.0
    accept_mm: float = 15.0
    limb_ok_mm: float = 15.0
    final_gates_mm: tuple[float, ...] = (40.0, 25.0)
    follow_gates_mm: tuple[float, ...] = (40.0, 25.0)
    bind_mm: float = 10.0
    budget_ms: float = 100.0
    solve: SolveConfig = SolveConfig(iterations=12, prior=1.0, tol_mm=0.05)
    coarse_solve: SolveConfig = SolveConfig(iterations=12, prior=1.0, tol_mm=0.05)


class StartSearch:
    """The start search for one model (its kinematics and marker model)."""

    def __init__(self, kin: Kinematics, marker_joint: np.ndarray, marker_offset: np.ndarray,
                 marker_weight: np.ndarray, config: StartConfig = StartConfig(), limbs: LimbCheck | None = None):
        """``limbs``: the per-subtree search that re-places a limb the ICP left in a wrong basin."""
        self.kin = kin
        self.limbs = limbs
        self._mj, self._off, self._w = marker_joint, marker_offset, marker_weight
        self._solver = FrameSolver(kin, marker_joint, marker_offset, marker_weight)
        self.config = config
        self._t_end = np.inf
        self.X = np.zeros((0, 3))
        self._history: list[np.ndarray] = []
        self._gen: Generator[None, None, tuple[np.ndarray, dict[int, int]] | None] | None = None

    def _markers(self, q: np.ndarray) -> np.ndarray:
        R, t, _, _ = self.kin.forward(q[None])
        return (R[0, self._mj] @ self._off[:, :, None])[..., 0] + t[0, self._mj]

    def _late(self) -> bool:
        return time.perf_counter() > self._t_end

    def step(self, X: np.ndarray, min_markers: int, budget_ms: float | None = None
             ) -> tuple[np.ndarray, dict[int, int]] | None:
        """Run the search on this frame's (K, 3) mm anonymous points for at most ``budget_ms``
        (default the config's) -> (start pose (P,), {point index: marker}) once found, else None.

        The search resumes where it stopped on the next call, on that frame's points (the actor
        moves little between frames; the refinements follow it), so a slow machine still finds the
        actor, over a few frames, without any frame taking longer than its budget."""
        self._t_end = time.perf_counter() + (self.config.budget_ms if budget_ms is None else budget_ms) / 1e3
        self.X = np.asarray(X, dtype=np.float64).reshape(-1, 3)
        if self.X.shape[0] < min_markers:
            self._gen = None
            return None
        if self._gen is None:
            self._history = []
            self._gen = self._search(self.X, min_markers)
        else:
            self._history.append(self.X)
        try:
            while True:
                next(self._gen)
                if self._late():
                    return None
        except StopIteration as done:
            self._gen = None
            return done.value

    def _search(self, X: np.ndarray, min_markers: int
                ) -> Generator[None, None, tuple[np.ndarray, dict[int, int]] | None]:
        """The search on the points ``X`` of the frame it starts on; yields between units of work
        (one ICP round, one limb candidate) so that it can pause.  Once found, the pose follows the
        frames that came meanwhile (a small-gate ICP on each) up to the current one."""
        cfg = self.config
        skel = self.kin.skeleton
        starts = []
        for yaw in np.linspace(0.0, 2 * np.pi, cfg.headings, endpoint=False):
            q = yield from self._icp_steps(place_rest(skel, X, yaw), X, cfg.coarse_gates_mm, None, min_markers,
                                           cfg.coarse_solve)
            starts.append((self._cloud_cost(q, X), q))
        starts.sort(key=lambda e: e[0])
        if starts[0][0] > cfg.hopeless_mm:
            return None  # no heading comes near: a pose the limb search does not rescue; a later frame
        best: tuple[float, np.ndarray] | None = None
        for _, q0 in starts[:cfg.best_headings]:
            q = yield from self._icp_steps(q0, X, cfg.fine_gates_mm, None, min_markers)
            for j in range(1, skel.n_joints):
                q = yield from self._relocate_limb(j, q, X, min_markers)
            q = yield from self._icp_steps(q, X, cfg.final_gates_mm, None, min_markers)
            cost = self._cloud_cost(q, X)
            if best is None or cost < best[0]:
                best = (cost, q)
            if cost < cfg.good_mm:
                break
        if best is None or best[0] > cfg.accept_mm:
            return None
        q, last = best[1], X
        while self._history:                     # catch up with the frames that came meanwhile
            last = self._history.pop(0)
            q = yield from self._icp_steps(q, last, cfg.follow_gates_mm, None, min_markers)
        Xp = self._markers(q)
        D = np.linalg.norm(last[:, None] - Xp[None], axis=2)
        r, c = linear_sum_assignment(D)
        return q, {int(k): int(m) for k, m in zip(r, c) if D[k, m] < cfg.bind_mm}

    def _cloud_cost(self, q: np.ndarray, X: np.ndarray) -> float:
        """Mean distance (capped) of the points to their markers (one-to-one)."""
        D = np.linalg.norm(X[:, None] - self._markers(q)[None], axis=2)
        r, c = linear_sum_assignment(D)
        return float(np.mean(np.minimum(D[r, c], self.config.cost_cap_mm)))

    def _icp(self, q: np.ndarray, X: np.ndarray, gates: tuple[float, ...], only: np.ndarray | None,
             min_markers: int) -> np.ndarray:
        """The ICP run to its end (see :meth:`_icp_steps`)."""
        gen = self._icp_steps(q, X, gates, only, min_markers)
        try:
            while True:
                next(gen)
        except StopIteration as done:
            return done.value

    def _icp_steps(self, q: np.ndarray, X: np.ndarray, gates: tuple[float, ...], only: np.ndarray | None,
                   min_markers: int, solve: SolveConfig | None = None) -> Generator[None, None, np.ndarray]:
        """Alternate nearest-point association (Hungarian) and fit with a shrinking gate, yielding
        after each round; ``only`` (M,) bool restricts the association to some markers (the others
        are held by the prior)."""
        M = self._mj.size
        sel = np.arange(M) if only is None else np.flatnonzero(only)
        for gate in gates:
            Xp = self._markers(q)
            D = np.linalg.norm(X[:, None] - Xp[sel][None], axis=2)
            r, c = linear_sum_assignment(D)
            obs = np.full((M, 3), np.nan)
            keep = D[r, c] < gate
            obs[sel[c[keep]]] = X[r[keep]]
            if keep.sum() < (2 if only is not None else min_markers):
                break
            q = self._solver.solve(q, obs, q, solve or self.config.solve)[0]
            yield
        return q

    def _relocate_limb(self, j: int, q: np.ndarray, X: np.ndarray, min_markers: int
                       ) -> Generator[None, None, np.ndarray]:
        """A joint whose subtree's markers sit far from the points: its subtree searched again
        (limbs.LimbCheck.search: a grid over its rotations carried down the subtree), the rest of the
        body held by the points nearest its markers."""
        kin, cfg = self.kin, self.config
        sub = kin.ancestors[self._mj, j]                   # markers in j's subtree
        if self.limbs is None or sub.sum() < 3 or not kin.dof_rot[kin.dof_joint == j].any():
            return q
        Xp = self._markers(q)
        D = np.linalg.norm(Xp[:, None] - X[None], axis=2)                                  # (M, K)
        r, c = linear_sum_assignment(D[sub])
        if r.size and float(np.median(D[sub][r, c])) < cfg.limb_ok_mm:
            return q  # most of the subtree's markers sit on points: not a wrong basin
        rest = np.flatnonzero(~sub)
        r, c = linear_sum_assignment(D[rest])
        keep = D[rest][r, c] < cfg.limb_ok_mm
        obs = np.full((self._mj.size, 3), np.nan)
        obs[rest[r[keep]]] = X[c[keep]]
        avail = np.ones(X.shape[0], bool)
        avail[c[keep]] = False
        got = yield from self.limbs.search_steps(j, q, X, avail, obs)
        return q if got is None else got[0]


def place_rest(skel, X: np.ndarray, yaw: float) -> np.ndarray:
    """(K, 3) mm points -> the rest pose with the root moved so the skeleton's joints are centred on
    the points, turned by ``yaw`` about Z (when the root has an ``rz`` DOF)."""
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
