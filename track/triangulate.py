"""Multi-view triangulation, vectorised over points: one linear DLT and its refinement.

All functions work on *normalised* (undistorted) image coordinates ``xn = (x/z, y/z)`` of the
camera frame and normalised projections ``P = [R | t]`` (C, 3, 4).  World coordinates are mm;
internally the DLT runs in metres for conditioning.  A mask ``(C, N)`` says which camera saw which
point; masked-out entries of ``x`` may hold anything (NaN included).  Pixel-scaled residuals use
the per-camera focal lengths ``f`` (C, 2) px.

- :func:`dlt_linear`: the linear (inhomogeneous) DLT of Hartley-Zisserman 12.2, all points'
  normal equations as one product with the per-camera :class:`ProjectionConstants`.
- :func:`refine_lm_errors` / :func:`refine_lm`: Levenberg-Marquardt on the px reprojection error,
  optionally with a prior position; :func:`dlt_gn_errors`: the DLT plus one Gauss-Newton step (the
  tracker's screening fit: one step from the linear start reaches the optimum to within 1e-3 mm
  at 0.3 px); :func:`prior_step` / :func:`prior_from_normal`: the same optimum with a prior.

Not here: correspondence (track.correspondence), the midpoint and Hartley-Sturm two-view methods
(track.two_view), the camera model (core.geometry, core.cameras).
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass
from typing import Any

import numpy as np
from cagecap.track import kernels

# The gufunc behind np.linalg.solve: for the tens of 3x3 systems of one frame, the public wrapper's
# argument checks cost more than the solve itself (40 vs 25 us for 40 points, measured); the
# wrapper is the fallback where numpy does not have it.  tests/track/test_triangulate.py checks both.
try:
    from numpy.linalg import _umath_linalg

    _solve1 = getattr(_umath_linalg, "solve1", None)
except ImportError:  # pragma: no cover
    _solve1 = None

_DLT_SCALE_MM = 1000.0  # DLT in metres: keeps A^T A well conditioned with t ~ 5000 mm
_LM_LAMBDA0 = 1e-3
_MIN_DEPTH_MM = 1e-9  # depths below this (a point on or behind a camera's plane) are clamped


@dataclass(frozen=True, eq=False)
class ProjectionConstants:
    """Per-camera constants of the normal equations of the DLT and of Gauss-Newton (computed once
    per camera group).

    Both normal matrices are sums over the observations of outer products of rows that are linear
    in the observation: ``(x_k P_3 - P_k)`` for the DLT (k = 0, 1: x, y), ``s (R_k - u_k R_2)`` for
    the Gauss-Newton Jacobian.  Expanding the products leaves per-camera constant outer products
    weighted by 1, -x_k, x_k^2 per observation, so each normal matrix of all points is one
    (N, 6C) x (6C, 16 or 9) product instead of (N, 2C, 4) row arrays and a batched product.
    """

    dlt: np.ndarray       # (6C, 16) DLT outer products (P in metres), weights 1, -x, x^2
    gn: np.ndarray        # (6C, 9) Gauss-Newton outer products, weights s^2, -s^2 u, s^2 u^2
    grad: np.ndarray      # (4C, 3) gradient rows of J^T r = sum s r (R_k - u_k R_2), weights s r, s r u
    rotations: np.ndarray  # (3, 3C) rotation rows: X @ rotations + translations -> all cameras' coordinates
    translations: np.ndarray  # (3C,) mm

    @classmethod
    def of(cls, P: np.ndarray) -> ProjectionConstants:
        """(C, 3, 4) normalised P -> the constants."""
        C = P.shape[0]
        Ps = P.copy()
        Ps[:, :, 3] /= _DLT_SCALE_MM
        Pk, P3 = Ps[:, :2, :], Ps[:, 2:3, :]  # (C, 2, 4), (C, 1, 4)
        # (x P3 - Pk)(x P3 - Pk)^T = x^2 P3 P3^T - x (P3 Pk^T + Pk P3^T) + Pk Pk^T
        dlt = _weighted_outer(Pk, P3, C, 16)
        R = P[:, :, :3]
        Rk, R2 = R[:, :2, :], R[:, 2:3, :]
        gn = _weighted_outer(Rk, R2, C, 9)
        grad = np.concatenate([Rk.reshape(2 * C, 3), -np.repeat(R2, 2, axis=1).reshape(2 * C, 3)])
        return cls(dlt, gn, grad, *projection_rows(P))

    def camera_coords(self, X: np.ndarray) -> np.ndarray:
        """(N, 3) mm -> (N, C, 3) mm in every camera's frame (:func:`camera_coords`)."""
        return camera_coords(X, self.rotations, self.translations)


