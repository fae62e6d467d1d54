"""Drop accounting: per-mille windows, and injected drops showing up under the right cause in a worker."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable

import numpy as np
import pytest
import zmq
from cagecap.acquire.backends import MemorySource
from cagecap.acquire.drops import DropCounter
from cagecap.acquire.worker import CaptureWorker
from cagecap.core import wire
from cagecap.core.rig import Rig
from cagecap.detect import Detector

from .conftest import truth_xy

pytestmark = pytest.mark.timeout(60)


def test_permille_over_last_second() -> None:
    now = [0]
    d = DropCounter(clock=lambda: now[0])
    for i in range(100):  # 100 Hz for one second; every 10th frame lost on the device
        now[0] = i * 10_000_000
        if i % 10 == 9:
            d.drop("device")
        else:
            d.frame()
    pm = d.permille()
    assert pm["device"] == pytest.approx(100.0)
    assert pm["network"] == 0.0
    assert d.totals == {"device": 10, "host": 0, "detect": 0, "network": 0}
    now[0] += 2_000_000_000  # a quiet second later the rate is back to 0, totals stay
    assert d.permille()["device"] == 0.0 and d.totals["device"] == 10
    with pytest.raises(ValueError):
        d.drop("gremlins")


class SlowDetector:
    def __init__(self, inner: Detector, every: int, sleep_s: float):
        self.inner, self.every, self.sleep_s, self.n = inner, every, sleep_s, 0

    def detect(self, image: np.ndarray) -> np.ndarray:
        self.n += 1
        if self.n % self.every == 0:
            time.sleep(self.sleep_s)
        return self.inner.detect(image)

    def update(self, mapping: object) -> None:
        pass


def _run(worker: CaptureWorker, timeout_s: float = 20.0) -> None:
    t = threading.Thread(target=worker.run, daemon=True)
    t.start()
    t.join(timeout_s)
    assert not t.is_alive(), "worker did not stop"


def test_injected_drops_by_cause(small_rig: Rig, render: Callable[[int], np.ndarray], zctx: zmq.Context) -> None:
    """device (sequence gaps), host (buffer overflow), detect (worker too slow): each under its own cause."""
    cam = small_rig.cameras[0]
    n = 120
    device = {10, 11, 12, 50}
    host = {30, 31, 70}
    src = MemorySource(cam, 200.0, render, paced=True, n_frames=n, drop_sequences=device,
                       overflow_sequences=host)
    pull = zctx.socket(zmq.PULL)
    pull.setsockopt(zmq.LINGER, 0)
    port = pull.bind_to_random_port("tcp://127.0.0.1")
    worker = CaptureWorker(cam, src, Detector.from_camera(cam), sync_mode="freerun", fps=200.0, ctx=zctx,
                           blobs_endpoint=f"tcp://127.0.0.1:{port}", control_bind=None)
    _run(worker)
    got = []
    while pull.poll(200):
        got.append(wire.decode(pull.recv_multipart()))
    pull.close(0)
    worker.close()
    stats = worker.stats()
    assert stats.drops["device"] == len(device)
    assert stats.drops["host"] == len(host)
    assert stats.drops["network"] == 0
    frames = [p.frame for p in got]
    assert frames == sorted(frames)
    missing = set(range(n)) - set(frames)
    assert device | host <= missing
    assert len(missing) == len(device) + len(host) + stats.drops["detect"]  # detect: only if the machine stalled
    assert stats.frames == len(got) == n - len(missing)
    # a gap before a frame is flagged on that frame
    by = {p.frame: p for p in got}
    assert by[13].flags & wire.FLAG_GAP_BEFORE and by[51].flags & wire.FLAG_GAP_BEFORE
    # the detector ran on every delivered frame and found the spot within 0.05 px
    err = [np.hypot(p.blobs["x"][0] - truth_xy(p.frame)[0], p.blobs["y"][0] - truth_xy(p.frame)[1]) for p in got]
    assert max(err) < 0.05


def test_detection_overrun_counted_as_detect(small_rig: Rig, render: Callable[[int], np.ndarray],
                                             zctx: zmq.Context) -> None:
    cam = small_rig.cameras[0]
    src = MemorySource(cam, 200.0, render, paced=True, n_frames=100)
    det = SlowDetector(Detector.from_camera(cam), every=25, sleep_s=0.12)  # 4 stalls of 24 periods each
    worker = CaptureWorker(cam, src, det, sync_mode="freerun", fps=200.0, ctx=zctx, control_bind=None,
                           queue_frames=4)
    stopper = threading.Timer(0.5 + 100 / 200.0 + 4 * 0.12, worker._stop.set)
    stopper.start()
    _run(worker)
    worker.close()
    s = worker.stats()
    assert s.drops["device"] == 0 and s.drops["host"] == 0 and s.drops["network"] == 0
    assert s.drops["detect"] >= 20  # each 120 ms stall loses about 24 - 4 queued frames
    assert s.frames + s.drops["detect"] == 100


def test_network_drops_when_receiver_is_gone(small_rig: Rig, render: Callable[[int], np.ndarray],
                                             zctx: zmq.Context) -> None:
    """Nobody accepts on the endpoint: after the high-water mark every packet is a counted network drop."""
    cam = small_rig.cameras[0]
    src = MemorySource(cam, 400.0, render, paced=True, n_frames=200)
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as holder:  # bound, never listening: the port is
        holder.bind(("127.0.0.1", 0))                                 # ours and every connect is refused
        port = holder.getsockname()[1]
        worker = CaptureWorker(cam, src, None, sync_mode="freerun", fps=400.0, ctx=zctx,
                               blobs_endpoint=f"tcp://127.0.0.1:{port}", control_bind=None, send_hwm=5,
                               max_frames=200)
        t0 = time.monotonic()
        _run(worker)
        worker.close()
    s = worker.stats()
    assert time.monotonic() - t0 < 10.0, "the camera loop blocked on the network"  # 0.5 s of frames
    assert s.frames == 200
    assert s.frames_sent <= 20, s  # the high-water mark (5) plus what ZeroMQ holds in its pipes
    assert s.drops["network"] == 200 - s.frames_sent
