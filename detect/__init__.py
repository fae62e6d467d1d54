"""detect: 2D marker detection in camera frames (the capture host's per-frame work).

    from detect import Detector
    det = Detector.from_camera(camera_config)        # acquire.rig.CameraConfig
    blobs = det.detect(frame)                       # (N,) BLOB_DTYPE px, sorted by y then x

See docs/detection.md for the rig's ``detector:`` keys and the pixel conventions.
"""

from .blobs import BLOB_CSV_HEADER, BLOB_DTYPE, BLOB_FIELDS, blobs_xy, empty_blobs, make_blobs
from .colour import pick_colour
from .config import DetectorConfig, validate_detector
from .detector import Detector
from .formats import PIXEL_FORMATS, format_for_image

__all__ = ["BLOB_CSV_HEADER", "BLOB_DTYPE", "BLOB_FIELDS", "blobs_xy", "empty_blobs", "make_blobs", "Detector",
           "DetectorConfig", "validate_detector", "pick_colour", "PIXEL_FORMATS", "format_for_image"]