def projection_rows(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(C, 3, 4) -> the (3, 3C) rotation rows and (3C,) translations of :func:`camera_coords`."""
    C = P.shape[0]
    return np.ascontiguousarray(P[:, :, :3].reshape(3 * C, 3).T), np.ascontiguousarray(P[:, :, 3].reshape(3 * C))


def camera_coords(X: np.ndarray, rotations: np.ndarray, translations: np.ndarray) -> np.ndarray:
    """(N, 3) mm, (3, 3C) rotation rows, (3C,) translations -> (N, C, 3) mm in every camera's frame:
    all cameras in one matrix product, point-major (the reshape is free)."""
    return (X @ rotations + translations).reshape(X.shape[0], -1, 3)


def _weighted_outer(Ak: np.ndarray, A3: np.ndarray, C: int, width: int) -> np.ndarray:
    """(C, 2, D) rows k, (C, 1, D) third row -> (6C, D^2): the outer products weighted 1, -x, x^2."""
    o33 = np.broadcast_to(A3[:, :, :, None] * A3[:, :, None, :], (C, 2) + (A3.shape[2],) * 2)
    ok3 = Ak[:, :, :, None] * A3[:, :, None, :]
    okk = Ak[:, :, :, None] * Ak[:, :, None, :]
    out = np.concatenate([okk.reshape(2 * C, width), (ok3 + ok3.transpose(0, 1, 3, 2)).reshape(2 * C, width),
                          o33.reshape(2 * C, width)])
    return np.ascontiguousarray(out)


_CONSTANTS: weakref.WeakKeyDictionary[Any, ProjectionConstants] = weakref.WeakKeyDictionary()


def constants_of(cams: Any) -> ProjectionConstants:
    """The :class:`ProjectionConstants` of a camera group (a core.cameras.CameraSet), computed on
    first use and kept as long as the group lives."""
    c = _CONSTANTS.get(cams)
    if c is None:
        c = _CONSTANTS[cams] = ProjectionConstants.of(cams.P)
    return c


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
    """(N, 3, 3) symmetric, (N, 3) -> (N, 3): x with A x = b by the adjugate (NaN/inf where singular)."""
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
    non-finite results anyway)."""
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


# ------------------------------------------------------------------------------ the linear DLT
def _dlt_normal(x: np.ndarray, mask: np.ndarray, dlt_c: np.ndarray) -> tuple[np.ndarray, ...]:
    """The DLT from the normal matrices as one product with the DLT constants -> (N, 3) mm (finite
    for points of fewer than two views: mask them), the (N, C) float mask, the (N, C, 2) observations
    (0 where none), the (N, 3, C, 2) weight buffer, (N,) few views."""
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
               consts: ProjectionConstants | None = None) -> np.ndarray:
    """(C, 3, 4) normalised P, (C, N, 2) normalised x, (C, N) bool -> (N, 3) mm, NaN below two views.

    The linear triangulation with the point's fourth coordinate fixed to 1 (the inhomogeneous form
    of Hartley-Zisserman 12.2): a 3x3 least-squares system per point.  ``consts``: the group's
    :class:`ProjectionConstants` when the caller keeps them."""
    if mask.shape[1] == 0:
        return np.zeros((0, 3))
    X, _, _, _, few = _dlt_normal(x, mask, (ProjectionConstants.of(P) if consts is None else consts).dlt)
    X[few] = np.nan
    return X


# ------------------------------------------------------------------------------ refinement
@dataclass(frozen=True)
class _Observations:
    """Point-major observations of N points in C cameras: (N, C, 2) normalised (0 where not
    observed) and (N, C, 2) px scale (the focal lengths, 0 where not observed)."""

    xc: np.ndarray
    fw: np.ndarray

    @classmethod
    def of(cls, f: np.ndarray, x: np.ndarray, mask: np.ndarray) -> _Observations:
        m = mask.T
        return cls(np.where(m[..., None], x.transpose(1, 0, 2), 0.0), f[None, :, :] * m[..., None])


