"""Camera backends behind one interface (:class:`CameraSource`); ``open_source`` picks one from the rig.

``genicam`` (harvesters + a GenTL producer), ``v4l2`` (OpenCV CAP_V4L2), ``file`` (a recorded
session), ``synthetic`` (the virtual cage, cagecap.synth, registered as an entry point), and
:class:`MemorySource`, the in-memory twin for tests.  See docs/cameras.md.
"""

from __future__ import annotations

from pathlib import Path

from cagecap.acquire.backends.base import CameraSource, Capabilities, CapturedFrame, MemorySource, stamp
from cagecap.core import plugins
from cagecap.core.errors import ConfigError
from cagecap.core.rig import CameraConfig, Rig

__all__ = ["Capabilities", "CameraSource", "CapturedFrame", "MemorySource", "make_source", "open_source", "stamp"]


def make_source(rig: Rig, camera: CameraConfig, base_dir: Path | None = None) -> CameraSource:
    """The backend object for a rig camera (not opened yet)."""
    fps = float(camera.fps or rig.fps)
    if camera.backend == "genicam":
        from cagecap.acquire.backends.genicam import GenICamSource

        return GenICamSource(camera, fps, rig.sync)
    if camera.backend == "v4l2":
        from cagecap.acquire.backends.v4l2 import V4L2Source

        return V4L2Source(camera, fps, rig.sync)
    if camera.backend == "file":
        from cagecap.acquire.backends.file import FileSource

        return FileSource(camera, fps, base_dir)
    # backends of upper layers (the synthetic cage) and of other packages register an entry point
    try:
        factory = plugins.lookup(plugins.BACKENDS, camera.backend)
    except ConfigError as exc:
        raise ConfigError(f"camera {camera.id}: unknown backend {camera.backend!r} ({exc})") from exc
    return factory(rig, camera, fps, base_dir)


def open_source(rig: Rig, camera: CameraConfig, base_dir: Path | None = None) -> CameraSource:
    """make_source + open; the caller closes it (or uses it as a context manager)."""
    src = make_source(rig, camera, base_dir)
    src.open()
    return src
