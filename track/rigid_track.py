"""Rigid bodies per frame: which tracker points are a body's markers, and the body's 6-DoF pose.

:class:`RigidTracker` is called once per frame with the tracker's points (ids, positions) and the
ids it may not take (the actor's).  Per body:

1. Continuity: the tracker ids bound to the body's markers (when it last had a pose) give a
   closed-form pose (track.rigid.solve_poses) when 3 or more are there and fit the reference
   (RMS gate).
2. Completion: the body's other markers are predicted from that pose and take the nearest free
   point within a gate (one-to-one); the pose is solved again on all of them.
3. Search, when continuity gives no pose: triangles of free points whose side lengths match one
   of the body's reference triangles (a tolerance; the largest first, so that a hidden marker
   leaves the others to key on) are hypotheses; each is posed from its 3 points,
   completed as in 2, and the one explaining the most markers (then the lowest RMS) wins if it
   passes the RMS gate and explains 4 or more (3 matching points fit a triangle exactly, right or
   wrong: 3 keep a body, they do not find it).  A body whose markers a rotation maps onto each
   other (a rectangle, a mirror-symmetric set whose markers pair up across the plane) has several
   equally good poses: give props an asymmetric marker layout, as in any optical system.
   Vectorised over point pairs; run only while the body is not tracked.
4. The pose of the points taken, refined by each point's ray geometry when the rig's cameras and
   the points' camera masks are given (track.rigid.refine_pose, ray_information).

Not here: the body definition and the closed form (rigid.py), the tracker's hook (fitting/hook.py).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from itertools import combinations
from typing import Any

import numpy as np
from cagecap.track.rigid import MIN_MARKERS, RigidBodyDef, RigidPoses, ray_information, refine_pose, solve_poses
from scipy.optimize import linear_sum_assignment


# Named, typed gates (duplicates pairs these configs by shape: fields with defaults, each its own setting)
@dataclass(frozen=True)
class RigidConfig:
    """``gate_mm``: a point is a body marker only this close to its predicted position;
    ``side_tol_mm``: a search triangle's sides must match the reference's within this;
    ``max_rms_mm``: a pose whose markers fit the reference worse than this (RMS) is refused;
    ``max_hypotheses``: at most this many search triangles are posed per body and frame;
    ``max_triangles``: reference triangles tried as search keys (largest first);
    ``acquire_markers``: a search hypothesis must explain this many markers (or all of a smaller
    body): any 3 points whose sides match a reference triangle fit it exactly, right or not, so 3
    only keep a body tracked (its ids known), they never find it."""

    gate_mm: float = 8.0
    side_tol_mm: float = 3.0
    max_rms_mm: float = 2.0
    max_hypotheses: int = 200
    max_triangles: int = 20
    acquire_markers: int = 4


@dataclass
class _BodyState:
    bound: dict[int, int] = field(default_factory=dict)   # tracker id -> body marker index


class RigidTracker:
    """Identification and pose of a model's rigid bodies, frame by frame."""

    def __init__(self, bodies: Sequence[RigidBodyDef], config: RigidConfig = RigidConfig(),
                 cameras: tuple[np.ndarray, np.ndarray] | None = None, kernel: Callable[..., Any] | None = None):
        """``cameras``: (P (C, 3, 4) normalised, f (C, 2) px) of the rig; with them, and the points'
        camera masks given to :meth:`process`, a pose is weighted by each point's ray geometry.
        ``kernel``: a compiled twin of the one-frame pose (track.fitting.compiled.rigid_pose: the
        closed form, then the refinement by rays; None while it is not loaded), the same numbers to
        rounding in one call."""
        self.bodies = tuple(bodies)
        self.kernel = kernel
        self.cameras = None if cameras is None else (np.asarray(cameras[0], np.float64),
                                                     np.asarray(cameras[1], np.float64).reshape(-1, 2))
        self.names = tuple(b.name for b in self.bodies)
        self.config = config
        self.state = [_BodyState() for _ in self.bodies]
        self._tris = [_triangles(b.reference_mm, config.max_triangles) for b in self.bodies]

    def process(self, ids: np.ndarray, X: np.ndarray, taken: np.ndarray | None = None,
                cams: np.ndarray | None = None) -> tuple[RigidPoses, list[dict[int, int]]]:
        """(K,) tracker ids, (K, 3) mm, (K,) bool points others own, (K, C) bool the cameras that
        measured each point -> the bodies' poses and, per body, {point index: body marker index} of
        the points it took.  With ``cams`` (and the rig's cameras) the closed-form pose is refined
        by each point's information matrix (track.rigid.ray_information): a point triangulated from
        2 cameras is poorly known along their rays, and the equal weights of the closed form let
        that error into the angle."""
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        X = np.asarray(X, dtype=np.float64).reshape(-1, 3)
        free = np.ones(ids.size, bool) if taken is None else ~np.asarray(taken, bool)
        B = len(self.bodies)
        R = np.tile(np.eye(3), (B, 1, 1))
        t = np.full((B, 3), np.nan)
        res = np.full(B, np.nan)
        ok = np.zeros(B, bool)
        seen = np.zeros(B, np.int64)
        took: list[dict[int, int]] = [{} for _ in range(B)]
        where = {int(i): k for k, i in enumerate(ids.tolist())}
        # continuity first for every body, so a body's own points are not taken by another's search
        solved: list[tuple | None] = [None] * B   # continuity's pose of the points it took
        for b in range(B):
            cont = self._continue(b, where, X, free)
            if cont is not None:
                took[b], solved[b] = cont
                free[list(took[b])] = False
        for b, body in enumerate(self.bodies):
            if not took[b]:
                took[b] = self._search(b, X, free)
                free[list(took[b])] = False
            if took[b]:
                k = np.array(list(took[b]))
                obs = np.full((body.n_markers, 3), np.nan)
                obs[[took[b][i] for i in k.tolist()]] = X[k]
                fit = solved[b]
                seen[b] = k.size
                cm, cameras = (None, None) if cams is None else (np.asarray(cams, bool), self.cameras)
                rays = cm is not None and cameras is not None
                if cm is not None and cameras is not None and self.kernel is not None:
                    mask = np.zeros((body.n_markers, cm.shape[1]), bool)
                    mask[[took[b][i] for i in k.tolist()]] = cm[k]
                    fast = self.kernel(body.reference_mm, obs, mask, cameras)
                    if fast is not None:
                        R[b], t[b], res[b], ok[b] = fast
                        rays = False              # done: the closed form and its refinement in one call
                        fit = None
                    elif fit is None:
                        fit = self._pose(body, obs)
                elif fit is None:
                    fit = self._pose(body, obs)
                if fit is not None:
                    res[b], R[b], t[b] = fit
                    ok[b] = True
                if fit is not None and rays and cm is not None and cameras is not None:
                    info = np.zeros((body.n_markers, 3, 3))
                    info[[took[b][i] for i in k.tolist()]] = ray_information(X[k], cm[k], *cameras)
                    R[b], t[b] = refine_pose(body.reference_mm, obs, info, R[b], t[b])
                    used = np.all(np.isfinite(obs), axis=1)
                    pred = body.reference_mm[used] @ R[b].T + t[b]
                    res[b] = float(np.sqrt(np.mean(np.sum((pred - obs[used]) ** 2, axis=1))))
            if took[b]:  # unposed, the ids stay bound: a marker hidden for a while comes back under its id
                self.state[b].bound = {int(ids[k]): m for k, m in took[b].items()}
        return RigidPoses(self.names, R, t, res, ok, seen), took

    @staticmethod
    def _pose(body: RigidBodyDef, obs: np.ndarray) -> tuple[float, np.ndarray, np.ndarray] | None:
        Rb, tb, rb, okb = solve_poses(body.reference_mm, obs[None])
        return (float(rb[0]), Rb[0], tb[0]) if okb[0] else None

    def _complete(self, b: int, R: np.ndarray, t: np.ndarray, X: np.ndarray, free: np.ndarray
                  ) -> dict[int, int]:
        """Predicted markers of body b at pose (R, t) -> {point index: marker} of the free points
        within the gate (one-to-one, Hungarian)."""
        pts = np.flatnonzero(free)
        if pts.size == 0:
            return {}
        P = self.bodies[b].reference_mm @ R.T + t
        D = np.linalg.norm(P[:, None] - X[pts][None], axis=2)
        r, c = linear_sum_assignment(np.where(D <= self.config.gate_mm, D, 1e6))
        keep = D[r, c] <= self.config.gate_mm
        return {int(pts[c[i]]): int(r[i]) for i in np.flatnonzero(keep)}

    def _accept(self, b: int, got: dict[int, int], X: np.ndarray) -> tuple[float, np.ndarray, np.ndarray] | None:
        body = self.bodies[b]
        if len(got) < MIN_MARKERS:
            return None
        obs = np.full((body.n_markers, 3), np.nan)
        k = np.array(list(got))
        obs[[got[i] for i in k.tolist()]] = X[k]
        fast = None if self.kernel is None else self.kernel(body.reference_mm, obs)
        if fast is not None:
            if not fast[3] or fast[2] > self.config.max_rms_mm:
                return None
            return float(fast[2]), fast[0], fast[1]
        R, t, res, ok = solve_poses(body.reference_mm, obs[None])
        if not ok[0] or res[0] > self.config.max_rms_mm:
            return None
        return float(res[0]), R[0], t[0]

    def _continue(self, b: int, where: dict[int, int], X: np.ndarray, free: np.ndarray
                  ) -> tuple[dict[int, int], tuple[float, np.ndarray, np.ndarray]] | None:
        """The bound ids' points, completed -> ({point index: marker}, their pose (RMS, R, t)), or
        None when they give no pose within the gate."""
        bound = {where[i]: m for i, m in self.state[b].bound.items() if i in where and free[where[i]]}
        fit = self._accept(b, bound, X)
        if fit is None:
            return None
        got = self._complete(b, fit[1], fit[2], X, free)
        if len(got) < len(bound) or got == bound:   # the same points: the same pose
            return bound, fit
        fit2 = self._accept(b, got, X)
        return (got, fit2) if fit2 is not None else (bound, fit)

    def _search(self, b: int, X: np.ndarray, free: np.ndarray) -> dict[int, int]:
        """Triangles of free points matching one of the body's reference triangles (the largest
        first: a hidden marker leaves the others) -> the best hypothesis's {point index: marker}
        (empty: none passes).  Every hypothesis of the frame is posed, completed and scored at once
        (array code); the one chosen is the one the triangles taken in turn would choose (the first
        with the most markers, then the lowest RMS; no further triangle once one explains every
        marker; at most ``max_hypotheses`` point triangles)."""
        body, cfg = self.bodies[b], self.config
        pts = np.flatnonzero(free)
        if pts.size < MIN_MARKERS:
            return {}
        P = X[pts]
        D = np.linalg.norm(P[:, None] - P[None], axis=2)
        ref, tol = body.reference_mm, cfg.side_tol_mm
        K = body.n_markers
        need = min(cfg.acquire_markers, K)
        # the hypotheses in the order the triangles would pose them, with their triangle's rank
        hyp: list[np.ndarray] = []
        n_hyp = 0
        for r, (ia, ib, ic) in enumerate(self._tris[b]):
            if n_hyp >= cfg.max_hypotheses:
                break
            dab, dac, dbc = (np.linalg.norm(ref[u] - ref[v]) for u, v in ((ia, ib), (ia, ic), (ib, ic)))
            ii, jj = np.nonzero(np.abs(D - dab) <= tol)                  # ordered pairs (a, b)
            if ii.size == 0:
                continue
            ok = (np.abs(D[ii] - dac) <= tol) & (np.abs(D[jj] - dbc) <= tol)   # (pairs, n) third point c
            pi, kk = np.nonzero(ok)
            m = min(pi.size, cfg.max_hypotheses - n_hyp)
            a, bb, c = ii[pi[:m]], jj[pi[:m]], kk[:m]
            distinct = (a != bb) & (a != c) & (bb != c)
            n_hyp += int(distinct.sum())
            if distinct.any():
                hyp.append(np.stack([np.full(int(distinct.sum()), r), a[distinct], bb[distinct], c[distinct]], axis=1))
        if not hyp:
            return {}
        H = np.concatenate(hyp)                                                # (h, 4): rank, a, b, c
        tris = np.array(self._tris[b])[H[:, 0]]                                # (h, 3) markers
        h = H.shape[0]
        obs = np.full((h, K, 3), np.nan)
        rows = np.arange(h)[:, None]
        obs[rows, tris] = P[H[:, 1:]]
        R, t, _, okp = solve_poses(ref, obs)
        # completion: every hypothesis's predicted markers against the free points, within the gate
        pred = np.einsum("hij,kj->hki", R, ref) + t[:, None]                   # (h, K, 3)
        Dp = np.linalg.norm(pred[:, :, None] - P[None, None], axis=3)          # (h, K, n)
        inside = (Dp <= cfg.gate_mm) & okp[:, None, None]
        near = np.argmin(np.where(inside, Dp, np.inf), axis=2)                 # (h, K)
        has = inside.any(axis=2)
        # one-to-one: a hypothesis whose gates leave a point to two markers or a marker two points
        # is assigned as _complete does (Hungarian); the others take their one point each
        clash = (inside.sum(axis=2) > 1).any(axis=1) | (inside.sum(axis=1) > 1).any(axis=1)
        got = np.where(has, near, -1)                                          # (h, K) point or -1
        for q in np.flatnonzero(clash):
            rr, cc = linear_sum_assignment(np.where(inside[q], Dp[q], 1e6))
            g = np.full(K, -1)
            keep = inside[q][rr, cc]
            g[rr[keep]] = cc[keep]
            got[q] = g
        cnt = (got >= 0).sum(axis=1)
        obs2 = np.where((got >= 0)[..., None], P[np.maximum(got, 0)], np.nan)
        _, _, res2, ok2 = solve_poses(ref, obs2)
        good = okp & (cnt >= MIN_MARKERS) & ok2 & (res2 <= cfg.max_rms_mm) & (cnt >= need)
        if not good.any():
            return {}
        # the triangles in turn: stop after the first triangle whose best explains every marker
        full = good & (cnt == K)
        if full.any():
            last = H[np.argmax(full), 0]
            good &= H[:, 0] <= last
        score = np.where(good, cnt, -1)
        top = np.flatnonzero(score == score.max())
        best = int(top[np.argmin(res2[top])])  # the first of the lowest
        return {int(pts[got[best, k]]): int(k) for k in range(K) if got[best, k] >= 0}


def _triangles(ref: np.ndarray, at_most: int) -> list[tuple[int, int, int]]:
    """The reference's marker triples by the area they span, largest first (the best-conditioned
    search keys), at most ``at_most``; nearly collinear ones (area under 1 % of the largest) left out."""
    tri = list(combinations(range(ref.shape[0]), 3))
    area = np.array([np.linalg.norm(np.cross(ref[b] - ref[a], ref[c] - ref[a])) for a, b, c in tri])
    order = np.argsort(-area, kind="stable")
    return [tri[i] for i in order[:at_most] if area[i] >= 0.01 * area[order[0]]]
