"""Camera calibration: intrinsics and extrinsics from boards, and wand calibration of a whole cage.

    board = parse_board("chessboard:9x6:25")
    views, missing, size = detect_views(board, iter_images(["left*.jpg"]))
    cam = calibrate_intrinsics(views, size).camera                    # K, dist
    rig_poses = calibrate_extrinsics([CameraViews(...), ...])          # board views of several cameras
    cal = calibrate_wand(load_wand_observations(session, opts), opts)  # bundle-adjusted cage

The command line is ``cagecap calibrate intrinsics|extrinsics|wand`` (track.calib.cli); formats and
conventions are in docs/calibration.md.
"""

from typing import TYPE_CHECKING

from cagecap.core.lazy import lazy_exports

if TYPE_CHECKING:  # for the type checker; at run time each name is imported on first use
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

# Importing the package imports none of its modules (`cagecap --help` and the workers stay fast):
# each public name is loaded from its module on first access.
_LAZY = {
    "Board": "cagecap.track.calib.boards",
    "BoardView": "cagecap.track.calib.boards",
    "parse_board": "cagecap.track.calib.boards",
    "BundleOptions": "cagecap.track.calib.bundle",
    "BundleResult": "cagecap.track.calib.bundle",
    "bundle_adjust": "cagecap.track.calib.bundle",
    "read_camera_file": "cagecap.track.calib.camfile",
    "write_camera_file": "cagecap.track.calib.camfile",
    "CameraViews": "cagecap.track.calib.extrinsics",
    "ExtrinsicsResult": "cagecap.track.calib.extrinsics",
    "calibrate_extrinsics": "cagecap.track.calib.extrinsics",
    "view_key": "cagecap.track.calib.extrinsics",
    "IntrinsicsOptions": "cagecap.track.calib.intrinsics",
    "IntrinsicsResult": "cagecap.track.calib.intrinsics",
    "calibrate_intrinsics": "cagecap.track.calib.intrinsics",
    "detect_views": "cagecap.track.calib.intrinsics",
    "default_transform": "cagecap.track.calib.origin",
    "floor_board_transform": "cagecap.track.calib.origin",
    "lframe_transform": "cagecap.track.calib.origin",
    "transform_cameras": "cagecap.track.calib.origin",
    "iter_images": "cagecap.track.calib.sources",
    "WandFinder": "cagecap.track.calib.wand",
    "WandSpec": "cagecap.track.calib.wand",
    "find_wand": "cagecap.track.calib.wand",
    "CameraReport": "cagecap.track.calib.wand_calib",
    "WandCalibration": "cagecap.track.calib.wand_calib",
    "WandOptions": "cagecap.track.calib.wand_calib",
    "calibrate_wand": "cagecap.track.calib.wand_calib",
    "load_wand_observations": "cagecap.track.calib.wand_calib",
}


__getattr__ = lazy_exports(__name__, _LAZY, globals())
