"""Rigid bodies: a prop, a tool or a drone carrying 3 or more markers, with a 6-DoF pose per frame.

A :class:`RigidBodyDef` is a name, the labels of its K markers and their reference positions
(K, 3) mm in the body frame, whose origin is the markers' centroid.  Per frame the pose is the
closed-form least-squares rigid transform (Kabsch / Umeyama without scale) from the reference to the
markers seen that frame: ``x_world = R @ x_body + t``.  With missing markers the pose uses the
markers that are seen (3 or more); fewer than 3 gives no pose.  :func:`solve_poses` is vectorised
over frames: one batched SVD.

In an actor model file the bodies are a top-level ``rigid_bodies:`` list::

    rigid_bodies:
    - name: box
      markers: [box1, box2, box3, box4]
      reference_mm: [[x, y, z], ...]   # one row per marker, body frame, mm

Not here: how a body is found in a take (model building) or defined from one (rigid_cli.py).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from cagecap.core.errors import ConfigError

MIN_MARKERS = 3  # a rigid pose needs 3 non-collinear points


@dataclass(frozen=True, eq=False)
class RigidBodyDef:
    """One rigid body: ``name``, marker ``labels`` (K,), ``reference_mm`` (K, 3) in the body frame."""

    name: str
    labels: tuple[str, ...]
    reference_mm: np.ndarray

    def __post_init__(self) -> None:
        ref = np.asarray(self.reference_mm, dtype=np.float64)
        if not self.name:
            raise ConfigError("rigid body: name must be non-empty")
        if ref.ndim != 2 or ref.shape[1] != 3 or ref.shape[0] != len(self.labels):
            raise ConfigError(f"rigid body {self.name!r}: reference_mm must be ({len(self.labels)}, 3), "
                              f"got {ref.shape}")
        if len(self.labels) < MIN_MARKERS:
            raise ConfigError(f"rigid body {self.name!r}: needs at least {MIN_MARKERS} markers, "
                              f"got {len(self.labels)}")
        if len(set(self.labels)) != len(self.labels):
            raise ConfigError(f"rigid body {self.name!r}: marker labels must be unique")
        if not np.all(np.isfinite(ref)):
            raise ConfigError(f"rigid body {self.name!r}: reference_mm must be finite")
        object.__setattr__(self, "reference_mm", ref)

    @property
    def n_markers(self) -> int:
        return len(self.labels)

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "markers": list(self.labels),
                "reference_mm": [[round(float(v), 3) for v in row] for row in self.reference_mm]}

    @classmethod
    def from_dict(cls, raw: Any, where: str = "rigid_bodies[0]") -> RigidBodyDef:
        """A ``{name, markers, reference_mm}`` mapping -> the body; errors name the key."""
        if not isinstance(raw, Mapping):
            raise ConfigError(f"{where}: expected a mapping with name, markers, reference_mm")
        extra = sorted(set(raw) - {"name", "markers", "reference_mm"})
        if extra:
            raise ConfigError(f"{where}: unknown key(s) {', '.join(map(str, extra))}")
        for key in ("name", "markers", "reference_mm"):
            if key not in raw:
                raise ConfigError(f"{where}.{key}: missing")
        name = raw["name"]
        if not isinstance(name, str) or not name:
            raise ConfigError(f"{where}.name: expected a non-empty string, got {name!r}")
        markers = raw["markers"]
        if not isinstance(markers, list) or not all(isinstance(m, str) and m for m in markers):
            raise ConfigError(f"{where}.markers: expected a list of marker labels")
        try:
            ref = np.asarray(raw["reference_mm"], dtype=np.float64)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}.reference_mm: expected a list of [x, y, z] rows (mm)") from None
        if ref.ndim != 2 or ref.shape != (len(markers), 3):
            raise ConfigError(f"{where}.reference_mm: expected {len(markers)} rows of [x, y, z], got shape "
                              f"{ref.shape}")
        try:
            return cls(name, tuple(markers), ref)
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc.problems[0] if exc.problems else exc}") from None

    @classmethod
    def from_points(cls, name: str, labels: Sequence[str], points_mm: np.ndarray) -> RigidBodyDef:
        """(F, K, 3) or (K, 3) mm observed marker positions (NaN = missing) -> a body whose reference
        is their per-marker mean, centred.  Frames are first aligned to the first complete frame so a
        body that moved during the take still gets its shape, not a smear."""
        X = np.asarray(points_mm, dtype=np.float64)
        if X.ndim == 2:
            X = X[None]
        if X.ndim != 3 or X.shape[1:] != (len(labels), 3):
            raise ConfigError(f"rigid body {name!r}: expected ({len(labels)}, 3) points per frame, got {X.shape[1:]}")
        full = np.all(np.isfinite(X), axis=(1, 2))
        if not full.any():
            raise ConfigError(f"rigid body {name!r}: no frame sees all of {', '.join(labels)}")
        ref = X[np.flatnonzero(full)[0]]
        ref = ref - ref.mean(axis=0)
        for _ in range(2):  # align every frame to the current reference, average, re-centre
            R, t, _, ok = solve_poses(ref, X)
            back = np.einsum("fji,fkj->fki", R[ok], X[ok] - t[ok, None, :])      # R^T (x - t)
            ref = np.nanmean(back, axis=0)
            ref = ref - ref.mean(axis=0)
        return cls(name, tuple(labels), ref)


def rigid_bodies_from_list(raw: Any, source: str | None = None) -> tuple[RigidBodyDef, ...]:
    """The ``rigid_bodies:`` list of a model file -> bodies (names unique)."""
    if raw is None:
        return ()
    if not isinstance(raw, list):
        raise ConfigError("rigid_bodies: expected a list of {name, markers, reference_mm}", source)
    out = []
    try:
        for i, r in enumerate(raw):
            out.append(RigidBodyDef.from_dict(r, f"rigid_bodies[{i}]"))
    except ConfigError as exc:
        raise ConfigError(exc.problems, source) from None
    names = [b.name for b in out]
    if len(set(names)) != len(names):
        raise ConfigError("rigid_bodies: names must be unique", source)
    return tuple(out)


def solve_poses(reference: np.ndarray, observed: np.ndarray, min_markers: int = MIN_MARKERS
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(K, 3) mm body-frame reference, (F, K, 3) mm observed (NaN = missing) ->
    R (F, 3, 3) body -> world, t (F, 3) mm, residual (F,) mm RMS over the seen markers, ok (F,) bool.

    Closed form per frame (Kabsch): centre both point sets on the seen markers' centroids, SVD of
    the 3x3 cross-covariance, a sign fix so R is a rotation, not a reflection.  Frames with fewer than
    ``min_markers`` seen markers, or seen markers that are (nearly) collinear, get ok False, R = I,
    t = NaN and residual NaN.
    """
    ref = np.asarray(reference, dtype=np.float64)
    X = np.asarray(observed, dtype=np.float64)
    if X.ndim == 2:
        X = X[None]
    F, K = X.shape[:2]
    seen = np.all(np.isfinite(X), axis=2)                                      # (F, K)
    n = seen.sum(axis=1)
    w = seen.astype(np.float64)
    Xz = np.where(seen[..., None], X, 0.0)
    nn = np.maximum(n, 1)[:, None]
    cx = Xz.sum(axis=1) / nn                                                    # (F, 3)
    cr = (w[..., None] * ref[None]).sum(axis=1) / nn
    A = (ref[None] - cr[:, None]) * w[..., None]                                # (F, K, 3)
    B = (Xz - cx[:, None]) * w[..., None]
    H = np.einsum("fki,fkj->fij", A, B)                                         # (F, 3, 3)
    U, S, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.einsum("fij,fjk->fik", U, Vt)))
    d = np.where(d == 0, 1.0, d)
    D = np.ones((F, 3))
    D[:, 2] = d
    R = np.einsum("fji,fj,fkj->fik", Vt, D, U)                                  # V diag(D) U^T
    t = cx - np.einsum("fij,fj->fi", R, cr)
    # a pose needs the seen reference markers to span a plane (second singular value of the spread)
    _, Sr, _ = np.linalg.svd(A)
    planar = Sr[:, 1] > 1e-3 * np.maximum(Sr[:, 0], 1e-12)
    ok = (n >= min_markers) & planar
    pred = np.einsum("fij,kj->fki", R, ref) + t[:, None]
    err = np.where(seen, np.sum((pred - Xz) ** 2, axis=2), 0.0)
    resid = np.sqrt(err.sum(axis=1) / nn[:, 0])
    R[~ok] = np.eye(3)
    t[~ok] = np.nan
    resid = np.where(ok, resid, np.nan)
    return R, t, resid, ok