def _projected(Xc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, C, 3) camera coordinates -> (N, C, 2) normalised projections, (N, C) depths (clamped
    away from 0: cameras that do not see a point have zero weight anyway)."""
    z = Xc[..., 2]
    z = np.where(np.abs(z) > _MIN_DEPTH_MM, z, _MIN_DEPTH_MM)
    return Xc[..., :2] / z[..., None], z


def _jacobian(R: np.ndarray, u: np.ndarray, z: np.ndarray, fw: np.ndarray) -> np.ndarray:
    """(C, 3, 3) rotations, (N, C, 2) projections, (N, C) depths, (N, C, 2) px scale -> (N, 2C, 3):
    d(f_k u_k)/dX = f_k (R_k - u_k R_2) / z, rows k = 0, 1 per camera."""
    N, C = z.shape
    J = (R[None, :, :2, :] - u[..., None] * R[None, :, 2:3, :]) * (fw / z[..., None])[..., None]
    return J.reshape(N, 2 * C, 3)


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
    rows = projection_rows(P)
    R = P[:, :, :3]
    obs = _Observations.of(f, x, mask)
    lam = np.full(N, _LM_LAMBDA0)
    use_prior = prior is not None
    pw = np.broadcast_to(np.asarray(prior_weight, dtype=np.float64), (N,)) if use_prior else np.zeros(N)

    def parts(Xq: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        u, zs = _projected(camera_coords(Xq, *rows))
        r = (u - obs.xc) * obs.fw  # (N, C, 2) px
        rr = r.reshape(N, 2 * C)
        c = (rr * rr).sum(axis=1)
        if use_prior:
            dp = Xq - prior
            c = c + pw * (dp * dp).sum(axis=1)
        return c, r, u, zs

    cost, r, u, z = parts(X)
    for _ in range(iterations):
        Jr = _jacobian(R, u, z, obs.fw)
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
    err[~mask | ~(z.T > _MIN_DEPTH_MM) | ~ok[None, :]] = np.nan
    return X, err


def dlt_gn_errors(P: np.ndarray, f: np.ndarray, x: np.ndarray, mask: np.ndarray, normal: bool = False,
                  consts: ProjectionConstants | None = None) -> tuple[np.ndarray, ...]:
    """(C, 3, 4), (C, 2) px, (C, N, 2), (C, N) bool -> (N, 3) mm and (C, N) px reprojection errors.

    :func:`dlt_linear` followed by one Gauss-Newton step on the px reprojection error: from the
    linear start one step reaches the optimum to within 1e-3 mm at 0.3 px noise (a thousandth of
    the noise's own effect), with a fraction of the array operations of :func:`refine_lm_errors`
    (no cost test: the linear start is never far; the normal matrices as products with the
    :class:`ProjectionConstants`).  Errors as :func:`reprojection_errors` (NaN where not observed or
    behind a camera); points seen by fewer than two cameras come back NaN.  With ``normal``, also
    the (N, 3, 3) Gauss-Newton normal matrix J^T J (px^2 / mm^2) of the step, e.g. to add a prior
    afterwards (:func:`prior_from_normal`).
    """
    C, N = mask.shape
    if N == 0:
        out: tuple[np.ndarray, ...] = (np.zeros((0, 3)), np.zeros((C, 0)))
        return out + (np.zeros((0, 3, 3)),) if normal else out
    k = ProjectionConstants.of(P) if consts is None else consts
    X, m, xc, W, few = _dlt_normal(x, mask, k.dlt)
    # one Gauss-Newton step: d(u_k)/dX = s_k (R_k - u_k R_2), s_k = f_k / z (rows k = 0, 1)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):  # degenerate (singular) points
        fw = f[None, :, :] * m[..., None]  # (N, C, 2): px scale, zero where not observed
        u, z = _projected(k.camera_coords(X))
        sc = fw / z[..., None]
        g = (u - xc) * fw * sc  # s_k r_k
        s2 = sc * sc
        W[:, 0] = s2
        W[:, 1] = s2 * u
        np.negative(W[:, 1], out=W[:, 1])
        W[:, 2] = -W[:, 1] * u
        JTJ = (W.reshape(N, 6 * C) @ k.gn).reshape(N, 3, 3)
        # J^T r = sum s r (R_k - u_k R_2)
        Gv = np.empty((N, 2, C, 2))
        Gv[:, 0] = g
        np.multiply(g, u, out=Gv[:, 1])
        JTr = Gv.reshape(N, 4 * C) @ k.grad
        X = X - solve3(JTJ, JTr, singular_nan=True)  # (a singular J^T J: a point no camera fixes)
        Xc = k.camera_coords(X)
        z2 = Xc[..., 2]
        d = (Xc[..., :2] / z2[..., None] - xc) * fw
        err = np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]).T  # (C, N)
        err[~mask | ~(z2.T > _MIN_DEPTH_MM)] = np.nan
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
    if kernels.ready():
        return kernels.prior_from_normal(JTJ, X0, prior, prior_weight)
    A = JTJ.copy()
    A.reshape(-1, 9)[:, ::4] += prior_weight
    return X0 - solve3(A, prior_weight * np.where(np.isfinite(prior), X0 - prior, 0.0))


def prior_step(P: np.ndarray, f: np.ndarray, x: np.ndarray, mask: np.ndarray, X0: np.ndarray,
               prior: np.ndarray, prior_weight: float) -> np.ndarray:
    """(C, 3, 4), (C, 2) px, (C, N, 2), (C, N) bool, (N, 3) mm, (N, 3) mm -> (N, 3) mm.

    One Gauss-Newton step on ``sum_i ||f_i (proj(P_i, X) - x_i)||^2 + w ||X - prior||^2`` from
    ``X0`` (the reprojection optimum of a two-view point): the added term is quadratic, so one
    step reaches its optimum; one iteration of :func:`refine_lm` without its cost test and its
    residuals (half the array operations)."""
    N, C = X0.shape[0], P.shape[0]
    if N == 0:
        return X0.copy()
    obs = _Observations.of(f, x, mask)
    u, z = _projected(camera_coords(X0, *projection_rows(P)))
    r = ((u - obs.xc) * obs.fw).reshape(N, 2 * C, 1)
    J = _jacobian(P[:, :, :3], u, z, obs.fw)
    JT = J.transpose(0, 2, 1)
    JTJ = JT @ J
    diag = JTJ.reshape(N, 9)[:, ::4]
    diag += prior_weight
    diag *= 1.0 + _LM_LAMBDA0
    diag += _LM_LAMBDA0 * 1e-12
    g = (JT @ r)[..., 0] + prior_weight * np.where(np.isfinite(prior), X0 - prior, 0.0)
    return X0 - solve3(JTJ, g)
