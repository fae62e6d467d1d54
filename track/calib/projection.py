"""Batched pinhole + OpenCV distortion projection for least-squares problems, one row per observation.

Unlike :class:`core.geometry.CameraModel` (one camera, many points) these functions take
per-observation parameter arrays so that a whole bundle-adjustment residual is one numpy
expression.  Conventions as everywhere: ``Xc = R X + t``, rvec Rodrigues, dist OpenCV order.
"""

from __future__ import annotations

import contextlib

import numpy as np


def single_blas_thread() -> contextlib.AbstractContextManager:
    """Limit BLAS to one thread for a block: on a loaded 2-core machine OpenBLAS threads contend on
    the small dense products of least_squares (measured 2-10x slower); no-op without threadpoolctl."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return contextlib.nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


def rodrigues_batch(rvec: np.ndarray) -> np.ndarray:
    """(N, 3) Rodrigues vectors -> (N, 3, 3) rotation matrices."""
    rvec = np.asarray(rvec, dtype=np.float64).reshape(-1, 3)
    theta = np.linalg.norm(rvec, axis=1)
    small = theta < 1e-12
    k = rvec / np.where(small, 1.0, theta)[:, None]
    K = np.zeros((rvec.shape[0], 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 0] = -k[:, 2], k[:, 1], k[:, 2]
    K[:, 1, 2], K[:, 2, 0], K[:, 2, 1] = -k[:, 0], -k[:, 1], k[:, 0]
    s = np.sin(theta)[:, None, None]
    c = (1 - np.cos(theta))[:, None, None]
    R = np.eye(3)[None] + s * K + c * (K @ K)
    # first order for tiny angles keeps the finite-difference Jacobian right near the identity
    R[small] = np.eye(3)[None] + _skew_batch(rvec[small])
    return R


def _skew_batch(v: np.ndarray) -> np.ndarray:
    S = np.zeros((v.shape[0], 3, 3))
    S[:, 0, 1], S[:, 0, 2], S[:, 1, 0] = -v[:, 2], v[:, 1], v[:, 2]
    S[:, 1, 2], S[:, 2, 0], S[:, 2, 1] = -v[:, 0], -v[:, 1], v[:, 0]
    return S


def distort(xn: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """(N, 2) ideal normalised, (N, D) or (D,) OpenCV coefficients (D <= 8) -> (N, 2) distorted normalised."""
    d = np.zeros((xn.shape[0], 8))
    dist = np.asarray(dist, dtype=np.float64)
    dist = np.broadcast_to(dist, (xn.shape[0], dist.shape[-1]))
    n = min(8, dist.shape[1])
    d[:, :n] = dist[:, :n]
    k1, k2, p1, p2, k3, k4, k5, k6 = d.T
    x, y = xn[:, 0], xn[:, 1]
    r2 = x * x + y * y
    r4 = r2 * r2
    radial = (1 + k1 * r2 + k2 * r4 + k3 * r4 * r2) / (1 + k4 * r2 + k5 * r4 + k6 * r4 * r2)
    xy2 = 2 * x * y
    return np.stack([x * radial + p1 * xy2 + p2 * (r2 + 2 * x * x),
                     y * radial + p1 * (r2 + 2 * y * y) + p2 * xy2], axis=1)


def project_obs(R: np.ndarray, t: np.ndarray, X: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Per observation: (N, 3, 3) R, (N, 3) t mm, (N, 3) X mm, (N, 3, 3) or (3, 3) K, (N, D) dist -> (N, 2) px."""
    Xc = np.einsum("nij,nj->ni", R, X) + t
    z = Xc[:, 2:3]
    # points behind the camera get a large but finite residual instead of NaN (least_squares needs finite)
    z = np.where(z > 1e-6, z, 1e-6)
    xd = distort(Xc[:, :2] / z, dist)
    K = np.broadcast_to(K, (X.shape[0], 3, 3))
    u = K[:, 0, 0] * xd[:, 0] + K[:, 0, 1] * xd[:, 1] + K[:, 0, 2]
    v = K[:, 1, 1] * xd[:, 1] + K[:, 1, 2]
    return np.stack([u, v], axis=1)


