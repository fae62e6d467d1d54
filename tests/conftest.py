"""Shared fixtures: repository paths, a ZeroMQ context, the bundled rig, the live tracker.

No test picks a "free" port and binds it later (another process can take it in between): bind
port 0 or use pyzmq's ``bind_to_random_port`` and read the port back."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[1]
RIG_CONFIGS = REPO / "rig_configs"
DATA = Path(__file__).resolve().parent / "data"


@pytest.fixture
def zctx() -> Iterator[Any]:
    """A ZeroMQ context that is always torn down (linger 0)."""
    import zmq

    ctx = zmq.Context()
    yield ctx
    ctx.destroy(linger=0)


@pytest.fixture(scope="session")
def rig_dir() -> Path:
    return RIG_CONFIGS


@dataclass
class LiveTracker:
    """A running TrackerService (thread) with a PUSH into its blobs socket and a SUB on its frames."""

    svc: Any
    push: Any
    sub: Any
    thread: threading.Thread
    got: list = field(default_factory=list)

    def drain(self, timeout_ms: int = 0) -> None:
        """Decode every published message waiting (waiting up to ``timeout_ms`` for each) into ``got``."""
        from cagecap.core import wire

        while self.sub.poll(timeout_ms):
            self.got.append(wire.decode(self.sub.recv_multipart()))


@contextmanager
def live_tracker(spec: Any, topics: tuple[bytes, ...] = (b"",)) -> Iterator[LiveTracker]:
    """Run the real tracker service of ``spec`` in a thread over real ZeroMQ sockets until the block ends."""
    import zmq
    from cagecap.track.service import TrackerService

    ctx = zmq.Context()
    stop = threading.Event()
    try:
        with TrackerService(spec, ctx) as svc:
            sub = ctx.socket(zmq.SUB)
            sub.setsockopt(zmq.LINGER, 0)
            for t in topics:
                sub.setsockopt(zmq.SUBSCRIBE, t)
            sub.connect(svc.frames_endpoint)
            push = ctx.socket(zmq.PUSH)
            push.setsockopt(zmq.LINGER, 0)
            push.connect(svc.blobs_endpoint)
            th = threading.Thread(target=svc.run, args=(stop,), daemon=True)
            th.start()
            time.sleep(0.3)  # slow joiner
            try:
                yield LiveTracker(svc, push, sub, th)
            finally:
                sub.close()
                push.close()
    finally:
        stop.set()
        ctx.destroy(linger=0)
