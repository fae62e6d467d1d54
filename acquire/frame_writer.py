"""A recording thread: writing frames (the store's writev or PNG encoding, both release the GIL) overlaps detection.

The worker hands each frame over after sending its packet; the thread writes it with
``core.session.CameraRecorder`` in order (image first, then its csv rows, so a killed process
still leaves a readable session).  The hand-over queue is bounded: when the disk or the encoder
is slower than the camera, the worker waits here, its frame queue fills, and the camera loop counts
the next frames as ``detect`` drops (worker too slow) -- a frame is either sent and recorded, or
dropped and counted, never sent and silently missing from the recording.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from cagecap.core.errors import SessionError
from cagecap.core.lifecycle import Closing
from cagecap.core.session import CameraRecorder

_DONE = object()


class AsyncRecorder(Closing):
    def __init__(self, recorder: CameraRecorder, depth: int = 8):
        self.recorder = recorder
        self.error = ""
        self.written = 0
        self._q: queue.Queue[Any] = queue.Queue(maxsize=depth)
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()

    def write(self, frame: int, timestamp_ns: int, image: np.ndarray | None, blobs: np.ndarray,
              extra: Sequence[Any], drop_totals: Mapping[str, int] | None = None) -> bool:
        """Queue one frame (waits while the queue is full); False once writing has failed.
        ``drop_totals``: the worker's drop counters by cause as this frame was taken (names the gaps)."""
        if self.error:
            return False
        while self._thread.is_alive():
            try:
                self._q.put((frame, timestamp_ns, image, blobs, tuple(extra),
                             dict(drop_totals) if drop_totals is not None else None), timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    @property
    def depth(self) -> int:
        return self._q.qsize()

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is _DONE:
                return
            try:
                self.recorder.write(*item)
                self.written += 1
            except SessionError as exc:  # e.g. disk full: keep what was written, refuse the rest
                self.error = str(exc)
                return
            except Exception as exc:  # noqa: BLE001 -- never end silently: the worker reports why
                self.error = f"recording failed: {type(exc).__name__}: {exc}"
                return

    def close(self) -> None:
        """Write everything queued, then close the files."""
        if self._thread.is_alive():
            self._q.put(_DONE)
            self._thread.join()
        self.recorder.close()
