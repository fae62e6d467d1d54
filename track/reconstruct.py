"""Correspondence and 3D reconstruction of markers from the 2D blobs of C cameras (method.md section 4).

:class:`CameraSet` holds the calibrated cameras as stacked arrays (normalised projections,
focal lengths, pairwise fundamental matrices on undistorted pixels).  :func:`reconstruct` finds
which blobs belong to one marker: epipolar search (a candidate in camera j lies within
``epipolar_px`` of the epipolar line of a blob of camera i), triangulation of every candidate
pair, reprojection into all other cameras where the nearest blob within ``reprojection_px``
joins the point, re-triangulation from all its blobs with outlier rejection, then a greedy
one-blob-one-marker selection that prefers points with more cameras and lower residuals.
The guard ``min_support`` (>= 3 cameras, or 2 for the binocular step) keeps false
correspondences out.  Any number of cameras works; all inner work is array code.

Not here: the triangulation formulas (track.triangulate), tracking over time (track.tracking).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from cagecap.core.geometry import _UNDISTORT_MAX_ITER, CameraModel, fundamental_matrix, undistort_normalised
from cagecap.track.config import TrackerConfig
from cagecap.track.ptv import finite_rows
from cagecap.track.triangulate import (
    dlt,
    dlt_gn_errors,
    dlt_inhomogeneous,
    dlt_linear,
    gn_constants,
    hartley_sturm,
    midpoint_multi,
    refine_lm,
    refine_lm_errors,
    reprojection_errors,
)
from scipy.spatial import cKDTree

_NORMALISE_EPS = 1e-12  # undistortion of blobs converged (normalised units: 1e-9 px at f = 1000 px)
_BIG_N = 400  # above this many blobs, candidate pairs are built per primary camera (memory)
_DENSE_MAX = 200_000  # up to this many query-point distances a brute-force array beats KD trees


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
        d12 = np.array([m._d12 for m in models], dtype=np.float64).reshape(C, 12)  # type: ignore[attr-defined]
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
                k1, k2, k3 = coef[0], coef[1], coef[4]
                # radial only: x = x0 s, y = y0 s with one factor s per point, so iterate on s
                # (OpenCV's fixed point written for the factor: the same root, fewer operations),
                # to 1e-12 (1e-9 px): far below the blobs' noise, and a third fewer iterations
                rho0 = x0 * x0 + y0 * y0
                l1 = np.abs(x0) + np.abs(y0)
                sc = np.ones_like(x0)
                cubic = 4 in used
                for i in range(_UNDISTORT_MAX_ITER):
                    R = rho0 * sc
                    R *= sc
                    poly = (k3 * R + k2) if cubic else k2 * R
                    if cubic:
                        poly *= R
                    poly += k1
                    poly *= R
                    poly += 1.0
                    sn = 1.0 / poly
                    check = i % 3 == 2
                    if check:
                        step = np.fmax.reduce(np.abs(sn - sc) * l1)  # NaN-ignoring, without nanmax's checks
                    sc = sn
                    if check and not step > _NORMALISE_EPS:
                        break
                x0, y0 = x0 * sc, y0 * sc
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
    def gn_consts(self) -> tuple[np.ndarray, ...]:
        """The per-camera constants of :func:`track.triangulate.dlt_gn_errors` (computed once)."""
        return gn_constants(self.P)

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


def triangulate_obs(cams: CameraSet, cfg: TrackerConfig, x: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(C, M, 2) normalised, (C, M) mask -> (M, 3) mm with the configured methods.

    Points with exactly two views use ``cfg.two_view``; the others ``cfg.triangulation``."""
    M = mask.shape[1]
    X = np.full((M, 3), np.nan)
    if M == 0:
        return X
    n = mask.sum(axis=0)
    two = n == 2
    many = n > 2
    for sel, method in ((two, cfg.two_view), (many, cfg.triangulation)):
        if not sel.any():
            continue
        xs, ms = x[:, sel], mask[:, sel]
        if method == "hartley_sturm":
            X[sel] = _hartley_sturm_pairs(cams, xs, ms)
        elif method == "midpoint":
            X[sel] = midpoint_multi(cams.P, xs, ms)
        else:
            if method == "dlt_lm":  # LM reaches the same optimum from the cheaper linear start
                X[sel] = refine_lm(cams.P, cams.f, xs, ms, dlt_inhomogeneous(cams.P, xs, ms), cfg.lm_iterations)
            else:
                X[sel] = dlt(cams.P, xs, ms)
    return X


