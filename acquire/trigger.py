"""Synchronisation: the software trigger master, a worker's trigger listener, and frame numbering.

Modes (rig ``sync.mode``):

- ``software``: :func:`run_trigger` binds a PUB and broadcasts numbered :class:`wire.Trigger`
  messages at the rig rate.  A worker's :class:`TriggerListener` fires the camera's TriggerSoftware
  (:class:`TriggeredNumbering`) or, where the camera has none (Viky, webcams), lets it free-run
  faster than the rig and takes the first frame that reaches the host after each trigger
  (:class:`EmulatedTriggerNumbering`).  The frame number is the trigger number, so frames of all
  cameras match.  A trigger number skipped on the wire is a ``network`` drop; a trigger without
  a frame before the next one is a ``device`` drop.
- ``hardware``: all cameras armed (TriggerMode=On) before the first pulse; frame numbers are the
  device frame ids counted from the first frame, gaps are device drops (:class:`SequenceNumbering`).
- ``freerun``: the same numbering, flagged FLAG_FREE_RUN; frames are grouped across cameras later by
  host timestamp.  When recording, numbers are host time slots from a shared epoch instead.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace

import zmq
from cagecap.acquire.backends.base import CameraSource, CapturedFrame
from cagecap.core import wire
from cagecap.core.curve import CurveKeys, load_keys, require_keys


@dataclass(frozen=True)
class TriggerSpec:
    """The trigger master: PUB ``bind`` (e.g. tcp://*:5560), ``fps``, ``count`` triggers (None = forever)."""

    bind: str
    fps: float
    count: int | None = None
    start_number: int = 0
    start_delay_s: float = 0.0   # after binding, before the first trigger (lets subscribers join)
    keys: str | None = None      # CURVE key folder (cagecap keys); required for a non-loopback bind


def run_trigger(spec: TriggerSpec, stop: threading.Event | None = None,
                on_bound: Callable[[str], None] | None = None, go: threading.Event | None = None) -> int:
    """Broadcast numbered triggers on a fixed monotonic schedule; returns how many were sent.

    ``on_bound`` gets the bound endpoint (useful with a ``*`` port); with ``go`` the master binds
    at once but sends only once ``go`` is set (e.g. when every worker is armed).  A late tick is
    sent at once (numbers never skip), so a stall shows as jitter, not as gaps.
    """
    stop = stop or threading.Event()
    keys = load_keys(spec.keys)
    require_keys(spec.bind, keys, "trigger")
    ctx: zmq.Context = zmq.Context.instance()
    zap = keys.zap(ctx) if keys is not None else None
    sock = ctx.socket(zmq.PUB)
    sock.setsockopt(zmq.LINGER, 0)
    if keys is not None:
        keys.server_socket(sock)
    sent = 0
    try:
        sock.bind(spec.bind)
        if on_bound is not None:
            on_bound(sock.getsockopt_string(zmq.LAST_ENDPOINT))
        while go is not None and not go.wait(0.05):
            if stop.is_set():
                return 0
        if stop.wait(spec.start_delay_s):
            return 0
        period = int(round(1e9 / spec.fps))
        t0 = time.monotonic_ns()
        n = spec.start_number
        while not stop.is_set() and (spec.count is None or sent < spec.count):
            due = t0 + sent * period
            wait = (due - time.monotonic_ns()) / 1e9
            if wait > 0 and stop.wait(wait):
                break
            sock.send_multipart(wire.encode(wire.Trigger(number=n, time_ns=time.time_ns(), fps=spec.fps)))
            n += 1
            sent += 1
    finally:
        sock.close(0)
        if zap is not None:
            zap.close()
    return sent


class TriggerListener:
    """A thread receiving triggers: fires the camera (native) or records arrivals (emulated)."""

    def __init__(self, endpoint: str, source: CameraSource, numbering: TriggeredNumbering | EmulatedTriggerNumbering,
                 ctx: zmq.Context | None = None, armed: threading.Event | None = None,
                 keys: CurveKeys | None = None):
        self.endpoint = endpoint
        self.keys = keys
        self.armed = armed  # triggers while the camera is stopped are ignored (neither fired nor dropped)
        self.source = source
        self.numbering = numbering
        self.ctx = ctx or zmq.Context.instance()
        self.received = 0
        self.malformed = wire.SafeDecoder()
        self.last_number: int | None = None
        self.missed = 0          # trigger numbers never received (network)
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"trigger-{source.camera_id}", daemon=True)

    def start(self) -> None:
        self._thread.start()
        self._ready.wait(2.0)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)

    def _run(self) -> None:
        sock = self.ctx.socket(zmq.SUB)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.SUBSCRIBE, wire.Trigger.KIND.encode())
        if self.keys is not None:
            self.keys.client_socket(sock)
        sock.connect(self.endpoint)
        self._ready.set()
        try:
            while not self._stop.is_set():
                if not sock.poll(100):
                    continue
                msg = self.malformed(sock.recv_multipart())
                if not isinstance(msg, wire.Trigger):
                    continue
                if self.armed is not None and not self.armed.is_set():
                    self.last_number = None
                    continue
                if self.last_number is not None and msg.number > self.last_number + 1:
                    self.missed += msg.number - self.last_number - 1
                self.last_number = msg.number
                self.received += 1
                if isinstance(self.numbering, TriggeredNumbering):
                    self.numbering.fired(msg.number)
                    self.source.fire_trigger(msg.number)
                else:
                    now = time.monotonic_ns()
                    self.numbering.arrived(msg.number, trigger_time(msg.time_ns, now, self.numbering.period_ns))
        finally:
            sock.close(0)


