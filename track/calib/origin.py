"""Placing the world of a wand calibration: origin, axes and floor.

A bundle adjustment fixes the cameras up to a rigid motion.  Three ways to choose it, in order
of preference:

* **L-frame**: 3-4 markers lying on the floor at known positions (``points_mm`` in the L-frame's
  own coordinates: origin, markers along +X, one along +Y; Z = X x Y points up).  The markers are
  triangulated with the calibrated cameras, identified by their distances, and the world becomes
  the L-frame's frame (rigid fit: the wand's scale is kept).
* **Floor board**: a calibration board lying on the floor, one image per camera (any subset);
  the world is the board frame with Z toward the cameras (up).
* **Default**: Z up along the mean of the cameras' "image up" vectors, X along the first camera's
  viewing direction made horizontal, the origin under the centre of the wand volume, at the height
  that puts the first camera at ``first_camera_height_mm``.

Each function returns ``T_new_old`` (4x4): new world coordinates from old ones; apply it with
:func:`transform_cameras`.
"""

from __future__ import annotations

import itertools

import numpy as np
from cagecap.core.errors import CalibrationError
from cagecap.core.geometry import CameraModel, fundamental_matrix, rodrigues_inv
from cagecap.track.calib.boards import Board
from cagecap.track.calib.extrinsics import TOWARD_CAMERAS, board_pose
from cagecap.track.calib.wand_init import triangulate
from scipy.optimize import linear_sum_assignment

DEFAULT_LFRAME_MM = ((0.0, 0.0, 0.0), (400.0, 0.0, 0.0), (800.0, 0.0, 0.0), (0.0, 600.0, 0.0))


def transform_cameras(cams: list[CameraModel | None], T_new_old: np.ndarray) -> list[CameraModel | None]:
    """Re-express camera poses in the new world: ``T_cam_new = T_cam_old @ inv(T_new_old)``."""
    Ti = np.linalg.inv(T_new_old)
    out: list[CameraModel | None] = []
    for c in cams:
        if c is None:
            out.append(None)
            continue
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = c.R, c.t
        Tn = T @ Ti
        out.append(c.with_extrinsics(rodrigues_inv(Tn[:3, :3]), Tn[:3, 3]))
    return out


def kabsch(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """(N, 3) A, (N, 3) B -> R, t with B ~ R A + t (rigid, proper rotation) and the RMS error (mm)."""
    ma, mb = A.mean(0), B.mean(0)
    U, _, Vt = np.linalg.svd((A - ma).T @ (B - mb))
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1, 1, d]) @ U.T
    t = mb - R @ ma
    rms = float(np.sqrt(np.mean(np.sum((A @ R.T + t - B) ** 2, axis=1))))
    return R, t, rms


def _T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _static_points(frames: list[np.ndarray], n: int) -> np.ndarray | None:
    """One camera's frames of (k, 2) px blobs -> (n, 2) px median positions of a static set of n blobs."""
    sets = [f for f in frames if f.shape[0] == n]
    if not sets:
        return None
    ref = sets[0]
    ordered = []
    for s in sets:
        _, col = linear_sum_assignment(np.linalg.norm(ref[:, None] - s[None], axis=2))
        ordered.append(s[col])
    return np.median(np.stack(ordered), axis=0)


