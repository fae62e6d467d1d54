"""The camera group: C calibrated cameras as stacked arrays, with batched undistortion.

:class:`CameraSet` is what every per-frame stage works with: the normalised projections
``P = [R | t]`` (C, 3, 4), focal lengths and principal points (C, 2) px, the pairwise fundamental
matrices on undistorted pixels (C, C, 3, 3), and the undistortion of the blobs of all cameras in
one pass (:meth:`CameraSet.normalise_flat`).  Conventions: docs/conventions.md (mm, OpenCV's
camera model, pixel origin at the centre of the top-left pixel).

Not here: one camera's model and its projections (core.geometry), triangulation (track.triangulate).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from cagecap.core.geometry import CameraModel, fundamental_matrix, undistort_normalised, undistort_radial

NORMALISE_EPS = 1e-12  # undistortion of blobs converged (normalised units: 1e-9 px at f = 1000 px)


def finite_rows(a: np.ndarray) -> np.ndarray:
    """(T, D) -> (T,) bool: every coordinate finite (a sum of the few columns: cheaper than
    ``isfinite(a).all(axis=1)``, whose reduction over a short axis costs more than the test)."""
    s = a[:, 0].copy()
    for k in range(1, a.shape[1]):
        s += a[:, k]
    return np.isfinite(s)


@dataclass(frozen=True, eq=False)
class CameraSet:
    """C calibrated cameras as arrays: P (C, 3, 4) normalised, f (C, 2) px, c (C, 2) px, F (C, C, 3, 3)."""

    models: tuple[CameraModel, ...]
    P: np.ndarray
    f: np.ndarray
    c: np.ndarray
    F: np.ndarray
    sizes: np.ndarray  # (C, 2) width, height px
    volume: np.ndarray | None = None  # (2, 3) min, max mm (with margin)
    d12: np.ndarray | None = None  # (C, 12) distortion coefficients (OpenCV order, zero padded)
    skew: np.ndarray | None = None  # (C,) K[0, 1]

    @classmethod
    def from_models(cls, models: list[CameraModel] | tuple[CameraModel, ...],
                    volume_mm: tuple | None = None, margin_mm: float = 0.0) -> CameraSet:
        models = tuple(models)
        C = len(models)
        P = np.stack([np.hstack([m.R, m.t[:, None]]) for m in models]) if C else np.zeros((0, 3, 4))
        f = np.array([[m.K[0, 0], m.K[1, 1]] for m in models]).reshape(C, 2)
        c = np.array([[m.K[0, 2], m.K[1, 2]] for m in models]).reshape(C, 2)
        F = np.zeros((C, C, 3, 3))
        for i in range(C):
            for j in range(C):
                if i != j:
                    F[i, j] = fundamental_matrix(models[i], models[j])
        sizes = np.array([m.image_size or (0, 0) for m in models], dtype=np.float64).reshape(C, 2)
        vol = None
        if volume_mm is not None:
            vol = np.array(volume_mm, dtype=np.float64) + np.array([[-margin_mm], [margin_mm]])
        d12 = np.array([m.dist12 for m in models], dtype=np.float64).reshape(C, 12)
        skew = np.array([m.K[0, 1] for m in models], dtype=np.float64).reshape(C)
        return cls(models, P, f, c, F, sizes, vol, d12, skew)

    @property
    def n(self) -> int:
        return len(self.models)

    def normalise(self, cam: int, uv: np.ndarray) -> np.ndarray:
        """(N, 2) raw px of camera ``cam`` -> (N, 2) ideal normalised coordinates."""
        return self.models[cam].pixels_to_normalised(uv)

    def normalise_all(self, uv: list[np.ndarray]) -> list[np.ndarray]:
        """Per camera (N_c, 2) raw px -> per camera (N_c, 2) ideal normalised coordinates.

        The same fixed-point undistortion as CameraModel.pixels_to_normalised, run on the blobs of
        all cameras at once (one loop instead of one per camera: the per-call overhead dominates)."""
        C = self.n
        if self.d12 is None or self.skew is None or len(uv) != C:
            return [self.normalise(k, u) for k, u in enumerate(uv)]
        sizes = [u.shape[0] for u in uv]
        if sum(sizes) == 0:
            return [np.zeros((0, 2)) for _ in range(C)]
        cam = np.repeat(np.arange(C), sizes)
        out = self.normalise_flat(np.concatenate(uv).reshape(-1, 2), cam)
        return np.split(out, np.cumsum(sizes)[:-1])

    def normalise_flat(self, pts: np.ndarray, cam: np.ndarray) -> np.ndarray:
        """(n, 2) raw px of the cameras ``cam`` (n,) -> (n, 2) ideal normalised coordinates
        (:meth:`normalise_all` on one flat array)."""
        pts = pts.astype(np.float64, copy=False)
        if self.d12 is None or self.skew is None:
            out = np.empty_like(pts)
            for k in range(self.n):
                sel = cam == k
                out[sel] = self.normalise(k, pts[sel])
            return out
        f, c = self.f[cam], self.c[cam]
        y0 = (pts[:, 1] - c[:, 1]) / f[:, 1]
        x0 = pts[:, 0] - c[:, 0]
        if self._skewed:
            x0 -= self.skew[cam] * y0
        x0 /= f[:, 0]
        used, radial = self._distortion_terms
        if used.size:
            coef = [self.d12[cam, i] if i in used else 0.0 for i in range(12)]
            if radial:
                # radial only: the factor iteration (to 1e-12, 1e-9 px: far below the blobs' noise)
                cubic = 4 in used
                x0, y0 = undistort_radial(x0, y0, coef[0], coef[1], coef[4] if cubic else None, NORMALISE_EPS)
            else:
                x0, y0 = undistort_normalised(x0, y0, tuple(coef))
        return np.stack([x0, y0], axis=1)

    @cached_property
    def _distortion_terms(self) -> tuple[np.ndarray, bool]:
        """The distortion coefficients any camera uses (indices in OpenCV order), and whether
        they are radial only (k1, k2, k3)."""
        assert self.d12 is not None
        used = np.flatnonzero((self.d12 != 0).any(axis=0))
        return used, bool(np.isin(used, (0, 1, 4)).all())

    @cached_property
    def _skewed(self) -> bool:
        return self.skew is not None and bool(np.any(self.skew != 0))

    @cached_property
    def _R2t(self) -> tuple[np.ndarray, np.ndarray]:
        C = self.n
        return np.ascontiguousarray(self.P[:, :, :3].reshape(3 * C, 3).T), self.P[:, :, 3].reshape(3 * C).copy()

    def camera_coords(self, X: np.ndarray) -> np.ndarray:
        """(N, 3) mm -> (C, N, 3) mm in every camera's frame (one matrix product for all cameras)."""
        R2, t = self._R2t
        return (X @ R2 + t).reshape(X.shape[0], self.n, 3).transpose(1, 0, 2)

    def to_pixels(self, xn: np.ndarray) -> np.ndarray:
        """(C, N, 2) normalised -> (C, N, 2) undistorted px (skew ignored: zero in practice)."""
        return xn * self.f[:, None, :] + self.c[:, None, :]

    def in_volume(self, X: np.ndarray) -> np.ndarray:
        """(N, 3) mm -> (N,) bool: finite and inside the volume (everywhere when the rig has none)."""
        if self.volume is None:
            return finite_rows(X)
        # NaN compares False (silently): inside the volume implies finite
        return ((X >= self.volume[0]) & (X <= self.volume[1])).all(axis=1)
