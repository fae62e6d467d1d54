"""detect: 2D marker detection in camera frames (the capture host's per-frame work).

    from cagecap.detect import Detector
    det = Detector.from_camera(camera_config)        # cagecap.core.rig.CameraConfig
    blobs = det.detect(frame)                       # (N,) cagecap.core.blobs.BLOB_DTYPE px, sorted by y then x

See docs/detection.md for the rig's ``detector:`` keys and the pixel conventions.
"""

from cagecap.detect.colour import pick_colour
from cagecap.detect.config import DetectorConfig, validate_detector
from cagecap.detect.detector import Detector
from cagecap.detect.formats import PIXEL_FORMATS, format_for_image

__all__ = ["Detector", "DetectorConfig", "validate_detector", "pick_colour", "PIXEL_FORMATS", "format_for_image"]
