"""Camera geometry against OpenCV and epipolar identities on random rigs."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from cagecap.core.geometry import (
    CameraModel,
    epipolar_lines,
    fundamental_matrix,
    point_line_distance,
    project_many,
    rodrigues,
)

DISTS = [
    [0, 0, 0, 0, 0],
    [-0.28, 0.07, 0.001, -0.0005, 0.0],
    [0.1, -0.2, 0.0005, 0.0003, 0.05],
    [-0.3, 0.1, 0.001, 0.001, -0.02, 0.01, 0.002, 0.001],
    [-0.2, 0.05, 0.0, 0.001, 0.0, 0.0, 0.0, 0.0, 0.001, -0.0005, 0.0008, 0.0002],
]


def random_camera(rng: np.random.Generator, dist) -> CameraModel:
    K = np.array([[rng.uniform(600, 1400), 0, rng.uniform(600, 680)],
                  [0, rng.uniform(600, 1400), rng.uniform(480, 540)], [0, 0, 1]])
    centre = rng.normal(size=3)
    centre = centre / np.linalg.norm(centre) * rng.uniform(3000, 5000)
    target = rng.uniform(-300, 300, 3)
    return CameraModel.look_at(K, centre, target, dist=dist, image_size=(1280, 1024))


def points_in_view(cam: CameraModel, rng: np.random.Generator, n: int) -> np.ndarray:
    # sample pixels in the central image region, back-project to a random depth
    uv = rng.uniform([100, 100], [1180, 924], (n, 2))
    o, d = cam.rays(uv)
    return o + d * rng.uniform(1500, 6000, (n, 1))


@pytest.mark.parametrize("dist", DISTS)
def test_project_matches_opencv(dist) -> None:
    rng = np.random.default_rng(1)
    cam = random_camera(rng, dist)
    X = points_in_view(cam, rng, 500)
    ref, _ = cv2.projectPoints(X, cam.rvec, cam.tvec, cam.K, np.asarray(dist, float))
    np.testing.assert_allclose(cam.project(X), ref.reshape(-1, 2), atol=1e-9, rtol=0)


@pytest.mark.parametrize("dist", DISTS)
def test_undistort_matches_opencv(dist) -> None:
    rng = np.random.default_rng(2)
    cam = random_camera(rng, dist)
    uv = rng.uniform([50, 50], [1230, 974], (500, 2))
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-16)
    ref = cv2.undistortPoints(uv.reshape(-1, 1, 2), cam.K, cam.dist, None, cam.K, criteria=crit).reshape(-1, 2)
    np.testing.assert_allclose(cam.undistort_points(uv), ref, atol=1e-9, rtol=0)
    # and it is the inverse of distortion: distort(undistort(uv)) == uv
    back = cam.normalised_to_pixels(cam.pixels_to_normalised(uv))
    np.testing.assert_allclose(back, uv, atol=1e-9)


def test_rodrigues_matches_opencv() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        rv = rng.normal(size=3) * rng.uniform(0, 3)
        np.testing.assert_allclose(rodrigues(rv), cv2.Rodrigues(rv)[0], atol=1e-12)


def test_centre_and_rays() -> None:
    rng = np.random.default_rng(4)
    cam = random_camera(rng, DISTS[1])
    np.testing.assert_allclose(cam.world_to_camera(cam.center[None]), 0, atol=1e-9)
    X = points_in_view(cam, rng, 100)
    o, d = cam.rays(cam.project(X))
    # every point lies on its pixel's ray
    v = X - o
    dist_to_ray = np.linalg.norm(v - (v @ d.T).diagonal()[:, None] * d, axis=1)
    assert dist_to_ray.max() < 1e-6
    assert np.allclose(np.linalg.norm(d, axis=1), 1)
    # projection matrix agrees with project() on undistorted pixels
    xh = np.hstack([X, np.ones((len(X), 1))]) @ cam.P.T
    np.testing.assert_allclose(xh[:, :2] / xh[:, 2:], cam.project(X, distort=False), atol=1e-8)


def test_behind_camera_is_nan() -> None:
    cam = CameraModel(K=np.diag([1000.0, 1000, 1]), rvec=np.zeros(3), tvec=np.zeros(3))
    uv = cam.project(np.array([[0, 0, -100.0], [0, 0, 100.0]]))
    assert np.isnan(uv[0]).all() and np.isfinite(uv[1]).all()


@pytest.mark.parametrize("seed", range(5))
def test_fundamental_matrix_epipolar_constraint(seed: int) -> None:
    rng = np.random.default_rng(10 + seed)
    ci, cj = random_camera(rng, DISTS[2]), random_camera(rng, DISTS[1])
    X = points_in_view(ci, rng, 2000)
    X = X[cj.in_image(cj.project(X))][:200]  # seen by both (undistortion is only defined inside the image)
    assert len(X) > 20
    xi = ci.undistort_points(ci.project(X))
    xj = cj.undistort_points(cj.project(X))
    F = fundamental_matrix(ci, cj)
    hi = np.hstack([xi, np.ones((len(X), 1))])
    hj = np.hstack([xj, np.ones((len(X), 1))])
    algebraic = np.einsum("ni,ij,nj->n", hj, F, hi)
    assert np.abs(algebraic).max() < 1e-9
    # geometric: x_j lies on the epipolar line of x_i (px), and the other way round with F^T
    assert point_line_distance(epipolar_lines(F, xi), xj).max() < 1e-6
    assert point_line_distance(epipolar_lines(F.T, xj), xi).max() < 1e-6
    # a wrong match is far from the line
    assert np.median(point_line_distance(epipolar_lines(F, xi), xj[::-1])) > 1.0
    # same F as Hartley-Zisserman's [e']x P' P+
    e2 = cj.P @ np.append(ci.center, 1.0)
    Fhz = np.array([[0, -e2[2], e2[1]], [e2[2], 0, -e2[0]], [-e2[1], e2[0], 0]]) @ cj.P @ np.linalg.pinv(ci.P)
    Fhz /= np.linalg.norm(Fhz)
    assert min(np.abs(Fhz - F).max(), np.abs(Fhz + F).max()) < 1e-9


def test_project_many_shapes() -> None:
    rng = np.random.default_rng(5)
    cams = [random_camera(rng, DISTS[0]) for _ in range(3)]
    assert project_many(cams, np.zeros((0, 3))).shape == (3, 0, 2)
    assert project_many(cams, rng.normal(size=(7, 3))).shape == (3, 7, 2)
    assert project_many([], rng.normal(size=(7, 3))).shape == (0, 7, 2)
