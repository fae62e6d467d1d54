"""Frame assembly: blob packets of all cameras -> one multi-camera frame, in frame order.

Packets are grouped by frame number (hardware or software trigger: frame k of every camera is
trigger k) or, in free run, by timestamp: a packet joins slot ``round((t - t0) / period)``,
i.e. within half a period.  A frame is *closed* when every camera that is expected has reported
or when its deadline passed (``deadline_periods`` frame periods after its first packet); frames
are handed out in increasing order.  Packets for a frame already handed out are counted *late*
per camera; a camera absent from ``dead_after_frames`` frames in a row is *dead* and no longer
waited for (it comes back with its next packet), so a dead camera never stalls the tracker.

With ``expected`` (replay: the frames each camera recorded), a frame waits for exactly the cameras
that have it, and ``deadline_periods`` may be infinite: the outcome does not depend on timing.

A packet whose frame number is more than ``window_s`` seconds of frames away from the current
frame (the last one handed out, else the oldest pending) is counted *out_of_window* and dropped:
one corrupt or hostile packet never moves the frame clock.  When the numbering really jumped (a
trigger master restarted), ``reanchor_packets`` consecutive out-of-window packets that agree with
each other move the clock there (frames still pending from before are dropped, counted the same way).

Not here: sockets (track.service), what a frame is used for (track.tracking).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from cagecap.core.wire import BlobPacket

_NS = 1_000_000_000


@dataclass
class AssembledFrame:
    """One frame: ``packets[k]`` is camera k's packet or None."""

    frame: int
    packets: list[BlobPacket | None]
    first_arrival_ns: int
    closed_ns: int = 0
    complete: bool = False

    @property
    def cameras_reported(self) -> int:
        return sum(p is not None for p in self.packets)

    @property
    def exposure_ns(self) -> int:
        """Earliest camera timestamp (device clock when given, else host) of the frame's packets."""
        ts = [p.device_timestamp_ns if p.device_timestamp_ns >= 0 else p.host_timestamp_ns
              for p in self.packets if p is not None]
        return min(ts) if ts else 0

    @property
    def exposure_clock(self) -> str:
        """The clock of :attr:`exposure_ns`: "device", "host" or "mixed" (wire.EXPOSURE_CLOCKS)."""
        dev = [p.device_timestamp_ns >= 0 for p in self.packets if p is not None]
        return "device" if dev and all(dev) else "host" if not any(dev) else "mixed"

    @property
    def first_sent_ns(self) -> int:
        ts = [p.sent_ns for p in self.packets if p is not None and p.sent_ns > 0]
        return min(ts) if ts else 0


@dataclass
class CameraCounters:
    received: int = 0        # packets that made it into a frame
    late: int = 0            # packets for a frame already handed out
    out_of_window: int = 0   # packets numbered too far from the current frame (dropped)
    missing: int = 0         # frames handed out without this camera (deadline or dead)
    duplicate: int = 0       # a second packet for the same frame
    dead: bool = False
    absent_run: int = 0      # consecutive frames without this camera

    def as_dict(self) -> dict:
        return {"received": self.received, "late": self.late, "missing": self.missing,
                "duplicate": self.duplicate, "out_of_window": self.out_of_window, "dead": self.dead}