def _hartley_sturm_pairs(cams: CameraSet, x: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Two-view points (exactly two True per column) -> (M, 3) mm, all camera pairs in one batch."""
    M = mask.shape[1]
    idx = np.argsort(~mask, axis=0, kind="stable")[:2]  # the two camera indices per point
    ci, cj = idx[0], idx[1]
    cols = np.arange(M)
    up = cams.to_pixels(x)
    y1, y2 = hartley_sturm(cams.F[ci, cj], up[ci, cols], up[cj, cols])
    xs = np.full_like(x, np.nan)
    xs[ci, cols] = (y1 - cams.c[ci]) / cams.f[ci]
    xs[cj, cols] = (y2 - cams.c[cj]) / cams.f[cj]
    return dlt(cams.P, xs, mask)


def _pair_candidates(cams: CameraSet, fb: FrameBlobs, avail: np.ndarray, eps_px: float,
                     fresh: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Epipolar candidate pairs among the available blobs ((n,) bool) -> (E,) cam_a, blob_a, cam_b,
    blob_b (cam_a < cam_b).

    With ``fresh`` ((n,) bool), only pairs with at least one fresh blob (the others were paired
    already and explained nothing)."""
    sel = np.flatnonzero(avail)
    cam_ids = fb.cam[sel]
    blob_ids = fb.slot[sel]
    N = cam_ids.size
    empty = np.zeros(0, np.int64)
    if N < 2:
        return empty, empty, empty, empty
    h = fb.uph[sel]
    # every blob's epipolar line in every camera, once (N, C, 3): x_b^T F[ca, cb] x_a = 0
    fwd = (cams.F[cam_ids] @ h[:, None, :, None])[..., 0]  # line of blob a in image j
    bwd = (h[:, None, None, :] @ cams.F[:, cam_ids].transpose(1, 0, 2, 3))[..., 0, :]  # of blob b in image i
    fr = None if fresh is None else fresh[sel]
    if fr is not None and int(fr.sum()) * N <= _BIG_N * _BIG_N:  # else the full search (a superset)
        return _fresh_pairs(cam_ids, blob_ids, h, fwd, bwd, fr, eps_px)
    chunks = [np.arange(N)] if N <= _BIG_N else [np.flatnonzero(cam_ids == k) for k in range(cams.n)]
    out = []
    for a_idx in chunks:
        b_idx = np.arange(N)
        ca, cb = cam_ids[a_idx], cam_ids[b_idx]
        # pairs (a, b) with cam_a < cam_b only
        valid = ca[:, None] < cb[None, :]
        if not valid.any():
            continue
        lines = fwd[a_idx[:, None], cb[None, :]]  # (A, B, 3)
        hb = h[b_idx]
        num = np.abs(lines[..., 0] * hb[:, 0] + lines[..., 1] * hb[:, 1] + lines[..., 2])
        with np.errstate(invalid="ignore", divide="ignore"):
            d_ab = num / np.hypot(lines[..., 0], lines[..., 1])
            back = bwd[b_idx[None, :], ca[:, None]]  # lines of b in image a
            d_ba = num / np.hypot(back[..., 0], back[..., 1])
        good = valid & (np.maximum(d_ab, d_ba) <= eps_px)
        ia, ib = np.nonzero(good)
        out.append((a_idx[ia], b_idx[ib]))
    if not out:
        return empty, empty, empty, empty
    A = np.concatenate([o[0] for o in out])
    B = np.concatenate([o[1] for o in out])
    return cam_ids[A], blob_ids[A], cam_ids[B], blob_ids[B]


def _fresh_pairs(cam_ids: np.ndarray, blob_ids: np.ndarray, h: np.ndarray, fwd: np.ndarray, bwd: np.ndarray,
                 fresh: np.ndarray, eps_px: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_pair_candidates` for the pairs of a fresh blob only: the same test on (F, N) instead of (N, N)."""
    a_idx = np.flatnonzero(fresh)
    b_idx = np.arange(cam_ids.size)
    ca, cb = cam_ids[a_idx][:, None], cam_ids[None, :]
    first = ca < cb
    # each pair once: (fresh, any) with the fresh blob's camera first, or (any, fresh) from a stale blob
    valid = (ca != cb) & (first | ~fresh[None, :])
    lo = np.where(first, a_idx[:, None], b_idx[None, :])
    hi = np.where(first, b_idx[None, :], a_idx[:, None])
    lines = fwd[lo, cam_ids[hi]]  # (F, N, 3) line of the first blob in the second one's image
    hb = h[hi]
    num = np.abs(lines[..., 0] * hb[..., 0] + lines[..., 1] * hb[..., 1] + lines[..., 2])
    with np.errstate(invalid="ignore", divide="ignore"):
        d_ab = num / np.hypot(lines[..., 0], lines[..., 1])
        back = bwd[hi, cam_ids[lo]]
        d_ba = num / np.hypot(back[..., 0], back[..., 1])
    good = valid & (np.maximum(d_ab, d_ba) <= eps_px)
    A, B = lo[good], hi[good]
    order = np.lexsort((B, A))  # the order of the full search
    A, B = A[order], B[order]
    return cam_ids[A], blob_ids[A], cam_ids[B], blob_ids[B]


def reconstruct(cams: CameraSet, cfg: TrackerConfig, xn: list[np.ndarray] | FrameBlobs,
                avail: list[np.ndarray] | np.ndarray | None = None, min_support: int | None = None,
                near: tuple[np.ndarray, np.ndarray] | None = None,
                fresh: list[np.ndarray] | np.ndarray | None = None) -> Points:
    """Per-camera (N_c, 2) normalised blobs (or the frame's :class:`FrameBlobs`) -> new :class:`Points`.

    ``avail`` (per camera (N_c,) bool, or flat (n,) with FrameBlobs): the blobs that may be used.
    Every available blob is used by at most one point; points have >= ``min_support`` cameras
    (default ``cfg.min_cameras``) and every observation within ``cfg.reprojection_px``.  With
    ``near`` = ((U, 3) mm, (U,) mm radii), points with fewer than ``cfg.min_cameras`` cameras are
    kept only within a radius of one of those positions (the binocular step of tracking).  With
    ``fresh`` (like ``avail``), only points seeded by a pair with a fresh blob are sought.
    """
    C = cams.n
    fb = xn if isinstance(xn, FrameBlobs) else FrameBlobs.of(xn, cams)
    min_support = cfg.min_cameras if min_support is None else min_support
    av = fb.flat(avail)
    fr = None if fresh is None else fb.flat(fresh)
    ca, ba, cb, bb = _pair_candidates(cams, fb, av, cfg.epipolar_px, fr)
    E = ca.size
    if E == 0:
        return Points.empty(C)
    # two-view seeds (linear; refined after the other cameras joined)
    obs = np.full((C, E), -1, np.int64)
    obs[ca, np.arange(E)] = ba
    obs[cb, np.arange(E)] = bb
    x, mask = gather(fb, obs)
    X = dlt_linear(cams.P, x, mask, cams.gn_consts)
    keep = cams.in_volume(X)
    obs, X = obs[:, keep], X[keep]
    if X.shape[0] == 0:
        return Points.empty(C)
    # reprojection into every camera: the nearest available blob within the bound joins
    join_px = cfg.reprojection_px + cfg.epipolar_px  # seeds are two-view points: be generous once
    obs = _join(cams, fb, av, X, obs, join_px)
    sup = (obs >= 0).sum(axis=0)
    keep = sup >= min_support
    if near is not None and min_support < cfg.min_cameras:
        # weak (few-camera) candidates are only wanted close to where a lost track is expected
        weak = keep & (sup < cfg.min_cameras)
        if np.count_nonzero(weak):
            ok_w = np.zeros(int(weak.sum()), bool)
            if near[0].shape[0]:
                d, i = nearest(X[weak], near[0])
                ok_w = d <= near[1][np.minimum(i, near[0].shape[0] - 1)]
            keep[np.flatnonzero(weak)[~ok_w]] = False
    if not np.count_nonzero(keep):
        return Points.empty(C)
    obs = obs[:, keep]
    X, obs, res, settled = _refine_settled(cams, cfg, fb, obs, final=False)
    ok = ((obs >= 0).sum(axis=0) >= min_support) & cams.in_volume(X)
    X, obs, res, settled = X[ok], obs[:, ok], res[ok], settled[ok]
    if X.shape[0] == 0:
        return Points.empty(C)
    before = obs.copy()  # _select takes blobs away from points in place
    sel = _select(obs, res, fb.offs, min_support)
    X, obs, res = X[sel], obs[:, sel], res[sel]
    # blobs may have been dropped from a point during selection: final re-triangulation (of
    # those points only when it would change nothing else: per-point results do not depend on
    # the batch)
    redo = (np.ones(sel.size, bool) if not _final_is_screen(cfg)
            else ~(settled[sel] & (obs == before[:, sel]).all(axis=0)))
    n_redo = np.count_nonzero(redo)
    if n_redo == redo.size:
        X, obs, res = _refine(cams, cfg, fb, obs)
    elif n_redo:
        X[redo], obs[:, redo], res[redo] = _refine(cams, cfg, fb, obs[:, redo])
    ok = (obs >= 0).sum(axis=0) >= min_support
    return Points(X[ok], obs[:, ok], res[ok])


def _join(cams: CameraSet, fb: FrameBlobs, avail: np.ndarray, X: np.ndarray, obs: np.ndarray,
          radius_px: float) -> np.ndarray:
    """(M, 3) points, (C, M) observations -> the same with, where a camera has none, the nearest
    available blob ((n,) bool) within ``radius_px`` of the point's projection."""
    proj_n = cams.camera_coords(X)
    z = proj_n[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = proj_n[..., :2] / z[..., None] * cams.f[:, None, :] + cams.c[:, None, :]
    obs = obs.copy()
    todo = (obs < 0) & (z > 0)
    pad = fb.pad_up
    if pad.shape[1] == 0:
        return obs
    if np.count_nonzero(avail) < avail.size:
        pad = pad.copy()
        gone = ~avail
        pad[fb.cam[gone], fb.slot[gone]] = np.nan
    if todo.size * pad.shape[1] <= _DENSE_MAX:
        # few points (the usual case after tracking): one brute-force distance array beats a
        # KD tree per camera (its build costs more than the whole search)
        d = dense_distances(uv, pad)
        d[np.isnan(d)] = np.inf
        best = np.argmin(d, axis=2)
        dmin = d.min(axis=2)
        hit = todo & (dmin <= radius_px)
        obs[hit] = best[hit]
        return obs
    for k in range(cams.n):
        lo, hi = int(fb.offs[k]), int(fb.offs[k + 1])
        ids = np.flatnonzero(avail[lo:hi])
        if ids.size == 0 or not todo[k].any():
            continue
        d, i = cKDTree(fb.up_flat[lo:hi][ids]).query(uv[k, todo[k]], k=1, distance_upper_bound=radius_px)
        hit = np.isfinite(d)
        t_idx = np.flatnonzero(todo[k])[hit]
        obs[k, t_idx] = ids[i[hit]]
    return obs


def nearest(q: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M, D) queries, (N, D) points (N >= 1) -> (M,) distance to the nearest point, (M,) its index.

    A brute-force distance array for small sets (a KD tree's build costs more than the search)."""
    if q.shape[0] * pts.shape[0] > _DENSE_MAX:
        d, i = cKDTree(pts).query(q, k=1)
        return d, i
    diff = q[:, None, :] - pts[None, :, :]
    d2 = (diff * diff).sum(axis=2)
    i = np.argmin(d2, axis=1)
    return np.sqrt(d2[np.arange(q.shape[0]), i]), i


def dense_distances(q: np.ndarray, pad: np.ndarray) -> np.ndarray:
    """(C, M, 2) query px, (C, N, 2) points (NaN padded) -> (C, M, N) distances px (NaN: no point)."""
    dx = q[:, :, None, 0] - pad[:, None, :, 0]
    dy = q[:, :, None, 1] - pad[:, None, :, 1]
    return np.sqrt(dx * dx + dy * dy)


def _screen_errors(cams: CameraSet, cfg: TrackerConfig, x: np.ndarray,
                   mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """:func:`_screen` -> (M, 3) mm, the (C, M) px reprojection errors at them and the (M, 3, 3)
    Gauss-Newton normal matrices of the fit (None with LM iterations)."""
    if cfg.lm_iterations <= 1:  # one Gauss-Newton step from the linear start
        X, err, JTJ = dlt_gn_errors(cams.P, cams.f, x, mask, normal=True, consts=cams.gn_consts)
        return X, err, JTJ
    X0 = dlt_inhomogeneous(cams.P, x, mask)
    X, err = refine_lm_errors(cams.P, cams.f, x, mask, X0, max(1, cfg.lm_iterations))
    return X, err, None


def _screen(cams: CameraSet, cfg: TrackerConfig, x: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """DLT + LM, whatever the configured methods: the triangulation used to judge observations."""
    if cfg.lm_iterations <= 1:
        return dlt_gn_errors(cams.P, cams.f, x, mask, consts=cams.gn_consts)[0]
    return refine_lm(cams.P, cams.f, x, mask, dlt_inhomogeneous(cams.P, x, mask), max(1, cfg.lm_iterations))


def _leave_one_out(cams: CameraSet, cfg: TrackerConfig, x: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(C, S, 2), (C, S) -> (C, S) px: each view's error against the point triangulated without it (0 elsewhere)."""
    C, S = mask.shape
    out = np.zeros((C, S))
    for c in range(C):
        sub = np.flatnonzero(mask[c])
        if sub.size == 0:
            continue
        m = mask[:, sub].copy()
        m[c] = False
        Xc = _screen(cams, cfg, x[:, sub], m)
        e = reprojection_errors(cams.P[c:c + 1], cams.f[c:c + 1], x[c:c + 1, sub], mask[c:c + 1, sub], Xc)[0]
        out[c, sub] = np.where(np.isfinite(e), e, 1e6)
    return out


def _refine(cams: CameraSet, cfg: TrackerConfig, xn: list[np.ndarray] | FrameBlobs, obs: np.ndarray,
            final: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(C, M) observations -> X (M, 3) mm, obs with outliers removed (-1), residual (M,) RMS px.

    Triangulates from all observations, drops the worst one while it exceeds the bound (twice at
    most, never below two views) and re-triangulates those points; ``final`` applies the
    configured triangulation methods to the result.  Points left with an observation over the
    bound, or fewer than two, lose all observations (obs column all -1, residual inf).
    """
    return _refine_settled(cams, cfg, xn, obs, final)[:3]


def refine_with_normal(cams: CameraSet, cfg: TrackerConfig, xn: list[np.ndarray] | FrameBlobs,
                       obs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """:func:`_refine` and the (M, 3, 3) Gauss-Newton normal matrices J^T J (px^2 / mm^2) of the
    final fits (None when the configured methods do not end with that fit), to add a prior with
    :func:`track.triangulate.prior_from_normal`."""
    X, obs, res, _, normal = _refine_settled(cams, cfg, xn, obs, True, with_normal=True)
    return X, obs, res, normal


def _final_is_screen(cfg: TrackerConfig) -> bool:
    """The final pass of :func:`_refine` does nothing beyond its screening one (the defaults)."""
    return (not cfg.leave_one_out and cfg.two_view == "dlt_lm" and cfg.triangulation == "dlt_lm"
            and cfg.lm_iterations >= 1)


def _refine_settled(cams: CameraSet, cfg: TrackerConfig, xn: list[np.ndarray] | FrameBlobs, obs: np.ndarray,
                    final: bool = True, with_normal: bool = False) -> tuple:
    """:func:`_refine` and (M,) bool "settled": refining the result again would not change it
    (its last outlier test passed; False where the two rounds ran out with this point still bad);
    ``with_normal``: and the normal matrices of :func:`refine_with_normal`."""
    obs = obs.copy()
    M = obs.shape[1]
    settled = np.ones(M, bool)
    x, mask = gather(xn, obs)
    X, err, normal = _screen_errors(cams, cfg, x, mask)
    cols = np.arange(M)
    n = np.add.reduce(mask.view(np.uint8), axis=0, dtype=np.int64)
    # observed errors (inf where the fit failed), -1 where not observed
    err_f = np.where(mask, err, -1.0)
    err_f[np.isnan(err_f)] = np.inf
    changed = False
    for rnd in range(2):
        if M == 0:
            break
        worst = err_f.argmax(axis=0)
        w = err_f[worst, cols]
        # relative test: a merged or wrong blob stands out against the other views' residuals
        e2 = np.minimum(err_f, 1e6)
        e2 *= e2
        e2[~mask] = 0.0
        with np.errstate(invalid="ignore", divide="ignore"):
            rest = np.sqrt((e2.sum(axis=0) - w * w) / np.maximum(n - 1, 1))
        rel = np.maximum(cfg.outlier_floor_px, cfg.outlier_ratio * rest)
        bad = ((w > cfg.reprojection_px) | (w > rel)) & (n > 2)
        # the least-squares fit spreads one bad view over all: where the worst view is above the
        # floor, judge each view against the fit without it (leave one out)
        if final and cfg.leave_one_out:
            sus = np.flatnonzero(~bad & (n > 3) & (w > cfg.outlier_floor_px))
            if sus.size:
                loo = _leave_one_out(cams, cfg, x[:, sus], mask[:, sus])
                lw = np.argmax(loo, axis=0)
                lv = loo[lw, np.arange(sus.size)]
                srt = np.sort(loo, axis=0)
                second = srt[-2] if srt.shape[0] >= 2 else np.zeros(sus.size)
                hit = (lv > cfg.reprojection_px) | (lv > np.maximum(2 * cfg.outlier_floor_px,
                                                                      cfg.outlier_ratio * second))
                bad[sus[hit]] = True
                worst[sus[hit]] = lw[hit]
        if not np.count_nonzero(bad):
            break
        if rnd == 1:
            settled = ~bad  # re-screened but not tested again
        sub = cols[bad]
        mask[worst[bad], sub] = False
        obs[worst[bad], sub] = -1
        n[sub] -= 1
        X[sub], err_s, normal_sub = _screen_errors(cams, cfg, x[:, sub], mask[:, sub])
        if normal is not None and normal_sub is not None:
            normal[sub] = normal_sub
        ef = np.where(mask[:, sub], err_s, -1.0)
        ef[np.isnan(ef)] = np.inf
        err_f[:, sub] = ef
        changed = True
    if final and M:
        redo = np.zeros(M, bool)
        if cfg.two_view != "dlt_lm":
            redo |= n == 2
        if cfg.triangulation != "dlt_lm" or cfg.lm_iterations < 1:
            redo |= n > 2
        if np.count_nonzero(redo):
            X[redo] = triangulate_obs(cams, cfg, x[:, redo], mask[:, redo])
            e = reprojection_errors(cams.P, cams.f, x[:, redo], mask[:, redo], X[redo])
            e = np.where(mask[:, redo], e, -1.0)
            e[np.isnan(e)] = np.inf
            err_f[:, redo] = e
            normal = None
            changed = True
    err = np.maximum(err_f, 0.0)  # 0 where not observed
    with np.errstate(invalid="ignore", divide="ignore"):
        res = np.sqrt((err * err).sum(axis=0) / n)
    wmax = err.max(axis=0, initial=0.0) if changed or M == 0 else np.maximum(w, 0.0)
    bad = (n < 2) | (wmax > cfg.reprojection_px) | ~np.isfinite(res)
    obs[:, bad] = -1
    res[bad] = np.inf
    if with_normal:
        return X, obs, res, settled, normal
    return X, obs, res, settled


def _select(obs: np.ndarray, res: np.ndarray, offsets: np.ndarray, min_support: int) -> np.ndarray:
    """(C, K) observations, (K,) residuals, (C + 1,) flat blob offsets per camera -> indices of
    points that share no blob (greedy by quality)."""
    C, K = obs.shape
    gid = np.where(obs >= 0, obs + offsets[:C, None], -1)  # global blob id per observation
    support = (gid >= 0).sum(axis=0)
    score = support * 1000.0 - np.minimum(res, 999.0)  # more cameras first, then lower residual
    alive = support >= min_support
    chosen: list[np.ndarray] = []
    used = np.zeros(int(offsets[-1]) + 1, bool)
    while np.count_nonzero(alive):
        cand = np.flatnonzero(alive)
        g = gid[:, cand]
        best_score = np.full(used.size, -np.inf)
        valid = g >= 0
        cam_idx, col = np.nonzero(valid)
        np.maximum.at(best_score, g[cam_idx, col], score[cand[col]])
        # a point wins when it is the best for every one of its blobs (ties: lowest index)
        is_best = np.ones(cand.size, bool)
        worse = score[cand[col]] < best_score[g[cam_idx, col]]
        is_best[np.unique(col[worse])] = False
        win = cand[is_best]
        # among exact ties for a blob keep only the first
        gw = gid[:, win]
        flat = gw[gw >= 0]
        owner = np.broadcast_to(np.arange(win.size), gw.shape)[gw >= 0]
        first = np.full(used.size, win.size, np.int64)
        np.minimum.at(first, flat, owner)
        lose = np.zeros(win.size, bool)
        lose[owner[first[flat] != owner]] = True
        win = win[~lose]
        if win.size == 0:
            break
        chosen.append(win)
        gw = gid[:, win]
        used[gw[gw >= 0]] = True
        alive[win] = False
        # the rest lose the blobs just taken; those left with too few cameras are out
        taken = (gid >= 0) & used[np.maximum(gid, 0)]
        taken[:, ~alive] = False  # the winners keep their blobs
        gid[taken] = -1
        obs[taken] = -1
        support = (gid >= 0).sum(axis=0)
        score = support * 1000.0 - np.minimum(res, 999.0)
        alive &= support >= min_support
    return np.concatenate(chosen) if chosen else np.zeros(0, np.int64)
