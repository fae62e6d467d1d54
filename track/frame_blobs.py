"""One frame's blobs of all cameras in flat arrays, and the points reconstructed from them.

:class:`FrameBlobs` is built once per frame (undistorted in one pass by the camera group) and
shared by every stage of reconstruction and tracking; :class:`Points` is what reconstruction
returns; :func:`gather` picks the observations of points out of a frame's blobs.

Not here: the cameras (core.cameras), which blobs belong together (track.correspondence).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from cagecap.core.cameras import NORMALISE_EPS, CameraSet
from cagecap.track import kernels


@dataclass(frozen=True)
class Points:
    """Reconstructed points: X (M, 3) mm, obs (C, M) blob index or -1, residual (M,) RMS px."""

    X: np.ndarray
    obs: np.ndarray
    residual: np.ndarray

    @property
    def support(self) -> np.ndarray:
        return (self.obs >= 0).sum(axis=0)

    @classmethod
    def empty(cls, n_cams: int) -> Points:
        return cls(np.zeros((0, 3)), np.zeros((n_cams, 0), np.int64), np.zeros(0))


@dataclass(frozen=True, eq=False)
class FrameBlobs:
    """One frame's blobs of all C cameras in flat arrays (built once per frame, shared by every stage).

    ``xn_flat`` (n + 1, 2) normalised and ``up_flat`` (n + 1, 2) undistorted px coordinates of the n
    blobs, cameras one after another, with a NaN row at index n: what a missing observation
    (-1) gathers.  ``offs`` (C + 1,) is where each camera's blobs start, ``cam`` (n,) the camera of
    each blob, ``slot`` (n,) its index within its camera.
    """

    xn_flat: np.ndarray
    up_flat: np.ndarray
    offs: np.ndarray
    cam: np.ndarray
    slot: np.ndarray

    @classmethod
    def of(cls, xn: list[np.ndarray], cams: CameraSet) -> FrameBlobs:
        """Per camera (N_c, 2) normalised blobs of the cameras ``cams``."""
        xf, offs = _flat_with_nan(xn)
        return cls._build(cams, xf, offs)

    @classmethod
    def from_px(cls, cams: CameraSet, uv: list[np.ndarray] | np.ndarray, sizes: list[int] | None = None) -> FrameBlobs:
        """Raw (distorted) px blobs, per camera (N_c, 2) or flat (n, 2) with per-camera ``sizes``,
        undistorted in one pass (:meth:`CameraSet.normalise_flat`)."""
        if sizes is None:
            assert isinstance(uv, list)
            sizes = [u.shape[0] for u in uv]
            flat = np.concatenate(uv).reshape(-1, 2) if sum(sizes) else np.zeros((0, 2))
        else:
            flat = np.asarray(uv).reshape(-1, 2)
        n = flat.shape[0]
        offs = np.zeros(len(sizes) + 1, np.int64)
        np.cumsum(sizes, out=offs[1:])
        if kernels.ready() and len(sizes) == cams.n:  # one compiled pass (the same numbers)
            k = kernels.frame_px(cams, flat, offs, NORMALISE_EPS)
            if k is not None:
                return cls(k[0], k[1], offs, k[2], k[3])
        xf = np.empty((n + 1, 2))
        if n:
            xf[:n] = cams.normalise_flat(flat, np.repeat(np.arange(len(sizes)), sizes))
        xf[n] = np.nan
        return cls._build(cams, xf, offs)

    @classmethod
    def _build(cls, cams: CameraSet, xf: np.ndarray, offs: np.ndarray) -> FrameBlobs:
        """(n + 1, 2) normalised rows ending in the NaN row, (C + 1,) offsets -> the frame's blobs."""
        n = xf.shape[0] - 1
        cam = np.repeat(np.arange(offs.size - 1), np.diff(offs))
        uf = np.empty_like(xf)
        np.multiply(xf[:n], cams.f[cam], out=uf[:n])
        uf[:n] += cams.c[cam]
        uf[n] = np.nan
        return cls(xf, uf, offs, cam, np.arange(n) - offs[cam])

    @property
    def n(self) -> int:
        return int(self.cam.size)

    @property
    def n_cams(self) -> int:
        return int(self.offs.size - 1)

    @cached_property
    def sizes(self) -> list[int]:
        return np.diff(self.offs).tolist()

    @cached_property
    def xn(self) -> list[np.ndarray]:
        """Per camera (N_c, 2) views of the normalised coordinates."""
        return [self.xn_flat[a:b] for a, b in zip(self.offs[:-1].tolist(), self.offs[1:].tolist())]

    @cached_property
    def up(self) -> list[np.ndarray]:
        """Per camera (N_c, 2) views of the undistorted px coordinates."""
        return [self.up_flat[a:b] for a, b in zip(self.offs[:-1].tolist(), self.offs[1:].tolist())]

    @cached_property
    def pad_up(self) -> np.ndarray:
        """(C, max N_c, 2) undistorted px, NaN where a camera has fewer blobs."""
        width = max(self.sizes, default=0)
        out = np.full((self.n_cams * width, 2), np.nan)
        out[self.cam * width + self.slot] = self.up_flat[:self.n]
        return out.reshape(self.n_cams, width, 2)

    @cached_property
    def uph(self) -> np.ndarray:
        """(n, 3) homogeneous undistorted px."""
        out = np.ones((self.n, 3))
        out[:, :2] = self.up_flat[:self.n]
        return out

    def index(self, obs: np.ndarray) -> np.ndarray:
        """(C, M) blob index per camera (-1 none) -> (C, M) flat index (n: the NaN row)."""
        return np.where(obs >= 0, obs + self.offs[:-1, None], self.n)

    def flat(self, per_cam: list[np.ndarray] | np.ndarray | None, default: bool = True) -> np.ndarray:
        """Per camera (N_c,) bool (or already flat (n,), or None: ``default``) -> (n,) bool."""
        if per_cam is None:
            return np.full(self.n, default)
        if isinstance(per_cam, np.ndarray):
            return per_cam
        return np.concatenate(per_cam) if self.n else np.zeros(0, bool)


def _flat_with_nan(xn: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Per camera (N_c, 2) -> (n + 1, 2) all cameras' rows then a NaN row, (C + 1,) offsets."""
    sizes = [x.shape[0] for x in xn]
    n = sum(sizes)
    flat = np.empty((n + 1, 2))
    if n:
        np.concatenate([x.reshape(-1, 2) for x in xn], out=flat[:n])
    flat[n] = np.nan
    offs = np.zeros(len(xn) + 1, np.int64)
    np.cumsum(sizes, out=offs[1:])
    return flat, offs


def gather(xn: list[np.ndarray] | FrameBlobs, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-camera (N_c, 2) arrays (or a frame's :class:`FrameBlobs`), (C, M) blob indices
    -> (C, M, 2) normalised coordinates (NaN where none), (C, M) mask."""
    if isinstance(xn, FrameBlobs):
        return xn.xn_flat[xn.index(obs)], obs >= 0
    flat, offs = _flat_with_nan(xn)
    return flat[np.where(obs >= 0, obs + offs[:-1, None], flat.shape[0] - 1)], obs >= 0
