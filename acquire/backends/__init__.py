"""Camera backends behind one interface (:class:`CameraSource`); ``open_source`` picks one from the rig.

``genicam`` (harvesters + a GenTL producer), ``v4l2`` (OpenCV CAP_V4L2), ``file`` (a recorded
session), ``synthetic`` (the virtual cage, acquire.synth), and :class:`MemorySource`, the in-memory
twin for tests.  See docs/cameras.md.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import ConfigError
from ..rig import CameraConfig, Rig
from .base import CameraSource, Capabilities, CapturedFrame, MemorySource, stamp

__all__ = ["Capabilities", "CameraSource", "CapturedFrame", "MemorySource", "make_source", "open_source", "stamp"]


def make_source(rig: Rig, camera: CameraConfig, base_dir: Path | None = None) -> CameraSource:
    """The backend object for a rig camera (not opened yet)."""
    fps = float(camera.fps or rig.fps)
    if camera.backend == "genicam":
        from .genicam import GenICamSource

        return GenICamSource(camera, fps, rig.sync)
    if camera.backend == "v4l2":
        from .v4l2 import V4L2Source

        return V4L2Source(camera, fps, rig.sync)
    if camera.backend == "file":
        from .file import FileSource

        return FileSource(camera, fps, base_dir)
    if camera.backend == "synthetic":
        from .synthetic import SyntheticSource

        return SyntheticSource(rig, camera, fps)
    raise ConfigError(f"camera {camera.id}: unknown backend {camera.backend!r}")


def open_source(rig: Rig, camera: CameraConfig, base_dir: Path | None = None) -> CameraSource:
    """make_source + open; the caller closes it (or uses it as a context manager)."""
    src = make_source(rig, camera, base_dir)
    src.open()
    return src
