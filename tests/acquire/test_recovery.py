"""Append-only recording: a restarted recorder reconciles and appends; a SIGKILLed worker loses nothing unnamed."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import zmq
from cagecap.acquire.worker import RECORD_COLUMNS
from cagecap.core import wire
from cagecap.core.blobs import make_blobs
from cagecap.core.recovery import account_camera, read_drops, reconcile_camera, stored_frames
from cagecap.core.rig import load_rig
from cagecap.core.session import CameraRecorder, SessionReader, SessionWriter, frame_name
from cagecap.core.video_store import VIDEO_NAME, VideoStore, scan_video
from cagecap.server.pipeline import free_tcp_port
from cagecap.synth.backend import make_source
from cagecap.synth.small_rig import small_synthetic_rig, write_small_synthetic_rig

from .conftest import REPO

ENV = {**os.environ, "PYTHONPATH": str(REPO)}


def _image(frame: int) -> np.ndarray:
    img = np.zeros((24, 32), np.uint8)
    img[frame % 24, frame % 32] = 255  # the frame number is readable from the image
    return img


def _blobs(frame: int) -> np.ndarray:
    return make_blobs(np.array([float(frame)]), np.array([2.0 * frame]), radius=np.array([1.5]))


def test_resumed_recorder_reconciles_and_appends(tmp_path: Path) -> None:
    rng = np.random.default_rng(int.from_bytes(os.urandom(4), "little"))
    n_first = int(rng.integers(5, 30))
    out = tmp_path / "s"
    SessionWriter(out, small_synthetic_rig(1), ["cam0"]).close()
    folder = out / "cam0"
    rec = CameraRecorder(folder, RECORD_COLUMNS, store="png")
    lost = {"device": 0, "host": 0, "detect": 0, "network": 0}
    frames = [f for f in range(n_first + 5) if f not in (3, 4)]
    for f in frames[:n_first]:
        if f == 5:
            lost["device"] = 1
            lost["detect"] = 1
        rec.write(f, 1000 + f, _image(f), _blobs(f), (-1, f, f, 100.0), dict(lost))
    written = list(frames[:n_first])
    rec.close()  # everything flushed, as after a "kill -9"; then the crash leftovers of the next frames:
    k = written[-1] + 1
    cv2.imwrite(str(folder / "frames" / frame_name(k)), _image(k))            # image, no row
    (folder / "frames" / (frame_name(k + 1) + ".tmp")).write_bytes(b"\x89PNG torn")  # torn image
    (folder / "frames" / frame_name(k + 2)).write_bytes(b"not a png")          # unreadable, no row
    with open(folder / "frames.csv", "a") as f:
        f.write(f"{k + 3},123")  # torn row, no newline
    before = (folder / "frames.csv").read_bytes()

    rec2 = CameraRecorder(folder, RECORD_COLUMNS, store="video")  # the restarted worker (keeps the folder's PNGs)
    assert rec2.resumed and rec2.store == "png" and rec2.recovered.listed == [k] and rec2.recovered.damaged == [k + 2]
    assert rec2.recovered.torn_images == [k + 1]
    assert (folder / "recovered" / frame_name(k + 2)).is_file()
    after = (folder / "frames.csv").read_bytes()
    assert after.startswith(before[: before.rfind(b"\n") + 1])  # nothing recorded was cut
    rec2.write(k - 1, 1, _image(0), _blobs(0), (-1, 0, 0, 1.0), dict(lost))  # numbering restarted: refused
    assert rec2.skipped == 1
    resume_at = k + 10
    rec2.write(resume_at, 5000, _image(resume_at), _blobs(resume_at), (-1, 0, resume_at, 1.0), dict(lost))
    rec2.close()
    text = (folder / "frames.csv").read_text()
    assert text.count("frame,timestamp_ns") == 1
    take = SessionReader(out).camera("cam0")
    assert take.frames.tolist() == written + [k, resume_at]
    for f in take.frames.tolist():
        img = take.image(f)
        assert img[f % 24, f % 32] == 255
    listed = {int(p.stem) for p in (folder / "frames").glob("*.png")}
    assert listed == set(take.frames.tolist())  # every image on disk is listed
    drops = read_drops(folder)
    assert {f: drops[f] for f in (3, 4)} in ({3: "device", 4: "detect"}, {3: "detect", 4: "device"})
    assert all(drops[f] == "restart" for f in range(k + 1, resume_at))
    acc = account_camera(folder, 0, resume_at + 4)
    assert acc.balanced and acc.drops["unaccounted"] == 0 and acc.recorded == len(written) + 2
    assert acc.drops["restart"] == resume_at - k - 1 and acc.drops["stop_skew"] == 4
    assert "listed" in (folder / "recovered.csv").read_text()


def test_resumed_video_recorder_reconciles_and_appends(tmp_path: Path) -> None:
    """The video store after a crash: a frame in video.mkv without its row is listed (with the video's
    own number and timestamp), a torn last frame is cut, a torn row is cut; then the same file goes on."""
    rng = np.random.default_rng(int.from_bytes(os.urandom(4), "little"))
    n_first = int(rng.integers(5, 25))
    out = tmp_path / "s"
    SessionWriter(out, small_synthetic_rig(1), ["cam0"], store="video").close()
    folder = out / "cam0"
    truth = {f: rng.integers(0, 256, (24, 32), dtype=np.uint8) for f in range(n_first + 40)}
    lost = {"device": 0, "host": 0, "detect": 0, "network": 0}
    with CameraRecorder(folder, RECORD_COLUMNS, store="video") as rec:
        for f in range(n_first):
            rec.write(f, 1000 + f, truth[f], _blobs(f), (-1, f, f, 100.0), dict(lost))
    k = n_first
    with VideoStore(folder / VIDEO_NAME) as vs:  # killed after the frame, before its row
        vs.write(k, 777_000 + k, truth[k])
    with VideoStore(folder / VIDEO_NAME) as vs:  # killed inside the next frame's pixels
        vs.write(k + 1, 888, truth[k + 1])
    index = scan_video(folder / VIDEO_NAME)
    size = int(index.clusters[-1])  # where frame k's Cluster ends
    os.truncate(folder / VIDEO_NAME, int(index.offsets[-1]) + int(rng.integers(0, 24 * 32)))
    with open(folder / "frames.csv", "a") as f:
        f.write(f"{k + 3},123")  # torn row, no newline
    before = (folder / "frames.csv").read_bytes()

    rec2 = CameraRecorder(folder, RECORD_COLUMNS, store="png")  # the restarted worker keeps the folder's video
    assert rec2.resumed and rec2.store == "video" and rec2.recovered.listed == [k]
    assert (folder / VIDEO_NAME).stat().st_size == size  # cut back to the last complete frame
    assert (folder / "frames.csv").read_bytes().startswith(before[: before.rfind(b"\n") + 1])
    resume_at = k + int(rng.integers(3, 30))
    rec2.write(resume_at, 5000, truth[resume_at], _blobs(resume_at), (-1, 0, resume_at, 1.0), dict(lost))
    rec2.close()
    take = SessionReader(out).camera("cam0")
    assert take.frames.tolist() == [*range(n_first), k, resume_at]
    assert take.timestamps_ns[n_first] == 777_000 + k  # the listed frame's time is the video's, exact
    for f in take.frames.tolist():
        assert np.array_equal(take.image(f), truth[f])
    assert not (folder / "frames").exists() and stored_frames(folder) == set(take.frames.tolist())
    assert all(read_drops(folder)[f] == "restart" for f in range(k + 1, resume_at))
    acc = account_camera(folder, 0, resume_at)
    assert acc.balanced and acc.drops["unaccounted"] == 0 and acc.drops["restart"] == resume_at - k - 1
    notes = (folder / "recovered.csv").read_text()
    assert "listed" in notes and "cut" in notes
    assert scan_video(folder / VIDEO_NAME).frames.tolist() == take.frames.tolist()


def test_reconcile_is_idempotent(tmp_path: Path) -> None:
    out = tmp_path / "s"
    SessionWriter(out, small_synthetic_rig(1), ["cam0"], extra_columns=RECORD_COLUMNS).close()
    folder = out / "cam0"
    cv2.imwrite(str(folder / "frames" / frame_name(7)), _image(7))
    first = reconcile_camera(folder)
    second = reconcile_camera(folder)
    assert first.listed == [7] and not second.changed
    assert SessionReader(out).camera("cam0").frames.tolist() == [7]


def _stats_until(sub: zmq.Socket, cond, timeout_s: float) -> wire.WorkerStats | None:  # noqa: ANN001
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if sub.poll(200):
            st = wire.SafeDecoder()(sub.recv_multipart())
            if isinstance(st, wire.WorkerStats) and cond(st):
                return st
    return None


def _truth(rig_path: Path):  # noqa: ANN202 -- frame number -> the image the synthetic camera rendered for it
    rig = load_rig(rig_path)
    src = make_source(rig, rig.cameras[0], rig.fps)
    take = src.take
    return lambda n: take.render(rig.cameras[0].id, take.start_frame + (n - take.start_frame) % take.n_frames)


@pytest.mark.timeout(120)
def test_sigkilled_worker_restarts_and_appends(tmp_path: Path, zctx: zmq.Context) -> None:
    """A real `cagecap worker --record` (video store) is SIGKILLed and started again (as the supervisor
    does); every frame listed when it died, and after the restart, reads back bit-exact."""
    rig_path = write_small_synthetic_rig(tmp_path / "rig.yaml", n_cameras=1, fps=40.0)
    out = tmp_path / "take"
    SessionWriter(out, small_synthetic_rig(1, fps=40.0), ["cam0"], store="video").close()
    pull = zctx.socket(zmq.PULL)
    pull.setsockopt(zmq.LINGER, 0)
    bport = pull.bind_to_random_port("tcp://127.0.0.1")
    sub = zctx.socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    sub.setsockopt(zmq.SUBSCRIBE, b"stats")
    sport = sub.bind_to_random_port("tcp://127.0.0.1")
    tport = free_tcp_port()
    trig = subprocess.Popen([sys.executable, "-m", "cagecap.server.cli", "trigger", "--rig", str(rig_path),
                             "--bind", f"tcp://127.0.0.1:{tport}", "--start-delay", "0"], env=ENV, cwd=REPO)
    argv = [sys.executable, "-m", "cagecap.server.cli", "worker", "--rig", str(rig_path), "--cameras", "cam0",
            "--trigger", f"tcp://127.0.0.1:{tport}", "--connect", f"tcp://127.0.0.1:{bport}",
            "--stats", f"tcp://127.0.0.1:{sport}", "--record", str(out), "--store", "video"]
    procs = [subprocess.Popen(argv, env=ENV, cwd=REPO)]
    csv = out / "cam0" / "frames.csv"
    video = out / "cam0" / VIDEO_NAME
    truth = _truth(rig_path)
    try:
        st = _stats_until(sub, lambda s: s.state == "running" and s.frames > 30, 40)
        assert st is not None, "the first worker never recorded 30 frames"
        os.kill(st.pid, signal.SIGKILL)
        assert procs[0].wait(15) != 0
        rows_before = csv.read_bytes()
        killed = SessionReader(out).camera("cam0")  # as the kill left it, before any repair
        assert killed.frames.size > 20
        for f in killed.frames.tolist():  # every frame up to the last row: bit-exact
            assert np.array_equal(killed.image(f), truth(f)), f
        killed.close()
        procs.append(subprocess.Popen(argv, env=ENV, cwd=REPO))
        st2 = _stats_until(sub, lambda s: s.pid != st.pid and s.state == "running" and s.frames > 20, 40)
        assert st2 is not None, "the restarted worker never recorded 20 frames"
        procs[1].send_signal(signal.SIGTERM)
        assert procs[1].wait(15) == 0
    finally:
        for p in [*procs, trig]:
            if p.poll() is None:
                p.kill()
                p.wait(5)
        sub.close(0)
        pull.close(0)
    rows_after = csv.read_bytes()
    assert rows_after.startswith(rows_before[: rows_before.rfind(b"\n") + 1])  # appended, never truncated
    take = SessionReader(out).camera("cam0")
    frames = take.frames.tolist()
    assert frames == sorted(frames) and len(frames) == len(set(frames)) and len(frames) > killed.frames.size + 15
    assert not (out / "cam0" / "frames").exists() and stored_frames(out / "cam0") == set(frames)  # all listed
    for f in frames:
        assert np.array_equal(take.image(f), truth(f)), f
    cap = cv2.VideoCapture(str(video))  # OpenCV reads the continued video, frames in frames.csv order
    for f in frames:
        ok, img = cap.read()
        assert ok and np.array_equal(img[..., 0], truth(f)), f
    assert not cap.read()[0]
    cap.release()
    acc = account_camera(out / "cam0", frames[0], frames[-1])
    assert acc.balanced and acc.drops["unaccounted"] == 0, acc.as_dict()
    assert acc.drops["restart"] > 0  # the frames while no worker ran are named as such
