"""cagecap.core: the base layer every other package builds on.

Errors (:mod:`~cagecap.core.errors`), strict validation helpers (:mod:`~cagecap.core.validation`),
the camera model (:mod:`~cagecap.core.geometry`), the rig file (:mod:`~cagecap.core.rig`), the
recorded session folder (:mod:`~cagecap.core.session`), the ZeroMQ wire (:mod:`~cagecap.core.wire`),
the blob format (:mod:`~cagecap.core.blobs`), calibration files of other tools
(:mod:`~cagecap.core.calib_io`) and the plug-in registries the upper layers fill
(:mod:`~cagecap.core.plugins`).  It imports no other cagecap package (docs/architecture.md).
"""

from cagecap.core.errors import (
    AcquisitionError,
    CagecapError,
    CalibrationError,
    ConfigError,
    DetectionError,
    MessageError,
    SessionError,
    TrackingError,
)
from cagecap.core.geometry import CameraModel, epipolar_lines, fundamental_matrix, point_line_distance, project_many
from cagecap.core.rig import CameraConfig, Rig, SyncConfig, load_rig, rig_from_dict, save_rig
from cagecap.core.session import SessionReader, SessionWriter

__all__ = [
    "AcquisitionError", "CagecapError", "CalibrationError", "ConfigError", "DetectionError", "MessageError",
    "SessionError", "TrackingError", "CameraModel", "epipolar_lines", "fundamental_matrix",
    "point_line_distance", "project_many", "CameraConfig", "Rig", "SyncConfig", "load_rig", "rig_from_dict",
    "save_rig", "SessionReader", "SessionWriter",
]
