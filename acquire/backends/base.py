"""The camera-source interface every backend implements, and its in-memory twin.

A :class:`CameraSource` delivers :class:`CapturedFrame` objects: an image plus everything the
device said about it (frame id, device timestamp, exposure) and how many device frames were lost
just before it.  Frame *numbers* shared across cameras are not the source's business: the sync
layer (acquire/trigger.py) assigns them.  Sources are context managers; ``read(timeout_s)``
never blocks longer than its timeout and returns ``None`` when no frame came.

:class:`MemorySource` is the in-memory twin used by worker and sync tests: it plays images from a
callable, can inject device drops and host-buffer overflows, and supports software trigger.
"""

from __future__ import annotations

import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from cagecap.core.errors import AcquisitionError
from cagecap.core.rig import CameraConfig

NAN = math.nan


@dataclass(frozen=True, eq=False)
class CapturedFrame:
    """One image from a source: (H, W) or (H, W, 3) uint8, stamped.

    ``sequence`` is the source's own 0-based frame count (device frame id minus the first id);
    ``device_timestamp_ns`` is -1 when the device has no clock; ``host_timestamp_ns`` wall clock
    when the frame reached the host; ``lost_before`` device frames missing just before this one;
    ``frame_number`` set only by sources that know the shared number (a recorded session) or -1;
    ``trigger`` set by the sync layer (-1 = none).
    """

    image: np.ndarray
    sequence: int
    device_timestamp_ns: int
    host_timestamp_ns: int
    host_monotonic_ns: int
    exposure_us: float = NAN
    lost_before: int = 0
    frame_number: int = -1
    trigger: int = -1
    device_frame_id: int = -1
    blobs: np.ndarray | None = None  # detections that came with the frame (recorded or synthetic truth)
    capture_monotonic_ns: int = -1   # when the frame was captured, on this host's monotonic clock, if known


@dataclass(frozen=True)
class Capabilities:
    """What a source can do; the worker chooses the sync strategy from these."""

    software_trigger: bool = False   # fire_trigger() makes the device expose one frame
    hardware_trigger: bool = False   # TriggerMode/TriggerSource exist
    settable: tuple[str, ...] = ()   # keys configure() accepts (exposure_us, gain_db, fps)
    device_timestamps: bool = False
    paced: bool = True               # frames arrive at a real rate (False: as fast as read)
    numbered: bool = False           # frames carry the shared frame number already (a recorded session)