def lframe_transform(cams: list[CameraModel | None], frames_xy: list[list[np.ndarray]],
                     points_mm: np.ndarray = np.asarray(DEFAULT_LFRAME_MM), max_rms_mm: float = 10.0,
                     ) -> tuple[np.ndarray, float, int]:
    """Cameras + per camera the frames' (k, 2) px blobs of a static L-frame -> (T_new_old, fit RMS mm, cameras used)."""
    P = np.asarray(points_mm, float).reshape(-1, 3)
    n = P.shape[0]
    if n not in (3, 4):
        raise CalibrationError(f"an L-frame has 3 or 4 markers, got {n}")
    obs = [None if c is None else _static_points(f, n) for c, f in zip(cams, frames_xy)]
    have = [i for i, o in enumerate(obs) if o is not None]
    if len(have) < 2:
        raise CalibrationError(f"the L-frame ({n} markers) was seen complete by {len(have)} camera(s); "
                               "need two or more (remove other reflective objects from the view)")
    # the pair with the widest baseline gives the least ambiguous epipolar matching
    centres = {i: cams[i].center for i in have}  # type: ignore[union-attr]
    a, b = max(itertools.combinations(have, 2), key=lambda p: np.linalg.norm(centres[p[0]] - centres[p[1]]))
    ca, cb = cams[a], cams[b]
    ua, ub = ca.undistort_points(obs[a]), cb.undistort_points(obs[b])  # type: ignore[union-attr,arg-type]
    F = fundamental_matrix(ca, cb)  # type: ignore[arg-type]
    ha, hb = np.hstack([ua, np.ones((n, 1))]), np.hstack([ub, np.ones((n, 1))])
    la = ha @ F.T
    cost = np.abs(hb @ la.T).T / np.linalg.norm(la[:, :2], axis=1)[:, None]   # (n_a, n_b) px
    ra, rb = linear_sum_assignment(cost)
    C = len(cams)
    xn = np.full((n, C, 2), np.nan)
    xn[ra, a] = ca.pixels_to_normalised(obs[a][ra])  # type: ignore[union-attr,index]
    xn[ra, b] = cb.pixels_to_normalised(obs[b][rb])  # type: ignore[union-attr,index]
    R = np.stack([c.R if c is not None else np.eye(3) for c in cams])
    t = np.stack([c.t if c is not None else np.zeros(3) for c in cams])
    use = np.array([c is not None for c in cams])
    X, _ = triangulate(xn, R, t, use)
    for i in have:
        if i in (a, b):
            continue
        proj = cams[i].project(X)  # type: ignore[union-attr]
        d = np.linalg.norm(proj[:, None] - obs[i][None], axis=2)  # type: ignore[index]
        r, c_ = linear_sum_assignment(d)
        if np.all(d[r, c_] < 5.0):
            xn[r, i] = cams[i].pixels_to_normalised(obs[i][c_])  # type: ignore[union-attr,index]
    X, nviews = triangulate(xn, R, t, use)
    best = None
    for perm in itertools.permutations(range(n)):
        Rk, tk, rms = kabsch(X[list(perm)], P)
        if best is None or rms < best[2]:
            best = (Rk, tk, rms)
    Rk, tk, rms = best  # type: ignore[misc]
    if rms > max_rms_mm:
        raise CalibrationError(f"the L-frame seen ({n} markers) does not match the given marker positions "
                               f"(best fit RMS {rms:.1f} mm > {max_rms_mm:g} mm): check --lframe-mm")
    return _T(Rk, tk), rms, int(np.min(nviews))


def floor_board_transform(cams: list[CameraModel | None], board: Board, images: dict[int, tuple[str, np.ndarray]]
                          ) -> tuple[np.ndarray, int]:
    """Cameras + {camera index: (name, image)} of a board on the floor -> (T_new_old, cameras used)."""
    Rs, ts = [], []
    for i, (name, img) in images.items():
        cam = cams[i]
        if cam is None:
            continue
        view = board.detect(img)
        if view is None:
            raise CalibrationError(f"{name}: the floor board {board.spec} is not visible in this image")
        T_cb = board_pose(cam, view)
        T_cw = _T(cam.R, cam.t)
        T_bw = np.linalg.inv(T_cb) @ T_cw
        Rs.append(T_bw[:3, :3])
        ts.append(T_bw[:3, 3])
    if not Rs:
        raise CalibrationError("no calibrated camera has a floor-board image")
    U, _, Vt = np.linalg.svd(np.sum(Rs, axis=0))
    R = U @ np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    T_bw = _T(R, np.mean(ts, axis=0))
    return _T(TOWARD_CAMERAS, np.zeros(3)) @ T_bw, len(Rs)


def default_transform(cams: list[CameraModel | None], points_mm: np.ndarray,
                      first_camera_height_mm: float = 2500.0) -> np.ndarray:
    """Cameras + (N, 3) mm wand points -> T_new_old: Z = mean camera up, origin under the volume centre."""
    used = [c for c in cams if c is not None]
    up = np.mean([-c.R[1] for c in used], axis=0)
    if np.linalg.norm(up) < 1e-6:
        raise CalibrationError("the cameras' up vectors cancel out: give an L-frame or a floor board")
    z = up / np.linalg.norm(up)
    fwd = used[0].R[2] - (used[0].R[2] @ z) * z
    if np.linalg.norm(fwd) < 1e-6:  # the first camera looks straight down: use its image x axis
        fwd = used[0].R[0] - (used[0].R[0] @ z) * z
    x = fwd / np.linalg.norm(fwd)
    y = np.cross(z, x)
    Rn = np.stack([x, y, z])
    pts = points_mm[~np.isnan(points_mm[:, 0])]
    centre = pts.mean(axis=0) if pts.size else np.mean([c.center for c in used], axis=0)
    tn = -Rn @ centre
    tn[2] += first_camera_height_mm - (Rn @ used[0].center + tn)[2]
    return _T(Rn, tn)
