"""Extrinsic calibration from board views: several cameras, each seeing a planar board in some views.

The world is the board frame of the first view (in key order) that every camera saw.  When no
view is shared by all cameras, poses are chained through the graph of cameras and board poses
(breadth-first from the board pose seen by the most cameras: a camera seeing a known board gets
its pose, a board seen by a known camera gets its pose), and then every camera pose and every
shared board pose are refined jointly by minimising the corners' reprojection error
(scipy least_squares, sparse Jacobian, Huber loss).  Intrinsics stay fixed here.

Views of different cameras are matched by their *key*: the frame number of a session image or
video frame, else the last group of digits in the file name (``left07.jpg`` and ``right07.jpg``
share key ``07``).
"""

from __future__ import annotations

import re
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from cagecap.core.errors import CalibrationError
from cagecap.core.geometry import CameraModel, rodrigues, rodrigues_inv
from cagecap.track.calib.boards import BoardView
from cagecap.track.calib.projection import block_sparsity, project_obs, rodrigues_batch, single_blas_thread
from scipy.optimize import least_squares

# up to this many unknowns the refinement takes dense exact trust-region steps (few iterations);
# above it the sparse pattern with lsmr keeps memory and time linear in the views
DENSE_MAX_PARAMS = 600

# world = board frame rotated 180 deg about X, so Z points toward the cameras (Z up for a floor board)
TOWARD_CAMERAS = np.diag([1.0, -1.0, -1.0])


def view_key(name: str) -> str:
    """``left07.jpg`` -> ``07``; ``cam0#000042`` -> ``000042``; a name without digits is its own key."""
    if "#" in name:
        return name.rsplit("#", 1)[1]
    digits = re.findall(r"\d+", Path(name).stem)
    return digits[-1] if digits else Path(name).stem


@dataclass
class CameraViews:
    """One camera's board views (key -> (name, view)) and its intrinsics."""

    id: str
    intrinsics: CameraModel
    views: dict[str, tuple[str, BoardView]]


@dataclass
class CameraFit:
    id: str
    camera: CameraModel            # with extrinsics, world mm
    observations: int              # board corners used
    rms_px: float
    points_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    residuals_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))


@dataclass
class ExtrinsicsResult:
    cameras: list[CameraFit]
    world_view: str                # key of the board pose that defines the world
    chained: bool                  # True when no board pose was seen by every camera
    shared_views: int              # board poses seen by two or more cameras
    rms_px: float
    warnings: list[str] = field(default_factory=list)


def _T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, np.asarray(t).reshape(3)
    return T


