"""Control port (REQ/REP) and heartbeats (PUB/SUB) of a running worker, over real sockets."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np
import pytest
import zmq
from cagecap.acquire.backends import MemorySource
from cagecap.acquire.worker import CaptureWorker
from cagecap.core import wire
from cagecap.core.rig import Rig
from cagecap.detect import Detector

pytestmark = pytest.mark.timeout(30)


def _ask(req: zmq.Socket, msg: wire.Control) -> wire.Message:
    req.send_multipart(wire.encode(msg))
    assert req.poll(3000), f"no answer to {msg.command}"
    return wire.decode(req.recv_multipart())


def test_control_and_heartbeats(small_rig: Rig, render: Callable[[int], np.ndarray], zctx: zmq.Context) -> None:
    cam = small_rig.cameras[0]
    sub = zctx.socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    sub.setsockopt(zmq.SUBSCRIBE, b"stats")
    sport = sub.bind_to_random_port("tcp://127.0.0.1")
    pull = zctx.socket(zmq.PULL)
    pull.setsockopt(zmq.LINGER, 0)
    bport = pull.bind_to_random_port("tcp://127.0.0.1")
    det = Detector.from_camera(cam)
    worker = CaptureWorker(cam, MemorySource(cam, 100.0, render), det, sync_mode="freerun", fps=100.0, ctx=zctx,
                           blobs_endpoint=f"tcp://127.0.0.1:{bport}", stats_endpoint=f"tcp://127.0.0.1:{sport}",
                           control_bind="tcp://127.0.0.1:0", heartbeat_s=0.1)
    t = threading.Thread(target=worker.run, daemon=True)
    t.start()
    req = zctx.socket(zmq.REQ)
    req.setsockopt(zmq.LINGER, 0)
    try:
        beats = []
        while len(beats) < 12 and sub.poll(3000):  # 1.2 s: the per-second rates are full
            m = wire.decode(sub.recv_multipart())
            assert isinstance(m, wire.WorkerStats)
            beats.append(m)
        assert len(beats) == 12
        assert [b.seq for b in beats] == list(range(beats[0].seq, beats[0].seq + 12))  # gaps would show PUB loss
        hb = beats[-1]
        assert hb.state == "running" and hb.camera_id == "m0" and hb.control_endpoint == worker.control_endpoint
        assert hb.fps > 50 and hb.blob_count == pytest.approx(1.0) and hb.detect_ms > 0
        req.connect(hb.control_endpoint)

        r = _ask(req, wire.Control("set_detector", request_id=1, params={"threshold": 250}))
        assert isinstance(r, wire.ControlReply) and r.ok and r.request_id == 1
        assert det.config.threshold == 250
        applied_at = worker.last_frame
        p = None
        while pull.poll(2000):
            p = wire.decode(pull.recv_multipart())
            if p.frame > applied_at + 1:
                break
        assert p is not None and p.frame > applied_at + 1
        assert p.blobs.size == 0  # the 200 DN spot is below the new threshold
        r = _ask(req, wire.Control("set_detector", request_id=2, params={"threshold": "high"}))
        assert isinstance(r, wire.ControlReply) and not r.ok and "threshold" in r.message  # refused, still alive

        r = _ask(req, wire.Control("configure", request_id=3, params={"exposure_us": 250, "gain_db": 3}))
        assert r.data == {"exposure_us": "ok", "gain_db": "not supported by this backend"} and not r.ok

        r = _ask(req, wire.Control("stop", request_id=4))
        assert r.ok
        time.sleep(0.2)
        frames_stopped = worker.frames
        time.sleep(0.3)
        assert worker.frames == frames_stopped  # acquisition is really off
        r = _ask(req, wire.Control("status", request_id=5))
        assert r.message == "stopped" and r.data["stats"]["state"] == "stopped"
        assert _ask(req, wire.Control("start", request_id=6)).ok
        time.sleep(0.3)
        assert worker.frames > frames_stopped

        r = _ask(req, wire.Control("preview", request_id=7, camera_id="someone-else"))
        assert not r.ok and "m0" in r.message
        req.send_multipart([b"control", b"garbage"])  # malformed: answered, counted, worker keeps running
        assert req.poll(3000) and not wire.decode(req.recv_multipart()).ok

        r = _ask(req, wire.Control("shutdown", request_id=8))
        assert r.ok
        t.join(5)
        assert not t.is_alive()
        last = None
        while sub.poll(500):
            last = wire.decode(sub.recv_multipart())
        assert last is not None and last.state == "stopped"  # the final heartbeat says so
    finally:
        worker._stop.set()
        t.join(5)
        req.close(0)
        sub.close(0)
        pull.close(0)
        worker.close()


def test_flags_for_replay_and_truncation(small_rig: Rig, zctx: zmq.Context) -> None:
    """Three spots with max_markers 2: the packet says the detector had to cut; synthetic-backend frames are
    flagged as not live."""
    from dataclasses import replace

    from .conftest import spot_image

    cam = replace(small_rig.cameras[0], detector={"threshold": 40, "min_area_px": 2, "max_markers": 2})
    img = np.maximum(np.maximum(spot_image(30, 30), spot_image(80, 60)), spot_image(120, 90))
    pull = zctx.socket(zmq.PULL)
    pull.setsockopt(zmq.LINGER, 0)
    port = pull.bind_to_random_port("tcp://127.0.0.1")
    worker = CaptureWorker(cam, MemorySource(cam, 100.0, lambda _s: img, n_frames=3), Detector.from_camera(cam),
                           sync_mode="freerun", fps=100.0, ctx=zctx, blobs_endpoint=f"tcp://127.0.0.1:{port}",
                           control_bind=None)
    worker.run()
    worker.close()
    packets = [wire.decode(pull.recv_multipart()) for _ in range(3) if pull.poll(1000)]
    pull.close(0)
    assert len(packets) == 3
    assert all(p.blobs.size == 2 and p.flags & wire.FLAG_BLOBS_TRUNCATED for p in packets)
    assert all(p.flags & wire.FLAG_REPLAY and p.flags & wire.FLAG_FREE_RUN for p in packets)