def block_sparsity(n_obs: int, n_cols: int, blocks: list[tuple[np.ndarray, int, int]], rows_per_obs: int = 2):
    """Jacobian pattern: the rows of observation i depend on block ``idx[i]`` of each parameter group.

    ``blocks`` lists ``(idx (n_obs,) int, block_size, column_offset)``; idx < 0 means "no such block"
    (a fixed parameter).  Returns a scipy CSR matrix (rows_per_obs * n_obs, n_cols) of ones.
    """
    from scipy.sparse import csr_matrix

    rows_l, cols_l = [], []
    obs = np.arange(n_obs)
    for idx, size, offset in blocks:
        ok = idx >= 0
        o, b = obs[ok], idx[ok]
        for r in range(rows_per_obs):
            for k in range(size):
                rows_l.append(o * rows_per_obs + r)
                cols_l.append(offset + b * size + k)
    rows = np.concatenate(rows_l) if rows_l else np.zeros(0, np.int64)
    cols = np.concatenate(cols_l) if cols_l else np.zeros(0, np.int64)
    return csr_matrix((np.ones(rows.size), (rows, cols)), shape=(rows_per_obs * n_obs, n_cols))


def right_jacobian_so3(rvec: np.ndarray) -> np.ndarray:
    """(3,) Rodrigues vector -> (3, 3) right Jacobian J_r: R(r + d) ~ R(r) Exp(J_r d)."""
    r = np.asarray(rvec, dtype=np.float64).reshape(3)
    th = float(np.linalg.norm(r))
    S = _skew_batch(r[None])[0]
    if th < 1e-8:
        return np.eye(3) - 0.5 * S
    return np.eye(3) - (1 - np.cos(th)) / th ** 2 * S + (th - np.sin(th)) / th ** 3 * (S @ S)


def project_camera_jac(Xc: np.ndarray, K: np.ndarray, dist: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One camera: (N, 3) camera-frame mm, (3, 3) K, (D,) dist (D <= 8) ->
    (N, 2) px, (N, 2, 3) d px / d Xc, (N, 2, 5) d px / d (focal scale, cx, cy, k1, k2)."""
    d = np.zeros(8)
    d[: min(8, dist.size)] = dist[:8]
    k1, k2, p1, p2, k3, k4, k5, k6 = d
    z = np.maximum(Xc[:, 2], 1e-6)
    x, y = Xc[:, 0] / z, Xc[:, 1] / z
    r2 = x * x + y * y
    num = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    den = 1 + r2 * (k4 + r2 * (k5 + r2 * k6))
    radial = num / den
    dnum = k1 + r2 * (2 * k2 + 3 * k3 * r2)
    dden = k4 + r2 * (2 * k5 + 3 * k6 * r2)
    drad = (dnum * den - num * dden) / (den * den)          # d radial / d r2
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    fx, s, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    uv = np.stack([fx * xd + s * yd + cx, fy * yd + cy], axis=1)
    # d(xd, yd) / d(x, y)
    a11 = radial + 2 * x * x * drad + 2 * p1 * y + 6 * p2 * x
    a12 = 2 * x * y * drad + 2 * p1 * x + 2 * p2 * y
    a22 = radial + 2 * y * y * drad + 6 * p1 * y + 2 * p2 * x
    # d(u, v) / d(x, y) = Kp @ A
    b11, b12 = fx * a11 + s * a12, fx * a12 + s * a22
    b21, b22 = fy * a12, fy * a22
    iz = 1 / z
    J = np.empty((Xc.shape[0], 2, 3))
    J[:, 0, 0], J[:, 0, 1], J[:, 0, 2] = b11 * iz, b12 * iz, -(b11 * x + b12 * y) * iz
    J[:, 1, 0], J[:, 1, 1], J[:, 1, 2] = b21 * iz, b22 * iz, -(b21 * x + b22 * y) * iz
    Ji = np.zeros((Xc.shape[0], 2, 5))
    Ji[:, 0, 0], Ji[:, 1, 0] = fx * xd + s * yd, fy * yd       # focal scale (fx, fy and skew together)
    Ji[:, 0, 1] = 1.0
    Ji[:, 1, 2] = 1.0
    for j, rr in ((3, r2 / den), (4, r2 * r2 / den)):           # k1, k2
        Ji[:, 0, j] = (fx * x + s * y) * rr
        Ji[:, 1, j] = fy * y * rr
    return uv, J, Ji
