"""Linux V4L2 cameras (webcams, USB3 cameras) through OpenCV's CAP_V4L2 backend.

OpenCV gives the kernel buffer timestamp (CAP_PROP_POS_MSEC) but no sequence number, so dropped
frames are inferred from timestamp gaps (:class:`TimestampGapCounter`).  The device is reached
through a ``capture_factory`` so that everything above the ioctl layer -- settings mapping, drop
detection, stamping -- is tested without a device (none can exist on CI machines); docs/cameras.md
says how to check a real camera.  V4L2 has no software trigger: the worker emulates it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from typing import Any, Protocol

import numpy as np
from cagecap.acquire.backends.base import NAN, CameraSource, Capabilities, CapturedFrame, stamp
from cagecap.core.errors import AcquisitionError
from cagecap.core.rig import CameraConfig, SyncConfig

MONOTONIC_PLAUSIBLE_NS = 1_000_000_000  # a kernel timestamp at most 1 s old is on the monotonic clock


class Capture(Protocol):
    """The part of cv2.VideoCapture this backend uses."""

    def isOpened(self) -> bool: ...  # noqa: N802 (OpenCV's name)
    def set(self, prop: int, value: float) -> bool: ...
    def get(self, prop: int) -> float: ...
    def read(self) -> tuple[bool, np.ndarray | None]: ...
    def release(self) -> None: ...


def _opencv_capture(device: str | int) -> Capture:
    import cv2

    return cv2.VideoCapture(device, cv2.CAP_V4L2)


@dataclass(frozen=True)
class Setting:
    name: str       # what the user asked for, e.g. "exposure_us"
    prop: int       # cv2.CAP_PROP_*
    value: float    # in the driver's unit


def capture_settings(config: CameraConfig, fps: float) -> list[Setting]:
    """The rig camera -> OpenCV properties, in the order V4L2 wants them (format before size before rate).

    V4L2's exposure_absolute is in units of 100 us; OpenCV's V4L2 backend means manual exposure by
    CAP_PROP_AUTO_EXPOSURE = 1.  Gain is in the driver's own units (not dB) on most webcams.
    """
    import cv2

    opts = config.source
    out: list[Setting] = []
    fourcc = str(opts.get("fourcc", "GREY" if config.pixel_format == "Mono8" else "MJPG"))
    if len(fourcc) != 4:
        raise AcquisitionError(f"camera {config.id}: source.fourcc must have 4 characters, got {fourcc!r}")
    out.append(Setting("fourcc", cv2.CAP_PROP_FOURCC, float(cv2.VideoWriter.fourcc(*fourcc))))
    out.append(Setting("width", cv2.CAP_PROP_FRAME_WIDTH, float(config.resolution[0])))
    out.append(Setting("height", cv2.CAP_PROP_FRAME_HEIGHT, float(config.resolution[1])))
    out.append(Setting("fps", cv2.CAP_PROP_FPS, float(config.fps or fps)))
    out.append(Setting("buffer_count", cv2.CAP_PROP_BUFFERSIZE, float(opts.get("buffer_count", 4))))
    if config.exposure_us is not None:
        out.append(Setting("auto_exposure", cv2.CAP_PROP_AUTO_EXPOSURE, 1.0))
        out.append(Setting("exposure_us", cv2.CAP_PROP_EXPOSURE, float(config.exposure_us) / 100.0))
    if config.gain_db is not None:
        out.append(Setting("gain_db", cv2.CAP_PROP_GAIN, float(config.gain_db)))
    return out


class TimestampGapCounter:
    """Kernel timestamps (ns) -> frames lost before each frame, from gaps longer than 1.5 periods.

    A gap of ``dt`` holds ``round(dt / period) - 1`` lost frames.  Timestamps that go backwards
    (a driver restart) re-anchor the counter instead of counting.
    """

    def __init__(self, fps: float, tolerance: float = 0.5):
        self.period_ns = 1e9 / fps
        self.tolerance = tolerance
        self._last: int | None = None

    def lost_before(self, timestamp_ns: int) -> int:
        last, self._last = self._last, timestamp_ns
        if last is None or timestamp_ns <= last:
            return 0
        periods = (timestamp_ns - last) / self.period_ns
        if periods < 1.0 + self.tolerance:
            return 0
        return max(0, int(math.floor(periods + 0.5)) - 1)


def to_gray_or_bgr(img: np.ndarray, pixel_format: str) -> np.ndarray:
    """OpenCV delivers BGR; a Mono8 camera gets its first channel (GREY arrives as 3 equal channels)."""
    if pixel_format == "Mono8" and img.ndim == 3:
        return np.ascontiguousarray(img[..., 0])
    return img


class V4L2Source(CameraSource):
    def __init__(self, config: CameraConfig, fps: float, sync: SyncConfig,
                 capture_factory: Callable[[str | int], Capture] = _opencv_capture):
        super().__init__(config, fps)
        if sync.mode == "hardware":
            raise AcquisitionError(f"camera {config.id}: V4L2 cameras have no trigger input through OpenCV; "
                                   "use sync.mode software (emulated) or freerun")
        dev = config.source.get("device", "/dev/video0")
        self.device: str | int = int(dev) if isinstance(dev, int) or str(dev).isdigit() else str(dev)
        self._factory = capture_factory
        self._cap: Capture | None = None
        self._gaps = TimestampGapCounter(self.fps)
        self._seq = 0
        self.applied: dict[str, float] = {}
        self.capabilities = Capabilities(software_trigger=False, hardware_trigger=False,
                                         settable=("exposure_us", "gain_db"), device_timestamps=True)

    def open(self) -> None:
        cap = self._factory(self.device)
        if not cap.isOpened():
            raise AcquisitionError(f"camera {self.camera_id}: cannot open V4L2 device {self.device} "
                                   "(does it exist? is your user in the 'video' group? `v4l2-ctl --list-devices`)")
        self._cap = cap
        for s in capture_settings(self.config, self.fps):
            self._apply(s)

    def _apply(self, s: Setting) -> bool:
        cap = self._require()
        ok = bool(cap.set(s.prop, s.value))
        got = float(cap.get(s.prop))
        self.applied[s.name] = got
        if not ok or (s.name in ("width", "height", "fourcc") and got != s.value):
            self.notes.append(f"camera {self.camera_id}: V4L2 device {self.device} refused {s.name}={s.value:g} "
                              f"(now {got:g})")
            if s.name in ("width", "height"):
                raise AcquisitionError(self.notes[-1] + "; choose a resolution the camera lists in "
                                       "`v4l2-ctl --list-formats-ext`")
            return False
        return True

    def _require(self) -> Capture:
        if self._cap is None:
            raise AcquisitionError(f"camera {self.camera_id}: V4L2 device is not open")
        return self._cap

    def configure(self, settings: Mapping[str, Any]) -> dict[str, str]:
        import cv2

        out = {}
        for k, val in settings.items():
            if k == "exposure_us":
                self._apply(Setting("auto_exposure", cv2.CAP_PROP_AUTO_EXPOSURE, 1.0))
                ok = self._apply(Setting(k, cv2.CAP_PROP_EXPOSURE, float(val) / 100.0))
            elif k == "gain_db":
                ok = self._apply(Setting(k, cv2.CAP_PROP_GAIN, float(val)))
            else:
                out[k] = "not supported by the V4L2 backend"
                continue
            out[k] = "ok" if ok else self.notes[-1]
        return out

    def start(self) -> None:
        self._gaps = TimestampGapCounter(self.fps)
        self._seq = 0

    def stop(self) -> None:
        """V4L2 streams from open to release; nothing to stop."""

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def read(self, timeout_s: float) -> CapturedFrame | None:
        import cv2

        cap = self._require()
        ok, img = cap.read()  # blocks at most one frame period on a streaming device
        if not ok or img is None:
            return None
        ts_ns = int(round(float(cap.get(cv2.CAP_PROP_POS_MSEC)) * 1e6))
        lost = self._gaps.lost_before(ts_ns)
        self._seq += lost
        seq = self._seq
        self._seq += 1
        exposure = self.applied.get("exposure_us", NAN)
        f = stamp(to_gray_or_bgr(img, self.config.pixel_format), seq, device_ns=ts_ns if ts_ns > 0 else -1,
                  exposure_us=exposure * 100.0 if not math.isnan(exposure) else NAN, lost_before=lost)
        # uvcvideo and most drivers stamp buffers with CLOCK_MONOTONIC, this host's monotonic clock: then
        # the emulated trigger can compare capture (not arrival) times with trigger arrivals
        if 0 < f.host_monotonic_ns - ts_ns < MONOTONIC_PLAUSIBLE_NS:
            f = replace(f, capture_monotonic_ns=ts_ns)
        return f
