"""A recorded session folder as a camera: frames in frames.csv order, with their recorded numbers.

Frame numbers and timestamps are those of the recording (a number missing from frames.csv comes
out as ``lost_before`` on the next frame, i.e. a device drop, exactly as it was recorded).
``source.pace``: ``recorded`` (default: the recorded inter-frame times), ``fps`` (the rig's rate)
or ``fast`` (as fast as the consumer reads).  A session recorded with ``--blobs-only`` has no
images: its frames carry the recorded blobs instead, with an empty image.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from cagecap.acquire.backends.base import NAN, CameraSource, Capabilities, CapturedFrame, from_storable, stamp
from cagecap.core.blobs import BLOB_DTYPE
from cagecap.core.errors import ConfigError, SessionError
from cagecap.core.rig import CameraConfig
from cagecap.core.session import CameraTake, SessionReader

PACES = ("recorded", "fps", "fast")


class FileSource(CameraSource):
    def __init__(self, config: CameraConfig, fps: float, base_dir: Path | None = None):
        super().__init__(config, fps)
        raw = Path(str(config.source["session"])).expanduser()
        if not raw.is_absolute() and base_dir is not None and not raw.exists():
            raw = base_dir / raw  # relative to the rig file
        self.session_path = raw
        pace = config.source.get("pace", "recorded")
        pace = {True: "recorded", False: "fast"}.get(pace, pace) if isinstance(pace, bool) else str(pace)
        if pace not in PACES:
            raise ConfigError(f"cameras[{config.id}].source.pace: expected one of {', '.join(PACES)}, got {pace!r}")
        self.pace = pace
        self.capabilities = Capabilities(software_trigger=False, device_timestamps=True, paced=pace != "fast",
                                         numbered=True)
        self._take: CameraTake | None = None
        self._blobs: dict[int, np.ndarray] | None = None
        self._idx = 0
        self._t0_mono = 0
        self._exposure: np.ndarray | None = None
        # frames whose image could not be read ({"frame", "error"}): sent without blobs, reported by replay
        self.unreadable: list[dict] = []

    def open(self) -> None:
        reader = SessionReader(self.session_path)
        take = reader.camera(str(self.config.source.get("camera", self.config.id)))
        self._take = take
        if take.has_blobs():
            self._blobs = take.blobs()
        self._exposure = take.columns.get("exposure_us")
        if self.config.fps is None and self.pace == "fps":
            self.fps = reader.fps

    @property
    def take(self) -> CameraTake:
        if self._take is None:
            raise ConfigError(f"camera {self.camera_id}: file source is not open")
        return self._take

    @property
    def n_frames(self) -> int:
        return int(self.take.frames.size)

    def start(self) -> None:
        self._idx = 0
        self._t0_mono = time.monotonic_ns()

    def stop(self) -> None:
        """Nothing to stop: the session is read on demand."""

    def close(self) -> None:
        if self._take is not None:
            self._take.close()

    @property
    def finished(self) -> bool:
        return self._take is not None and self._idx >= self._take.frames.size

    def read(self, timeout_s: float) -> CapturedFrame | None:
        take = self.take
        if self._idx >= take.frames.size:
            time.sleep(min(timeout_s, 0.01))
            return None
        i = self._idx
        frame = int(take.frames[i])
        if self.pace != "fast":
            if self.pace == "recorded":
                due = self._t0_mono + int(take.timestamps_ns[i] - take.timestamps_ns[0])
            else:
                due = self._t0_mono + int((frame - int(take.frames[0])) * 1e9 / self.fps)
            wait = (due - time.monotonic_ns()) / 1e9
            if wait > timeout_s:
                time.sleep(timeout_s)
                return None
            if wait > 0:
                time.sleep(wait)
        self._idx += 1
        lost = 0 if i == 0 else max(0, frame - int(take.frames[i - 1]) - 1)
        image = np.zeros((0, 0), np.uint8)
        if take.has_images:
            try:
                image = from_storable(take.image(frame), self.config.pixel_format)
            except SessionError as exc:  # a missing or corrupt image: this frame only, counted and named
                self.unreadable.append({"frame": frame, "error": str(exc)})
        exposure = float(self._exposure[i]) if self._exposure is not None else NAN
        f = stamp(image, i, device_ns=int(take.timestamps_ns[i]), exposure_us=exposure, lost_before=lost,
                  frame_number=frame)
        if self.unreadable and self.unreadable[-1]["frame"] == frame:
            f = replace(f, blobs=np.zeros(0, dtype=BLOB_DTYPE))  # skipped: nothing of this frame is used
        elif self._blobs is not None:
            f = replace(f, blobs=self._blobs.get(frame))
        return f
