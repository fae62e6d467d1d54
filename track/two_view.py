"""Two-view and ray triangulation: the midpoint of the common perpendicular (the thesis's
method, also averaged over camera pairs) and Hartley-Sturm's optimal correction.

Same conventions as track.triangulate: normalised projections ``P = [R | t]`` (C, 3, 4), mm.
Not here: the multi-view DLT and its refinement (track.triangulate).
"""

from __future__ import annotations

import numpy as np


def _clean(x: np.ndarray, mask: np.ndarray) -> np.ndarray:
    return np.where(mask[..., None], x, 0.0)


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