def _inv(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    return _T(R.T, -R.T @ t)


def board_pose(cam: CameraModel, view: BoardView) -> np.ndarray:
    """A board view -> (4, 4) T_cam_board (board mm -> camera mm), IPPE then Levenberg-Marquardt."""
    obj = view.obj.astype(np.float64)
    img = view.img.astype(np.float64).reshape(-1, 1, 2)
    flag = cv2.SOLVEPNP_IPPE if np.allclose(obj[:, 2], 0) else cv2.SOLVEPNP_ITERATIVE
    ok, rv, tv = cv2.solvePnP(obj, img, cam.K, cam.dist, flags=flag)
    if not ok:
        raise CalibrationError("solvePnP failed")
    rv, tv = cv2.solvePnPRefineLM(obj, img, cam.K, cam.dist, rv, tv)
    return _T(rodrigues(rv.reshape(3)), tv.reshape(3))


def calibrate_extrinsics(cams: list[CameraViews], toward_cameras: bool = True) -> ExtrinsicsResult:
    """Board views of C cameras -> every camera's pose in the world of one board pose."""
    if len(cams) < 2:
        raise CalibrationError("extrinsic calibration needs at least two cameras (--camera ID=GLOB twice)")
    for c in cams:
        if not c.views:
            raise CalibrationError(f"camera {c.id}: the board was found in none of its images")
    seen: dict[str, list[int]] = {}
    for ci, c in enumerate(cams):
        for k in c.views:
            seen.setdefault(k, []).append(ci)
    order = sorted(seen, key=lambda k: (len(k), k))
    full = [k for k in order if len(seen[k]) == len(cams)]
    world = full[0] if full else max(order, key=lambda k: len(seen[k]))
    poses = {(ci, k): board_pose(c.intrinsics, v) for ci, c in enumerate(cams) for k, (_, v) in c.views.items()}

    # breadth-first chaining over the bipartite graph cameras <-> board poses
    T_wb: dict[str, np.ndarray] = {world: _T(TOWARD_CAMERAS, np.zeros(3)) if toward_cameras else np.eye(4)}
    T_cw: dict[int, np.ndarray] = {}
    queue: deque[tuple[str, object]] = deque([("board", world)])
    while queue:
        kind, node = queue.popleft()
        if kind == "board":
            k = str(node)
            for ci in seen[k]:
                if ci not in T_cw:
                    T_cw[ci] = poses[(ci, k)] @ _inv(T_wb[k])
                    queue.append(("cam", ci))
        else:
            ci = int(node)  # type: ignore[call-overload]
            for k in cams[ci].views:
                if k not in T_wb:
                    T_wb[k] = _inv(T_cw[ci]) @ poses[(ci, k)]
                    queue.append(("board", k))
    lost = [cams[ci].id for ci in range(len(cams)) if ci not in T_cw]
    if lost:
        raise CalibrationError(f"camera(s) {', '.join(lost)} share no board view, directly or through other "
                               "cameras, with the rest: take views where the board is seen by them and another "
                               "camera at the same time")
    return _refine(cams, seen, world, T_wb, T_cw, chained=not full)


def _refine(cams: list[CameraViews], seen: dict[str, list[int]], world: str, T_wb: dict[str, np.ndarray],
            T_cw: dict[int, np.ndarray], chained: bool) -> ExtrinsicsResult:
    shared = [k for k in T_wb if len(seen[k]) >= 2 and k != world]
    bidx = {k: i for i, k in enumerate(shared)}
    cam_i, board_i, P, uv = [], [], [], []
    for ci, c in enumerate(cams):
        for k, (_, v) in c.views.items():
            if k != world and k not in bidx:
                continue  # a board pose only one camera saw says nothing about the others
            cam_i.append(np.full(v.count, ci))
            board_i.append(np.full(v.count, bidx.get(k, -1)))
            P.append(v.obj)
            uv.append(v.img)
    ci_a, bi_a = np.concatenate(cam_i), np.concatenate(board_i)
    P_a, uv_a = np.concatenate(P), np.concatenate(uv)
    C, B = len(cams), len(shared)
    Ks = np.stack([c.intrinsics.K for c in cams])
    D = max(c.intrinsics.dist.size for c in cams)
    dists = np.zeros((C, max(D, 5)))
    for i, c in enumerate(cams):
        dists[i, : c.intrinsics.dist.size] = c.intrinsics.dist
    T0_wb = _T(*_split(T_wb[world]))

    def pack() -> np.ndarray:
        x = [np.r_[rodrigues_inv(T_cw[i][:3, :3]), T_cw[i][:3, 3]] for i in range(C)]
        x += [np.r_[rodrigues_inv(T_wb[k][:3, :3]), T_wb[k][:3, 3]] for k in shared]
        return np.concatenate(x) if x else np.zeros(0)

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        cp = x[: 6 * C].reshape(C, 6)
        bp = x[6 * C:].reshape(B, 6)
        Rb = np.concatenate([rodrigues_batch(bp[:, :3]), T0_wb[None, :3, :3]])
        tb = np.concatenate([bp[:, 3:], T0_wb[None, :3, 3]])
        return rodrigues_batch(cp[:, :3]), cp[:, 3:], Rb, tb

    def residuals(x: np.ndarray) -> np.ndarray:
        Rc, tc, Rb, tb = unpack(x)
        Xw = np.einsum("nij,nj->ni", Rb[bi_a], P_a) + tb[bi_a]
        return (project_obs(Rc[ci_a], tc[ci_a], Xw, Ks[ci_a], dists[ci_a]) - uv_a).ravel()

    n = ci_a.size
    sp = block_sparsity(n, 6 * (C + B), [(ci_a, 6, 0), (np.where(bi_a >= 0, bi_a, -1), 6, 6 * C)])
    x0 = pack()
    # small problems (a few cameras and boards): a dense exact trust-region step converges in a few
    # iterations; large ones keep the sparse pattern and lsmr
    dense = x0.size <= DENSE_MAX_PARAMS
    with single_blas_thread():
        sol = least_squares(residuals, x0, jac_sparsity=None if dense else sp, loss="huber", f_scale=1.0,
                            x_scale="jac", method="trf", tr_solver="exact" if dense else "lsmr", xtol=1e-12,
                            ftol=1e-12, max_nfev=100)
    Rc, tc, _, _ = unpack(sol.x)
    r = residuals(sol.x).reshape(-1, 2)
    fits = []
    for i, c in enumerate(cams):
        m = ci_a == i
        rr = r[m]
        rms = float(np.sqrt(np.mean(np.sum(rr * rr, axis=1)))) if rr.size else float("nan")
        model = CameraModel(K=c.intrinsics.K, dist=c.intrinsics.dist, rvec=rodrigues_inv(Rc[i]), tvec=tc[i],
                            image_size=c.intrinsics.image_size)
        fits.append(CameraFit(c.id, model, int(m.sum()), rms, uv_a[m], rr))
    total = float(np.sqrt(np.mean(np.sum(r * r, axis=1))))
    warnings = []
    if chained:
        warnings.append(f"no board pose was seen by all {len(cams)} cameras: poses were chained through "
                        f"{len(shared)} shared board pose(s) and refined jointly")
    for f in fits:
        if f.rms_px > 1.0:
            warnings.append(f"camera {f.id}: RMS {f.rms_px:.2f} px after refinement is high "
                            "(wrong intrinsics or views not simultaneous?)")
    return ExtrinsicsResult(fits, world, chained, len(shared) + 1, total, warnings)


def _split(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return T[:3, :3], T[:3, 3]
