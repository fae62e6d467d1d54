"""Frame accounting: dropped frames by cause, rates over the last second, detection timings.

Causes (wire.DROP_CAUSES): ``device`` (frame-id / sequence / timestamp gaps, missed triggers),
``host`` (host-buffer underrun or overflow reported by the backend), ``detect`` (the worker fell
behind: the frame queue was full), ``network`` (a packet ZeroMQ would not take, or a software
trigger that never arrived).  The tracker adds ``late``.  Per-mille over the last second is
``drops / (frames + drops) * 1000`` in that window, as Qualisys reports it.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable

import numpy as np
from cagecap.core.wire import DROP_CAUSES

WINDOW_NS = 1_000_000_000


class DropCounter:
    """Totals since start and a one-second window per cause; not thread-safe (one owner thread)."""

    def __init__(self, causes: tuple[str, ...] = DROP_CAUSES, clock: Callable[[], int] = time.monotonic_ns):
        self.causes = causes
        self.clock = clock
        self.totals = dict.fromkeys(causes, 0)
        self._events: dict[str, deque[tuple[int, int]]] = {c: deque() for c in causes}
        self._frames: deque[int] = deque()
        self.frames = 0

    def frame(self, now_ns: int | None = None) -> None:
        """Count one frame that made it (for the per-mille denominator)."""
        self.frames += 1
        self._frames.append(self.clock() if now_ns is None else now_ns)

    def drop(self, cause: str, n: int = 1, now_ns: int | None = None) -> None:
        if n <= 0:
            return
        if cause not in self.totals:
            raise ValueError(f"unknown drop cause {cause!r} (one of {', '.join(self.causes)})")
        self.totals[cause] += n
        self._events[cause].append((self.clock() if now_ns is None else now_ns, n))

    def _trim(self, now: int) -> None:
        cut = now - WINDOW_NS
        while self._frames and self._frames[0] < cut:
            self._frames.popleft()
        for ev in self._events.values():
            while ev and ev[0][0] < cut:
                ev.popleft()

    def permille(self, now_ns: int | None = None) -> dict[str, float]:
        """Per cause: drops per thousand expected frames over the last second."""
        now = self.clock() if now_ns is None else now_ns
        self._trim(now)
        recent = {c: sum(n for _, n in ev) for c, ev in self._events.items()}
        expected = len(self._frames) + sum(recent.values())
        return {c: (1000.0 * n / expected if expected else 0.0) for c, n in recent.items()}

    def fps(self, now_ns: int | None = None) -> float:
        now = self.clock() if now_ns is None else now_ns
        self._trim(now)
        return float(len(self._frames))

    @property
    def total(self) -> int:
        return sum(self.totals.values())


class Window:
    """Values over the last second (e.g. detection ms, blobs per frame): mean and p99."""

    def __init__(self, clock: Callable[[], int] = time.monotonic_ns):
        self.clock = clock
        self._t: deque[int] = deque()
        self._v: deque[float] = deque()

    def add(self, value: float, now_ns: int | None = None) -> None:
        self._t.append(self.clock() if now_ns is None else now_ns)
        self._v.append(float(value))

    def _trim(self) -> None:
        cut = self.clock() - WINDOW_NS
        while self._t and self._t[0] < cut:
            self._t.popleft()
            self._v.popleft()

    def mean(self) -> float:
        self._trim()
        return float(np.mean(self._v)) if self._v else 0.0

    def p99(self) -> float:
        self._trim()
        return float(np.percentile(np.fromiter(self._v, float), 99)) if self._v else 0.0
