"""Triangulation, vectorised over points: DLT + Levenberg-Marquardt, midpoint, Hartley-Sturm.

All functions work on *normalised* (undistorted) image coordinates ``xn = (x/z, y/z)`` of the
camera frame and normalised projections ``P = [R | t]`` (C, 3, 4).  World coordinates are mm;
internally the DLT runs in metres for conditioning.  A mask ``(C, N)`` says which camera saw which
point; masked-out entries of ``x`` may hold anything (NaN included).  Pixel-scaled residuals use
the per-camera focal lengths ``f`` (C, 2) px.

Not here: correspondence (track.reconstruct), the camera model (core.geometry).
"""

from __future__ import annotations

import numpy as np

try:  # the gufunc behind np.linalg.solve (numpy 1.x and 2.x); the public wrapper is the fallback
    from numpy.linalg import _umath_linalg

    _solve1 = getattr(_umath_linalg, "solve1", None)
except ImportError:  # pragma: no cover
    _solve1 = None

_DLT_SCALE_MM = 1000.0  # DLT in metres: keeps A^T A well conditioned with t ~ 5000 mm
_LM_LAMBDA0 = 1e-3


def _clean(x: np.ndarray, mask: np.ndarray) -> np.ndarray:
    return np.where(mask[..., None], x, 0.0)


