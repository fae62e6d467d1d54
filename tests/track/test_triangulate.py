"""Triangulation against generated truth: the linear DLT, LM and Gauss-Newton, midpoint, Hartley-Sturm."""

from __future__ import annotations

import numpy as np
import pytest
from cagecap.core.geometry import CameraModel, skew
from cagecap.synth.cage import RingLayout, ring_rig
from cagecap.track import triangulate as tri
from cagecap.track.triangulate import (
    ProjectionConstants,
    dlt_gn_errors,
    dlt_linear,
    prior_from_normal,
    prior_step,
    project_normalised,
    refine_lm,
    refine_lm_errors,
    reprojection_errors,
    solve3,
)
from cagecap.track.two_view import hartley_sturm, midpoint, midpoint_multi, rays_from_normalised

dlt = dlt_linear


# the ring cage (cagecap.synth.cage) without lens distortion: two heights, evenly spaced, aimed at 1 m
FLAT_RING = RingLayout(radius_mm=4500.0, heights_mm=(2500.0, 2800.0), target_mm=(0.0, 0.0, 1000.0), stagger=False)


def ring(n: int) -> list[CameraModel]:
    return ring_rig(n, FLAT_RING, dist=(0, 0, 0, 0, 0)).models()


def setup(n_cams: int, n_pts: int, noise_px: float, seed: int = 0):
    rng = np.random.default_rng(seed)
    cams = ring(n_cams)
    X = rng.uniform([-800, -800, 100], [800, 800, 1900], (n_pts, 3))
    P = np.stack([np.hstack([c.R, c.t[:, None]]) for c in cams])
    f = np.array([[c.K[0, 0], c.K[1, 1]] for c in cams])
    xn, _ = project_normalised(P, X)
    xn = xn + rng.normal(0, noise_px, xn.shape) / f[:, None, :]
    mask = rng.random((n_cams, n_pts)) < 0.8
    mask[:2] = True  # every point seen by at least two cameras
    return cams, P, f, X, xn, mask


def test_dlt_exact_without_noise():
    _, P, _, X, xn, mask = setup(8, 50, 0.0)
    np.testing.assert_allclose(dlt(P, xn, mask), X, atol=1e-6)


def test_dlt_needs_two_cameras_and_handles_empty():
    _, P, _, _, xn, mask = setup(4, 5, 0.0)
    mask[:, 0] = False
    mask[0, 0] = True
    assert np.isnan(dlt(P, xn, mask)[0]).all()
    assert dlt(P, xn[:, :0], mask[:, :0]).shape == (0, 3)


def test_lm_reduces_reprojection_error_and_beats_dlt():
    _, P, f, X, xn, mask = setup(8, 200, 0.3, seed=1)
    X0 = dlt(P, xn, mask)
    X1 = refine_lm(P, f, xn, mask, X0)
    e0 = np.nansum(reprojection_errors(P, f, xn, mask, X0) ** 2, axis=0)
    e1 = np.nansum(reprojection_errors(P, f, xn, mask, X1) ** 2, axis=0)
    assert np.all(e1 <= e0 + 1e-9)
    rms1 = np.sqrt(np.mean(np.sum((X1 - X) ** 2, axis=1)))
    rms0 = np.sqrt(np.mean(np.sum((X0 - X) ** 2, axis=1)))
    # 0.3 px at 4.5 m with f = 1050 px is 1.3 mm per view laterally
    assert rms1 < 1.5
    assert rms1 <= rms0 * 1.02


def test_lm_is_a_minimum():
    # the gradient of the cost vanishes at the LM solution (finite differences)
    _, P, f, _, xn, mask = setup(5, 10, 0.5, seed=2)
    X1 = refine_lm(P, f, xn, mask, dlt(P, xn, mask), iterations=10)

    def cost(Xq):
        return np.nansum(reprojection_errors(P, f, xn, mask, Xq) ** 2, axis=0)

    h = 1e-3
    for k in range(3):
        d = np.zeros(3)
        d[k] = h
        g = (cost(X1 + d) - cost(X1 - d)) / (2 * h)
        assert np.all(np.abs(g) < 1e-3)


def test_midpoint_of_intersecting_rays_is_the_point():
    cams, P, _, X, xn, _ = setup(2, 30, 0.0)
    c1, d1 = rays_from_normalised(P[0], xn[0])
    c2, d2 = rays_from_normalised(P[1], xn[1])
    m = midpoint(np.broadcast_to(c1, d1.shape), d1, np.broadcast_to(c2, d2.shape), d2)
    np.testing.assert_allclose(m, X, atol=1e-6)
    np.testing.assert_allclose(c1, cams[0].center, atol=1e-9)
    allm = midpoint_multi(P, xn, np.ones((2, 30), bool))
    np.testing.assert_allclose(allm, X, atol=1e-6)