@dataclass
class FrameAssembler:
    camera_ids: Sequence[str]
    fps: float
    deadline_periods: float = 2.0
    dead_after_frames: int = 20
    by_timestamp: bool = False
    expected: Mapping[str, set[int]] | None = None
    counters: dict[str, CameraCounters] = field(default_factory=dict)
    unknown_camera: int = 0
    window_s: float = 30.0
    reanchor_packets: int = 0  # 0: max(8, 3 per camera)

    def __post_init__(self) -> None:
        self.index = {c: k for k, c in enumerate(self.camera_ids)}
        self.counters = {c: CameraCounters() for c in self.camera_ids}
        self.period_ns = int(round(_NS / self.fps))
        self.deadline_ns = (math.inf if not math.isfinite(self.deadline_periods)
                            else int(self.deadline_periods * self.period_ns))
        self._pending: dict[int, AssembledFrame] = {}
        self._last_out: int | None = None
        self._last_close_ns = 0
        self._t0: int | None = None
        self.frames_out = 0
        self.frames_complete = 0
        self.window = max(64, int(self.window_s * self.fps))
        self.reanchor = self.reanchor_packets or max(8, 3 * len(self.camera_ids))
        self._oow_last: int | None = None
        self._oow_run = 0
        self.reanchored = 0

    # ------------------------------------------------------------------ input
    def key(self, p: BlobPacket) -> int:
        if not self.by_timestamp:
            return int(p.frame)
        t = p.device_timestamp_ns if p.device_timestamp_ns >= 0 else p.host_timestamp_ns
        if self._t0 is None:
            self._t0 = t
        return int(round((t - self._t0) / self.period_ns))

    def add(self, p: BlobPacket, now_ns: int) -> None:
        """Take one packet (arrival time ``now_ns``, monotonic)."""
        k = self.index.get(p.camera_id)
        if k is None:
            self.unknown_camera += 1
            return
        c = self.counters[p.camera_id]
        key = self.key(p)
        if not self._in_window(p.camera_id, key):
            c.out_of_window += 1
            if self._oow_run < self.reanchor:
                return
            self._reanchor()
            c.out_of_window -= 1  # this packet is taken after all: counted once, below
            key = self.key(p)
        c.dead = False
        c.absent_run = 0
        if self._last_out is not None and key <= self._last_out:
            c.late += 1
            return
        slot = self._pending.get(key)
        if slot is None:
            slot = AssembledFrame(key, [None] * len(self.camera_ids), now_ns)
            self._pending[key] = slot
        if slot.packets[k] is not None:
            c.duplicate += 1
            return
        slot.packets[k] = p

    def _in_window(self, cam: str, key: int) -> bool:
        """Whether ``key`` is near the current frame; tracks runs of agreeing out-of-window keys."""
        if self.expected is not None:
            ok = key in self.expected.get(cam, ())
        else:
            ref = self._last_out if self._last_out is not None else (min(self._pending) if self._pending else None)
            ok = ref is None or abs(key - ref) <= self.window
        if ok:
            self._oow_run = 0
            return True
        agrees = self._oow_last is not None and abs(key - self._oow_last) <= self.window
        self._oow_run = self._oow_run + 1 if agrees else 1
        self._oow_last = key
        return False

    def _reanchor(self) -> None:
        """The numbering jumped for real: restart the frame clock at the agreeing packets."""
        for key in list(self._pending):
            slot = self._pending.pop(key)
            for cam, k in self.index.items():
                if slot.packets[k] is not None:
                    self.counters[cam].out_of_window += 1
        self._last_out = None
        self._t0 = None
        self._oow_run = 0
        self._oow_last = None
        self.reanchored += 1

    @property
    def out_of_window(self) -> int:
        return sum(c.out_of_window for c in self.counters.values())

    # ------------------------------------------------------------------ output
    def _waiting_for(self, slot: AssembledFrame) -> bool:
        for cam, k in self.index.items():
            if slot.packets[k] is not None:
                continue
            if self.expected is not None:
                if slot.frame in self.expected.get(cam, ()):
                    return True
            elif not self.counters[cam].dead:
                return True
        return False

    def pop_ready(self, now_ns: int) -> list[AssembledFrame]:
        """Frames that are complete or past their deadline, oldest first."""
        out: list[AssembledFrame] = []
        while self._pending:
            key = min(self._pending)
            slot = self._pending[key]
            if self._waiting_for(slot) and now_ns < self._slot_deadline(key, slot):
                break
            out.append(self._close(key, now_ns, complete=not self._waiting_for(slot)))
        return out

    def _slot_deadline(self, key: int, slot: AssembledFrame) -> float:
        """When an incomplete frame may be closed: ``deadline_periods`` after its first packet, and not
        before the frame clock could have reached it (a packet numbered ahead of the others waits for
        them instead of making every frame before it late)."""
        due = slot.first_arrival_ns + self.deadline_ns
        if self._last_out is not None and math.isfinite(self.deadline_periods):
            ahead = key - self._last_out - 1 - self.deadline_periods
            if ahead > 0:
                due = max(due, self._last_close_ns + ahead * self.period_ns)
        return due

    def flush(self, now_ns: int) -> list[AssembledFrame]:
        """Close every pending frame (end of the take)."""
        return [self._close(k, now_ns, complete=not self._waiting_for(self._pending[k]))
                for k in sorted(self._pending)]

    def next_deadline_ns(self) -> float:
        """Monotonic ns when the oldest pending frame's deadline passes (inf when nothing waits)."""
        if not self._pending:
            return math.inf
        key = min(self._pending)
        return self._slot_deadline(key, self._pending[key])

    @property
    def pending(self) -> int:
        return len(self._pending)

    @property
    def pending_packets(self) -> int:
        """Packets in frames not handed out yet (every packet is counted once: here, or received,
        late, duplicate or out of window)."""
        return sum(p is not None for slot in list(self._pending.values()) for p in slot.packets)

    def _close(self, key: int, now_ns: int, complete: bool) -> AssembledFrame:
        slot = self._pending.pop(key)
        slot.closed_ns = now_ns
        slot.complete = complete
        self._last_out = key
        self._last_close_ns = now_ns
        self.frames_out += 1
        self.frames_complete += complete
        for cam, k in self.index.items():
            c = self.counters[cam]
            if slot.packets[k] is not None:
                c.received += 1
                continue
            if self.expected is not None and key not in self.expected.get(cam, ()):
                continue  # not recorded for this camera: a device drop, counted by the worker
            c.missing += 1
            c.absent_run += 1
            if c.absent_run >= self.dead_after_frames:
                c.dead = True
        return slot
