"""acquire: cameras and rigs -- the rig file, the camera model, recorded sessions, camera backends,
capture workers and the ZeroMQ wire.  Importing this package imports no camera SDK."""

from .errors import (
    AcquisitionError,
    CagecapError,
    CalibrationError,
    ConfigError,
    DetectionError,
    MessageError,
    SessionError,
    TrackingError,
)
from .geometry import CameraModel, epipolar_lines, fundamental_matrix, point_line_distance, project_many
from .rig import CameraConfig, Rig, SyncConfig, load_rig, rig_from_dict, save_rig
from .session import SessionReader, SessionWriter

__all__ = [
    "AcquisitionError", "CagecapError", "CalibrationError", "ConfigError", "DetectionError", "MessageError",
    "SessionError", "TrackingError", "CameraModel", "epipolar_lines", "fundamental_matrix",
    "point_line_distance", "project_many", "CameraConfig", "Rig", "SyncConfig", "load_rig", "rig_from_dict",
    "save_rig", "SessionReader", "SessionWriter",
]