class CameraSource:
    """Base class: ``open() -> start() -> read()* -> stop() -> close()``; also a context manager."""

    capabilities: Capabilities = Capabilities()

    def __init__(self, config: CameraConfig, fps: float):
        self.config = config
        self.fps = float(config.fps or fps)
        self.host_drops = 0          # host-buffer underruns/overflows the backend saw
        self.notes: list[str] = []   # settings that could not be applied, said once, shown in stats

    @property
    def camera_id(self) -> str:
        return self.config.id

    def open(self) -> None:
        """Connect to the device and apply the camera config."""

    def start(self) -> None:
        raise NotImplementedError

    def stop(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        """Release the device (idempotent)."""

    def read(self, timeout_s: float) -> CapturedFrame | None:
        raise NotImplementedError

    def fire_trigger(self, number: int = -1) -> None:
        """Expose one frame now (software trigger); ``number`` is the trigger number, for sources that
        render on demand."""
        raise AcquisitionError(f"camera {self.camera_id}: this {type(self).__name__} has no software trigger")

    def configure(self, settings: Mapping[str, Any]) -> dict[str, str]:
        """Apply live settings (exposure_us, gain_db, fps); returns key -> "ok" or why not."""
        return {k: "not supported by this backend" for k in settings}

    def temperature_c(self) -> float | None:
        return None

    def describe(self) -> dict[str, Any]:
        return {"backend": self.config.backend, "camera": self.camera_id}

    def __enter__(self) -> CameraSource:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            self.stop()
        finally:
            self.close()


def stamp(image: np.ndarray, sequence: int, *, device_ns: int = -1, exposure_us: float = NAN,
          lost_before: int = 0, frame_number: int = -1, device_frame_id: int = -1) -> CapturedFrame:
    """Wrap an image that reached the host now."""
    return CapturedFrame(image=image, sequence=sequence, device_timestamp_ns=device_ns,
                         host_timestamp_ns=time.time_ns(), host_monotonic_ns=time.monotonic_ns(),
                         exposure_us=exposure_us, lost_before=lost_before, frame_number=frame_number,
                         device_frame_id=device_frame_id)


@dataclass
class _Injected:
    drop: set[int] = field(default_factory=set)      # sequences the "device" loses
    overflow: set[int] = field(default_factory=set)  # sequences lost in the "host buffer"


class MemorySource(CameraSource):
    """In-memory twin: ``render(sequence) -> image``, paced at fps or triggered by fire_trigger().

    ``drop_sequences`` are lost "on the device" (they show as a gap before the next frame, like
    a frame-id jump); ``overflow_sequences`` are lost "in the host buffer" (counted in host_drops).
    """

    def __init__(self, config: CameraConfig, fps: float, render: Callable[[int], np.ndarray], *,
                 triggered: bool = False, paced: bool = True, n_frames: int | None = None,
                 drop_sequences: Iterable[int] = (), overflow_sequences: Iterable[int] = ()):
        super().__init__(config, fps)
        self._render = render
        self.triggered = triggered
        self.capabilities = Capabilities(software_trigger=True, settable=("exposure_us",), paced=paced,
                                         device_timestamps=True)
        self.n_frames = n_frames
        self._inj = _Injected(set(drop_sequences), set(overflow_sequences))
        self._fires: queue.SimpleQueue[int] = queue.SimpleQueue()
        self._running = threading.Event()
        self._seq = 0
        self._lost = 0
        self._next_ns = 0
        self.exposure_us = float(config.exposure_us) if config.exposure_us else 1000.0

    @property
    def finished(self) -> bool:
        """All ``n_frames`` were played (the worker ends when its queue is drained)."""
        return self.n_frames is not None and self._seq >= self.n_frames

    def start(self) -> None:
        self._running.set()
        self._next_ns = time.monotonic_ns()

    def stop(self) -> None:
        self._running.clear()

    def fire_trigger(self, number: int = -1) -> None:
        self._fires.put(time.monotonic_ns())

    def configure(self, settings: Mapping[str, Any]) -> dict[str, str]:
        out = {}
        for k, val in settings.items():
            if k == "exposure_us":
                self.exposure_us = float(val)
                out[k] = "ok"
            else:
                out[k] = "not supported by this backend"
        return out

    def read(self, timeout_s: float) -> CapturedFrame | None:
        if not self._running.is_set():
            time.sleep(min(timeout_s, 0.01))
            return None
        while True:
            if self.n_frames is not None and self._seq >= self.n_frames:
                time.sleep(min(timeout_s, 0.01))
                return None
            if self.triggered:
                try:
                    self._fires.get(timeout=timeout_s)
                except queue.Empty:
                    return None
            elif self.capabilities.paced:
                wait = (self._next_ns - time.monotonic_ns()) / 1e9
                if wait > timeout_s:
                    time.sleep(timeout_s)
                    return None
                if wait > 0:
                    time.sleep(wait)
                self._next_ns += int(1e9 / self.fps)
            seq = self._seq
            self._seq += 1
            if seq in self._inj.drop:
                self._lost += 1
                continue
            if seq in self._inj.overflow:
                self.host_drops += 1
                continue
            lost, self._lost = self._lost, 0
            return stamp(self._render(seq), seq, device_ns=int(seq * 1e9 / self.fps),
                         exposure_us=self.exposure_us, lost_before=lost, device_frame_id=seq + 1)


def storable(image: np.ndarray, pixel_format: str) -> np.ndarray:
    """A frame in the camera's pixel format -> what a session PNG holds: mono (8/16 bit) or BGR."""
    import cv2

    codes = {"RGB8": cv2.COLOR_RGB2BGR, "RGBa8": cv2.COLOR_RGBA2BGR, "BGRa8": cv2.COLOR_BGRA2BGR}
    if pixel_format in codes and image.ndim == 3:
        return cv2.cvtColor(image, codes[pixel_format])
    return image


def from_storable(image: np.ndarray, pixel_format: str) -> np.ndarray:
    """A session image (mono, or BGR as OpenCV reads PNGs) -> the camera's pixel format layout (inverse of storable)."""
    import cv2

    codes = {"RGB8": cv2.COLOR_BGR2RGB, "RGBa8": cv2.COLOR_BGR2RGBA, "BGRa8": cv2.COLOR_BGR2BGRA}
    if pixel_format in codes and image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, codes[pixel_format])
    return image


class CaptureClock:
    """Capture times of frames from a camera that has no usable clock, from their frame ids.

    A frame reaches the host some latency after its capture; the least-delayed recent frames bound
    it.  The device period is fitted to the least-delayed 30 % of the last ``window_s`` of (id,
    arrival) pairs (a nominal rate is often a few % off: Viky asked for 100 Hz runs at 95-98 Hz), and
    frame i was captured at about ``min_j(arrival_j + (i - id_j) * period)``.  A burst of frames
    fetched late after a stall thus gets the capture times it had, not its arrival; never later
    than the frame's own arrival.
    """

    def __init__(self, rate_hz: float, window_s: float = 2.0, refit_every: int = 16):
        self.nominal_ns = 1e9 / rate_hz
        self.period_ns = self.nominal_ns
        self.window_ns = int(window_s * 1e9)
        self.refit_every = refit_every
        self._hist: deque[tuple[int, int]] = deque()  # (frame id, arrival ns)
        self._n = 0

    def reset(self) -> None:
        self._hist.clear()
        self.period_ns = self.nominal_ns

    def _refit(self) -> None:
        ids = np.fromiter((h[0] for h in self._hist), np.float64, len(self._hist))
        arr = np.fromiter((h[1] for h in self._hist), np.float64, len(self._hist))
        if ids.size < 20 or ids[-1] - ids[0] < 20:
            return
        arr = arr - arr[0]
        slope, icpt = np.polyfit(ids, arr, 1)
        low = arr - (icpt + slope * ids) <= np.percentile(arr - (icpt + slope * ids), 30)
        if np.count_nonzero(low) >= 10 and np.ptp(ids[low]) >= 10:
            slope = np.polyfit(ids[low], arr[low], 1)[0]
        self.period_ns = float(np.clip(slope, 0.5 * self.nominal_ns, 2.0 * self.nominal_ns))

    def capture_ns(self, frame_id: int, arrival_mono_ns: int) -> int:
        self._hist.append((frame_id, arrival_mono_ns))
        while self._hist and self._hist[0][1] < arrival_mono_ns - self.window_ns:
            self._hist.popleft()
        self._n += 1
        if self._n % self.refit_every == 0:
            self._refit()
        p = self.period_ns
        best = min(a - i * p for i, a in self._hist)
        return int(min(arrival_mono_ns, best + frame_id * p))
