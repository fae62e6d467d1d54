"""Re-initialising the skeleton from labelled markers: a closed-form pose per segment, then the angles.

When the per-frame fit is lost (its residual or its marker support beyond a bound), the markers that
still carry labels (tracker ids bound to model markers before) give each segment with 3 or more of
them a rigid pose in closed form (Kabsch, track.rigid.solve_poses) from the model's marker offsets
in that segment's frame.  A segment whose markers do not fit rigidly (a wrong label) drops its worst
marker while it has more than 3.  The joint angles follow in tree order: a joint's local rotation
``(R_parent R_rest)^T R_joint`` decomposed into its DOF axes (Tait-Bryan angles for any axis order;
a joint with fewer rotations keeps the leading ones), joints of unposed segments keep the hint's
angles (or zero).  A short Gauss-Newton on the segment frames (their origin and three axis points)
and the markers then polishes the whole pose.  Works for any joint tree.

Not here: the start search without labels (start.py), the per-frame flow (aided.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from cagecap.track.fitting.compiled import FrameSolver
from cagecap.track.fitting.globalfit import SolveConfig
from cagecap.track.fitting.kinematics import Kinematics
from cagecap.track.rigid import solve_poses
from cagecap.track.skeleton import axis_rotations


@dataclass(frozen=True)
class ReinitConfig:
    """``segment_rms_mm``: a segment's labelled markers must fit its marker model this well (RMS)
    to pose it; ``min_segments``: fewer posed segments than this, no re-initialisation; ``axis_mm``:
    length of the virtual axis points that carry a posed segment's orientation into the polish;
    ``solve``: the polish (on the frames and markers)."""

    segment_rms_mm: float = 6.0
    min_segments: int = 2
    axis_mm: float = 100.0
    solve: SolveConfig = SolveConfig(iterations=15, prior=0.05, tol_mm=0.05)


def segment_poses(marker_joint: np.ndarray, marker_offset: np.ndarray, obs: np.ndarray, n_joints: int,
                  rms_mm: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(M,) joint, (M, 3) mm offsets, (M, 3) mm labelled points (NaN = none) ->
    R (J, 3, 3), t (J, 3) mm joint frames, posed (J,) bool."""
    R = np.tile(np.eye(3), (n_joints, 1, 1))
    t = np.full((n_joints, 3), np.nan)
    posed = np.zeros(n_joints, bool)
    seen = np.all(np.isfinite(obs), axis=1)
    for j in range(n_joints):
        ms = np.flatnonzero((marker_joint == j) & seen)
        while ms.size >= 3:
            Rj, tj, res, ok = solve_poses(marker_offset[ms], obs[ms][None])
            if not ok[0]:
                break
            if res[0] <= rms_mm:
                R[j], t[j], posed[j] = Rj[0], tj[0], True
                break
            if ms.size == 3:
                break
            err = np.linalg.norm((Rj[0] @ marker_offset[ms].T).T + tj[0] - obs[ms], axis=1)
            ms = np.delete(ms, int(np.argmax(err)))  # a wrong label: drop the worst and retry
    return R, t, posed


def tait_bryan(L: np.ndarray, axes: list[int]) -> np.ndarray:
    """(3, 3) rotation, the joint's rotation axes in DOF order (0 x, 1 y, 2 z) -> (n,) radians with
    ``L ~= R_a0(q0) R_a1(q1) ...``; exact for 3 distinct axes, the leading angles of that
    decomposition (axes completed by the missing ones) for fewer."""
    n = len(axes)
    if n == 0:
        return np.zeros(0)
    if n == 1:
        i = axes[0]
        j, k = (i + 1) % 3, (i + 2) % 3
        return np.array([np.arctan2(L[k, j] - L[j, k], L[j, j] + L[k, k])])
    seq = list(dict.fromkeys(axes))[:3]
    seq += [a for a in range(3) if a not in seq][:3 - len(seq)]
    i, j, k = seq
    e = 1.0 if (j - i) % 3 == 1 else -1.0
    b = np.arcsin(np.clip(e * L[i, k], -1.0, 1.0))
    a = np.arctan2(-e * L[j, k], L[k, k])
    c = np.arctan2(-e * L[i, j], L[i, i])
    return np.array([a, b, c])[:n]


