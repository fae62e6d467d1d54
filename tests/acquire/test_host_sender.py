"""One packet per host: HostSender over real sockets, and `cagecap worker --one-process` into a real
tracker with a host killed by SIGKILL while the other host's cameras go on."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zmq
from cagecap.acquire.host_sender import HostSender
from cagecap.acquire.trigger import TriggerSpec, run_trigger
from cagecap.core import wire
from cagecap.core.blobs import make_blobs
from cagecap.synth.small_rig import write_small_synthetic_rig
from cagecap.track.service import TrackerSpec

from tests.conftest import live_tracker

REPO = Path(__file__).resolve().parents[2]


def _pkt(cam: str, frame: int, n: int) -> wire.BlobPacket:
    b = make_blobs(np.arange(n, dtype=float) + frame, np.full(n, 3.0), radius=np.ones(n))
    return wire.BlobPacket(cam, frame, frame, -1, time.time_ns(), 100.0, 10.0, 0, b)


def _recv_sets(pull: zmq.Socket, timeout_ms: int = 500) -> list[wire.BlobSet]:
    out = []
    while pull.poll(timeout_ms):
        msg = wire.decode(pull.recv_multipart())
        assert isinstance(msg, wire.BlobSet)
        out.append(msg)
        timeout_ms = 200
    return out


def test_host_sender_one_set_per_frame_waits_a_little_and_retires(zctx: zmq.Context) -> None:
    seed = int.from_bytes(os.urandom(4), "little")
    rng = np.random.default_rng(seed)
    pull = zctx.socket(zmq.PULL)
    pull.setsockopt(zmq.LINGER, 0)
    port = pull.bind_to_random_port("tcp://127.0.0.1")
    cams = ("a", "b", "c")
    skipped = {int(f) for f in rng.choice(np.arange(5, 40), 6, replace=False)}  # frames camera c loses
    # 5 periods of wait (not the default half period): a loaded test machine may delay a camera thread by
    # more than 5 ms, and the exact sets below are the subject here, not the latency
    with HostSender(zctx, f"tcp://127.0.0.1:{port}", cams, fps=100.0, wait_periods=5.0) as sender:
        time.sleep(0.2)
        t0 = time.monotonic() + 0.05

        def camera(cam: str) -> None:  # triggered with the others every 10 ms, 0-2 ms of detection jitter
            for f in range(60):
                if cam == "c" and (f in skipped or f >= 50):
                    continue  # c loses some frames, then its loop ends (retired below)
                time.sleep(max(0.0, t0 + f * 0.01 + float(rng.uniform(0, 0.002)) - time.monotonic()))
                sender.submit(_pkt(cam, f, int(rng.integers(0, 5))))
            if cam == "c":
                sender.retire("c")

        threads = [threading.Thread(target=camera, args=(c,)) for c in cams]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        t_wait = time.monotonic()
        sets = _recv_sets(pull)
    pull.close(0)
    assert time.monotonic() - t_wait < 2.0
    by_frame = {s.frames[0]: s for s in sets}
    assert sorted(by_frame) == list(range(60)) and len(sets) == 60, seed  # one set per frame, nothing lost
    for f, s in by_frame.items():
        assert set(s.frames) == {f} and sum(s.counts) == s.blobs.size
        want = ("a", "b") if f in skipped or f >= 50 else cams
        assert s.camera_ids == want, (seed, f, s.camera_ids)
        for p in s.packets():  # each camera's blobs, intact
            assert np.all(p.blobs["x"] == np.arange(p.blobs.size) + f)
    assert sender.sent == {"a": 60, "b": 60, "c": 50 - len(skipped)} and sender.dropped == {"a": 0, "b": 0, "c": 0}


def test_host_sender_counts_network_drops_per_camera(zctx: zmq.Context, tmp_path: Path) -> None:
    """Nobody listening and a high-water mark of 1: ZeroMQ takes one set, no more; each camera of each
    set it would not take counts a network drop."""
    with HostSender(zctx, f"ipc://{tmp_path}/nobody", ("a", "b"), fps=100.0, send_hwm=1) as sender:
        for f in range(5):
            sender.submit(_pkt("a", f, 2))
            sender.submit(_pkt("b", f, 1))
        assert sender.dropped == {"a": 4, "b": 4} and sender.sent == {"a": 1, "b": 1} and sender.sets_sent == 1


def _host(rig: Path, cams: str, blobs: str, stats: str, trigger: str) -> subprocess.Popen:
    with open(rig.parent / f"host-{cams}.log", "w") as log:
        return subprocess.Popen([sys.executable, "-m", "cagecap.server.cli", "worker", "--rig", str(rig), "--cameras",
                                 cams, "--one-process", "--connect", blobs, "--stats", stats, "--trigger", trigger],
                                env={**os.environ, "PYTHONPATH": str(REPO)}, cwd=REPO, start_new_session=True,
                                stdout=subprocess.DEVNULL, stderr=log)


@pytest.mark.timeout(150)
def test_one_process_hosts_into_the_tracker_and_a_host_killed(tmp_path: Path) -> None:
    """Two worker processes of two cameras each (software trigger): the tracker receives one BlobSet
    per frame and host; SIGKILL of one host's process group leaves its cameras dead and the other
    host's frames going on."""
    rig = write_small_synthetic_rig(tmp_path / "rig.yaml", n_cameras=4, fps=50.0)
    spec = TrackerSpec(rig_path=str(rig), blobs_endpoint="tcp://127.0.0.1:*", frames_endpoint="tcp://127.0.0.1:*",
                       stats_endpoint="tcp://127.0.0.1:*", overrides={"dead_after_frames": 10})
    bound: list[str] = []
    go, stop_trig = threading.Event(), threading.Event()
    trig = threading.Thread(target=run_trigger, args=(TriggerSpec("tcp://127.0.0.1:*", 50.0),), daemon=True,
                            kwargs=dict(stop=stop_trig, on_bound=bound.append, go=go))
    trig.start()
    while not bound:
        time.sleep(0.01)
    with live_tracker(spec, topics=(b"frame3d",)) as lt:
        kinds: dict[str, int] = {}

        class Counting(wire.SafeDecoder):  # what arrives on the tracker's sockets, by kind
            def __call__(self, frames):  # type: ignore[no-untyped-def]
                msg = super().__call__(frames)
                kinds[type(msg).__name__] = kinds.get(type(msg).__name__, 0) + 1
                return msg

        hosts = [_host(rig, c, lt.svc.blobs_endpoint, lt.svc.stats_endpoint, bound[0])
                 for c in ("cam0,cam1", "cam2,cam3")]
        try:
            t_end = time.monotonic() + 90
            while len(lt.svc.worker_stats) < 4 or any(s.state != "running" for s in lt.svc.worker_stats.values()):
                assert time.monotonic() < t_end, "the worker hosts did not start"
                assert all(h.poll() is None for h in hosts), [p.read_text() for p in tmp_path.glob("host-*.log")]
                time.sleep(0.1)
            time.sleep(0.5)
            lt.svc.decoder = Counting()
            go.set()
            while lt.svc.frames_done < 60 and time.monotonic() < t_end:
                lt.drain(0)
                time.sleep(0.02)
            full = lt.svc.frames_done
            os.killpg(hosts[1].pid, signal.SIGKILL)  # host 2 and everything it started
            hosts[1].wait(10)
            while lt.svc.frames_done < full + 80 and time.monotonic() < t_end:
                lt.drain(0)
                time.sleep(0.02)
            t_last = time.monotonic() + 0.3  # what is still on its way (bounded: host 1 keeps publishing)
            while time.monotonic() < t_last:
                lt.drain(0)
                time.sleep(0.02)
            report = lt.svc.report()
        finally:
            stop_trig.set()
            for h in hosts:
                if h.poll() is None:
                    h.terminate()
                    h.wait(10)
    frames = [m for m in lt.got if isinstance(m, wire.Frame3D)]
    assert kinds.get("BlobSet", 0) >= 2 * 60 and kinds.get("BlobPacket", 0) == 0, kinds
    assert kinds.get("NoneType", 0) == 0, kinds
    assert len(frames) >= full + 60
    assert frames[-1].cameras_reported == 2  # host 1's cameras go on after host 2 was killed
    cams = report["cameras"]
    assert cams["cam2"]["dead"] and cams["cam3"]["dead"] and not cams["cam0"]["dead"]
    assert cams["cam0"]["frames_received"] >= full + 70 and cams["cam1"]["frames_received"] >= full + 70
    assert cams["cam2"]["dropped"]["missing"] >= 10
