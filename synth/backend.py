"""The virtual cage as a live camera: synth.SyntheticTake rendered at the rig's rate.

Free run / hardware sync: frames are paced at the camera's fps and numbered from 0; software
trigger: each trigger renders the frame whose number is the trigger number, so every synthetic
camera shows the same instant of the take.  Frames the take marks as dropped (``source.drop_frames``)
are not delivered and come out as a device gap before the next frame, like a real frame-id jump;
so are triggers that arrive while more than MAX_BACKLOG are waiting to be rendered.
The take is wrapped around after ``LIVE_TAKE_S`` seconds of frames.
"""

from __future__ import annotations

import queue
import time
from typing import Any

from cagecap.acquire.backends.base import CameraSource, Capabilities, CapturedFrame, stamp
from cagecap.core.rig import CameraConfig, Rig

LIVE_TAKE_S = 600.0
MAX_BACKLOG = 4  # triggers waiting to be rendered before the oldest are skipped


class SyntheticSource(CameraSource):
    def __init__(self, rig: Rig, config: CameraConfig, fps: float):
        super().__init__(config, fps)
        self.rig = rig
        self.capabilities = Capabilities(software_trigger=True, settable=(), device_timestamps=True, paced=True)
        self._take: Any = None
        self._fires: queue.SimpleQueue[int] = queue.SimpleQueue()
        self._seq = 0
        self._next_ns = 0
        self._lost = 0  # frames not delivered since the last one that was: reported with the next frame
        self._running = False
        self.triggered = rig.sync.mode == "software"

    def open(self) -> None:
        from cagecap.synth import SyntheticTake

        n = max(1, int(LIVE_TAKE_S * self.fps))
        self._take = SyntheticTake(self.rig, n_frames=n, cameras=[self.camera_id])

    @property
    def take(self) -> Any:  # a SyntheticTake (imported lazily: it pulls in the actor model)
        if self._take is None:
            self.open()
        return self._take

    def start(self) -> None:
        self._running = True
        self._seq = 0
        self._lost = 0
        self._next_ns = time.monotonic_ns()

    def stop(self) -> None:
        self._running = False

    def fire_trigger(self, number: int = -1) -> None:
        self._fires.put(number)

    def _frame(self, n: int) -> int:
        take = self.take
        return take.start_frame + (n - take.start_frame) % take.n_frames

    def read(self, timeout_s: float) -> CapturedFrame | None:
        if not self._running:
            time.sleep(min(timeout_s, 0.01))
            return None
        # ``self._lost`` carries over a read that times out after a dropped frame: the drop is still
        # reported, before the next delivered frame (a count kept per call lost it, so a camera
        # dropping 30 % of its frames showed ~9 % when the read timeout was under a frame period)
        deadline = time.monotonic() + timeout_s
        while True:
            if self.triggered:
                try:
                    n = self._fires.get(timeout=max(0.0, deadline - time.monotonic()))
                except queue.Empty:
                    return None
                n = n if n >= 0 else self._seq
                if self._fires.qsize() >= MAX_BACKLOG:
                    # rendering fell behind the triggers: like a camera that cannot keep up, this
                    # frame is never exposed and shows as a device gap before the next one
                    self._lost += 1
                    self._seq = n + 1
                    continue
            else:
                wait = (self._next_ns - time.monotonic_ns()) / 1e9
                if time.monotonic() + wait > deadline:
                    time.sleep(max(0.0, deadline - time.monotonic()))
                    return None
                if wait > 0:
                    time.sleep(wait)
                self._next_ns += int(round(1e9 / self.fps))
                n = self._seq
            self._seq = n + 1
            frame = self._frame(n)
            if self.take.is_dropped(self.camera_id, frame):
                self._lost += 1
                continue
            image = self.take.render(self.camera_id, frame)
            lost, self._lost = self._lost, 0
            return stamp(image, n, device_ns=int(self.take.timestamp_ns(frame)), lost_before=lost,
                         device_frame_id=n + 1)


def make_source(rig: Rig, camera: CameraConfig, fps: float, base_dir: object = None) -> SyntheticSource:
    """The ``synthetic`` backend's factory (registered in the ``cagecap.backends`` entry points)."""
    return SyntheticSource(rig, camera, fps)
