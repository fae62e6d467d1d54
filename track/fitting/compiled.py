"""The per-frame skeleton fit compiled (numba): one frame's damped Gauss-Newton on the marker model.

The same solver as globalfit.solve_points for one frame (forward kinematics joint by joint, the
analytic Jacobian ``axis x (X - pivot)`` of every rotational DOF and ``axis`` of every translation,
the normal equations with a rotational prior toward a reference pose, Levenberg-Marquardt damping,
limits), without numpy's per-call overhead: a few tens of microseconds per frame for a 23-joint,
60-marker body, where the batched numpy solver spends milliseconds on a single frame.

numba is imported by :func:`load`, which ModelStage calls before its first frame (a replay's outputs
must not depend on when the compiler finished, and a compiler running beside the live tracker would
hold the interpreter for seconds: a signal could not stop it within a second).  Compiling takes
seconds once, then the cache next to this file (or numba's user cache) serves.  Without numba, or
with CAGECAP_FIT_KERNELS=0, :func:`ready` stays False and the numpy solver serves: the same results to rounding.

Not here: the batched numpy solvers (globalfit.py), the DOF layout (kinematics.py).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from cagecap.core.jit import KernelLoader
from cagecap.track.fitting.globalfit import SolveConfig, solve_points
from cagecap.track.fitting.kinematics import Kinematics

DISABLE_ENV = "CAGECAP_FIT_KERNELS"  # "0": the numpy solver only
_solve: Any = None
_batch: Any = None
_nearest: Any = None
_far: Any = None
_mono: Any = None
_mono_all_k: Any = None
_rigid_k: Any = None


def _forward(q: np.ndarray, parents: np.ndarray, offsets: np.ndarray, rest: np.ndarray, dof_ptr: np.ndarray,
             dof_rot: np.ndarray, dof_axis: np.ndarray, Rg: np.ndarray, tg: np.ndarray, axes: np.ndarray,
             piv: np.ndarray) -> None:  # pragma: no cover (compiled)
    """(P,) pose -> joint frames Rg (J, 3, 3), tg (J, 3) mm, DOF axes (P, 3) and pivots (P, 3) mm, in place."""
    J = parents.shape[0]
    R = np.empty((3, 3))
    t = np.empty(3)
    for j in range(J):
        p = parents[j]
        for a in range(3):
            if p < 0:
                t[a] = offsets[j, a]
                for b in range(3):
                    R[a, b] = rest[j, a, b]
            else:
                t[a] = (tg[p, a] + Rg[p, a, 0] * offsets[j, 0] + Rg[p, a, 1] * offsets[j, 1]
                        + Rg[p, a, 2] * offsets[j, 2])
                for b in range(3):
                    R[a, b] = Rg[p, a, 0] * rest[j, 0, b] + Rg[p, a, 1] * rest[j, 1, b] + Rg[p, a, 2] * rest[j, 2, b]
        for i in range(dof_ptr[j], dof_ptr[j + 1]):
            ax = dof_axis[i]
            for a in range(3):
                axes[i, a] = R[a, ax]
                piv[i, a] = t[a]
            if dof_rot[i]:
                c, s = np.cos(q[i]), np.sin(q[i])
                u, v = (ax + 1) % 3, (ax + 2) % 3
                for a in range(3):
                    ru, rv = R[a, u], R[a, v]
                    R[a, u] = ru * c + rv * s
                    R[a, v] = rv * c - ru * s
            else:
                for a in range(3):
                    t[a] += R[a, ax] * q[i]
        for a in range(3):
            tg[j, a] = t[a]
            for b in range(3):
                Rg[j, a, b] = R[a, b]


def _forward_some(q: np.ndarray, parents: np.ndarray, offsets: np.ndarray, rest: np.ndarray, dof_ptr: np.ndarray,
                  dof_rot: np.ndarray, dof_axis: np.ndarray, need: np.ndarray, Rg: np.ndarray, tg: np.ndarray
                  ) -> None:  # pragma: no cover (compiled)
    """_forward's joint frames Rg (J, 3, 3), tg (J, 3) mm for the joints ``need`` (J,) only (with
    their ancestors: joints come in tree order), the same arithmetic; the others are left as they are."""
    J = parents.shape[0]
    R = np.empty((3, 3))
    t = np.empty(3)
    for j in range(J):
        if not need[j]:
            continue
        p = parents[j]
        for a in range(3):
            if p < 0:
                t[a] = offsets[j, a]
                for b in range(3):
                    R[a, b] = rest[j, a, b]
            else:
                t[a] = (tg[p, a] + Rg[p, a, 0] * offsets[j, 0] + Rg[p, a, 1] * offsets[j, 1]
                        + Rg[p, a, 2] * offsets[j, 2])
                for b in range(3):
                    R[a, b] = Rg[p, a, 0] * rest[j, 0, b] + Rg[p, a, 1] * rest[j, 1, b] + Rg[p, a, 2] * rest[j, 2, b]
        for i in range(dof_ptr[j], dof_ptr[j + 1]):
            ax = dof_axis[i]
            if dof_rot[i]:
                c, s = np.cos(q[i]), np.sin(q[i])
                u, v = (ax + 1) % 3, (ax + 2) % 3
                for a in range(3):
                    ru, rv = R[a, u], R[a, v]
                    R[a, u] = ru * c + rv * s
                    R[a, v] = rv * c - ru * s
            else:
                for a in range(3):
                    t[a] += R[a, ax] * q[i]
        for a in range(3):
            tg[j, a] = t[a]
            for b in range(3):
                Rg[j, a, b] = R[a, b]


def _markers_cost(q: np.ndarray, qr: np.ndarray, lam: np.ndarray, mj: np.ndarray, off: np.ndarray, T: np.ndarray,
                  W: np.ndarray, parents: np.ndarray, offsets: np.ndarray, rest: np.ndarray, dof_ptr: np.ndarray,
                  dof_rot: np.ndarray, dof_axis: np.ndarray, Rg: np.ndarray, tg: np.ndarray, axes: np.ndarray,
                  piv: np.ndarray, X: np.ndarray) -> float:  # pragma: no cover (compiled)
    """FK at q, the markers X (M, 3) mm in place -> the weighted cost (markers + prior)."""
    _forward(q, parents, offsets, rest, dof_ptr, dof_rot, dof_axis, Rg, tg, axes, piv)
    cost = 0.0
    for m in range(mj.shape[0]):
        j = mj[m]
        for a in range(3):
            X[m, a] = tg[j, a] + Rg[j, a, 0] * off[m, 0] + Rg[j, a, 1] * off[m, 1] + Rg[j, a, 2] * off[m, 2]
            if W[m] > 0.0:
                d = X[m, a] - T[m, a]
                cost += W[m] * d * d
    for i in range(q.shape[0]):
        d = q[i] - qr[i]
        cost += lam[i] * d * d
    return cost


def _solve_frame(q0: np.ndarray, T: np.ndarray, W: np.ndarray, qr: np.ndarray, lam: np.ndarray, lo: np.ndarray,
                 hi: np.ndarray, mj: np.ndarray, off: np.ndarray, chain: np.ndarray, chain_n: np.ndarray,
                 parents: np.ndarray, offsets: np.ndarray, rest: np.ndarray, dof_ptr: np.ndarray, dof_rot: np.ndarray,
                 dof_axis: np.ndarray, iterations: int, tol_mm: float) -> tuple:  # pragma: no cover (compiled)
    """One frame: (P,) start, (M, 3) mm targets, (M,) weights (0 = unseen), (P,) prior reference and
    weights, limits, the marker model and the DOF chains of the joints (J, P) -> (pose, RMS mm)."""
    J, P, M = parents.shape[0], q0.shape[0], mj.shape[0]
    Rg = np.empty((J, 3, 3))
    tg = np.empty((J, 3))
    axes = np.empty((P, 3))
    piv = np.empty((P, 3))
    X = np.empty((M, 3))
    Xn = np.empty((M, 3))
    q = q0.copy()
    qn = np.empty(P)
    cost = _markers_cost(q, qr, lam, mj, off, T, W, parents, offsets, rest, dof_ptr, dof_rot, dof_axis,
                         Rg, tg, axes, piv, X)
    mu = 1e-3
    H = np.empty((P, P))
    g = np.empty(P)
    Jm = np.empty((P, 3))
    A = np.empty((P, P))
    step = np.empty(P)
    for _ in range(iterations):
        H[:] = 0.0
        for i in range(P):
            g[i] = lam[i] * (q[i] - qr[i])
            H[i, i] = lam[i]
        for m in range(M):
            w = W[m]
            if w <= 0.0:
                continue
            j = mj[m]
            n = chain_n[j]
            for k in range(n):
                i = chain[j, k]
                if dof_rot[i]:
                    vx, vy, vz = X[m, 0] - piv[i, 0], X[m, 1] - piv[i, 1], X[m, 2] - piv[i, 2]
                    Jm[k, 0] = axes[i, 1] * vz - axes[i, 2] * vy
                    Jm[k, 1] = axes[i, 2] * vx - axes[i, 0] * vz
                    Jm[k, 2] = axes[i, 0] * vy - axes[i, 1] * vx
                else:
                    Jm[k, 0], Jm[k, 1], Jm[k, 2] = axes[i, 0], axes[i, 1], axes[i, 2]
            r0, r1, r2 = X[m, 0] - T[m, 0], X[m, 1] - T[m, 1], X[m, 2] - T[m, 2]
            for k in range(n):
                i = chain[j, k]
                g[i] += w * (Jm[k, 0] * r0 + Jm[k, 1] * r1 + Jm[k, 2] * r2)
                for k2 in range(k + 1):
                    i2 = chain[j, k2]
                    h = w * (Jm[k, 0] * Jm[k2, 0] + Jm[k, 1] * Jm[k2, 1] + Jm[k, 2] * Jm[k2, 2])
                    H[i, i2] += h
                    if i2 != i:
                        H[i2, i] += h
        # damped normal equations, Cholesky
        for a in range(P):
            for b in range(P):
                A[a, b] = H[a, b]
            A[a, a] += mu * (H[a, a] + 1e-9)
        ok = True
        for a in range(P):
            s = A[a, a]
            for k in range(a):
                s -= A[a, k] * A[a, k]
            if s <= 0.0:
                ok = False
                break
            A[a, a] = np.sqrt(s)
            for b in range(a + 1, P):
                s2 = A[b, a]
                for k in range(a):
                    s2 -= A[b, k] * A[a, k]
                A[b, a] = s2 / A[a, a]
        if not ok:
            mu *= 10.0
            continue
        for a in range(P):
            s = -g[a]
            for k in range(a):
                s -= A[a, k] * step[k]
            step[a] = s / A[a, a]
        for a in range(P - 1, -1, -1):
            s = step[a]
            for k in range(a + 1, P):
                s -= A[k, a] * step[k]
            step[a] = s / A[a, a]
        for i in range(P):
            qn[i] = min(max(q[i] + step[i], lo[i]), hi[i])
        cost_n = _markers_cost(qn, qr, lam, mj, off, T, W, parents, offsets, rest, dof_ptr, dof_rot, dof_axis,
                               Rg, tg, axes, piv, Xn)
        if cost_n < cost:
            moved = 0.0
            for m in range(M):
                for a in range(3):
                    moved = max(moved, abs(Xn[m, a] - X[m, a]))
                    X[m, a] = Xn[m, a]
            q[:] = qn
            cost = cost_n
            mu *= 0.3
            if moved < tol_mm:
                break
        else:
            mu *= 10.0
            # the frames of the accepted pose for the next Jacobian
            _markers_cost(q, qr, lam, mj, off, T, W, parents, offsets, rest, dof_ptr, dof_rot, dof_axis,
                          Rg, tg, axes, piv, X)
    ss, n_seen = 0.0, 0
    for m in range(M):
        if W[m] > 0.0:
            n_seen += 1
            for a in range(3):
                d = X[m, a] - T[m, a]
                ss += d * d
    return q, np.sqrt(ss / max(n_seen, 1))


def _markers_batch(Q: np.ndarray, mj: np.ndarray, off: np.ndarray, parents: np.ndarray, offsets: np.ndarray,
                   rest: np.ndarray, dof_ptr: np.ndarray, dof_rot: np.ndarray, dof_axis: np.ndarray,
                   out: np.ndarray) -> None:  # pragma: no cover (compiled)
    """(n, P) poses -> out (n, M, 3) mm: the markers (joint mj, local offsets off) of every pose."""
    n, P = Q.shape
    J = parents.shape[0]
    Rg = np.empty((J, 3, 3))
    tg = np.empty((J, 3))
    axes = np.empty((P, 3))
    piv = np.empty((P, 3))
    for k in range(n):
        _forward(Q[k], parents, offsets, rest, dof_ptr, dof_rot, dof_axis, Rg, tg, axes, piv)
        for m in range(mj.shape[0]):
            j = mj[m]
            for a in range(3):
                out[k, m, a] = tg[j, a] + Rg[j, a, 0] * off[m, 0] + Rg[j, a, 1] * off[m, 1] + Rg[j, a, 2] * off[m, 2]


def _nearest_cost(Q: np.ndarray, mj: np.ndarray, off: np.ndarray, C: np.ndarray, cap: float, parents: np.ndarray,
                  offsets: np.ndarray, rest: np.ndarray, dof_ptr: np.ndarray, dof_rot: np.ndarray,
                  dof_axis: np.ndarray, need: np.ndarray, out: np.ndarray) -> None:  # pragma: no cover (compiled)
    """(n, P) poses, the markers (joint mj, offsets off), (K, 3) mm points -> out (n,): the mean over
    the markers of each one's distance to its nearest point, capped at ``cap`` mm.  Only the joints
    ``need`` (J,) (the markers' joints and their ancestors) are posed: a limb's grid does not pose
    the rest of the body for every point of the grid."""
    n = Q.shape[0]
    J, M, K = parents.shape[0], mj.shape[0], C.shape[0]
    Rg = np.zeros((J, 3, 3))
    tg = np.zeros((J, 3))
    x = np.empty(3)
    cap2 = cap * cap
    for k in range(n):
        _forward_some(Q[k], parents, offsets, rest, dof_ptr, dof_rot, dof_axis, need, Rg, tg)
        total = 0.0
        for m in range(M):
            j = mj[m]
            for a in range(3):
                x[a] = tg[j, a] + Rg[j, a, 0] * off[m, 0] + Rg[j, a, 1] * off[m, 1] + Rg[j, a, 2] * off[m, 2]
            best = cap2
            for c in range(K):
                d0, d1, d2 = C[c, 0] - x[0], C[c, 1] - x[1], C[c, 2] - x[2]
                d = d0 * d0 + d1 * d1 + d2 * d2
                if d < best:
                    best = d
            total += np.sqrt(best)
        out[k] = total / max(M, 1)


def _far_blobs(proj: np.ndarray, f: np.ndarray, blobs: np.ndarray, cam: np.ndarray, r2: float,
               keep: np.ndarray) -> None:  # pragma: no cover (compiled)
    """(C, K, 2) normalised projections, (C, 2) px focal lengths, (B, 2) normalised
    blobs of cameras cam (B,) -> keep (B,) in place: no projection within sqrt(r2) px."""
    K = proj.shape[1]
    for i in range(blobs.shape[0]):
        c = cam[i]
        keep[i] = True
        for k in range(K):
            dx = (proj[c, k, 0] - blobs[i, 0]) * f[c, 0]
            dy = (proj[c, k, 1] - blobs[i, 1]) * f[c, 1]
            if dx * dx + dy * dy < r2:
                keep[i] = False
                break


def far_blobs(proj: np.ndarray, f: np.ndarray, blobs: np.ndarray, cam: np.ndarray, r_px: float) -> np.ndarray:
    """(C, K, 2) normalised projections of K points, (C, 2) px focal lengths,
    (B, 2) normalised blobs of cameras ``cam`` (B,) -> (B,) bool: the blobs farther than ``r_px``
    from every projection in their camera (compiled once :func:`load` has run)."""
    if not ready():
        d2 = np.sum(((blobs[:, None, :] - proj[cam]) * f[cam][:, None, :]) ** 2, axis=2)  # (B, K) px^2
        return ~np.any(d2 < r_px ** 2, axis=1)
    keep = np.empty(blobs.shape[0], np.bool_)
    _far(np.require(proj, np.float64, ("C", "W")), np.require(f, np.float64, ("C", "W")),
         np.require(blobs, np.float64, ("C", "W")), np.require(cam, np.int64, ("C", "W")), float(r_px) ** 2, keep)
    return keep


def _mono_camera(o: np.ndarray, d: np.ndarray, J: np.ndarray, r: np.ndarray, Xt: np.ndarray, gate: float,
                 P: np.ndarray, E: np.ndarray, cam: np.ndarray) -> None:  # pragma: no cover (compiled)
    """One camera at o (3,) mm, its rays d (n, 3) (unit), s markers' spheres (centre J (s, 3) mm,
    radius r (s,) mm) and fitted positions Xt (s, 3) mm -> P (s, 3) mm: each marker's intersection
    (one observation per marker, greedy by error, at most ``gate`` mm from Xt), E (s,) its error
    (inf: none), in place; cam (n,) bool rays taken."""
    s_n, n = J.shape[0], d.shape[0]
    best = np.full(s_n, np.inf)
    err = np.full((s_n, 2 * n), np.inf)
    pts = np.empty((s_n, 2 * n, 3))
    for s in range(s_n):
        oc0, oc1, oc2 = J[s, 0] - o[0], J[s, 1] - o[1], J[s, 2] - o[2]
        cc = oc0 * oc0 + oc1 * oc1 + oc2 * oc2 - r[s] * r[s]
        for k in range(n):
            b = oc0 * d[k, 0] + oc1 * d[k, 1] + oc2 * d[k, 2]
            disc = b * b - cc
            if disc < 0:
                continue
            root = np.sqrt(disc)
            for h in range(2):
                lam = b - root if h == 0 else b + root
                e2 = 0.0
                for a in range(3):
                    v = o[a] + lam * d[k, a]
                    pts[s, 2 * k + h, a] = v
                    e2 += (v - Xt[s, a]) ** 2
                e = np.sqrt(e2)
                err[s, 2 * k + h] = e
                if e < best[s]:
                    best[s] = e
    order = np.argsort(best)
    for s in order:
        E[s] = np.inf
        kb, eb = -1, np.inf
        for k in range(2 * n):
            if not cam[k // 2] and err[s, k] < eb:
                kb, eb = k, err[s, k]
        if kb >= 0 and eb <= gate:
            cam[kb // 2] = True
            E[s] = eb
            for a in range(3):
                P[s, a] = pts[s, kb, a]


def _mono_all(o: np.ndarray, Rc: np.ndarray, blobs: np.ndarray, ptr: np.ndarray, vis: np.ndarray, J: np.ndarray,
              r: np.ndarray, Xt: np.ndarray, gate: float, acc: np.ndarray, cnt: np.ndarray,
              cam_of: np.ndarray) -> None:  # pragma: no cover (compiled)
    """Every camera's :func:`_mono_camera` in one call: cameras c at o (C, 3) mm, world <- camera
    rotations Rc (C, 3, 3) (the rows of R_c), their normalised blobs blobs[ptr[c]:ptr[c + 1]] (N, 2),
    vis (k, C) whether marker i may be seen by camera c, its sphere (J (k, 3) mm, r (k,) mm) and fitted
    position Xt (k, 3) mm -> acc (k, 3) the sum of its intersections, cnt (k,) their number, cam_of
    (k,) the last camera that gave one (as the per-camera loop), in place."""
    C, k = o.shape[0], J.shape[0]
    for c in range(C):
        n = ptr[c + 1] - ptr[c]
        if n == 0:
            continue
        m = 0
        for i in range(k):
            if vis[i, c]:
                m += 1
        if m == 0:
            continue
        sel = np.empty(m, np.int64)
        m = 0
        for i in range(k):
            if vis[i, c]:
                sel[m] = i
                m += 1
        d = np.empty((n, 3))
        for q in range(n):
            x, y = blobs[ptr[c] + q, 0], blobs[ptr[c] + q, 1]
            nn = 0.0
            for a in range(3):
                v = x * Rc[c, 0, a] + y * Rc[c, 1, a] + Rc[c, 2, a]
                d[q, a] = v
                nn += v * v
            nn = np.sqrt(nn)
            for a in range(3):
                d[q, a] /= nn
        Js, rs, Xs = J[sel], r[sel], Xt[sel]
        P = np.full((m, 3), np.nan)
        E = np.full(m, np.inf)
        _mono_camera(o[c], d, Js, rs, Xs, gate, P, E, np.zeros(n, np.bool_))
        for q in range(m):
            if np.isfinite(E[q]):
                i = sel[q]
                for a in range(3):
                    acc[i, a] += P[q, a]
                cnt[i] += 1
                cam_of[i] = c


def mono_all(o: np.ndarray, Rc: np.ndarray, blobs: np.ndarray, ptr: np.ndarray, vis: np.ndarray, J: np.ndarray,
             r: np.ndarray, Xt: np.ndarray, gate: float) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """:func:`_mono_all` compiled -> (acc (k, 3) mm, cnt (k,), cam_of (k,) index into the cameras
    given, -1 none), or None before :func:`load`."""
    if not ready():
        return None
    k = J.shape[0]
    acc, cnt, cam_of = np.zeros((k, 3)), np.zeros(k), np.full(k, -1, np.int64)
    c = lambda a: np.require(a, np.float64, ("C", "W"))  # noqa: E731
    _mono_all_k(c(o), c(Rc), c(blobs), np.require(ptr, np.int64, ("C", "W")), np.require(vis, np.bool_, ("C", "W")),
                c(J), c(r), c(Xt), float(gate), acc, cnt, cam_of)
    return acc, cnt, cam_of


def mono_camera(o: np.ndarray, d: np.ndarray, J: np.ndarray, r: np.ndarray, Xt: np.ndarray, gate: float
                ) -> tuple[np.ndarray, np.ndarray] | None:
    """:func:`_mono_camera` compiled -> (P (s, 3) mm, E (s,) mm), or None before :func:`load`."""
    if not ready():
        return None
    P = np.full((J.shape[0], 3), np.nan)
    E = np.full(J.shape[0], np.inf)
    c = lambda a: np.require(a, np.float64, ("C", "W"))  # noqa: E731
    _mono(c(o), c(d), c(J), c(r), c(Xt), float(gate), P, E, np.zeros(d.shape[0], np.bool_))
    return P, E


def _rigid_pose(ref: np.ndarray, obs: np.ndarray, cams: np.ndarray, P: np.ndarray, f: np.ndarray, rays: bool,
                iterations: int, min_markers: int, R: np.ndarray, t: np.ndarray) -> float:  # pragma: no cover
    """track.rigid.solve_poses for one frame (Kabsch of ref (K, 3) onto obs (K, 3), NaN = missing),
    then with ``rays`` track.rigid.refine_pose on track.rigid.ray_information of each seen point's
    cameras (cams (K, C) bool, P (C, 3, 4) normalised, f (C, 2) px) -> R (3, 3), t (3,) in place and
    the RMS residual of the seen markers at that pose (NaN: no pose, R = I, t = NaN)."""
    K, C = ref.shape[0], P.shape[0]
    seen = np.zeros(K, np.bool_)
    n = 0
    cx = np.zeros(3)
    cr = np.zeros(3)
    for k in range(K):
        if np.isfinite(obs[k, 0]) and np.isfinite(obs[k, 1]) and np.isfinite(obs[k, 2]):
            seen[k] = True
            n += 1
            for a in range(3):
                cx[a] += obs[k, a]
                cr[a] += ref[k, a]
    for a in range(3):
        for b in range(3):
            R[a, b] = 1.0 if a == b else 0.0
        t[a] = np.nan
    if n < max(min_markers, 1):
        return np.nan
    for a in range(3):
        cx[a] /= n
        cr[a] /= n
    H = np.zeros((3, 3))
    A = np.zeros((n, 3))
    i = 0
    for k in range(K):
        if seen[k]:
            for a in range(3):
                A[i, a] = ref[k, a] - cr[a]
            for a in range(3):
                for b in range(3):
                    H[a, b] += A[i, a] * (obs[k, b] - cx[b])
            i += 1
    Sr = np.linalg.svd(A)[1]
    if n < 2 or not Sr[1] > 1e-3 * max(Sr[0], 1e-12):
        return np.nan
    U, S, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(U @ Vt))
    if d == 0:
        d = 1.0
    for a in range(3):
        for b in range(3):
            R[a, b] = Vt[0, a] * U[b, 0] + Vt[1, a] * U[b, 1] + d * Vt[2, a] * U[b, 2]
    for a in range(3):
        t[a] = cx[a] - (R[a, 0] * cr[0] + R[a, 1] * cr[1] + R[a, 2] * cr[2])
    if rays:
        W = np.zeros((K, 3, 3))
        for k in range(K):
            if not seen[k]:
                continue
            for c in range(C):
                if not cams[k, c]:
                    continue
                Xc = np.empty(3)
                for a in range(3):
                    Xc[a] = P[c, a, 0] * obs[k, 0] + P[c, a, 1] * obs[k, 1] + P[c, a, 2] * obs[k, 2] + P[c, a, 3]
                z = Xc[2]
                uv0, uv1 = Xc[0] / z, Xc[1] / z
                for row in range(2):
                    u = uv0 if row == 0 else uv1
                    sc = f[c, row] / z
                    Jr = np.empty(3)
                    for j in range(3):
                        Jr[j] = (P[c, row, j] - u * P[c, 2, j]) * sc
                    for a in range(3):
                        for b in range(3):
                            W[k, a, b] += Jr[a] * Jr[b]
        R0 = R.copy()
        t0 = t.copy()
        for _ in range(iterations):
            Hn = np.zeros((6, 6))
            g = np.zeros(6)
            for k in range(K):
                if not seen[k]:
                    continue
                q = np.empty(3)
                e = np.empty(3)
                for a in range(3):
                    q[a] = R[a, 0] * ref[k, 0] + R[a, 1] * ref[k, 1] + R[a, 2] * ref[k, 2]
                    e[a] = q[a] + t[a] - obs[k, a]
                Jk = np.zeros((3, 6))
                Jk[0, 1], Jk[0, 2], Jk[1, 2] = q[2], -q[1], q[0]
                Jk[1, 0], Jk[2, 0], Jk[2, 1] = -q[2], q[1], -q[0]
                Jk[0, 3] = Jk[1, 4] = Jk[2, 5] = 1.0
                WJ = W[k] @ Jk
                for a in range(6):
                    for b in range(3):
                        g[a] += WJ[b, a] * e[b]
                    for c2 in range(6):
                        for b in range(3):
                            Hn[a, c2] += Jk[b, a] * WJ[b, c2]
            # Gaussian elimination with partial pivoting (6 x 6)
            M = np.empty((6, 7))
            for a in range(6):
                for b in range(6):
                    M[a, b] = Hn[a, b]
                M[a, 6] = -g[a]
            scale = 0.0
            for a in range(6):
                scale = max(scale, abs(Hn[a, a]))
            singular = scale == 0.0
            for col in range(6):
                piv = col
                for a in range(col + 1, 6):
                    if abs(M[a, col]) > abs(M[piv, col]):
                        piv = a
                if abs(M[piv, col]) <= 1e-12 * scale:
                    singular = True
                    break
                if piv != col:
                    for b in range(7):
                        M[col, b], M[piv, b] = M[piv, b], M[col, b]
                for a in range(col + 1, 6):
                    fac = M[a, col] / M[col, col]
                    for b in range(col, 7):
                        M[a, b] -= fac * M[col, b]
            dx = np.zeros(6)
            if not singular:
                for a in range(5, -1, -1):
                    acc = M[a, 6]
                    for b in range(a + 1, 6):
                        acc -= M[a, b] * dx[b]
                    dx[a] = acc / M[a, a]
            ww = dx[0] * dx[0] + dx[1] * dx[1] + dx[2] * dx[2]
            tt = dx[3] * dx[3] + dx[4] * dx[4] + dx[5] * dx[5]
            if singular or not (np.isfinite(ww) and np.isfinite(tt) and ww <= 0.01 and tt <= 100.0):
                for a in range(3):
                    t[a] = t0[a]
                    for b in range(3):
                        R[a, b] = R0[a, b]
                break
            th = np.sqrt(ww)
            Kx = np.zeros((3, 3))
            if th > 0:
                Kx[0, 1], Kx[0, 2], Kx[1, 2] = -dx[2] / th, dx[1] / th, -dx[0] / th
                Kx[1, 0], Kx[2, 0], Kx[2, 1] = dx[2] / th, -dx[1] / th, dx[0] / th
            dR = np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * (Kx @ Kx)
            Rn = dR @ R
            for a in range(3):
                t[a] += dx[3 + a]
                for b in range(3):
                    R[a, b] = Rn[a, b]
    ss = 0.0
    for k in range(K):
        if seen[k]:
            for a in range(3):
                v = R[a, 0] * ref[k, 0] + R[a, 1] * ref[k, 1] + R[a, 2] * ref[k, 2] + t[a] - obs[k, a]
                ss += v * v
    return np.sqrt(ss / n)


def rigid_pose(ref: np.ndarray, obs: np.ndarray, cams: np.ndarray | None = None, cameras: tuple | None = None,
               iterations: int = 2, min_markers: int = 3) -> tuple[np.ndarray, np.ndarray, float, bool] | None:
    """:func:`_rigid_pose` compiled -> (R, t, residual mm, ok), or None before :func:`load`."""
    if not ready():
        return None
    R, t = np.empty((3, 3)), np.empty(3)
    rays = cams is not None and cameras is not None
    K = ref.shape[0]
    Pc = cameras[0] if rays else np.zeros((1, 3, 4))  # type: ignore[index]
    fc = cameras[1] if rays else np.ones((1, 2))      # type: ignore[index]
    m = np.require(cams if rays else np.zeros((K, 1), np.bool_), np.bool_, ("C", "W"))
    res = _rigid_k(np.require(ref, np.float64, ("C", "W")), np.require(obs, np.float64, ("C", "W")), m,
                   np.require(Pc, np.float64, ("C", "W")), np.require(fc, np.float64, ("C", "W")), bool(rays),
                   int(iterations), int(min_markers), R, t)
    return R, t, float(res), bool(np.isfinite(res))


def _build(numba: Any) -> None:
    """Compile the solver (or read numba's disk cache), run it once, install it."""
    global _solve, _batch, _nearest, _far, _mono, _mono_all_k, _rigid_k
    jit = numba.njit(cache=True, nogil=True)
    g = globals()
    # the callees first: a compiled function calls the compiled functions its globals name
    g["_forward"] = jit(g["_forward"])
    g["_forward_some"] = jit(g["_forward_some"])
    g["_markers_cost"] = jit(g["_markers_cost"])
    _solve = jit(_solve_frame)
    _batch = jit(_markers_batch)
    _nearest = jit(_nearest_cost)
    _far = jit(_far_blobs)
    g["_mono_camera"] = jit(g["_mono_camera"])
    _mono = g["_mono_camera"]
    _mono_all_k = jit(_mono_all)
    _rigid_k = jit(_rigid_pose)
    _warm_up()


# start(): in a background thread (the numpy solver serves until then); load(): in this thread,
# idempotent (waits for a load under way) -> whether the solver is ready; ready(): whether it can be
# called now, without compiling anything on that call.  A missing cache is compiled in a child process.
LOADER = KernelLoader("fit", DISABLE_ENV, _build, module=__name__, cached_sources=[Path(__file__).resolve()])
ready, start, load = LOADER.ready, LOADER.start, LOADER.load


def _warm_up() -> None:
    """One call (a two-joint chain) so that no frame pays for compiling."""
    from cagecap.track.skeleton import Joint, Skeleton

    sk = Skeleton([Joint("a", None, (0.0, 0.0, 0.0), ("tx", "ty", "tz", "rz")),
                   Joint("b", "a", (0.0, 0.0, 100.0), ("rx",))])
    kin = Kinematics(sk)
    solver = FrameSolver(kin, np.array([0, 1, 1]), np.array([[10.0, 0, 0], [0, 10.0, 0], [0, 0, 10.0]]), np.ones(3))
    # the compiled calls themselves (ready() is still False while loading: the public methods would
    # take the numpy path and the first frame would compile)
    solver._frames_compiled(sk.zero_params())
    solver._markers_compiled(sk.zero_params(2), np.array([True, False, True]))
    solver._nearest_compiled(sk.zero_params(2), np.array([True, False, True]), np.zeros((2, 3)), 60.0)
    keep = np.empty(1, np.bool_)
    _far(np.zeros((1, 2, 2)), np.ones((1, 2)), np.zeros((1, 2)), np.zeros(1, np.int64), 4.0, keep)
    _mono(np.zeros(3), np.array([[0.0, 0, 1]]), np.array([[0.0, 0, 100]]), np.array([10.0]), np.zeros((1, 3)), 20.0,
          np.zeros((1, 3)), np.zeros(1), np.zeros(1, np.bool_))
    _mono_all_k(np.zeros((1, 3)), np.eye(3)[None], np.zeros((1, 2)), np.array([0, 1], np.int64),
                np.ones((1, 1), np.bool_), np.array([[0.0, 0, 100]]), np.array([10.0]), np.zeros((1, 3)), 20.0,
                np.zeros((1, 3)), np.zeros(1), np.zeros(1, np.int64))
    ref = np.array([[0.0, 0, 0], [100.0, 0, 0], [0, 100.0, 0]])
    cam = np.array([[[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 3000.0]]])
    _rigid_k(ref, ref + 1.0, np.ones((3, 1), np.bool_), cam, np.ones((1, 2)), True, 2, 3, np.empty((3, 3)), np.empty(3))
    solver._solve_compiled(sk.zero_params(), np.array([[10.0, 0, 0], [0, 10.0, 100.0], [np.nan, np.nan, np.nan]]),
                           sk.zero_params(), SolveConfig(iterations=2))


class FrameSolver:
    """The single-frame fit for one kinematics and marker model: compiled once :func:`load` has run,
    else globalfit.solve_points (the same solver in numpy)."""

    def __init__(self, kin: Kinematics, marker_joint: np.ndarray, marker_offset: np.ndarray, weights: np.ndarray):
        sk = kin.skeleton
        self.kin = kin
        self.parents = np.require(kin.parents, np.int64, ("C", "W"))
        self.offsets = np.require(kin.offsets, np.float64, ("C", "W"))
        self.rest = np.require(kin.rest, np.float64, ("C", "W"))
        J, P = kin.n_joints, kin.n_params
        ptr = np.zeros(J + 1, np.int64)
        for j, joint in enumerate(sk.joints):
            sl = sk.param_slice(joint.name)
            if sl.start != ptr[j]:
                raise ValueError("the pose's parameters are not laid out joint by joint")
            ptr[j + 1] = sl.stop
        self.dof_ptr = ptr
        self.dof_rot = np.require(kin.dof_rot, np.bool_, ("C", "W"))
        self.dof_axis = np.require(kin.dof_axis, np.int64, ("C", "W"))
        chain = np.zeros((J, P), np.int64)
        chain_n = np.zeros(J, np.int64)
        for j in range(J):
            ds = np.flatnonzero(kin.frame_dofs[j])
            chain[j, :ds.size] = ds
            chain_n[j] = ds.size
        self.chain, self.chain_n = chain, chain_n
        self.mj = np.require(marker_joint, np.int64, ("C", "W"))
        self.off = np.require(marker_offset, np.float64, ("C", "W"))
        self.w = np.asarray(weights, dtype=np.float64)
        self.lo = np.require(sk.lower, np.float64, ("C", "W"))
        self.hi = np.require(sk.upper, np.float64, ("C", "W"))

    def frames(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(P,) pose -> joint frames R (J, 3, 3), t (J, 3) mm."""
        if not ready():
            R, t, _, _ = self.kin.forward(np.asarray(q)[None])
            return R[0], t[0]
        return self._frames_compiled(q)

    def _frames_compiled(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        J, P = self.parents.size, self.dof_rot.size
        R, t = np.empty((J, 3, 3)), np.empty((J, 3))
        _forward(np.require(q, np.float64, ("C", "W")), self.parents, self.offsets, self.rest, self.dof_ptr,
                 self.dof_rot, self.dof_axis, R, t, np.empty((P, 3)), np.empty((P, 3)))
        return R, t

    def markers(self, Q: np.ndarray, which: np.ndarray) -> np.ndarray:
        """(n, P) poses, (M,) bool markers -> (n, m, 3) mm those markers in every pose."""
        Q = np.require(Q, np.float64, ("C", "W"))
        if not ready():
            R, t, _, _ = self.kin.forward(Q)
            mj = self.mj[which]
            return (R[:, mj] @ self.off[which][:, :, None])[..., 0] + t[:, mj]
        return self._markers_compiled(Q, which)

    def _markers_compiled(self, Q: np.ndarray, which: np.ndarray) -> np.ndarray:
        out = np.empty((Q.shape[0], int(np.sum(which)), 3))
        off = np.require(self.off[which], np.float64, ("C", "W"))
        _batch(Q, self.mj[which], off, self.parents, self.offsets, self.rest, self.dof_ptr, self.dof_rot,
               self.dof_axis, out)
        return out

    def nearest_cost(self, Q: np.ndarray, which: np.ndarray, points: np.ndarray, cap_mm: float) -> np.ndarray:
        """(n, P) poses, (M,) bool markers, (K, 3) mm points -> (n,) the mean distance (capped at
        ``cap_mm``) of those markers to their nearest points in every pose (the grid searches' cost)."""
        if not ready():
            Xs = self.markers(Q, which)                                                    # (n, m, 3)
            D = np.minimum(np.linalg.norm(Xs[:, :, None] - points[None, None], axis=3), cap_mm)
            return D.min(axis=2).mean(axis=1) if points.shape[0] else np.full(Q.shape[0], cap_mm)
        return self._nearest_compiled(Q, which, points, cap_mm)

    def _nearest_compiled(self, Q: np.ndarray, which: np.ndarray, points: np.ndarray, cap_mm: float) -> np.ndarray:
        out = np.empty(Q.shape[0])
        off = np.require(self.off[which], np.float64, ("C", "W"))
        mj = self.mj[which]
        need = np.require(self.kin.ancestors[mj].any(axis=0), np.bool_, ("C", "W"))
        need[mj] = True
        _nearest(np.require(Q, np.float64, ("C", "W")), mj, off,
                 np.require(points, np.float64, ("C", "W")), float(cap_mm), self.parents, self.offsets, self.rest,
                 self.dof_ptr, self.dof_rot, self.dof_axis, need, out)
        return out

    def solve(self, q0: np.ndarray, targets: np.ndarray, q_ref: np.ndarray, config: SolveConfig
              ) -> tuple[np.ndarray, float]:
        """(P,) start, (M, 3) mm targets (NaN = missing), (P,) prior reference -> (pose (P,), RMS mm)."""
        if not ready():
            qq, e = solve_points(self.kin, np.asarray(q0)[None], np.asarray(targets)[None], self.mj, self.off, self.w,
                                 q_ref=np.asarray(q_ref)[None], config=config)
            return qq[0], float(e[0])
        return self._solve_compiled(q0, targets, q_ref, config)

    def _solve_compiled(self, q0: np.ndarray, targets: np.ndarray, q_ref: np.ndarray, config: SolveConfig
                        ) -> tuple[np.ndarray, float]:
        seen = np.all(np.isfinite(targets), axis=1)
        T = np.where(seen[:, None], targets, 0.0)
        W = np.where(seen, self.w, 0.0)
        lam = np.where(self.dof_rot, config.prior ** 2, 1e-6)
        q0, q_ref = np.require(q0, np.float64, ("C", "W")), np.require(q_ref, np.float64, ("C", "W"))
        q, rms = _solve(q0, T, W, q_ref, lam, self.lo, self.hi, self.mj, self.off, self.chain, self.chain_n,
                        self.parents, self.offsets, self.rest, self.dof_ptr, self.dof_rot, self.dof_axis,
                        int(config.iterations), float(config.tol_mm))
        return q, float(rms)