def test_midpoint_multi_noisy_close_to_truth():
    _, P, _, X, xn, mask = setup(6, 100, 0.1, seed=3)
    m = midpoint_multi(P, xn, mask)
    assert np.sqrt(np.mean(np.sum((m - X) ** 2, axis=1))) < 0.5


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_hartley_sturm_is_optimal_two_view(seed):
    _, P, _, X, xn, _ = setup(2, 40, 0.5, seed=seed)
    R = P[1, :, :3] @ P[0, :, :3].T
    t = P[1, :, 3] - R @ P[0, :, 3]
    E = skew(t) @ R  # F on normalised coordinates
    y1, y2 = hartley_sturm(E, xn[0], xn[1])
    h1 = np.hstack([y1, np.ones((40, 1))])
    h2 = np.hstack([y2, np.ones((40, 1))])
    assert np.max(np.abs(np.einsum("ni,ij,nj->n", h2, E, h1))) < 1e-10  # on the epipolar constraint
    # the corrected pair is the projection of the two-view least-squares point (same cost)
    mask = np.ones((2, 40), bool)
    ones = np.ones((2, 2))
    Xlm = refine_lm(P, ones, xn, mask, dlt(P, xn, mask), iterations=20)
    proj, _ = project_normalised(P, Xlm)
    np.testing.assert_allclose(y1, proj[0], atol=1e-7)
    np.testing.assert_allclose(y2, proj[1], atol=1e-7)
    Xhs = dlt(P, np.stack([y1, y2]), mask)
    np.testing.assert_allclose(Xhs, Xlm, atol=1e-3)


def test_triangulate_many_cameras():
    _, P, f, X, xn, mask = setup(32, 100, 0.1, seed=4)
    Xt = refine_lm(P, f, xn, mask, dlt(P, xn, mask), iterations=3)
    # 0.1 px is 0.43 mm per view; ~25 views average it down
    assert np.sqrt(np.mean(np.sum((Xt - X) ** 2, axis=1))) < 0.25


def test_dlt_gn_reaches_the_lm_optimum_with_its_errors_and_normal_matrix():
    # one Gauss-Newton step from the linear start = many LM iterations (the optimum), at 0.3 px noise
    _, P, f, _, xn, mask = setup(8, 300, 0.3, seed=4)
    mask[:, :5] = False
    mask[0, :5] = True  # seen once: NaN
    X, err, JTJ = dlt_gn_errors(P, f, xn, mask, normal=True)
    Xo = refine_lm(P, f, xn, mask, dlt(P, xn, mask), iterations=20)
    assert np.isnan(X[:5]).all() and np.isnan(err[:, :5]).all()
    assert np.abs(X[5:] - Xo[5:]).max() < 1e-3  # mm; the noise itself moves points by about 1 mm
    np.testing.assert_allclose(err[:, 5:], reprojection_errors(P, f, xn, mask, X)[:, 5:], atol=1e-9, equal_nan=True)
    # the normal matrix is J^T J of the px residuals (finite differences of the projection)
    k = 7
    h = 1e-4
    cams_k = mask[:, k]
    J = []
    for d in range(3):
        dX = np.zeros((1, 3))
        dX[0, d] = h
        up = (project_normalised(P, X[k:k + 1] + dX)[0] - project_normalised(P, X[k:k + 1] - dX)[0]) / (2 * h)
        J.append((up[cams_k, 0] * f[cams_k]).reshape(-1))
    J = np.stack(J, axis=1)
    np.testing.assert_allclose(JTJ[k], J.T @ J, rtol=1e-3)
    # a prior from the normal matrix = the Gauss-Newton prior step
    prior = X[5:] + np.array([1.0, -2.0, 0.5])
    a = prior_from_normal(JTJ[5:], X[5:], prior, 0.01)
    b = prior_step(P, f, xn[:, 5:], mask[:, 5:], X[5:], prior, 0.01)
    assert np.abs(a - b).max() < 2e-3  # mm (b damps its step by 1e-3)


def test_solve3_handles_singular_rows():
    rng = np.random.default_rng(5)
    B = rng.normal(size=(6, 5, 3))
    A = B.transpose(0, 2, 1) @ B
    A[2] = 0.0
    b = rng.normal(size=(6, 3))
    x = solve3(A, b)
    good = np.array([0, 1, 3, 4, 5])
    np.testing.assert_allclose(x[good], np.linalg.solve(A[good], b[good][..., None])[..., 0], rtol=1e-10)
    assert not np.isfinite(x[2]).all()


def test_lm_errors_match_reprojection_errors():
    _, P, f, _, xn, mask = setup(6, 40, 0.2, seed=6)
    X, err = refine_lm_errors(P, f, xn, mask, dlt(P, xn, mask), 3)
    np.testing.assert_allclose(err, reprojection_errors(P, f, xn, mask, X), atol=1e-9, equal_nan=True)


def test_solve3_without_the_gufunc_matches(monkeypatch):
    # the public np.linalg.solve path (numpy builds without the gufunc) gives the same answers
    rng = np.random.default_rng(7)
    B = rng.normal(size=(20, 5, 3))
    A = B.transpose(0, 2, 1) @ B
    b = rng.normal(size=(20, 3))
    fast = solve3(A, b)
    monkeypatch.setattr(tri, "_solve1", None)
    np.testing.assert_allclose(solve3(A, b), fast, rtol=1e-12)


def test_projection_constants_map_points_into_every_camera():
    cams, P, _, X, _, _ = setup(5, 12, 0.0, seed=8)
    Xc = ProjectionConstants.of(P).camera_coords(X)  # (N, C, 3)
    for k, cam in enumerate(cams):
        np.testing.assert_allclose(Xc[:, k], X @ cam.R.T + cam.t, atol=1e-9)
