"""The camera model: pinhole + OpenCV lens distortion, vectorised over points.

Conventions (docs/conventions.md): world millimetres, Z up; ``Xc = R @ X + t`` maps world to
camera (``T_cam_world``); ``rvec`` is the Rodrigues vector of R; ``dist`` is OpenCV's
``[k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4]`` (any prefix of length 4, 5, 8 or 12);
pixel coordinates are raw (distorted) image pixels with the origin at the centre of the
top-left pixel.  "Undistorted pixels" are ``K @ normalised`` -- the ideal pinhole image.

Not here: triangulation (track.reconstruct) and calibration (track.calib).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from cagecap.core.errors import ConfigError

UNDISTORT_MAX_ITER = 100  # fixed-point iterations at most (they converge in a handful for real lenses)
_UNDISTORT_EPS = 1e-15


def rodrigues(rvec: np.ndarray) -> np.ndarray:
    """(3,) Rodrigues vector -> (3, 3) rotation matrix (as cv2.Rodrigues)."""
    r = np.asarray(rvec, dtype=np.float64).reshape(3)
    theta = float(np.linalg.norm(r))
    if theta < 1e-15:
        return np.eye(3)
    k = r / theta
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * Kx + (1 - np.cos(theta)) * (Kx @ Kx)


def rodrigues_inv(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> (3,) Rodrigues vector."""
    import cv2

    rv, _ = cv2.Rodrigues(np.asarray(R, dtype=np.float64))
    return rv.reshape(3)


def skew(v: np.ndarray) -> np.ndarray:
    """(3,) -> (3, 3) cross-product matrix [v]x."""
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]], dtype=np.float64)


def _dist12(dist: np.ndarray) -> np.ndarray:
    d = np.zeros(12)
    d[: min(dist.size, 12)] = dist[:12]
    return d


