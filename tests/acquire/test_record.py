"""Recording: `cagecap record` of the Viky and synthetic rigs, a SIGKILLed worker, a full disk, `cagecap worker`."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import cagecap.core.session as session_mod
import cv2
import numpy as np
import pytest
import zmq
from cagecap.acquire.backends import MemorySource
from cagecap.acquire.record import RecordJob, run_record
from cagecap.acquire.worker import RECORD_COLUMNS, CaptureWorker
from cagecap.core import wire
from cagecap.core.rig import Rig, load_rig
from cagecap.core.session import CameraRecorder, SessionReader, SessionWriter
from cagecap.detect import Detector
from cagecap.server.cli import main as cagecap

from .conftest import REPO, viky_square_centre

VIKY = str(REPO / "rig_configs" / "viky.yaml")
SYNTH = str(REPO / "rig_configs" / "synthetic-8cam.yaml")
ENV = {**os.environ, "PYTHONPATH": str(REPO)}


@pytest.mark.timeout(90)
def test_record_viky_rig(tmp_path: Path) -> None:
    out = tmp_path / "viky"
    results = run_record(RecordJob(rig_path=VIKY, out=str(out), seconds=2.0))
    n_trig = 50  # 2 s at 25 Hz
    reader = SessionReader(out)
    assert reader.camera_ids == ["red", "green", "blue"] and reader.fps == 25.0
    sets = []
    for take in reader.cameras():
        frames = take.frames.tolist()
        sets.append(set(frames))
        assert frames == sorted(frames) and set(frames) <= set(range(n_trig))
        r = results[take.id]
        assert r.frames == len(frames) and r.frames + sum(r.drops.values()) == n_trig  # every trigger accounted
        blobs = take.blobs()
        assert all(blobs[f].size == 1 for f in frames)  # one blob (the square) per frame
        # the blob is exactly where Viky drew the square in that device frame (1 px per device frame)
        ex, ey = viky_square_centre(take.columns["device_frame"])
        assert np.array_equal([blobs[f]["x"][0] for f in frames], ex)
        assert np.array_equal([blobs[f]["y"][0] for f in frames], ey)
        assert np.all(take.columns["trigger"] == take.frames)
        img = take.image(frames[len(frames) // 2])
        b = blobs[frames[len(frames) // 2]]
        assert img.shape == (400, 400) and img[int(b["y"][0]), int(b["x"][0])] == 0  # the square is there
    # frame numbers match across the three cameras (frame k = trigger k everywhere).  On a quiet machine
    # all 50 are common and frame k's host timestamps agree within 10 ms (measured); on one so loaded
    # that a worker is not scheduled for 3 trigger periods, triggers are lost and counted above as
    # device drops, and arrival times say more about the scheduler than the cameras, so neither the
    # count nor the timing is asserted more tightly here.
    common = sorted(set.intersection(*sets))
    assert len(common) >= n_trig // 2
    cap = json.loads((out / "capture.json").read_text())
    assert cap["triggers"] == n_trig and cap["sync"] == "software"
    assert {c: v["recorded"] for c, v in cap["cameras"].items()} == {c: r.frames for c, r in results.items()}
    for c, v in cap["cameras"].items():  # the session folder's own account adds up, every drop with a cause
        assert v["triggered"] == n_trig and v["recorded"] + sum(v["drops"].values()) == n_trig, (c, v)
        assert v["drops"].get("unaccounted", 0) == 0 and v["worker"]["frames"] == results[c].frames
    assert cap["complete"] and cap["balanced"]


@pytest.mark.timeout(90)
def test_cagecap_record_synthetic_blobs_only(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "syn"
    code = cagecap(["record", "--rig", SYNTH, "--seconds", "1", "--out", str(out), "--blobs-only",
                    "--cameras", "cam0,cam1"])
    assert code == 0
    assert "cam0:" in capsys.readouterr().out
    reader = SessionReader(out)
    assert reader.camera_ids == ["cam0", "cam1"]
    for take in reader.cameras():
        assert not take.has_images and take.frames.size >= 30
        blobs = take.blobs()
        assert np.mean([blobs[int(f)].size for f in take.frames]) > 10  # the actor's markers were detected


def _wait_for(cond: Callable[[], bool], timeout_s: float) -> bool:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if cond():
            return True
        time.sleep(0.05)
    return False


@pytest.mark.timeout(90)
def test_worker_killed_mid_recording_leaves_valid_session(tmp_path: Path, zctx: zmq.Context) -> None:
    """`cagecap worker --record` on Viky; SIGKILL the camera process while it writes; the session reads."""
    out = tmp_path / "killed"
    SessionWriter(out, load_rig(VIKY), ["red"]).close()
    pull = zctx.socket(zmq.PULL)
    pull.setsockopt(zmq.LINGER, 0)
    bport = pull.bind_to_random_port("tcp://127.0.0.1")
    sub = zctx.socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    sub.setsockopt(zmq.SUBSCRIBE, b"stats")
    sport = sub.bind_to_random_port("tcp://127.0.0.1")
    proc = subprocess.Popen([sys.executable, "-m", "cagecap.server.cli", "worker", "--rig", VIKY, "--cameras", "red",
                             "--sync", "freerun", "--connect", f"tcp://127.0.0.1:{bport}",
                             "--stats", f"tcp://127.0.0.1:{sport}", "--record", str(out), "--store", "png"],
                            env=ENV, cwd=REPO)
    try:
        pid = None
        t_end = time.monotonic() + 40
        while pid is None and time.monotonic() < t_end:
            if sub.poll(500):
                st = wire.decode(sub.recv_multipart())
                if isinstance(st, wire.WorkerStats) and st.state == "running":
                    pid = st.pid
        assert pid is not None and pid != proc.pid  # the camera runs in its own process
        csv = out / "red" / "frames.csv"
        assert _wait_for(lambda: csv.read_text().count("\n") > 41, 20)  # header + more than 40 frames
        os.kill(pid, signal.SIGKILL)
        time.sleep(0.3)
        proc.send_signal(signal.SIGTERM)
        proc.wait(15)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
        sub.close(0)
        pull.close(0)
    take = SessionReader(out).camera("red")
    frames = take.frames.tolist()
    assert len(frames) > 40 and frames == list(range(len(frames)))
    blobs = take.blobs()
    for f in frames:  # every listed frame is complete: image readable, its blob written
        assert take.image(f).shape == (400, 400)
        assert blobs[f].size == 1
    assert len(list((out / "red" / "frames").glob("*.tmp"))) <= 1  # at most the one being written when killed


@pytest.mark.timeout(30)
def test_full_disk_stops_recording_and_keeps_what_was_written(tmp_path: Path, small_rig: Rig,
                                                              render: Callable[[int], np.ndarray],
                                                              zctx: zmq.Context,
                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    cam = small_rig.cameras[0]
    out = tmp_path / "full"
    SessionWriter(out, small_rig).close()
    real = session_mod._write_png
    calls = [0]

    def write_png(path: Path, image: np.ndarray) -> None:
        calls[0] += 1
        if calls[0] > 20:
            raise OSError(errno.ENOSPC, "No space left on device")
        real(path, image)

    monkeypatch.setattr(session_mod, "_write_png", write_png)
    rec = CameraRecorder(out / cam.id, RECORD_COLUMNS, store="png")
    worker = CaptureWorker(cam, MemorySource(cam, 100.0, render), Detector.from_camera(cam), sync_mode="freerun",
                           fps=100.0, ctx=zctx, control_bind=None, recorder=rec, max_frames=60)
    result: list[int] = []
    t = threading.Thread(target=lambda: result.append(worker.run()), daemon=True)
    t.start()
    t.join(10)
    worker.close()
    # the recording stopped, the worker did not: it streamed on to its 60 frames and says why in its heartbeat
    assert result == [0] and worker.frames == 60 and worker.stats().state == "stopped"
    err = worker.stats().recording_error
    assert err.startswith("disk full on ") and "at frame 20" in err and "20 frames before it are kept" in err
    take = SessionReader(out).camera(cam.id)
    assert take.frames.tolist() == list(range(20))
    assert all(cv2.imread(str(out / cam.id / "frames" / f"{f:06d}.png")) is not None for f in range(20))


@pytest.mark.timeout(60)
def test_cagecap_worker_streams_synthetic_camera(zctx: zmq.Context) -> None:
    pull = zctx.socket(zmq.PULL)
    pull.setsockopt(zmq.LINGER, 0)
    port = pull.bind_to_random_port("tcp://127.0.0.1")
    proc = subprocess.Popen([sys.executable, "-m", "cagecap.server.cli", "worker", "--rig", SYNTH, "--cameras", "cam3",
                             "--sync", "freerun", "--frames", "30", "--connect", f"tcp://127.0.0.1:{port}"],
                            env=ENV, cwd=REPO)
    try:
        packets = []
        while len(packets) < 30 and pull.poll(30000):
            packets.append(wire.decode(pull.recv_multipart()))
        assert proc.wait(20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
        pull.close(0)
    frames = [p.frame for p in packets]
    assert len(frames) == 30 and frames == sorted(frames) and frames[0] == 0
    assert all(p.camera_id == "cam3" for p in packets)
    assert np.mean([p.blobs.size for p in packets]) > 10
    assert all(p.sent_ns >= p.host_timestamp_ns for p in packets)
