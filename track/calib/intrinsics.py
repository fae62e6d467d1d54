"""Intrinsic calibration (Zhang's method through OpenCV) with outlier-view rejection and a coverage check.

:func:`detect_views` finds the board in every image; :func:`calibrate_intrinsics` runs
``cv2.calibrateCameraExtended`` on the views, drops the worst view while its RMS error exceeds
``reject_ratio`` x the median view error (and ``reject_floor_px``), and reports how much of the image
the board covered.  Not here: writing files (camfile) and drawing (report).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import cv2
import numpy as np
from cagecap.core.errors import CalibrationError
from cagecap.core.geometry import CameraModel
from cagecap.track.calib.boards import Board, BoardView
from cagecap.track.calib.sources import image_size
from tqdm import tqdm

# name -> (OpenCV flags, number of coefficients written)
DIST_MODELS: dict[str, tuple[int, int]] = {
    "radial": (cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_K3, 5),      # k1, k2
    "radial3": (cv2.CALIB_ZERO_TANGENT_DIST, 5),                         # k1, k2, k3
    "standard": (0, 5),                                                  # k1, k2, p1, p2, k3
    "rational": (cv2.CALIB_RATIONAL_MODEL, 8),                           # + k4, k5, k6
}
CORNER_NAMES = ("top-left", "top-right", "bottom-left", "bottom-right")


@dataclass(frozen=True)
class IntrinsicsOptions:
    model: str = "standard"
    fix_aspect_ratio: bool = False
    fix_principal_point: bool = False
    reject_ratio: float = 3.0       # a view is an outlier above this many times the median view error
    reject_floor_px: float = 0.3    # ... and above this absolute RMS
    min_views: int = 5
    corner_region: float = 0.15     # an image corner is "reached" when a board corner lies in this fraction


@dataclass(frozen=True)
class ViewError:
    name: str
    error_px: float       # RMS reprojection error of the view's corners
    corners: int
    reason: str = ""      # why a view was rejected


@dataclass(frozen=True)
class Coverage:
    cells_fraction: float              # fraction of an 8x8 grid over the image holding a corner
    corners_missing: tuple[str, ...]   # image corners the board never reached


@dataclass
class IntrinsicsResult:
    camera: CameraModel                 # K, dist, image_size (no extrinsics)
    rms_px: float
    used: list[ViewError]
    rejected: list[ViewError]
    coverage: Coverage
    warnings: list[str] = field(default_factory=list)
    points_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))     # (N, 2) detected corners
    residuals_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (N, 2) projected - detected

    def to_dict(self, board: Board, model: str) -> dict:
        w, h = self.camera.image_size or (0, 0)
        return {
            "image_size": [w, h], "K": self.camera.K, "dist": self.camera.dist, "rms_px": self.rms_px,
            "model": model, "board": board.spec,
            "views_used": [{"name": v.name, "error_px": v.error_px, "corners": v.corners} for v in self.used],
            "views_rejected": [{"name": v.name, "error_px": v.error_px, "reason": v.reason}
                               for v in self.rejected],
            "coverage": {"cells_fraction": self.coverage.cells_fraction,
                         "corners_missing": list(self.coverage.corners_missing)},
            "warnings": list(self.warnings),
        }


def detect_views(board: Board, images: Iterable[tuple[str, np.ndarray]], what: str = "",
                 progress: bool = True) -> tuple[list[tuple[str, BoardView]], list[str], tuple[int, int] | None]:
    """(name, image) pairs -> (views with the board, names without it, image size (w, h))."""
    views: list[tuple[str, BoardView]] = []
    missing: list[str] = []
    size: tuple[int, int] | None = None
    first = ""
    for name, img in tqdm(images, desc=f"finding {board.kind} {what}".rstrip(), unit="img", disable=not progress,
                          leave=False):
        s = image_size(img)
        if size is None:
            size, first = s, name
        elif s != size:
            raise CalibrationError(f"{name}: image is {s[0]}x{s[1]} but {first} is {size[0]}x{size[1]}; "
                                   "one calibration needs images of one size")
        v = board.detect(img)
        if v is None:
            missing.append(name)
        else:
            views.append((name, v))
    return views, missing, size


def _flags(opt: IntrinsicsOptions) -> int:
    if opt.model not in DIST_MODELS:
        raise CalibrationError(f"unknown distortion model {opt.model!r} (choose {', '.join(DIST_MODELS)})")
    flags = DIST_MODELS[opt.model][0]
    if opt.fix_aspect_ratio:
        flags |= cv2.CALIB_FIX_ASPECT_RATIO
    if opt.fix_principal_point:
        flags |= cv2.CALIB_FIX_PRINCIPAL_POINT
    return flags


def _calibrate(views: list[BoardView], size: tuple[int, int], flags: int, ncoef: int
               ) -> tuple[CameraModel, list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    obj = [v.obj.astype(np.float32) for v in views]
    img = [v.img.astype(np.float32).reshape(-1, 1, 2) for v in views]
    f0 = float(max(size))  # a sane start for planar targets (OpenCV's own init is fine too)
    K0 = np.array([[f0, 0, (size[0] - 1) / 2], [0, f0, (size[1] - 1) / 2], [0, 0, 1]])
    try:
        _, K, dist, rvecs, tvecs, *_ = cv2.calibrateCameraExtended(
            obj, img, size, K0, np.zeros(ncoef), flags=flags,
            criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12))
    except cv2.error as exc:
        raise CalibrationError(f"OpenCV calibration failed: {exc.err}") from exc
    cam = CameraModel(K=K, dist=np.asarray(dist).reshape(-1)[:ncoef], image_size=size)
    residuals = []
    for v, rv, tv in zip(views, rvecs, tvecs):
        proj = cam.with_extrinsics(np.asarray(rv).reshape(3), np.asarray(tv).reshape(3)).project(v.obj)
        residuals.append(proj - v.img)
    return cam, list(rvecs), list(tvecs), residuals


def coverage(points: np.ndarray, size: tuple[int, int], region: float = 0.15) -> Coverage:
    """(N, 2) px corners -> fraction of 8x8 cells hit and the image corners never reached."""
    w, h = size
    if points.size == 0:
        return Coverage(0.0, CORNER_NAMES)
    gx = np.clip((points[:, 0] / w * 8).astype(int), 0, 7)
    gy = np.clip((points[:, 1] / h * 8).astype(int), 0, 7)
    cells = np.zeros((8, 8), bool)
    cells[gy, gx] = True
    left, right = points[:, 0] < region * w, points[:, 0] > (1 - region) * w
    top, bottom = points[:, 1] < region * h, points[:, 1] > (1 - region) * h
    hit = (np.any(left & top), np.any(right & top), np.any(left & bottom), np.any(right & bottom))
    return Coverage(float(cells.mean()), tuple(n for n, ok in zip(CORNER_NAMES, hit) if not ok))


def calibrate_intrinsics(views: list[tuple[str, BoardView]], size: tuple[int, int],
                         opt: IntrinsicsOptions = IntrinsicsOptions(), camera: str = "camera") -> IntrinsicsResult:
    """Named board views of one camera -> intrinsics, with outlier views rejected."""
    if len(views) < opt.min_views:
        raise CalibrationError(f"{camera}: only {len(views)} view(s) show the board; intrinsic calibration needs "
                               f"at least {opt.min_views} (take more pictures, tilted and reaching the corners)")
    flags = _flags(opt)
    ncoef = DIST_MODELS[opt.model][1]
    active = list(range(len(views)))
    rejected: list[ViewError] = []
    while True:
        cam, _, _, res = _calibrate([views[i][1] for i in active], size, flags, ncoef)
        errs = np.array([float(np.sqrt(np.mean(np.sum(r * r, axis=1)))) for r in res])
        med = float(np.median(errs))
        worst = int(np.argmax(errs))
        limit = max(opt.reject_ratio * med, opt.reject_floor_px)
        if errs[worst] <= limit or len(active) <= opt.min_views:
            break
        name = views[active[worst]][0]
        rejected.append(ViewError(name, float(errs[worst]), views[active[worst]][1].count,
                                  f"error {errs[worst]:.2f} px > {limit:.2f} px ({opt.reject_ratio:g} x median)"))
        del active[worst]
    used = [ViewError(views[i][0], float(e), views[i][1].count) for i, e in zip(active, errs)]
    pts = np.concatenate([views[i][1].img for i in active])
    resid = np.concatenate(res)
    rms = float(np.sqrt(np.mean(np.sum(resid * resid, axis=1))))
    cov = coverage(pts, size, opt.corner_region)
    warnings = []
    if cov.corners_missing:
        warnings.append(f"{camera}: the board never reached the image corner(s) {', '.join(cov.corners_missing)}; "
                        "distortion there is extrapolated -- add views with the board in those corners")
    if rms > 1.0:
        warnings.append(f"{camera}: RMS reprojection error {rms:.2f} px is high (blur, a bent board or a wrong "
                        "board size?)")
    if errs[worst] > max(opt.reject_ratio * med, opt.reject_floor_px):
        warnings.append(f"{camera}: view {views[active[worst]][0]} still has error {errs[worst]:.2f} px but "
                        f"only {len(active)} views are left")
    return IntrinsicsResult(cam, rms, used, rejected, cov, warnings, pts, resid)
