"""The wand bundle-adjustment problem: residuals and their analytic sparse Jacobian.

Parameters (full layout): per camera ``[rvec(3), tvec(3)]`` (+ ``[focal scale, dcx, dcy, dk1, dk2]``
when intrinsics are refined), then per wand frame ``[centre(3), a, b]`` where the wand direction is
``Q_f @ normalise([a, b, 1])`` (``Q_f`` from the initial direction, so a = b = 0 at the start and
the chart never reaches its singularity).  ``free`` selects the columns being solved (the
reference camera's pose is fixed).  Observations are kept sorted by camera so that every camera
is one contiguous slice: projection is one matrix product per camera, not a gather per point.
"""

from __future__ import annotations

import numpy as np
from cagecap.core.geometry import rodrigues
from cagecap.track.calib.projection import distort, project_camera_jac, right_jacobian_so3
from scipy.sparse import csr_matrix

N_INTR = 5  # focal scale, cx, cy, k1, k2 (deltas)


def frame_basis(d: np.ndarray) -> np.ndarray:
    """(G, 3) directions -> (G, 3, 3) rotations Q with Q @ [0, 0, 1] = d / |d|."""
    z = d / np.linalg.norm(d, axis=1, keepdims=True)
    helper = np.where(np.abs(z[:, [0]]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    x = np.cross(helper, z)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=2)


class WandProblem:
    """Residuals (2N,) px and Jacobian (2N, free columns) of N marker observations."""

    def __init__(self, of: np.ndarray, oc: np.ndarray, om: np.ndarray, uv: np.ndarray, n_cams: int,
                 n_frames: int, offsets_mm: np.ndarray, Q: np.ndarray, K0: np.ndarray, dist0: np.ndarray,
                 refine_intrinsics: bool, free: np.ndarray):
        order = np.argsort(oc, kind="stable")
        self.order = order                       # position in the caller's arrays of each sorted row
        self.of, self.oc, self.om, self.uv = of[order], oc[order], om[order], uv[order]
        self.C, self.G = n_cams, n_frames
        self.ncam = 6 + (N_INTR if refine_intrinsics else 0)
        self.refine = refine_intrinsics
        self.off = np.asarray(offsets_mm, float)
        self.Q, self.K0, self.dist0 = Q, K0, dist0
        self.free = free
        bounds = np.searchsorted(self.oc, np.arange(n_cams + 1))
        self.slices = [slice(int(bounds[c]), int(bounds[c + 1])) for c in range(n_cams)]
        self._structure()

    # ------------------------------------------------------------------ parameters
    def split(self, x_full: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        C, n = self.C, self.ncam
        return x_full[: C * n].reshape(C, n), x_full[C * n:].reshape(self.G, 5)

    def camera(self, cp: np.ndarray, c: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """-> R, t, K, dist of camera c."""
        K = self.K0[c].copy()
        dist = self.dist0[c].copy()
        if self.refine:
            K[0, :2] *= 1 + cp[c, 6]
            K[1, 1] *= 1 + cp[c, 6]
            K[0, 2] += cp[c, 7]
            K[1, 2] += cp[c, 8]
            dist[0] += cp[c, 9]
            dist[1] += cp[c, 10]
        return rodrigues(cp[c, :3]), cp[c, 3:6], K, dist

    def directions(self, wp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """-> (G, 3) unit wand directions and (G, 3, 2) their derivative by (a, b)."""
        v = np.concatenate([wp[:, 3:5], np.ones((wp.shape[0], 1))], axis=1)
        nv = np.linalg.norm(v, axis=1)
        n = v / nv[:, None]
        dn = (np.eye(3)[None] - n[:, :, None] * n[:, None, :]) / nv[:, None, None]   # (G, 3, 3)
        d = np.einsum("gij,gj->gi", self.Q, n)
        dd = np.einsum("gij,gjk->gik", self.Q, dn[:, :, :2])
        return d, dd

    def markers(self, wp: np.ndarray) -> np.ndarray:
        """(G, 5) wand parameters -> (G, M, 3) mm marker positions."""
        d, _ = self.directions(wp)
        return wp[:, None, :3] + self.off[None, :, None] * d[:, None, :]

    # ------------------------------------------------------------------ residuals and Jacobian
    def residuals(self, x_full: np.ndarray) -> np.ndarray:
        cp, wp = self.split(x_full)
        d, _ = self.directions(wp)
        X = wp[self.of, :3] + self.off[self.om, None] * d[self.of]
        out = np.empty((self.of.size, 2))
        for c, sl in enumerate(self.slices):
            if sl.start == sl.stop:
                continue
            R, t, K, dist = self.camera(cp, c)
            Xc = X[sl] @ R.T + t
            z = np.maximum(Xc[:, 2:3], 1e-6)  # behind the camera: large but finite residuals
            xd = distort(Xc[:, :2] / z, dist)
            out[sl, 0] = K[0, 0] * xd[:, 0] + K[0, 1] * xd[:, 1] + K[0, 2]
            out[sl, 1] = K[1, 1] * xd[:, 1] + K[1, 2]
        return (out - self.uv).ravel()

    def _structure(self) -> None:
        """Column index of every Jacobian entry, row-major (CSR order), and the free-column map."""
        N, n = self.of.size, self.ncam
        cam_cols = self.oc[:, None] * n + np.arange(n)[None]                        # (N, ncam)
        frame_cols = self.C * n + self.of[:, None] * 5 + np.arange(5)[None]          # (N, 5)
        cols = np.concatenate([cam_cols, frame_cols], axis=1)                        # (N, ncam + 5)
        cols = np.repeat(cols[:, None, :], 2, axis=1).reshape(-1)                    # rows 2i, 2i+1
        col_map = np.cumsum(self.free) - 1
        col_map[~self.free] = -1
        mapped = col_map[cols]
        self._keep = mapped >= 0
        self._indices = mapped[self._keep].astype(np.int32)
        per_row = self._keep.reshape(2 * N, n + 5).sum(axis=1)
        self._indptr = np.concatenate([[0], np.cumsum(per_row)]).astype(np.int64)
        self.n_free = int(self.free.sum())

    def jacobian(self, x_full: np.ndarray) -> csr_matrix:
        cp, wp = self.split(x_full)
        d, dd = self.directions(wp)
        X = wp[self.of, :3] + self.off[self.om, None] * d[self.of]
        N, n = self.of.size, self.ncam
        V = np.zeros((N, 2, n + 5))
        for c, sl in enumerate(self.slices):
            if sl.start == sl.stop:
                continue
            R, t, K, dist = self.camera(cp, c)
            Xw = X[sl]
            _, J, Ji = project_camera_jac(Xw @ R.T + t, K, dist)
            JR = J @ R                                                                # d px / d X world
            V[sl, :, 0:3] = np.cross(Xw[:, None, :], JR) @ right_jacobian_so3(cp[c, :3])
            V[sl, :, 3:6] = J
            if self.refine:
                Ji[:, :, 0] /= 1 + cp[c, 6]  # derivative by the scale factor, not by the scaled focal
                V[sl, :, 6:6 + N_INTR] = Ji
            V[sl, :, n:n + 3] = JR
            V[sl, :, n + 3:n + 5] = np.einsum("nij,njk->nik", JR, dd[self.of[sl]]) * self.off[self.om[sl], None, None]
        data = V.reshape(-1)[self._keep]
        return csr_matrix((data, self._indices, self._indptr), shape=(2 * N, self.n_free))