@dataclass(frozen=True, eq=False)
class CameraModel:
    """One calibrated camera.  Extrinsics may be absent (intrinsics-only calibration)."""

    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    rvec: np.ndarray | None = None
    tvec: np.ndarray | None = None  # mm
    image_size: tuple[int, int] | None = None  # width, height
    # the 12 OpenCV coefficients k1 k2 p1 p2 k3 k4 k5 k6 s1 s2 s3 s4 (dist zero padded), derived
    dist12: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        dist = np.asarray(self.dist, dtype=np.float64).reshape(-1)
        if dist.size > 12 and np.any(dist[12:] != 0):
            raise ConfigError("dist: the tilted-sensor model (14 coefficients) is not supported")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist)
        object.__setattr__(self, "dist12", _dist12(dist))
        if self.rvec is not None:
            object.__setattr__(self, "rvec", np.asarray(self.rvec, dtype=np.float64).reshape(3))
            object.__setattr__(self, "tvec", np.asarray(self.tvec, dtype=np.float64).reshape(3))
            object.__setattr__(self, "_R", rodrigues(self.rvec))

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_Rt(cls, K: Any, dist: Any, R: np.ndarray, t: np.ndarray,
                image_size: tuple[int, int] | None = None) -> CameraModel:
        return cls(K=np.asarray(K), dist=np.asarray(dist), rvec=rodrigues_inv(R), tvec=np.asarray(t),
                   image_size=image_size)

    @classmethod
    def look_at(cls, K: Any, centre_mm: Any, target_mm: Any, up: Any = (0, 0, 1), dist: Any = (0, 0, 0, 0, 0),
                image_size: tuple[int, int] | None = None) -> CameraModel:
        """A camera at ``centre_mm`` looking at ``target_mm``, image y pointing down along -up."""
        C = np.asarray(centre_mm, dtype=np.float64)
        z = np.asarray(target_mm, dtype=np.float64) - C
        z /= np.linalg.norm(z)
        x = np.cross(z, np.asarray(up, dtype=np.float64))
        if np.linalg.norm(x) < 1e-9:
            x = np.cross(z, np.array([0.0, 1.0, 0.0]))
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])
        return cls.from_Rt(K, dist, R, -R @ C, image_size)

    def with_extrinsics(self, rvec: Any, tvec: Any) -> CameraModel:
        return CameraModel(K=self.K, dist=self.dist, rvec=np.asarray(rvec), tvec=np.asarray(tvec),
                           image_size=self.image_size)

    def to_dict(self) -> dict:
        d: dict[str, Any] = {"K": self.K.tolist(), "dist": self.dist.tolist()}
        if self.rvec is not None and self.tvec is not None:
            d["rvec"] = self.rvec.tolist()
            d["tvec"] = self.tvec.tolist()
        return d

    # ------------------------------------------------------------------ properties
    @property
    def has_extrinsics(self) -> bool:
        return self.rvec is not None

    def _need_extrinsics(self) -> None:
        if self.rvec is None:
            raise ConfigError("this camera has intrinsics only (no rvec/tvec): calibrate its extrinsics first")

    @property
    def R(self) -> np.ndarray:
        """(3, 3) world -> camera rotation."""
        self._need_extrinsics()
        return self._R  # type: ignore[attr-defined,no-any-return]

    @property
    def t(self) -> np.ndarray:
        self._need_extrinsics()
        return self.tvec  # type: ignore[return-value]

    @property
    def center(self) -> np.ndarray:
        """(3,) mm: camera centre in world coordinates, C = -R^T t."""
        return -self.R.T @ self.t

    @property
    def P(self) -> np.ndarray:
        """(3, 4): the pinhole projection K [R | t] (acts on undistorted pixels)."""
        return self.K @ np.hstack([self.R, self.t[:, None]])

    @property
    def is_distorted(self) -> bool:
        return bool(np.any(self.dist12 != 0))

    # ------------------------------------------------------------------ mapping
    def world_to_camera(self, X: np.ndarray) -> np.ndarray:
        """(N, 3) mm world -> (N, 3) mm camera frame."""
        X = np.asarray(X, dtype=np.float64).reshape(-1, 3)
        return X @ self.R.T + self.t

    def distort_normalised(self, xn: np.ndarray) -> np.ndarray:
        """(N, 2) ideal normalised -> (N, 2) distorted normalised coordinates."""
        xn = np.asarray(xn, dtype=np.float64).reshape(-1, 2)
        k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = self.dist12
        x, y = xn[:, 0], xn[:, 1]
        r2 = x * x + y * y
        r4 = r2 * r2
        r6 = r4 * r2
        radial = (1 + k1 * r2 + k2 * r4 + k3 * r6) / (1 + k4 * r2 + k5 * r4 + k6 * r6)
        xy2 = 2 * x * y
        xd = x * radial + p1 * xy2 + p2 * (r2 + 2 * x * x) + s1 * r2 + s2 * r4
        yd = y * radial + p1 * (r2 + 2 * y * y) + p2 * xy2 + s3 * r2 + s4 * r4
        return np.stack([xd, yd], axis=1)

    def normalised_to_pixels(self, xn: np.ndarray, distort: bool = True) -> np.ndarray:
        xn = np.asarray(xn, dtype=np.float64).reshape(-1, 2)
        if distort and self.is_distorted:
            xn = self.distort_normalised(xn)
        K = self.K
        u = K[0, 0] * xn[:, 0] + K[0, 1] * xn[:, 1] + K[0, 2]
        v = K[1, 1] * xn[:, 1] + K[1, 2]
        return np.stack([u, v], axis=1)

    def project(self, X: np.ndarray, distort: bool = True) -> np.ndarray:
        """(N, 3) mm world -> (N, 2) px raw image (NaN for points at or behind the camera)."""
        Xc = self.world_to_camera(X)
        z = Xc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xn = Xc[:, :2] / z[:, None]
        xn[z <= 0] = np.nan
        return self.normalised_to_pixels(xn, distort)

    def pixels_to_normalised(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) px raw image -> (N, 2) ideal normalised coordinates (undistorted)."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        K = self.K
        y0 = (uv[:, 1] - K[1, 2]) / K[1, 1]
        x0 = (uv[:, 0] - K[0, 2] - K[0, 1] * y0) / K[0, 0]
        if not self.is_distorted:
            return np.stack([x0, y0], axis=1)
        x, y = undistort_normalised(x0, y0, self.dist12)
        return np.stack([x, y], axis=1)

    def undistort_points(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) px raw image -> (N, 2) px undistorted (ideal pinhole, same K)."""
        return self.normalised_to_pixels(self.pixels_to_normalised(uv), distort=False)

    def rays(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) px raw -> origin (3,) mm and (N, 3) unit world directions of the pixel rays."""
        xn = self.pixels_to_normalised(uv)
        d = np.hstack([xn, np.ones((xn.shape[0], 1))]) @ self.R  # R^T applied row-wise
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return self.center, d

    def in_image(self, uv: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
        """(N, 2) px -> (N,) bool: inside the image (needs image_size)."""
        if self.image_size is None:
            raise ConfigError("camera has no image_size")
        w, h = self.image_size
        u, v = uv[:, 0], uv[:, 1]
        with np.errstate(invalid="ignore"):
            return ((u >= -0.5 + margin_px) & (u <= w - 0.5 - margin_px)
                    & (v >= -0.5 + margin_px) & (v <= h - 0.5 - margin_px))


def undistort_normalised(x0: np.ndarray, y0: np.ndarray, d12: Any) -> tuple[np.ndarray, np.ndarray]:
    """(N,), (N,) distorted normalised -> (N,), (N,) ideal normalised coordinates.

    ``d12`` is the 12 OpenCV coefficients ``k1 k2 p1 p2 k3 k4 k5 k6 s1 s2 s3 s4``, each a scalar or
    an (N,) array (per-point coefficients let callers undistort the points of many cameras at once).
    OpenCV's fixed-point iteration, run to convergence rather than a fixed 5 steps.
    """
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = d12
    x, y = x0, y0
    for _ in range(UNDISTORT_MAX_ITER):
        r2 = x * x + y * y
        r4 = r2 * r2
        icdist = (1 + ((k6 * r2 + k5) * r2 + k4) * r2) / (1 + ((k3 * r2 + k2) * r2 + k1) * r2)
        dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x) + s1 * r2 + s2 * r4
        dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y + s3 * r2 + s4 * r4
        xn_, yn_ = (x0 - dx) * icdist, (y0 - dy) * icdist
        step = np.nanmax(np.abs(xn_ - x) + np.abs(yn_ - y)) if x.size else 0.0
        x, y = xn_, yn_
        if not step > _UNDISTORT_EPS:
            break
    return x, y


