"""Rotation centres from rigid marker groups: the sphere and circle fits, and group frames.

A marker of one segment, expressed in the moving frame of the adjacent segment, stays on a sphere
around the joint (a circle for a hinge).  :func:`fit_sphere` fits the centre minimising
``sum_k w_k (||p_k - c|| - r)^2`` with ``w_k = 1 / n_cell`` (:func:`grid_weights`: n_cell = samples
in the sample's cell of a regular grid over the trajectory's bounding box, so dwelling does not
dominate); a near-planar trajectory is fitted as a circle, its normal is the hinge axis.  The
fit's standard error tells how much of the sphere the trajectory covers (topology.py weighs the
markers' centres by it).

Segment frames are tracked with a weighted Kabsch fit of the group's reference shape to the visible
markers (any three), rather than from three fixed axis markers, so a frame survives the loss of
one marker; the reference frame itself is built the classical way (origin = weighted mean,
X toward the farthest marker, Y toward the marker farthest from X, Z = X x Y).

Not here: which groups are joined (topology.py), the kinematic fit (globalfit.py).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

_GRID_CELLS = 8          # cells along the longest side of a trajectory's bounding box
_PLANAR_RATIO = 0.06     # smallest / largest principal spread below which a trajectory is a circle
_MIN_SAMPLES = 20
_MIN_TRAVEL_MM = 25.0  # smallest trajectory extent (1-99 percentile range) that defines a centre
_HINGE_RATIO = 4.0     # a common centre this much less certain along one direction than across ...
_HINGE_MIN_SD_MM = 2.0  # ... and by more than this (standard error): a hinge


@dataclass(frozen=True)
class SphereFit:
    """A rotation centre: ``centre`` (3,) and ``radius`` mm, ``rms`` mm geometric residual,
    ``axis`` (3,) unit normal for a circle (hinge) or None for a sphere, ``n`` samples used,
    ``sigma`` mm the centre's standard error (in the circle's plane for a circle)."""

    centre: np.ndarray
    radius: float
    rms: float
    axis: np.ndarray | None
    n: int
    sigma: float = float("nan")


def grid_weights(P: np.ndarray, cells: int = _GRID_CELLS) -> np.ndarray:
    """(N, 3) mm -> (N,) weights 1 / n_cell over a regular grid on the bounding box."""
    if len(P) == 0:
        return np.zeros(0)
    lo = P.min(axis=0)
    size = max(float(np.max(P.max(axis=0) - lo)) / cells, 1e-9)
    idx = np.floor((P - lo) / size).astype(np.int64)
    _, inverse, counts = np.unique(idx, axis=0, return_inverse=True, return_counts=True)
    return 1.0 / counts[inverse.ravel()]


def fit_sphere(P: np.ndarray, w: np.ndarray | None = None, iterations: int = 10) -> SphereFit:
    """(N, 3) mm points, (N,) weights -> weighted geometric sphere fit (algebraic start, Gauss-Newton).

    Near-planar point sets are fitted as a circle instead (the sphere centre is then unobservable
    along the plane normal): centre in the plane, ``axis`` = the plane normal.
    """
    P = np.asarray(P, dtype=np.float64)
    n = len(P)
    w = np.ones(n) if w is None else np.asarray(w, dtype=np.float64)
    if n < 4:
        return SphereFit(np.full(3, np.nan), np.nan, np.nan, None, n)
    wn = w / w.sum()
    mu = wn @ P
    Q = P - mu
    evals, evecs = np.linalg.eigh((Q * wn[:, None]).T @ Q)
    if np.sqrt(max(evals[0], 0.0)) < _PLANAR_RATIO * np.sqrt(max(evals[2], 1e-12)):
        return _fit_circle(P, w, mu, evecs)
    sw = np.sqrt(w)
    A = np.hstack([2.0 * Q, np.ones((n, 1))]) * sw[:, None]
    b = np.sum(Q * Q, axis=1) * sw
    sol = np.linalg.lstsq(A, b, rcond=None)[0]
    c = sol[:3]
    r = float(np.sqrt(max(sol[3] + c @ c, 1e-12)))
    for _ in range(iterations):
        v = Q - c
        dist = np.linalg.norm(v, axis=1)
        e = dist - r
        J = np.hstack([-v / np.maximum(dist, 1e-12)[:, None], -np.ones((n, 1))])
        step = np.linalg.lstsq(J * sw[:, None], -e * sw, rcond=None)[0]
        c = c + step[:3]
        r += float(step[3])
        if np.linalg.norm(step) < 1e-6:
            break
    v = Q - c
    dist = np.linalg.norm(v, axis=1)
    e = dist - r
    rms = float(np.sqrt(wn @ (e * e)))
    J = np.hstack([-v / np.maximum(dist, 1e-12)[:, None], -np.ones((n, 1))])
    return SphereFit(c + mu, abs(r), rms, None, n, _centre_sigma(J, wn, rms, 3))


def fit_common_centre(paths: list[np.ndarray], weights: list[np.ndarray], marker_w: np.ndarray,
                      starts: list[np.ndarray], iterations: int = 12
                      ) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """One rotation centre shared by several markers: (N_m, D) mm paths in a moving frame (D = 3, or 2
    for paths projected onto a hinge's plane), (N_m,) sample weights each, (M,) marker weights,
    candidate starts (D,) -> centre (D,), (M,) per-marker RMS mm at it (each with its own radius),
    standard error mm of the centre, its (D, D) mm^2 covariance (a hinge leaves a 3-D centre free
    along its axis: one large eigenvalue).

    Minimises ``sum_m marker_w[m] * sum_k w_mk (||p_mk - c|| - r_m)^2`` (sample weights
    normalised per marker) over c, each r_m at its optimum (the weighted mean distance), by
    Gauss-Newton on c from every start (the lowest cost wins).  A marker whose path covers a small
    cap fits a small sphere of its own as well as the true one (its own centre can be 100 mm off);
    the centre all markers share is fixed by those that cover more."""
    P = np.concatenate(paths)
    mk = np.concatenate([np.full(len(q), i) for i, q in enumerate(paths)])
    w = np.concatenate([marker_w[i] * wi / max(float(wi.sum()), 1e-12) for i, wi in enumerate(weights)])
    M, D = len(paths), P.shape[1]
    sw = np.bincount(mk, w, M)

    def residual(c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        v = P - c
        d = np.linalg.norm(v, axis=1)
        r = np.bincount(mk, w * d, M) / np.maximum(sw, 1e-12)
        u = v / np.maximum(d, 1e-12)[:, None]
        ubar = np.stack([np.bincount(mk, w * u[:, k], M) for k in range(D)], axis=1) / np.maximum(sw, 1e-12)[:, None]
        return d - r[mk], ubar[mk] - u      # e, de/dc

    best: tuple[float, np.ndarray] | None = None
    for c0 in starts:
        c = np.asarray(c0, dtype=np.float64).copy()
        if not np.all(np.isfinite(c)):
            continue
        for _ in range(iterations):
            e, J = residual(c)
            sq = np.sqrt(w)
            step = np.linalg.lstsq(J * sq[:, None], -e * sq, rcond=None)[0]
            c = c + step
            if np.linalg.norm(step) < 1e-4:
                break
        e, _ = residual(c)
        cost = float(w @ (e * e))
        if best is None or cost < best[0]:
            best = (cost, c)
    if best is None:
        return np.full(D, np.nan), np.full(M, np.nan), float("nan"), np.full((D, D), np.nan)
    c = best[1]
    e, J = residual(c)
    rms_m = np.sqrt(np.bincount(mk, w * e * e, M) / np.maximum(sw, 1e-12))
    wn = w / w.sum()
    rms = float(np.sqrt(wn @ (e * e)))
    try:
        cov = np.linalg.inv((J * wn[:, None]).T @ J) * max(rms, 1e-3) ** 2 * float(np.sum(wn * wn))
    except np.linalg.LinAlgError:
        cov = np.full((D, D), np.inf)
    return c, rms_m, _centre_sigma(J, wn, rms, D), cov


@dataclass(frozen=True)
class RelativeRotation:
    """How group B turns in group A's frame over a take: ``axis_a`` (3,) unit principal rotation axis
    in A's local coordinates, ``axis_b`` (3,) the same axis in B's, ``spread`` (3,) rad standard
    deviations of the rotation vectors (about their mean rotation) along the principal directions,
    ascending, ``n`` frames where both are seen, ``mean`` (3, 3) their mean (A <- B), ``noise`` (3,)
    rad the frames' noise along the principal directions.  A hinge turns about one axis fixed in both
    segments: its rotation vectors spread along one direction only (``ratio`` small)."""

    axis_a: np.ndarray
    axis_b: np.ndarray
    spread: np.ndarray
    n: int
    mean: np.ndarray    # (3, 3) the mean rotation (A <- B)
    noise: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))   # (3,) rad, the frames' noise along them

    @property
    def excess(self) -> np.ndarray:
        """(3,) rad the spreads beyond the frames' noise: sqrt(spread^2 - noise^2), 0 where below it."""
        n = np.nan_to_num(self.noise, nan=0.0)
        return np.sqrt(np.maximum(self.spread ** 2 - n ** 2, 0.0))

    @property
    def ratio(self) -> float:
        """Second spread over the first, both beyond the noise: near 0 for a hinge, of order 1 for 2 or
        3 rotations."""
        e = self.excess
        return float(e[1] / max(e[2], 1e-12))


def relative_rotation(Ra: np.ndarray, Rb: np.ndarray) -> RelativeRotation | None:
    """(F, 3, 3) world <- A and world <- B frames (NaN where unseen) -> B's rotation in A's frame,
    its principal axis and spread (None with fewer than ``_MIN_SAMPLES`` frames of both).

    The relative rotations ``L_f = Ra_f^T Rb_f`` of a hinge are ``Rot(u_a, theta_f) L_0``: turned
    back by their mean (chordal L2), each is a rotation about u_a by theta_f - mean, whose rotation
    vector lies along u_a.  The axis is the principal direction of those vectors (every frame of
    both groups' markers at once: far better determined than one marker's circle normal, which
    carries the noise of a thin segment's frame about its long axis at the marker's lever)."""
    from scipy.spatial.transform import Rotation

    ok = np.all(np.isfinite(Ra.reshape(len(Ra), -1)), axis=1) & np.all(np.isfinite(Rb.reshape(len(Rb), -1)), axis=1)
    if int(ok.sum()) < _MIN_SAMPLES:
        return None
    L = np.einsum("fji,fjk->fik", Ra[ok], Rb[ok])
    rot = Rotation.from_matrix(L)
    mean = rot.mean()
    rv = (rot * mean.inv()).as_rotvec()
    ev, V = np.linalg.eigh(rv.T @ rv / len(rv))
    u_a = V[:, 2]
    u_b = mean.as_matrix().T @ u_a
    # the frames' noise along each principal direction: second differences of consecutive frames (the
    # motion's own change over two frames at 100 Hz is far below it), sd / sqrt(6)
    idx = np.flatnonzero(ok)
    run = np.flatnonzero((idx[2:] - idx[:-2]) == 2)
    noise = np.full(3, np.nan)
    if run.size >= _MIN_SAMPLES:
        d2 = (rv[run + 2] - 2.0 * rv[run + 1] + rv[run]) @ V
        noise = np.sqrt(np.mean(d2 ** 2, axis=0) / 6.0)
    return RelativeRotation(u_a, u_b / np.linalg.norm(u_b), np.sqrt(np.maximum(ev, 0.0)), int(ok.sum()),
                            mean.as_matrix(), noise)


def _centre_sigma(J: np.ndarray, wn: np.ndarray, rms: float, k: int) -> float:
    """Standard error (mm) of the first k parameters of a weighted least-squares fit with Jacobian J,
    normalised weights wn and residual RMS: sqrt(trace(rms^2 (J^T W J)^-1) / n_eff)."""
    n_eff = 1.0 / float(np.sum(wn * wn))
    H = (J * wn[:, None]).T @ J
    try:
        cov = np.linalg.inv(H) * (max(rms, 1e-3) ** 2) / n_eff
    except np.linalg.LinAlgError:
        return float("inf")
    return float(np.sqrt(max(np.trace(cov[:k, :k]), 1e-12)))


def circle_2d(q: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, float]:
    """(N, 2) mm points in a plane, (N,) weights -> the algebraic (Kasa) circle: centre (2,), radius mm."""
    sw = np.sqrt(w)
    A = np.hstack([2.0 * q, np.ones((len(q), 1))]) * sw[:, None]
    b = np.sum(q * q, axis=1) * sw
    sol = np.linalg.lstsq(A, b, rcond=None)[0]
    c = sol[:2]
    return c, float(np.sqrt(max(sol[2] + c @ c, 1e-12)))


def plane_basis(u: np.ndarray) -> np.ndarray:
    """(3,) unit axis -> (3, 2) an orthonormal basis of the plane perpendicular to it."""
    e = np.eye(3)[int(np.argmin(np.abs(u)))]
    a = np.cross(u, e)
    a /= np.linalg.norm(a)
    return np.stack([a, np.cross(u, a)], axis=1)


def _fit_circle(P: np.ndarray, w: np.ndarray, mu: np.ndarray, evecs: np.ndarray) -> SphereFit:
    """Weighted circle fit in the best plane (algebraic Kasa fit, then Gauss-Newton)."""
    axis = evecs[:, 0]
    U = evecs[:, 1:]
    q = (P - mu) @ U
    sw = np.sqrt(w)
    c, r = circle_2d(q, w)
    for _ in range(10):
        v = q - c
        dist = np.linalg.norm(v, axis=1)
        J = np.hstack([-v / np.maximum(dist, 1e-12)[:, None], -np.ones((len(q), 1))])
        step = np.linalg.lstsq(J * sw[:, None], -(dist - r) * sw, rcond=None)[0]
        c = c + step[:2]
        r += float(step[2])
        if np.linalg.norm(step) < 1e-6:
            break
    wn = w / w.sum()
    e3 = (P - mu) @ axis
    v = q - c
    dist = np.linalg.norm(v, axis=1)
    e = dist - r
    rms = float(np.sqrt(wn @ (e * e + e3 * e3)))
    J = np.hstack([-v / np.maximum(dist, 1e-12)[:, None], -np.ones((len(q), 1))])
    return SphereFit(mu + U @ c, abs(r), rms, axis, len(P), _centre_sigma(J, wn, rms, 2))


def reference_frame(S: np.ndarray, w: np.ndarray) -> np.ndarray:
    """(k, 3) mm shape, (k,) weights -> (k, 3) the shape in its local frame (origin = weighted
    mean, X to the farthest marker, Y to the one farthest from X)."""
    o = (w @ S) / w.sum()
    Q = S - o
    if len(S) < 3:
        return Q
    ix = int(np.argmax(np.linalg.norm(Q, axis=1)))
    x = Q[ix] / max(np.linalg.norm(Q[ix]), 1e-12)
    off = Q - np.outer(Q @ x, x)
    iy = int(np.argmax(np.linalg.norm(off, axis=1)))
    y = off[iy] / max(np.linalg.norm(off[iy]), 1e-12)
    z = np.cross(x, y)
    return Q @ np.stack([x, y, z], axis=1)


def kabsch(ref: np.ndarray, X: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(k, 3) local shape, (F, k, 3) mm observations (NaN = missing), (k,) weights ->
    R (F, 3, 3), o (F, 3) with ``X ~ R @ ref + o``; NaN for frames with fewer than 3 markers of weight
    > 0 seen (a marker of weight 0, its reference not known yet, does not fix the rotation: 2 weighted
    markers leave it free about their line)."""
    seen = np.all(np.isfinite(X), axis=2)
    W = seen * w[None, :]
    Xc = np.where(seen[..., None], X, 0.0)
    sw = W.sum(axis=1)
    ok = (np.sum(W > 0, axis=1) >= 3) & (sw > 0)
    sw = np.where(ok, sw, 1.0)
    mx = np.einsum("fk,fki->fi", W, Xc) / sw[:, None]
    mr = (W @ ref) / sw[:, None]
    H = np.einsum("fk,fki,fkj->fij", W, ref[None] - mr[:, None], Xc - mx[:, None])
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.einsum("fij,fjk->fik", U, Vt)))
    D = np.ones((len(X), 3))
    D[:, 2] = d
    R = np.einsum("fji,fj,fkj->fik", Vt, D, U)  # V diag(d) U^T
    o = mx - np.einsum("fij,fj->fi", R, mr)
    R[~ok] = np.nan
    o[~ok] = np.nan
    return R, o


def segment_frames(X: np.ndarray, idx: np.ndarray, w: np.ndarray, iterations: int = 2,
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(F, M, 3) mm, group marker indices (k,), weights (M,) -> R (F, 3, 3), o (F, 3), ref (k, 3).

    The reference shape starts from the frame where most group markers are seen and is refined
    as the mean of the aligned observations.
    """
    G = X[:, idx]
    wg = w[idx]
    seen = np.all(np.isfinite(G), axis=2)
    f0 = int(np.argmax(seen.sum(axis=1)))
    keep = seen[f0]
    ref = np.zeros((idx.size, 3))
    ref[keep] = reference_frame(G[f0, keep], wg[keep])
    wk = np.where(keep, wg, 0.0)
    R, o = kabsch(ref, G, wk)
    for _ in range(iterations):
        local = np.einsum("fji,fkj->fki", R, G - o[:, None])  # R^T (x - o)
        ok = np.all(np.isfinite(local), axis=2)
        cnt = ok.sum(axis=0)
        ref = np.where(ok[..., None], local, 0.0).sum(axis=0) / np.maximum(cnt, 1)[:, None]
        wk = np.where(cnt >= _MIN_SAMPLES, wg, 0.0)
        R, o = kabsch(ref, G, wk)
    return R, o, ref