def angles_from_frames(kin: Kinematics, R: np.ndarray, t: np.ndarray, posed: np.ndarray,
                       q_hint: np.ndarray | None = None) -> np.ndarray:
    """Joint frames R (J, 3, 3), t (J, 3) mm of the posed joints -> (P,) pose, in tree order."""
    sk = kin.skeleton
    q = sk.zero_params() if q_hint is None else np.array(q_hint, dtype=np.float64)
    q[~np.isfinite(q)] = 0.0
    J = sk.n_joints
    # the root's heading: its own frame, else that of the nearest posed joint (the chain between at rest)
    root_R = R[0] if posed[0] else None
    if root_R is None and posed.any():
        depth = np.array([kin.ancestors[j].sum() for j in range(J)])
        root_R = R[int(np.flatnonzero(posed)[np.argmin(depth[posed])])]
    Rg = np.empty((J, 3, 3))
    tg = np.empty((J, 3))
    for j, joint in enumerate(sk.joints):
        sl = sk.param_slice(joint.name)
        p = int(sk.parents[j])
        Rp = np.eye(3) if p < 0 else Rg[p]
        base = Rp @ kin.rest[j]
        target = R[j] if posed[j] else (root_R if p < 0 else None)
        rots = [(sl.start + k, "xyz".index(d[1])) for k, d in enumerate(joint.dofs) if d[0] == "r"]
        if target is not None and rots:
            ang = tait_bryan(base.T @ target, [a for _, a in rots])
            for (i, _), v in zip(rots, ang):
                q[i] = np.clip(v, sk.lower[i], sk.upper[i])
        # this joint's global frame from the angles as set (translations: the root's, below)
        Rj = base
        for k, d in enumerate(joint.dofs):
            if d[0] == "r":
                Rj = Rj @ axis_rotations("xyz".index(d[1]), np.array(q[sl.start + k]))
        Rg[j] = Rj
        tg[j] = kin.offsets[j] if p < 0 else tg[p] + Rg[p] @ kin.offsets[j]
    # the root's translations: put the posed joints' origins where they were seen (mean shift)
    start = sk.param_slice(sk.joints[0].name).start
    trans = [(start + k, "xyz".index(d[1])) for k, d in enumerate(sk.joints[0].dofs) if d[0] == "t"]
    if trans and posed.any():
        _, t_now, _, _ = kin.forward(q[None])
        shift = np.mean(t[posed] - t_now[0, posed], axis=0)
        local = kin.rest[0].T @ shift
        for i, a in trans:
            q[i] += local[a]
    return q


def reinitialise(kin: Kinematics, marker_joint: np.ndarray, marker_offset: np.ndarray, weights: np.ndarray,
                 obs: np.ndarray, q_hint: np.ndarray | None = None, config: ReinitConfig = ReinitConfig()
                 ) -> tuple[np.ndarray, float] | None:
    """(M, 3) mm labelled points (NaN = none) -> (pose (P,), marker RMS mm) or None (too few segments
    posed)."""
    J = kin.n_joints
    R, t, posed = segment_poses(marker_joint, marker_offset, obs, J, config.segment_rms_mm)
    if posed.sum() < min(config.min_segments, J):
        return None
    q = angles_from_frames(kin, R, t, posed, q_hint)
    # polish on the posed frames (origin + 3 axis points each) and every labelled marker
    pj = np.flatnonzero(posed)
    L = config.axis_mm
    loc = np.array([[0.0, 0.0, 0.0], [L, 0, 0], [0, L, 0], [0, 0, L]])
    fr_joint = np.repeat(pj, 4)
    fr_local = np.tile(loc, (pj.size, 1))
    fr_world = (np.einsum("jab,kb->jka", R[pj], loc) + t[pj, None]).reshape(-1, 3)
    joint = np.concatenate([fr_joint, marker_joint])
    local = np.concatenate([fr_local, marker_offset])
    targets = np.concatenate([fr_world, obs])
    w = np.concatenate([np.full(fr_joint.size, 0.25), weights])
    qq = FrameSolver(kin, joint, local, w).solve(q, targets, q, config.solve)[0][None]
    Rf, tf, _, _ = kin.forward(qq)
    X = (Rf[0, marker_joint] @ marker_offset[:, :, None])[..., 0] + tf[0, marker_joint]
    seen = np.all(np.isfinite(obs), axis=1)
    rms = float(np.sqrt(np.mean(np.sum((X[seen] - obs[seen]) ** 2, axis=1)))) if seen.any() else float("nan")
    return qq[0], rms
