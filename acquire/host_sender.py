"""One packet per host: the cameras of one worker process send each frame as one BlobSet.

When a worker process serves several cameras (``cagecap worker --cameras a,b,c --one-process``),
each camera keeps its own capture loop (acquire.worker.CaptureWorker, a thread each) but hands its
frame's :class:`~cagecap.core.wire.BlobPacket` to one :class:`HostSender` instead of its own PUSH
socket.  The sender groups them by frame number and sends one :class:`~cagecap.core.wire.BlobSet`
per frame as soon as every camera it still serves has given that frame, or ``wait_periods`` frame
periods after the frame's first packet (a camera that is late or lost that frame: the set goes
without it, the tracker counts it missing).  So the tracker wakes, receives and decodes once per
frame and host, not once per camera.

Faults stay per camera: a set ZeroMQ would not take without blocking counts a ``network`` drop for
each camera in it (:meth:`HostSender.dropped`, folded into that camera's heartbeat); a camera whose
loop ends (its source failed, or it was told to stop) is :meth:`HostSender.retire`\\ d and no longer
waited for while the other cameras go on.

Not here: the camera loop (acquire.worker), the process around it (acquire.worker_process.run_host).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Sequence

import zmq
from cagecap.core import wire
from cagecap.core.curve import CurveKeys
from cagecap.core.lifecycle import Closing


class HostSender(Closing):
    """One PUSH socket for ``camera_ids``: ``submit(pkt)`` from any camera's thread; a flusher thread
    sends frames whose wait is over.  Every socket call happens under one lock (a ZeroMQ socket is
    not thread-safe)."""

    def __init__(self, ctx: zmq.Context, endpoint: str, camera_ids: Sequence[str], fps: float, *,
                 send_hwm: int = 1000, keys: CurveKeys | None = None, wait_periods: float = 0.5):
        self.camera_ids = tuple(camera_ids)
        self.wait_ns = int(wait_periods * 1e9 / max(fps, 1e-9))
        self.push = ctx.socket(zmq.PUSH)
        self.push.setsockopt(zmq.LINGER, 0)
        self.push.setsockopt(zmq.SNDHWM, send_hwm)
        if keys is not None:
            keys.client_socket(self.push)
        self.push.connect(endpoint)
        self.live = set(self.camera_ids)
        self.sent = {c: 0 for c in self.camera_ids}       # packets handed to ZeroMQ, per camera
        self.dropped = {c: 0 for c in self.camera_ids}    # packets ZeroMQ would not take (network)
        self.sets_sent = 0
        self._pending: dict[int, dict[str, wire.BlobPacket]] = {}
        self._due: dict[int, int] = {}                     # frame -> monotonic ns its set goes anyway
        self._cond = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._flusher, name="host-sender", daemon=True)
        self._thread.start()

    def submit(self, pkt: wire.BlobPacket) -> None:
        """One camera's packet; its frame's set goes now if every live camera has given it."""
        with self._cond:
            if self._closed:
                return
            slot = self._pending.setdefault(pkt.frame, {})
            if not slot:
                self._due[pkt.frame] = time.monotonic_ns() + self.wait_ns
                self._cond.notify()
            slot[pkt.camera_id] = pkt
            if self.live <= slot.keys():
                self._send(pkt.frame)

    def retire(self, camera_id: str) -> None:
        """``camera_id``'s loop ended: frames no longer wait for it (those now complete go at once)."""
        with self._cond:
            self.live.discard(camera_id)
            for frame in [f for f, slot in self._pending.items() if self.live <= slot.keys()]:
                self._send(frame)

    def _send(self, frame: int) -> None:
        """Send ``frame``'s set (caller holds the lock)."""
        slot = self._pending.pop(frame)
        self._due.pop(frame, None)
        pkts = [slot[c] for c in self.camera_ids if c in slot]  # rig order within the set
        try:
            self.push.send_multipart(wire.encode(wire.BlobSet.of(pkts, sent_ns=time.time_ns())),
                                     flags=zmq.NOBLOCK, copy=False)
        except zmq.Again:
            for p in pkts:
                self.dropped[p.camera_id] += 1
            return
        self.sets_sent += 1
        for p in pkts:
            self.sent[p.camera_id] += 1

    def _flusher(self) -> None:
        with self._cond:
            while not self._closed:
                due = min(self._due.values()) if self._due else math.inf
                now = time.monotonic_ns()
                if due <= now:
                    for frame in sorted(f for f, d in self._due.items() if d <= now):
                        self._send(frame)
                    continue
                self._cond.wait(None if due == math.inf else (due - now) / 1e9)

    def flush(self) -> None:
        """Send every pending set now (the end of acquisition)."""
        with self._cond:
            for frame in sorted(self._pending):
                self._send(frame)

    def close(self, linger_ms: int = 0) -> None:
        """Send what is pending, stop the flusher and close the socket (``linger_ms`` to deliver)."""
        self.flush()
        with self._cond:
            self._closed = True
            self._cond.notify()
        self._thread.join(2.0)
        self.push.close(linger=linger_ms)
