"""Camera calibration: intrinsics and extrinsics from boards, and wand calibration of a whole cage.

    board = parse_board("chessboard:9x6:25")
    views, missing, size = detect_views(board, iter_images(["left*.jpg"]))
    cam = calibrate_intrinsics(views, size).camera                    # K, dist
    rig_poses = calibrate_extrinsics([CameraViews(...), ...])          # board views of several cameras
    cal = calibrate_wand(load_wand_observations(session, opts), opts)  # bundle-adjusted cage

The command line is ``cagecap calibrate intrinsics|extrinsics|wand`` (track.calib.cli); formats and
conventions are in docs/calibration.md.
"""

from cagecap.track.calib.boards import Board, BoardView, parse_board
from cagecap.track.calib.bundle import BundleOptions, BundleResult, bundle_adjust
from cagecap.track.calib.camfile import read_camera_file, write_camera_file
from cagecap.track.calib.extrinsics import CameraViews, ExtrinsicsResult, calibrate_extrinsics, view_key
from cagecap.track.calib.intrinsics import IntrinsicsOptions, IntrinsicsResult, calibrate_intrinsics, detect_views
from cagecap.track.calib.origin import default_transform, floor_board_transform, lframe_transform, transform_cameras
from cagecap.track.calib.sources import iter_images
from cagecap.track.calib.wand import WandFinder, WandSpec, find_wand
from cagecap.track.calib.wand_calib import (
    CameraReport,
    WandCalibration,
    WandOptions,
    calibrate_wand,
    load_wand_observations,
)

__all__ = [
    "Board", "BoardView", "BundleOptions", "BundleResult", "CameraReport", "CameraViews", "ExtrinsicsResult",
    "IntrinsicsOptions", "IntrinsicsResult", "WandCalibration", "WandFinder", "WandOptions", "WandSpec",
    "bundle_adjust", "calibrate_extrinsics", "calibrate_intrinsics", "calibrate_wand", "default_transform",
    "detect_views", "find_wand", "floor_board_transform", "iter_images", "lframe_transform",
    "load_wand_observations", "parse_board", "read_camera_file", "transform_cameras", "view_key",
    "write_camera_file",
]
