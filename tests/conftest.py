"""Shared fixtures: repository paths, a ZeroMQ context, the bundled rig, the live tracker.

No test picks a "free" port and binds it later (another process can take it in between): bind
port 0 or use pyzmq's ``bind_to_random_port`` and read the port back."""

from __future__ import annotations

import os
import shutil
import subprocess
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.special import erf

REPO = Path(__file__).resolve().parents[1]
RIG_CONFIGS = REPO / "rig_configs"
DATA = Path(__file__).resolve().parent / "data"
RIG8 = RIG_CONFIGS / "synthetic-8cam.yaml"  # the bundled synthetic cage: 8 calibrated cameras in a ring


@contextmanager
def mounted_tmpfs(where: Path, size: str) -> Iterator[Path]:
    """A real small filesystem (tmpfs of ``size``, e.g. "4m") mounted at ``where`` for a disk-full test;
    skips the test when this process cannot mount one (it needs root)."""
    if os.geteuid() != 0 or not shutil.which("mount"):
        pytest.skip("a small real filesystem needs root to mount a tmpfs (not root here)")
    where.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)], capture_output=True,
                       text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)


def gaussian_image(w: int, h: int, centres: np.ndarray, sigma: float | np.ndarray, amp: float | np.ndarray,
                   background: float = 20.0) -> np.ndarray:
    """(H, W) float DN: Gaussian spots (peak amp) integrated exactly over each pixel (erf), on a flat level."""
    img = np.full((h, w), background, dtype=np.float64)
    n = centres.shape[0]
    sig = np.broadcast_to(np.asarray(sigma, float), (n,))
    am = np.broadcast_to(np.asarray(amp, float), (n,))
    for (cx, cy), s, a in zip(centres, sig, am):
        half = int(np.ceil(5 * s)) + 1
        x0, y0 = max(int(round(cx)) - half, 0), max(int(round(cy)) - half, 0)
        x1, y1 = min(int(round(cx)) + half + 1, w), min(int(round(cy)) + half + 1, h)
        ex = erf((np.arange(x0, x1 + 1) - 0.5 - cx) / (np.sqrt(2) * s))
        ey = erf((np.arange(y0, y1 + 1) - 0.5 - cy) / (np.sqrt(2) * s))
        gx, gy = 0.5 * np.diff(ex), 0.5 * np.diff(ey)
        img[y0:y1, x0:x1] += a * 2 * np.pi * s * s * gy[:, None] * gx[None, :]
    return img


def spot_image(x: float, y: float, w: int, h: int, sigma: float = 1.5, amp: float = 200.0) -> np.ndarray:
    """(H, W) uint8: one Gaussian spot of peak ``amp`` DN at (x, y) px on black (:func:`gaussian_image`)."""
    img = gaussian_image(w, h, np.array([[x, y]]), sigma, amp, background=0.0)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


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


@pytest.fixture(scope="session")
def rig8() -> Any:
    """The bundled "synthetic-8cam" rig (:data:`RIG8`), loaded once: the one fixture for it (a frozen Rig)."""
    from cagecap.core.rig import load_rig

    return load_rig(RIG8)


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
                stop.set()  # the loop ends before its sockets close under it
                th.join(10)
                sub.close()
                push.close()
    finally:
        stop.set()
        ctx.destroy(linger=0)
