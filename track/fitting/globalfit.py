"""Global skeleton fitting (docs/algorithms.md §7, global method): pose the skeleton to the markers.

Three solvers share one kinematic model (track.fitting.kinematics) and its analytic Jacobian:

- :func:`solve_points`: damped Gauss-Newton (Levenberg-Marquardt) in numpy, batched over frames,
  on 3D residuals ``G_j(q) o_m - x_m`` of points attached to joints (markers with their local
  offsets, or joint origins for the inverse kinematics that turns local-method joints into a pose).
  A weak prior toward a reference pose keeps DOFs that no point constrains (a twist with no marker
  off the axis) where they were.  This is the per-frame solver of model-aided tracking.
- :func:`fit_distances`: the method's global method, per frame with ``scipy.optimize.least_squares``
  and an explicit Jacobian, on marker-joint distances ``||x_m - J_j(q)|| - d_mj``.
- :func:`fit_all_frames`: the all-frames variant that also solves bone lengths and the marker-joint
  distances, with a sparse explicit Jacobian.

Not here: the local method (local.py), model building (model.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from cagecap.track.fitting.kinematics import Kinematics
from scipy import sparse
from scipy.optimize import least_squares

_MU0 = 1e-3


@dataclass(frozen=True)
class SolveConfig:
    """``iterations`` LM steps at most; ``prior`` weight (mm per rad) pulling rotations toward the
    reference pose; ``tol_mm`` stops when the step moves no point more than this."""

    iterations: int = 8
    prior: float = 2.0
    tol_mm: float = 0.02


def solve_points(kin: Kinematics, q0: np.ndarray, targets: np.ndarray, joint: np.ndarray, local: np.ndarray,
                 weights: np.ndarray | None = None, q_ref: np.ndarray | None = None,
                 config: SolveConfig = SolveConfig(), prior: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(F, P) start pose, (F, M, 3) mm targets (NaN = missing), (M,) joint, (M, 3) mm local offsets ->
    (F, P) pose, (F,) RMS residual mm over the observed points.

    Damped Gauss-Newton batched over frames: each frame keeps its own damping and accepts a step
    only if its cost falls.  ``q_ref`` (default ``q0``) is the pose the rotational prior pulls to;
    ``prior`` (P,) mm/rad per DOF overrides ``config.prior``.
    """
    q = np.array(np.atleast_2d(q0), dtype=np.float64)
    F, P = q.shape
    M = len(joint)
    T = np.asarray(targets, dtype=np.float64).reshape(F, M, 3)
    seen = np.all(np.isfinite(T), axis=2)
    w = np.ones(M) if weights is None else np.asarray(weights, dtype=np.float64)
    W = seen * w[None, :]                                     # (F, M)
    Tc = np.where(seen[..., None], T, 0.0)
    qr = q.copy() if q_ref is None else np.array(np.atleast_2d(q_ref), dtype=np.float64)
    pw = np.full(P, config.prior) if prior is None else np.asarray(prior, dtype=np.float64)
    lam = np.where(kin.dof_rot, pw ** 2, 1e-6)               # translations: only a tiny gauge prior
    lo, hi = kin.skeleton.lower, kin.skeleton.upper

    def evaluate(qq: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        R, t, ax, pv = kin.forward(qq)
        X = (R[:, joint] @ local[:, :, None])[..., 0] + t[:, joint]
        r = (X - Tc) * seen[..., None]
        dq = qq - qr
        cost = np.sum(W * np.sum(r * r, axis=2), axis=1) + np.sum(lam * dq * dq, axis=1)
        return X, r, cost, ax, pv

    X, r, cost, ax, pv = evaluate(q)
    mu = np.full(F, _MU0)
    eye = np.eye(P)
    W3 = np.repeat(W, 3, axis=1)[:, :, None]                  # (F, 3M, 1)
    for _ in range(config.iterations):
        Jm = kin.point_jacobian(X, joint, ax, pv, kin.frame_dofs).reshape(F, 3 * M, P)
        JwT = (Jm * W3).transpose(0, 2, 1)                    # (F, P, 3M)
        H = JwT @ Jm + lam * eye
        g = (JwT @ r.reshape(F, 3 * M, 1))[..., 0] + lam * (q - qr)
        D = np.einsum("fpp->fp", H) + 1e-9
        step = np.linalg.solve(H + mu[:, None, None] * D[:, :, None] * eye, -g[..., None])[..., 0]
        q_new = np.clip(q + step, lo, hi)
        X_new, r_new, cost_new, ax_new, pv_new = evaluate(q_new)
        better = cost_new < cost
        moved = float(np.max(np.abs(X_new - X))) if better.any() else 0.0
        q[better] = q_new[better]
        X[better], r[better], cost[better] = X_new[better], r_new[better], cost_new[better]
        ax[better], pv[better] = ax_new[better], pv_new[better]
        mu = np.where(better, mu * 0.3, mu * 10.0)
        if better.all() and moved < config.tol_mm:
            break
    n = np.maximum(seen.sum(axis=1), 1)
    rms = np.sqrt(np.einsum("fmi,fmi->f", r, r) / n)
    return q, rms


def track_points(kin: Kinematics, q0: np.ndarray, targets: np.ndarray, joint: np.ndarray, local: np.ndarray,
                 weights: np.ndarray | None = None, config: SolveConfig = SolveConfig()
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(P,) start pose, (F, M, 3) mm targets over consecutive frames -> (F, P) poses, (F,) RMS mm.

    Frame by frame, each started from (and its prior pulled to) the previous frame's pose: the
    motion between frames is small, so this stays in the right basin through large joint angles.
    """
    F = targets.shape[0]
    out = np.zeros((F, kin.n_params))
    rms = np.zeros(F)
    q = np.asarray(q0, dtype=np.float64).reshape(1, -1)
    for f in range(F):
        q, e = solve_points(kin, q, targets[f:f + 1], joint, local, weights, config=config)
        out[f], rms[f] = q[0], e[0]
    return out, rms


# ---------------------------------------------------------------- the method's global method
def _distance_terms(kin: Kinematics, q: np.ndarray, obs: np.ndarray, pm: np.ndarray, pj: np.ndarray,
                    d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One frame: residuals (K,) mm and Jacobian (K, P) of ``||x_m - J_j(q)|| - d`` for pairs (pm, pj)."""
    R, t, ax, pv = kin.forward(q[None])
    v = obs[pm] - t[0, pj]
    dist = np.linalg.norm(v, axis=1)
    n = v / np.maximum(dist, 1e-9)[:, None]
    Jj = kin.point_jacobian(t[:, pj], pj, ax, pv, kin.position_dofs)[0]   # (K, 3, P)
    return dist - d, -np.einsum("ki,kip->kp", n, Jj)


def fit_distances(kin: Kinematics, q0: np.ndarray, obs: np.ndarray, pair_marker: np.ndarray,
                  pair_joint: np.ndarray, distance_mm: np.ndarray, prior: float = 0.5) -> np.ndarray:
    """(F, P) start poses, (F, M, 3) mm markers (NaN = missing), pairs (K,), (K,) mm -> (F, P) poses.

    Per frame, ``scipy.optimize.least_squares`` (trust region reflective, explicit Jacobian) on the
    marker-joint distance residuals of the pairs whose marker is seen, plus a weak prior (mm/rad)
    toward the start pose for DOFs that distances leave free (twists).
    """
    q0 = np.atleast_2d(q0)
    out = q0.copy()
    rot = kin.dof_rot.astype(np.float64) * prior
    lo = np.where(np.isfinite(kin.skeleton.lower), kin.skeleton.lower, -np.inf)
    hi = np.where(np.isfinite(kin.skeleton.upper), kin.skeleton.upper, np.inf)
    for f in range(q0.shape[0]):
        ok = np.all(np.isfinite(obs[f, pair_marker]), axis=1)
        if ok.sum() < 6:
            continue
        pm, pj, d = pair_marker[ok], pair_joint[ok], distance_mm[ok]
        qs = np.clip(q0[f], lo + 1e-9, hi - 1e-9)

        def fun(q: np.ndarray, pm=pm, pj=pj, d=d, f=f, qs=qs) -> np.ndarray:
            r, _ = _distance_terms(kin, q, obs[f], pm, pj, d)
            return np.concatenate([r, rot * (q - qs)])

        def jac(q: np.ndarray, pm=pm, pj=pj, d=d, f=f) -> np.ndarray:
            _, Jd = _distance_terms(kin, q, obs[f], pm, pj, d)
            return np.vstack([Jd, np.diag(rot)])

        res = least_squares(fun, qs, jac=jac, bounds=(lo, hi), method="trf", x_scale="jac",
                            xtol=1e-8, ftol=1e-8, max_nfev=50)
        out[f] = res.x
    return out


def fit_all_frames(kin: Kinematics, q0: np.ndarray, obs: np.ndarray, pair_marker: np.ndarray,
                   pair_joint: np.ndarray, distance_mm: np.ndarray, prior: float = 0.5,
                   max_nfev: int = 30) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(F, P) poses, (F, M, 3) mm, pairs (K,), (K,) mm -> poses (F, P), bone lengths (J,) mm,
    distances (K,) mm, solved together (docs/algorithms.md §7: all frames at once).

    Unknowns: every frame's pose, every bone's length (offset direction kept from the skeleton)
    and every pair's distance.  ``least_squares`` gets the sparse explicit Jacobian: a frame's
    residuals depend on that frame's pose, the bone lengths above the joint, and the pair's distance.
    """
    sk = kin.skeleton
    F, P = q0.shape
    J, K = sk.n_joints, len(pair_marker)
    lengths0 = np.linalg.norm(kin.offsets, axis=1)
    bones = np.flatnonzero((sk.parents >= 0) & (lengths0 > 1e-9))
    dirs = kin.offsets[bones] / lengths0[bones, None]
    seen = np.all(np.isfinite(obs[:, pair_marker]), axis=2)         # (F, K)
    fi, ki = np.nonzero(seen)
    nres = fi.size
    rot = kin.dof_rot.astype(np.float64) * prior
    # bone b moves joint j's origin when b is j or an ancestor of j (its offset lies on j's path)
    bone_moves = kin.ancestors[:, bones] & (np.arange(J)[:, None] != 0)  # (J, B)
    nb = bones.size

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return x[:F * P].reshape(F, P), x[F * P:F * P + nb], x[F * P + nb:]

    def model(x: np.ndarray) -> tuple[np.ndarray, ...]:
        q, L, d = unpack(x)
        kin.offsets = kin.skeleton.offsets.copy()
        kin.offsets[bones] = dirs * L[:, None]
        R, t, ax, pv = kin.forward(q)
        v = obs[fi, pair_marker[ki]] - t[fi, pair_joint[ki]]
        dist = np.linalg.norm(v, axis=1)
        return q, L, d, R, t, ax, pv, v, dist

    q_start = q0.copy()

    def fun(x: np.ndarray) -> np.ndarray:
        q, L, d, R, t, ax, pv, v, dist = model(x)
        return np.concatenate([dist - d[ki], (rot * (q - q_start)).ravel()])

    def jac(x: np.ndarray) -> sparse.csr_matrix:
        q, L, d, R, t, ax, pv, v, dist = model(x)
        n = v / np.maximum(dist, 1e-9)[:, None]
        pj = pair_joint[ki]
        Jq = np.zeros((nres, P))
        for f in range(F):  # per frame block: (k_f, 3, P)
            sel = fi == f
            if sel.any():
                Jj = kin.point_jacobian(t[f:f + 1, pj[sel]], pj[sel], ax[f:f + 1], pv[f:f + 1],
                                        kin.position_dofs)[0]
                Jq[sel] = -np.einsum("ki,kip->kp", n[sel], Jj)
        # d joint origin / d bone length = the bone direction in world (parent frame of the bone)
        Rb = R[fi][:, kin.parents[bones]]                          # (nres, B, 3, 3)
        dworld = np.einsum("nbij,bj->nbi", Rb, dirs)
        JL = -np.einsum("ni,nbi->nb", n, dworld) * bone_moves[pj]
        rows_q = np.repeat(np.arange(nres), P)
        cols_q = (fi[:, None] * P + np.arange(P)[None, :]).ravel()
        rows_L = np.repeat(np.arange(nres), nb)
        cols_L = np.tile(F * P + np.arange(nb), nres)
        rows_d = np.arange(nres)
        cols_d = F * P + nb + ki
        prior_rows = nres + np.arange(F * P)
        data = np.concatenate([Jq.ravel(), JL.ravel(), -np.ones(nres), np.tile(rot, F)])
        rows = np.concatenate([rows_q, rows_L, rows_d, prior_rows])
        cols = np.concatenate([cols_q, cols_L, cols_d, np.arange(F * P)])
        return sparse.csr_matrix((data, (rows, cols)), shape=(nres + F * P, F * P + nb + K))

    x0 = np.concatenate([q0.ravel(), lengths0[bones], distance_mm])
    saved = kin.offsets.copy()
    try:
        res = least_squares(fun, x0, jac=jac, method="trf", tr_solver="lsmr", x_scale="jac",
                            max_nfev=max_nfev, xtol=1e-8, ftol=1e-8)
    finally:
        kin.offsets = saved
    q, L, d = unpack(res.x)
    lengths = lengths0.copy()
    lengths[bones] = L
    return q, lengths, d