def dlt(P: np.ndarray, x: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(C, 3, 4) normalised P, (C, N, 2) normalised x, (C, N) bool -> (N, 3) mm.

    Linear homogeneous triangulation (Hartley-Zisserman 12.2) over all cameras that saw each
    point, solved as the smallest eigenvector of A^T A per point.  Points seen by fewer than two
    cameras come back NaN.
    """
    C, N = mask.shape
    if N == 0:
        return np.zeros((0, 3))
    Ps = P.copy()
    Ps[:, :, 3] /= _DLT_SCALE_MM
    xc = _clean(x, mask)
    w = mask.astype(np.float64)
    # rows: x * P3 - P1 and y * P3 - P2, weighted by the mask: (C, N, 2, 4)
    rows = xc[..., None] * Ps[:, None, 2:3, :] - Ps[:, None, 0:2, :]
    rows *= w[..., None, None]
    A = rows.transpose(1, 0, 2, 3).reshape(N, 2 * C, 4)
    M = np.matmul(A.transpose(0, 2, 1), A)
    _, vecs = np.linalg.eigh(M)
    Xh = vecs[:, :, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        X = Xh[:, :3] / Xh[:, 3:4] * _DLT_SCALE_MM
    X[mask.sum(axis=0) < 2] = np.nan
    return X


def project_normalised(P: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(C, 3, 4), (N, 3) mm -> (C, N, 2) normalised coordinates and (C, N) depth mm."""
    Xc = np.matmul(X[None], P[:, :, :3].transpose(0, 2, 1)) + P[:, None, :, 3]
    z = Xc[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        return Xc[..., :2] / z[..., None], z


def reprojection_errors(P: np.ndarray, f: np.ndarray, x: np.ndarray, mask: np.ndarray,
                        X: np.ndarray) -> np.ndarray:
    """(C, 3, 4), (C, 2) px, (C, N, 2), (C, N) bool, (N, 3) mm -> (C, N) px (NaN where not observed)."""
    proj, z = project_normalised(P, X)
    d = (proj - x) * f[:, None, :]
    err = np.sqrt((d * d).sum(axis=-1))
    err[~mask | ~(z > 0)] = np.nan
    return err


def solve_sym3(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 3, 3) symmetric, (N, 3) -> (N, 3): x with A x = b by the adjugate (NaN/inf where singular).

    Closed form on (N,) columns: for the tiny systems of triangulation this is several times
    cheaper than a batched LAPACK call, whose fixed cost per matrix dominates."""
    a, bb, c = A[:, 0, 0], A[:, 0, 1], A[:, 0, 2]
    d, e, f = A[:, 1, 1], A[:, 1, 2], A[:, 2, 2]
    c00 = d * f - e * e
    c01 = c * e - bb * f
    c02 = bb * e - c * d
    c11 = a * f - c * c
    c12 = bb * c - a * e
    c22 = a * d - bb * bb
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / (a * c00 + bb * c01 + c * c02)
        g0, g1, g2 = b[:, 0], b[:, 1], b[:, 2]
        out = np.empty_like(b)
        out[:, 0] = (c00 * g0 + c01 * g1 + c02 * g2) * inv
        out[:, 1] = (c01 * g0 + c11 * g1 + c12 * g2) * inv
        out[:, 2] = (c02 * g0 + c12 * g1 + c22 * g2) * inv
    return out


def solve3(A: np.ndarray, b: np.ndarray, singular_nan: bool = False) -> np.ndarray:
    """(N, 3, 3) symmetric, (N, 3) -> (N, 3): one batched LAPACK solve, :func:`solve_sym3` where a
    matrix is singular or not finite (``singular_nan``: leave those rows NaN, for callers that reject
    non-finite results anyway).

    Calls the solve gufunc behind ``np.linalg.solve`` directly where numpy has it: the wrapper's
    checks cost more than the solve for tens of points."""
    if _solve1 is None:
        try:
            return np.linalg.solve(A, b[..., None])[..., 0]
        except np.linalg.LinAlgError:
            return solve_sym3(A, b)
    with np.errstate(all="ignore"):  # singular matrices give NaN rows, handled below
        x = _solve1(A, b, signature="dd->d")
    if singular_nan:
        return x
    bad = ~np.isfinite(x[:, 0] + x[:, 1] + x[:, 2])
    if np.count_nonzero(bad):
        x[bad] = solve_sym3(A[bad], b[bad])
    return x


def dlt_inhomogeneous(P: np.ndarray, x: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(C, 3, 4) normalised P, (C, N, 2) normalised x, (C, N) bool -> (N, 3) mm.

    The linear triangulation with the point's fourth coordinate fixed to 1 (the inhomogeneous
    form of Hartley-Zisserman 12.2): a 3x3 least-squares system per point instead of an
    eigen-decomposition.  A start for :func:`refine_lm` (which reaches the same optimum from
    either form); points seen by fewer than two cameras come back NaN.
    """
    C, N = mask.shape
    if N == 0:
        return np.zeros((0, 3))
    Ps = P.copy()
    Ps[:, :, 3] /= _DLT_SCALE_MM
    xw = np.where(mask[..., None], x, 0.0)
    rows = xw[..., None] * Ps[:, None, 2:3, :] - Ps[:, None, 0:2, :]  # (C, N, 2, 4)
    rows *= mask[..., None, None]
    A = rows.transpose(1, 0, 2, 3).reshape(N, 2 * C, 4)
    M = np.matmul(A.transpose(0, 2, 1), A)
    few = mask.sum(axis=0) < 2
    if few.any():  # no solution wanted there: keep their systems regular
        M[few, :3, :3] += np.eye(3)
    X = solve3(M[:, :3, :3], -M[:, :3, 3]) * _DLT_SCALE_MM
    X[few] = np.nan
    return X


def refine_lm(P: np.ndarray, f: np.ndarray, x: np.ndarray, mask: np.ndarray, X0: np.ndarray,
              iterations: int = 5, prior: np.ndarray | None = None,
              prior_weight: np.ndarray | float = 0.0) -> np.ndarray:
    """(C, 3, 4), (C, 2) px, (C, N, 2), (C, N) bool, (N, 3) mm -> (N, 3) mm.

    Levenberg-Marquardt on ``sum_i ||f_i (proj(P_i, X) - x_i)||^2`` per point, batched: each
    iteration builds the (N, 3, 3) normal equations with the analytic Jacobian and accepts a
    step only where it lowers that point's cost (else raises its damping).  With ``prior``
    (N, 3) mm the cost gains ``prior_weight * ||X - prior||^2`` (weight in px^2 / mm^2, per point
    or scalar; 0 = none): a position expected from the motion, which fixes the poorly determined
    depth of two-view points.
    """
    return refine_lm_errors(P, f, x, mask, X0, iterations, prior, prior_weight)[0]


def refine_lm_errors(P: np.ndarray, f: np.ndarray, x: np.ndarray, mask: np.ndarray, X0: np.ndarray,
                     iterations: int = 5, prior: np.ndarray | None = None,
                     prior_weight: np.ndarray | float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """:func:`refine_lm` -> (N, 3) mm and the (C, N) px reprojection errors at the result
    (as :func:`reprojection_errors`: NaN where not observed or behind the camera), which the
    last iteration has computed anyway."""
    X = np.array(X0, dtype=np.float64, copy=True)
    N = X.shape[0]
    C = P.shape[0]
    if N == 0:
        return X, np.zeros((C, 0))
    ok = np.isfinite(X[:, 0] + X[:, 1] + X[:, 2])
    X[~ok] = 0.0
    # point-major layout (N, C, ...) throughout: reshapes are free, no transposes per iteration
    R = P[:, :, :3]
    R2 = np.ascontiguousarray(R.reshape(3 * C, 3).T)  # X @ R2 -> (N, 3C) camera coordinates
    t = P[:, :, 3].reshape(3 * C)
    Rxy, Rz = R[None, :, :2, :], R[None, :, 2:3, :]
    m = mask.T
    xc = np.where(m[..., None], x.transpose(1, 0, 2), 0.0)  # (N, C, 2)
    fw = f[None, :, :] * m[..., None]  # (N, C, 2): px scale, zero where not observed
    lam = np.full(N, _LM_LAMBDA0)
    use_prior = prior is not None
    pw = np.broadcast_to(np.asarray(prior_weight, dtype=np.float64), (N,)) if use_prior else np.zeros(N)

    def parts(Xq: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        Xc = (Xq @ R2 + t).reshape(N, C, 3)
        z = Xc[..., 2]
        zs = np.where(np.abs(z) > 1e-9, z, 1e-9)
        u = Xc[..., :2] / zs[..., None]
        r = (u - xc) * fw  # (N, C, 2) px
        rr = r.reshape(N, 2 * C)
        c = (rr * rr).sum(axis=1)
        if use_prior:
            dp = Xq - prior
            c = c + pw * (dp * dp).sum(axis=1)
        return c, r, u, zs

    cost, r, u, z = parts(X)
    for _ in range(iterations):
        # d(u_k)/dX = f_k (R_k - u_k R_2) / z, rows k = 0, 1: (N, C, 2, 3)
        J = (Rxy - u[..., None] * Rz) * (fw / z[..., None])[..., None]
        Jr = J.reshape(N, 2 * C, 3)
        JrT = Jr.transpose(0, 2, 1)
        JTJ = np.matmul(JrT, Jr)
        JTr = np.matmul(JrT, r.reshape(N, 2 * C, 1))[..., 0]
        diag = JTJ.reshape(N, 9)[:, ::4]  # a view of the diagonals
        if prior is not None:
            diag += pw[:, None]
            JTr = JTr + pw[:, None] * np.where(np.isfinite(prior), X - prior, 0.0)
        diag *= 1.0 + lam[:, None]
        diag += lam[:, None] * 1e-12
        Xn = X - solve3(JTJ, JTr)
        cost_n, r_n, u_n, z_n = parts(Xn)
        better = cost_n < cost
        if better.all():
            X, cost, r, u, z = Xn, cost_n, r_n, u_n, z_n
        else:
            X[better] = Xn[better]
            cost = np.where(better, cost_n, cost)
            r[better], u[better], z[better] = r_n[better], u_n[better], z_n[better]
        lam = np.where(better, lam * 0.1, lam * 10.0)
    X[~ok] = np.nan
    err = np.sqrt((r * r).sum(axis=2)).T  # (C, N); r is zero where not observed
    err[~mask | ~(z.T > 1e-9) | ~ok[None, :]] = np.nan
    return X, err


def gn_constants(P: np.ndarray) -> tuple[np.ndarray, ...]:
    """(C, 3, 4) normalised P -> the per-camera constants of :func:`dlt_gn_errors`' normal equations.

    Both normal matrices are sums over the observations of outer products of rows that are
    linear in the observation: ``(x_k P_3 - P_k)`` for the DLT (k = 0, 1: x, y), ``s (R_k - u_k
    R_2)`` for the Gauss-Newton Jacobian.  Expanding the products leaves per-camera constant
    outer products weighted by 1, -x_k, x_k^2 per observation, so each normal matrix of all
    points is one (N, 6C) x (6C, 16 or 9) matrix product instead of building the (N, 2C, 4) or
    (N, 2C, 3) row arrays and a batched product.  Returns (6C, 16) for the DLT (in metres),
    (6C, 9) for Gauss-Newton, (4C, 3) for its gradient J^T r = sum s r (R_k - u_k R_2), and the
    (3, 3C) rotation rows and (3C,) translations that map X to all cameras in one product.
    """
    C = P.shape[0]
    Ps = P.copy()
    Ps[:, :, 3] /= _DLT_SCALE_MM
    Pk, P3 = Ps[:, :2, :], Ps[:, 2:3, :]  # (C, 2, 4), (C, 1, 4)
    # (x P3 - Pk)(x P3 - Pk)^T = x^2 P3 P3^T - x (P3 Pk^T + Pk P3^T) + Pk Pk^T
    o33 = np.broadcast_to(P3[:, :, :, None] * P3[:, :, None, :], (C, 2, 4, 4))
    ok3 = Pk[:, :, :, None] * P3[:, :, None, :]
    okk = Pk[:, :, :, None] * Pk[:, :, None, :]
    dlt_c = np.concatenate([okk.reshape(2 * C, 16), (ok3 + ok3.transpose(0, 1, 3, 2)).reshape(2 * C, 16),
                            o33.reshape(2 * C, 16)])  # weights 1, -x, x^2
    R = P[:, :, :3]
    Rk, R2 = R[:, :2, :], R[:, 2:3, :]
    g33 = np.broadcast_to(R2[:, :, :, None] * R2[:, :, None, :], (C, 2, 3, 3))
    gk3 = Rk[:, :, :, None] * R2[:, :, None, :]
    gkk = Rk[:, :, :, None] * Rk[:, :, None, :]
    gn_c = np.concatenate([gkk.reshape(2 * C, 9), (gk3 + gk3.transpose(0, 1, 3, 2)).reshape(2 * C, 9),
                           g33.reshape(2 * C, 9)])  # weights s^2, -s^2 u, s^2 u^2
    grad_c = np.concatenate([Rk.reshape(2 * C, 3), -np.repeat(R2, 2, axis=1).reshape(2 * C, 3)])  # weights s r, s r u
    R2rows = np.ascontiguousarray(R.reshape(3 * C, 3).T)
    return (np.ascontiguousarray(dlt_c), np.ascontiguousarray(gn_c), grad_c, R2rows,
            np.ascontiguousarray(P[:, :, 3].reshape(3 * C)))


def _dlt_normal(x: np.ndarray, mask: np.ndarray, dlt_c: np.ndarray) -> tuple[np.ndarray, ...]:
    """The inhomogeneous DLT from the normal matrices as one product with :func:`gn_constants`' DLT
    constants -> (N, 3) mm (finite for points of fewer than two views: mask them), the (N, C) float
    mask, the (N, C, 2) observations (0 where none), the (N, 3, C, 2) weight buffer, (N,) few views."""
    C, N = mask.shape
    m = mask.T.astype(np.float64)
    xc = x.transpose(1, 0, 2) * m[..., None]
    xc[np.isnan(xc)] = 0.0  # (0 * NaN where not observed)
    W = np.empty((N, 3, C, 2))
    W[:, 0] = m[..., None]
    np.negative(xc, out=W[:, 1])
    np.multiply(xc, xc, out=W[:, 2])
    M = (W.reshape(N, 6 * C) @ dlt_c).reshape(N, 4, 4)
    few = np.add.reduce(mask.view(np.uint8), axis=0) < 2
    if np.count_nonzero(few):  # no solution wanted there: keep their systems regular
        M[few, :3, :3] += np.eye(3)
    X = solve3(M[:, :3, :3], -M[:, :3, 3], singular_nan=True) * _DLT_SCALE_MM  # (no point: NaN)
    return X, m, xc, W, few


def dlt_linear(P: np.ndarray, x: np.ndarray, mask: np.ndarray,
               consts: tuple[np.ndarray, ...] | None = None) -> np.ndarray:
    """:func:`dlt_inhomogeneous` through :func:`gn_constants` (one matrix product for all points'
    normal equations; ``consts`` when the caller keeps them): (N, 3) mm, NaN below two views."""
    if mask.shape[1] == 0:
        return np.zeros((0, 3))
    X, _, _, _, few = _dlt_normal(x, mask, (gn_constants(P) if consts is None else consts)[0])
    X[few] = np.nan
    return X


def dlt_gn_errors(P: np.ndarray, f: np.ndarray, x: np.ndarray, mask: np.ndarray, normal: bool = False,
                  consts: tuple[np.ndarray, ...] | None = None) -> tuple[np.ndarray, ...]:
    """(C, 3, 4), (C, 2) px, (C, N, 2), (C, N) bool -> (N, 3) mm and (C, N) px reprojection errors.

    The inhomogeneous DLT (:func:`dlt_inhomogeneous`) followed by one Gauss-Newton step on the
    px reprojection error: from the linear start one step reaches the optimum to within 1e-3 mm
    at 0.3 px noise (a thousandth of the noise's own effect), with a fraction of the array
    operations of :func:`refine_lm_errors` (no cost test: the linear start is never far; the
    normal matrices as products with :func:`gn_constants`, ``consts`` when the caller keeps
    them).  Errors as :func:`reprojection_errors` (NaN where not observed or behind a camera);
    points seen by fewer than two cameras come back NaN.  With ``normal``, also the (N, 3, 3)
    Gauss-Newton normal matrix J^T J (px^2 / mm^2) of the step, e.g. to add a prior afterwards.
    """
    C, N = mask.shape
    if N == 0:
        out: tuple[np.ndarray, ...] = (np.zeros((0, 3)), np.zeros((C, 0)))
        return out + (np.zeros((0, 3, 3)),) if normal else out
    dlt_c, gn_c, grad_c = (gn_constants(P) if consts is None else consts)[:3]
    X, m, xc, W, few = _dlt_normal(x, mask, dlt_c)
    # one Gauss-Newton step: d(u_k)/dX = s_k (R_k - u_k R_2), s_k = f_k / z (rows k = 0, 1)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):  # degenerate (singular) points
        R2, t = (P[:, :, :3].reshape(3 * C, 3).T, P[:, :, 3].reshape(3 * C)) if consts is None else consts[3:5]
        fw = f[None, :, :] * m[..., None]  # (N, C, 2): px scale, zero where not observed
        Xc = (X @ R2 + t).reshape(N, C, 3)
        z = Xc[..., 2:3]
        z = np.where(np.abs(z) > 1e-9, z, 1e-9)  # (cameras that do not see the point have fw = 0)
        u = Xc[..., :2] / z
        sc = fw / z
        g = (u - xc) * fw * sc  # s_k r_k
        s2 = sc * sc
        W[:, 0] = s2
        W[:, 1] = s2 * u
        np.negative(W[:, 1], out=W[:, 1])
        W[:, 2] = -W[:, 1] * u
        JTJ = (W.reshape(N, 6 * C) @ gn_c).reshape(N, 3, 3)
        # J^T r = sum s r (R_k - u_k R_2)
        Gv = np.empty((N, 2, C, 2))
        Gv[:, 0] = g
        np.multiply(g, u, out=Gv[:, 1])
        JTr = Gv.reshape(N, 4 * C) @ grad_c
        X = X - solve3(JTJ, JTr, singular_nan=True)  # (a singular J^T J: a point no camera fixes)
        Xc = (X @ R2 + t).reshape(N, C, 3)
        z2 = Xc[..., 2]
        d = (Xc[..., :2] / z2[..., None] - xc) * fw
        err = np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]).T  # (C, N)
        err[~mask | ~(z2.T > 1e-9)] = np.nan
        X[few] = np.nan
        err[:, few] = np.nan
    return (X, err, JTJ) if normal else (X, err)


def prior_from_normal(JTJ: np.ndarray, X0: np.ndarray, prior: np.ndarray, prior_weight: float) -> np.ndarray:
    """(N, 3, 3) Gauss-Newton normal matrices at the reprojection optimum ``X0`` (N, 3) mm, (N, 3)
    prior mm -> (N, 3) mm: the optimum of ``sum ||f (proj - x)||^2 + w ||X - prior||^2``.

    At the optimum the reprojection gradient is zero, so the step is ``(J^T J + w I)^-1 w (prior -
    X0)``: :func:`prior_step` without building the Jacobian again (the fit has it)."""
    if X0.shape[0] == 0:
        return X0.copy()
    A = JTJ.copy()
    A.reshape(-1, 9)[:, ::4] += prior_weight
    return X0 - solve3(A, prior_weight * np.where(np.isfinite(prior), X0 - prior, 0.0))


def prior_step(P: np.ndarray, f: np.ndarray, x: np.ndarray, mask: np.ndarray, X0: np.ndarray,
               prior: np.ndarray, prior_weight: float) -> np.ndarray:
    """(C, 3, 4), (C, 2) px, (C, N, 2), (C, N) bool, (N, 3) mm, (N, 3) mm -> (N, 3) mm.

    One Gauss-Newton step on ``sum_i ||f_i (proj(P_i, X) - x_i)||^2 + w ||X - prior||^2`` from
    ``X0`` (the reprojection optimum of a two-view point): the added term is quadratic, so one
    step reaches its optimum; :func:`refine_lm` with one iteration without its cost test and its
    residuals (half the array operations)."""
    N, C = X0.shape[0], P.shape[0]
    if N == 0:
        return X0.copy()
    m = mask.T
    xc = np.where(m[..., None], x.transpose(1, 0, 2), 0.0)  # (N, C, 2)
    fw = f[None, :, :] * m[..., None]
    R = P[:, :, :3]
    Xc = (X0 @ R.reshape(3 * C, 3).T + P[:, :, 3].reshape(3 * C)).reshape(N, C, 3)
    z = Xc[..., 2]
    z = np.where(np.abs(z) > 1e-9, z, 1e-9)
    u = Xc[..., :2] / z[..., None]
    r = ((u - xc) * fw).reshape(N, 2 * C, 1)
    J = ((R[None, :, :2, :] - u[..., None] * R[None, :, 2:3, :]) * (fw / z[..., None])[..., None]).reshape(N, 2 * C, 3)
    JT = J.transpose(0, 2, 1)
    JTJ = JT @ J
    diag = JTJ.reshape(N, 9)[:, ::4]
    diag += prior_weight
    diag *= 1.0 + _LM_LAMBDA0
    diag += _LM_LAMBDA0 * 1e-12
    g = (JT @ r)[..., 0] + prior_weight * np.where(np.isfinite(prior), X0 - prior, 0.0)
    return X0 - solve3(JTJ, g)


def triangulate(P: np.ndarray, f: np.ndarray, x: np.ndarray, mask: np.ndarray,
                iterations: int = 3) -> np.ndarray:
    """(C, 3, 4), (C, 2), (C, N, 2), (C, N) bool -> (N, 3) mm: multi-view DLT then LM."""
    X0 = dlt(P, x, mask)
    if iterations <= 0:
        return X0
    return refine_lm(P, f, x, mask, X0, iterations)


# ---------------------------------------------------------------------------------- two views
def midpoint(c1: np.ndarray, d1: np.ndarray, c2: np.ndarray, d2: np.ndarray,
             weight: float = 0.5) -> np.ndarray:
    """Rays (N, 3) origins mm and (N, 3) directions -> (N, 3) mm: point on the common perpendicular.

    Solves ``a d1 - b d2 + c (d1 x d2) = c2 - c1`` for every ray pair; ``weight`` = 0.5 is the
    midpoint, other values move it toward ray 1 (0) or ray 2 (1), e.g. the nearer camera.
    Parallel rays give NaN.
    """
    c1 = np.broadcast_to(np.asarray(c1, dtype=np.float64), d1.shape)
    c2 = np.broadcast_to(np.asarray(c2, dtype=np.float64), d2.shape)
    n = np.cross(d1, d2)
    A = np.stack([d1, -d2, n], axis=-1)  # (N, 3, 3), columns a, b, c
    T = c2 - c1
    det = np.linalg.det(A)
    good = np.abs(det) > 1e-12 * np.linalg.norm(d1, axis=1) * np.linalg.norm(d2, axis=1)
    abc = np.full((d1.shape[0], 3), np.nan)
    if good.any():
        abc[good] = np.linalg.solve(A[good], T[good][..., None])[..., 0]
    p1 = c1 + abc[:, :1] * d1
    p2 = c2 + abc[:, 1:2] * d2
    return p1 + weight * (p2 - p1)


def rays_from_normalised(P: np.ndarray, xn: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(3, 4) normalised P, (N, 2) -> origin (3,) mm and (N, 3) world directions (not unit)."""
    R, t = P[:, :3], P[:, 3]
    d = np.hstack([xn, np.ones((xn.shape[0], 1))]) @ R  # R^T row-wise
    return -R.T @ t, d


def midpoint_multi(P: np.ndarray, x: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(C, 3, 4), (C, N, 2), (C, N) -> (N, 3) mm: mean of the pairwise midpoints (the thesis's method)."""
    C, N = mask.shape
    acc = np.zeros((N, 3))
    cnt = np.zeros(N)
    for i in range(C):
        ci, di = rays_from_normalised(P[i], _clean(x[i], mask[i]))
        for j in range(i + 1, C):
            both = mask[i] & mask[j]
            if not both.any():
                continue
            cj, dj = rays_from_normalised(P[j], _clean(x[j][both], mask[j][both]))
            m = midpoint(np.broadcast_to(ci, dj.shape), di[both], np.broadcast_to(cj, dj.shape), dj)
            fin = np.isfinite(m).all(axis=1)
            idx = np.flatnonzero(both)[fin]
            acc[idx] += m[fin]
            cnt[idx] += 1
    with np.errstate(invalid="ignore", divide="ignore"):
        return acc / cnt[:, None]


def _hs_frame(x: np.ndarray, e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per point: translation to the origin then rotation taking the epipole (N, 3) to (s, 0, e3).

    Returns T (N, 3, 3) = R_e @ T_x and the transformed epipole (N, 3)."""
    N = x.shape[0]
    T = np.tile(np.eye(3), (N, 1, 1))
    T[:, 0, 2], T[:, 1, 2] = -x[:, 0], -x[:, 1]
    et = np.einsum("nij,nj->ni", T, e)
    s = np.hypot(et[:, 0], et[:, 1])
    s = np.where(s > 0, s, 1.0)
    c, sn = et[:, 0] / s, et[:, 1] / s
    Rm = np.zeros((N, 3, 3))
    Rm[:, 0, 0], Rm[:, 0, 1], Rm[:, 1, 0], Rm[:, 1, 1], Rm[:, 2, 2] = c, sn, -sn, c, 1.0
    return Rm @ T, np.einsum("nij,nj->ni", Rm, et)


def hartley_sturm(F: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(3, 3) or (N, 3, 3) F with ``x2^T F x1 = 0``, (N, 2), (N, 2) -> corrected (N, 2), (N, 2).

    Optimal two-view correction (Hartley-Zisserman algorithm 12.1): moves both points onto a
    pair of corresponding epipolar lines ``l(t)`` minimising ``d(x1, l1(t))^2 + d(x2, l2(t))^2``;
    t is the best real root of a degree-6 polynomial (companion-matrix eigenvalues, batched)
    or t = infinity.  Triangulating the corrected pair with :func:`dlt` is then exact.
    Coordinates are in the units F was made for (undistorted px, or normalised with F = E).
    """
    N = x1.shape[0]
    if N == 0:
        return x1.copy(), x2.copy()
    F = np.broadcast_to(np.asarray(F, dtype=np.float64), (N, 3, 3))
    _, _, Vt = np.linalg.svd(F)
    e1 = Vt[:, -1]  # F e1 = 0
    _, _, Vt2 = np.linalg.svd(F.transpose(0, 2, 1))
    e2 = Vt2[:, -1]  # F^T e2 = 0
    # per point: move x to the origin and rotate its epipole onto the x axis (HZ steps i-v)
    T1, et1 = _hs_frame(x1, e1)
    T2, et2 = _hs_frame(x2, e2)
    n1 = np.hypot(et1[:, 0], et1[:, 1])
    n2 = np.hypot(et2[:, 0], et2[:, 1])
    f1 = et1[:, 2] / np.where(n1 > 0, n1, 1.0)
    f2 = et2[:, 2] / np.where(n2 > 0, n2, 1.0)
    # F' = T2^-T F T1^-1
    Fp = np.einsum("nji,njk,nkl->nil", np.linalg.inv(T2), F, np.linalg.inv(T1))
    a, b, c, d = Fp[:, 1, 1], Fp[:, 1, 2], Fp[:, 2, 1], Fp[:, 2, 2]
    ff1, ff2 = f1 * f1, f2 * f2
    poly = np.zeros((N, 7))
    # g(t) = t ((a t + b)^2 + f2^2 (c t + d)^2)^2 - (a d - b c) (1 + f1^2 t^2)^2 (a t + b)(c t + d)
    q = _pmul(np.stack([a, b], 1), np.stack([a, b], 1)) + ff2[:, None] * _pmul(np.stack([c, d], 1),
                                                                            np.stack([c, d], 1))
    term1 = _pmul(np.stack([np.ones(N), np.zeros(N)], 1), _pmul(q, q))  # degree 5 -> 6 coefficients
    s = np.stack([ff1, np.zeros(N), np.ones(N)], 1)  # 1 + f1^2 t^2, highest first
    term2 = ((a * d - b * c)[:, None]) * _pmul(_pmul(s, s), _pmul(np.stack([a, b], 1), np.stack([c, d], 1)))
    poly[:, 1:] = term1
    poly -= term2
    roots = _real_roots(poly)  # (N, 6), NaN where complex
    # cost at each root and at infinity
    def cost(tv: np.ndarray) -> np.ndarray:
        return (tv * tv / (1 + ff1[:, None] * tv * tv)
                + (c[:, None] * tv + d[:, None]) ** 2
                / ((a[:, None] * tv + b[:, None]) ** 2 + ff2[:, None] * (c[:, None] * tv + d[:, None]) ** 2))
    with np.errstate(invalid="ignore", divide="ignore"):
        costs = cost(roots)
    costs = np.where(np.isfinite(costs), costs, np.inf)
    inf_cost = 1 / np.where(ff1 > 0, ff1, 1e-300) + c * c / (a * a + ff2 * c * c)
    best = np.argmin(costs, axis=1)
    tmin = roots[np.arange(N), best]
    use_inf = ~(costs[np.arange(N), best] <= inf_cost)
    # lines l1 = (t f1, 1, -t), l2 = (-f2 (c t + d), a t + b, c t + d); at t = inf: (f1, 0, -1), (-f2 c, a, c)
    t_ = np.where(use_inf, 0.0, tmin)
    l1 = np.stack([t_ * f1, np.ones(N), -t_], 1)
    l2 = np.stack([-f2 * (c * t_ + d), a * t_ + b, c * t_ + d], 1)
    l1[use_inf] = np.stack([f1, np.zeros(N), -np.ones(N)], 1)[use_inf]
    l2[use_inf] = np.stack([-f2 * c, a, c], 1)[use_inf]
    # closest point to the origin on each line, then back to the original frames
    y1 = np.stack([-l1[:, 0] * l1[:, 2], -l1[:, 1] * l1[:, 2], l1[:, 0] ** 2 + l1[:, 1] ** 2], 1)
    y2 = np.stack([-l2[:, 0] * l2[:, 2], -l2[:, 1] * l2[:, 2], l2[:, 0] ** 2 + l2[:, 1] ** 2], 1)
    X1 = np.einsum("nij,nj->ni", np.linalg.inv(T1), y1)
    X2 = np.einsum("nij,nj->ni", np.linalg.inv(T2), y2)
    return X1[:, :2] / X1[:, 2:3], X2[:, :2] / X2[:, 2:3]


def _pmul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Batched polynomial product, coefficients highest first: (N, a), (N, b) -> (N, a + b - 1)."""
    out = np.zeros((p.shape[0], p.shape[1] + q.shape[1] - 1))
    for i in range(p.shape[1]):
        out[:, i:i + q.shape[1]] += p[:, i:i + 1] * q
    return out


def _real_roots(poly: np.ndarray) -> np.ndarray:
    """(N, 7) coefficients highest first -> (N, 6) real roots (NaN where complex), batched."""
    N, k = poly.shape
    deg = k - 1
    lead = poly[:, 0]
    small = np.abs(lead) < 1e-14 * np.max(np.abs(poly), axis=1)
    # a vanishing leading coefficient drops a degree: nudge it so the companion matrix exists;
    # the spurious root goes to |t| ~ 1e14 whose cost equals the t = inf case anyway.
    lead = np.where(small, 1e-14 * np.max(np.abs(poly), axis=1) + 1e-300, lead)
    comp = np.zeros((N, deg, deg))
    comp[:, 0, :] = -poly[:, 1:] / lead[:, None]
    comp[:, np.arange(1, deg), np.arange(deg - 1)] = 1.0
    r = np.linalg.eigvals(comp)
    real = np.abs(r.imag) <= 1e-7 * np.maximum(1.0, np.abs(r.real))
    return np.where(real, r.real, np.nan)
