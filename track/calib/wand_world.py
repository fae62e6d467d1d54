"""Glue for `cagecap calibrate wand`: choose the world (L-frame, floor board, default) and draw the report."""

from __future__ import annotations

import argparse

import cv2
import numpy as np
from cagecap.core.blobs import blobs_xy
from cagecap.core.errors import CagecapError, CalibrationError
from cagecap.core.geometry import CameraModel
from cagecap.core.session import SessionReader
from cagecap.track.calib import report as rp
from cagecap.track.calib.boards import parse_board
from cagecap.track.calib.origin import default_transform, floor_board_transform, lframe_transform, transform_cameras
from cagecap.track.calib.wand_calib import WandCalibration


def place_world(cal: WandCalibration, args: argparse.Namespace, lframe_mm: np.ndarray
                ) -> tuple[list[CameraModel], str, np.ndarray]:
    """-> cameras in the chosen world, a one-line description of how it was set, and T_new_old (4, 4)."""
    cams: list[CameraModel | None] = list(cal.cameras)
    ids = cal.data.camera_ids
    if args.lframe:
        try:
            reader = SessionReader(args.lframe)
            frames_xy: list[list[np.ndarray]] = []
            for cid in ids:
                if cid not in reader.camera_ids:
                    frames_xy.append([])
                    continue
                take = reader.camera(cid)
                blobs = take.blobs()
                frames_xy.append([blobs_xy(blobs[int(f)]) for f in take.frames])
        except CagecapError as exc:
            raise CalibrationError(f"--lframe {args.lframe}: {exc}") from exc
        T, rms, nviews = lframe_transform(cams, frames_xy, lframe_mm)
        how = f"L-frame {args.lframe} ({lframe_mm.shape[0]} markers, fit RMS {rms:.2f} mm, >= {nviews} cameras)"
    elif args.floor_board:
        board = parse_board(args.floor_board)
        images = {}
        for item in args.floor_image:
            if "=" not in item:
                raise CalibrationError(f"--floor-image {item!r}: expected ID=IMAGE")
            cid, path = item.split("=", 1)
            if cid not in ids:
                raise CalibrationError(f"--floor-image {item!r}: no camera {cid!r} (have: {', '.join(ids)})")
            img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
            if img is None:
                raise CalibrationError(f"{path}: unreadable image (--floor-image for camera {cid})")
            images[ids.index(cid)] = (path, img)
        if not images:
            raise CalibrationError("--floor-board needs at least one --floor-image ID=IMAGE")
        T, n = floor_board_transform(cams, board, images)
        how = f"floor board {board.spec} seen by {n} camera(s)"
    else:
        pts = cal.bundle.wand_X.reshape(-1, 3)
        T = default_transform(cams, pts, args.first_camera_height_mm)
        how = (f"default: Z up = mean camera up vector, origin under the wand volume centre, "
               f"{ids[0]} at height {args.first_camera_height_mm:g} mm")
    out = transform_cameras(cams, T)
    return [c for c in out if c is not None], how, T


def wand_report(cal: WandCalibration, world: str, cams: list[CameraModel] | None = None,
                T_new_old: np.ndarray | None = None) -> np.ndarray:
    """The PNG report of a wand calibration: a plan of the cage, per camera coverage + residual histogram."""
    b = cal.bundle
    tiles = []
    for ci, r in enumerate(cal.reports):
        m = b.obs_c == ci
        cam = cal.data.intrinsics[ci]
        lines = (f"{r.wand_frames} wand frames, {r.observations} obs, RMS {r.rms_px:.3f} px",
                 f"wand length error {r.wand_error_mean_mm:+.2f} +- {r.wand_error_std_mm:.2f} mm",
                 *((r.flag,) if r.flag else ()))
        tiles.append(rp.camera_tile(rp.CameraPanel(r.id, b.uv[m], b.residuals[m], cam.image_size or (1, 1),
                                                   lines, bool(r.flag))))
    rms = float(np.sqrt(np.mean(np.sum(b.residuals ** 2, axis=1)))) if b.residuals.size else float("nan")
    head = [f"Wand calibration: {len(cal.reports)} cameras, wand {cal.data.obs.shape[2]} markers",
            f"RMS {rms:.3f} px; wand length error {cal.wand_error_mean_mm:+.3f} +- {cal.wand_error_std_mm:.3f} mm; "
            f"{b.nfev} evaluations in {b.seconds:.1f} s; {b.dropped} outlier observations dropped",
            f"world: {world}", *cal.warnings]
    extra = []
    if cams:
        pts = cal.bundle.wand_X.reshape(-1, 3)
        if T_new_old is not None:
            pts = pts @ T_new_old[:3, :3].T + T_new_old[:3, 3]
        extra.append(rp.layout_top_view(np.array([c.center for c in cams]), np.array([c.R[2] for c in cams]),
                                        cal.data.camera_ids, pts, width=372 * min(4, len(tiles)), height=560))
    return rp.compose(head, tiles, cols=4, extra=extra)