def ray_information(X: np.ndarray, cams: np.ndarray, P: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(K, 3) mm triangulated points, (K, C) bool the cameras that measured each, P (C, 3, 4)
    normalised cameras, f (C, 2) px focal lengths -> (K, 3, 3) each point's information matrix
    (inverse covariance, up to the blob noise's scale): ``sum_c J_c^T diag(f_c^2) J_c`` over its
    cameras, J_c the Jacobian of its normalised projection.  A point seen by 2 cameras is known
    well across their rays and poorly along them; one seen by 5, well in every direction."""
    X = np.asarray(X, dtype=np.float64).reshape(-1, 3)
    m = np.asarray(cams, bool).reshape(X.shape[0], -1)
    Rc = P[:, :, :3]                                                           # (C, 3, 3)
    Xc = np.einsum("cij,kj->kci", Rc, X) + P[None, :, :, 3]                    # (K, C, 3)
    z = np.where(m, Xc[..., 2], 1.0)
    uv = Xc[..., :2] / z[..., None]
    # d(uv)/dX = [[1, 0, -u], [0, 1, -v]] R_c / z, each row scaled by the focal length (px)
    A = np.zeros(uv.shape[:2] + (2, 3))
    A[..., 0, 0] = A[..., 1, 1] = 1.0
    A[..., 0, 2], A[..., 1, 2] = -uv[..., 0], -uv[..., 1]
    J = np.einsum("kcab,cbj->kcaj", A, Rc) * (f[None, :, :, None] / z[..., None, None])
    J = np.where(m[..., None, None], J, 0.0)
    return np.einsum("kcai,kcaj->kij", J, J)


def refine_pose(reference: np.ndarray, observed: np.ndarray, info: np.ndarray, R: np.ndarray, t: np.ndarray,
                iterations: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """The pose that fits the observed points by their information matrices: minimises
    ``sum_k e_k^T W_k e_k``, ``e_k = R r_k + t - x_k``, by Gauss-Newton from (R, t) (the closed
    form), the rotation updated about the body's origin (2 steps: within 0.0004 deg of converged
    on the generated box).  (K, 3) reference, (K, 3) observed (NaN = missing), (K, 3, 3) W ->
    R (3, 3), t (3,); the start pose back when the normal equations are singular (too few
    informative points) or a step is not a small correction (> 0.1 rad or > 10 mm)."""
    seen = np.all(np.isfinite(observed), axis=1)
    r, x, W = reference[seen], observed[seen], info[seen]
    R0, t0 = R, t
    for _ in range(iterations):
        q = r @ R.T                                                            # (n, 3) turned offsets
        e = q + t - x
        # J_k = [-[q_k]x, I]: d e / d (omega, dt)
        Jw = np.zeros((q.shape[0], 3, 3))
        Jw[:, 0, 1], Jw[:, 0, 2], Jw[:, 1, 2] = q[:, 2], -q[:, 1], q[:, 0]
        Jw[:, 1, 0], Jw[:, 2, 0], Jw[:, 2, 1] = -q[:, 2], q[:, 1], -q[:, 0]
        J = np.concatenate([Jw, np.broadcast_to(np.eye(3), Jw.shape)], axis=2)  # (n, 3, 6)
        WJ = W @ J
        H = np.einsum("kai,kaj->ij", J, WJ)
        g = np.einsum("kai,ka->i", WJ, e)
        try:
            dx = -np.linalg.solve(H, g)
        except np.linalg.LinAlgError:
            return R0, t0
        if not (np.all(np.isfinite(dx)) and dx[:3] @ dx[:3] <= 0.01 and dx[3:] @ dx[3:] <= 100.0):
            return R0, t0
        w = dx[:3]
        th = float(np.linalg.norm(w))
        K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]]) / max(th, 1e-300)
        R = (np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * (K @ K)) @ R
        t = t + dx[3:]
    return R, t


def quaternions(R: np.ndarray) -> np.ndarray:
    """(F, 3, 3) rotations -> (F, 4) unit quaternions (w, x, y, z), w >= 0 (Shepperd's method)."""
    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    tr = np.einsum("fii->f", R)
    diag = np.stack([tr, R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]], axis=1)
    k = np.argmax(diag, axis=1)
    q = np.empty((R.shape[0], 4))
    # one branch per largest component keeps the square root away from zero
    for case in range(4):
        s = k == case
        if not s.any():
            continue
        r = R[s]
        if case == 0:
            w = np.sqrt(np.maximum(1.0 + tr[s], 0.0)) * 2
            q[s] = np.stack([0.25 * w, (r[:, 2, 1] - r[:, 1, 2]) / w, (r[:, 0, 2] - r[:, 2, 0]) / w,
                             (r[:, 1, 0] - r[:, 0, 1]) / w], axis=1)
        else:
            i = case - 1
            j, m = (i + 1) % 3, (i + 2) % 3
            v = np.sqrt(np.maximum(1.0 + r[:, i, i] - r[:, j, j] - r[:, m, m], 0.0)) * 2
            qq = np.empty((r.shape[0], 4))
            qq[:, 0] = (r[:, m, j] - r[:, j, m]) / v
            qq[:, 1 + i] = 0.25 * v
            qq[:, 1 + j] = (r[:, j, i] + r[:, i, j]) / v
            qq[:, 1 + m] = (r[:, m, i] + r[:, i, m]) / v
            q[s] = qq
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1.0
    return q


def quaternion_matrix(q: np.ndarray) -> np.ndarray:
    """(F, 4) quaternions (w, x, y, z) -> (F, 3, 3) rotations."""
    q = np.asarray(q, dtype=np.float64).reshape(-1, 4)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=1)], axis=1)


@dataclass(frozen=True)
class RigidPoses:
    """One frame's poses of B bodies: names (B,), R (B, 3, 3), t (B, 3) mm, residual (B,) mm,
    ok (B,) bool (False: too few markers seen, no pose), seen (B,) markers used."""

    names: tuple[str, ...]
    R: np.ndarray
    t: np.ndarray
    residual: np.ndarray
    ok: np.ndarray
    seen: np.ndarray