def trigger_time(sent_wall_ns: int, arrival_mono_ns: int, period_ns: float, max_correction: float = 2.0) -> int:
    """When a trigger was sent, on this host's monotonic clock.

    The master's wall-clock stamp, converted, undoes the listener's scheduling delay; it is trusted
    up to ``max_correction`` periods before the arrival (clocks of other hosts may be off) and never
    after it.
    """
    sent_mono = sent_wall_ns - (time.time_ns() - time.monotonic_ns())
    return int(min(arrival_mono_ns, max(sent_mono, arrival_mono_ns - max_correction * period_ns)))


class SequenceNumbering:
    """Hardware trigger and free run: frame number = recorded number, else sequence from the first frame.

    With ``epoch_ns`` (free run while recording, so that frame numbers are shared across cameras as
    the session format requires) the number is the host time slot instead:
    ``round((host_timestamp_ns - epoch_ns) * fps / 1e9)``, i.e. frames within half a period of the
    same instant get the same number; a second frame in an already used slot is discarded.
    After a stop/start the device's count restarts; numbers continue after the last one instead
    (in hardware sync, restart every camera together while the sync generator is off).
    """

    def __init__(self, free_run: bool, fps: float = 0.0, epoch_ns: int | None = None):
        self.flags = wire.FLAG_FREE_RUN if free_run else 0
        self.device_lost = 0
        self.fps = fps
        self.epoch_ns = epoch_ns if free_run and fps > 0 else None
        self._last = -1
        self._offset = 0

    def flush(self) -> None:
        """Nothing is pending without triggers."""

    def number(self, f: CapturedFrame) -> CapturedFrame | None:
        self.device_lost += f.lost_before
        if self.epoch_ns is not None and f.frame_number < 0:
            n = int(round((f.host_timestamp_ns - self.epoch_ns) * self.fps / 1e9))
            if n <= self._last or n < 0:
                return None
            self._last = n
            return replace(f, frame_number=n)
        if f.frame_number >= 0:
            return f
        if f.sequence + self._offset <= self._last:
            # the device restarted its count (stop/start): continue after the last number, never repeat
            self._offset = self._last + 1 - f.sequence
        n = f.sequence + self._offset
        self._last = n
        return replace(f, frame_number=n)


class TriggeredNumbering:
    """Native software trigger: the k-th frame after arming answers the k-th trigger fired.

    A device frame-id gap of g before a frame means the frames of the g oldest pending triggers
    were lost (device drops).
    """

    def __init__(self) -> None:
        self.flags = 0
        self._pending: deque[int] = deque()
        self._lock = threading.Lock()
        self.device_lost = 0

    def fired(self, number: int) -> None:
        with self._lock:
            self._pending.append(number)

    def flush(self) -> None:
        """At stop: triggers still waiting for their frame are device drops."""
        with self._lock:
            self.device_lost += len(self._pending)
            self._pending.clear()

    def number(self, f: CapturedFrame) -> CapturedFrame | None:
        with self._lock:
            for _ in range(min(f.lost_before, len(self._pending))):
                self._pending.popleft()
                self.device_lost += 1
            if not self._pending:
                return None  # a frame nobody triggered (e.g. left over from before arming)
            n = self._pending.popleft()
        return replace(f, frame_number=n, trigger=n)


class EmulatedTriggerNumbering:
    """Emulated software trigger: each trigger claims the first frame that reaches the host after it.

    The camera free-runs faster than the triggers.  Pending triggers are served first in, first out,
    so a scheduling stall that delivers a burst of buffered frames late still gives every trigger
    its own frame.  Frames no trigger is waiting for are discarded (never requested, not drops).  A
    trigger still without a frame ``max_wait_periods`` after it arrived is a device drop.
    """

    def __init__(self, fps: float, max_wait_periods: float = 3.0):
        self.flags = wire.FLAG_TRIGGER_EMULATED
        self.period_ns = 1e9 / fps
        self.max_wait_ns = int(max_wait_periods * self.period_ns)
        self._pending: deque[tuple[int, int]] = deque()
        self._lock = threading.Lock()
        self.device_lost = 0
        self.unclaimed = 0

    def arrived(self, number: int, mono_ns: int) -> None:
        with self._lock:
            self._pending.append((number, mono_ns))

    def flush(self) -> None:
        """At stop: triggers still waiting for their frame are device drops."""
        with self._lock:
            self.device_lost += len(self._pending)
            self._pending.clear()

    def number(self, f: CapturedFrame) -> CapturedFrame | None:
        # the capture instant when the driver gives it on our clock (V4L2), else arrival on the host
        t = f.capture_monotonic_ns if f.capture_monotonic_ns >= 0 else f.host_monotonic_ns
        with self._lock:
            while self._pending and t - self._pending[0][1] > self.max_wait_ns:
                self._pending.popleft()  # its frame never came in time
                self.device_lost += 1
            if not self._pending or self._pending[0][1] > t:
                self.unclaimed += 1
                return None
            n = self._pending.popleft()[0]
        return replace(f, frame_number=n, trigger=n)