def undistort_radial(x0: np.ndarray, y0: np.ndarray, k1: Any, k2: Any, k3: Any | None,
                     eps: float = 1e-12) -> tuple[np.ndarray, np.ndarray]:
    """(N,), (N,) distorted normalised -> (N,), (N,) ideal normalised, for lenses with radial terms only.

    :func:`undistort_normalised` specialised to ``k1 k2 [k3]`` (scalars or (N,) per point): the
    point moves along its ray, ``x = x0 s``, ``y = y0 s`` with one factor ``s`` per point, so the
    fixed point is iterated on ``s`` (the same root, a third of the operations).  ``k3`` None: no
    cubic term.  Stops when the factor moves the point by less than ``eps`` (normalised units;
    the default 1e-12 is 1e-9 px at f = 1000 px), checked every third step.
    """
    rho0 = x0 * x0 + y0 * y0
    l1 = np.abs(x0) + np.abs(y0)
    sc = np.ones_like(x0)
    for i in range(UNDISTORT_MAX_ITER):
        R = rho0 * sc
        R *= sc
        poly = (k3 * R + k2) if k3 is not None else k2 * R
        if k3 is not None:
            poly *= R
        poly += k1
        poly *= R
        poly += 1.0
        sn = 1.0 / poly
        check = i % 3 == 2
        if check:
            step = np.fmax.reduce(np.abs(sn - sc) * l1)  # NaN-ignoring, without nanmax's checks
        sc = sn
        if check and not step > eps:
            break
    return x0 * sc, y0 * sc


def fundamental_matrix(cam_i: CameraModel, cam_j: CameraModel) -> np.ndarray:
    """(3, 3) F_ij on undistorted pixels, with ``x_j^T F_ij x_i = 0``.

    F = K_j^-T [t]x R K_i^-1 with the relative pose R = R_j R_i^T, t = t_j - R t_i;
    equal (up to scale) to Hartley-Zisserman's ``[e']x P' P+``.
    """
    R = cam_j.R @ cam_i.R.T
    t = cam_j.t - R @ cam_i.t
    E = skew(t) @ R
    F = np.linalg.inv(cam_j.K).T @ E @ np.linalg.inv(cam_i.K)
    return F / np.linalg.norm(F)


def epipolar_lines(F: np.ndarray, x: np.ndarray) -> np.ndarray:
    """(N, 2) undistorted px in image i -> (N, 3) lines ``a u + b v + c = 0`` in image j, a^2 + b^2 = 1."""
    x = np.asarray(x, dtype=np.float64).reshape(-1, 2)
    lines = np.hstack([x, np.ones((x.shape[0], 1))]) @ F.T
    n = np.linalg.norm(lines[:, :2], axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return lines / n


def point_line_distance(lines: np.ndarray, x: np.ndarray) -> np.ndarray:
    """(N, 3) normalised lines, (N, 2) px -> (N,) px distances (pairwise by row).

    For all pairs use ``np.abs(x @ lines[:, :2].T + lines[:, 2])`` -> (M, N).
    """
    x = np.asarray(x, dtype=np.float64).reshape(-1, 2)
    return np.abs(np.sum(lines[:, :2] * x, axis=1) + lines[:, 2])


def project_many(cams: list[CameraModel], X: np.ndarray) -> np.ndarray:
    """C cameras, (N, 3) mm -> (C, N, 2) px raw (NaN behind a camera)."""
    X = np.asarray(X, dtype=np.float64).reshape(-1, 3)
    if not cams:
        return np.zeros((0, X.shape[0], 2))
    return np.stack([c.project(X) for c in cams])
