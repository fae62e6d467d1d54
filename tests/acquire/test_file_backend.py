"""The file backend replays a recorded session exactly: frame numbers, timestamps, images, gaps, pacing."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zmq
from cagecap.acquire.backends import open_source
from cagecap.acquire.worker import CaptureWorker
from cagecap.core import wire
from cagecap.core.blobs import make_blobs
from cagecap.core.rig import Rig, rig_from_dict
from cagecap.core.session import SessionWriter
from cagecap.detect import Detector

from .conftest import H, W, spot_image, truth_xy

pytestmark = pytest.mark.timeout(60)

FRAMES = [int(f) for f in range(40, 100) if f not in (45, 46, 47, 80)]  # 4 frames dropped in the recording
T0 = 1_797_000_000_000_000_000


def _record(tmp: Path, small_rig: Rig, with_images: bool = True) -> Path:
    out = tmp / "take"
    rng = np.random.default_rng(3)
    with SessionWriter(out, small_rig, write_images=with_images) as w:
        for f in FRAMES:
            x, y = truth_xy(f)
            ts = T0 + f * 10_000_000 + int(rng.integers(-300_000, 300_000))
            w.write("m0", f, ts, spot_image(x, y) if with_images else None, make_blobs([x], [y], area=[9.0]))
    return out


def _file_rig(session: Path, pace: str) -> Rig:
    return rig_from_dict({"name": "replay", "fps": 100, "sync": {"mode": "freerun"},
                          "cameras": [{"id": "m0", "backend": "file", "resolution": [W, H],
                                       "source": {"session": str(session), "pace": pace},
                                       "detector": {"threshold": 40, "min_area_px": 2}}]})


def test_replays_exactly(tmp_path: Path, small_rig: Rig) -> None:
    session = _record(tmp_path, small_rig)
    rig = _file_rig(session, "fast")
    src = open_source(rig, rig.cameras[0])
    src.start()
    got = []
    while (f := src.read(0.1)) is not None:
        got.append(f)
    src.close()
    assert [f.frame_number for f in got] == FRAMES
    from cagecap.core.session import SessionReader

    take = SessionReader(session).camera("m0")
    assert [f.device_timestamp_ns for f in got] == take.timestamps_ns.tolist()
    lost = {f.frame_number: f.lost_before for f in got if f.lost_before}
    assert lost == {48: 3, 81: 1}
    for f in got[::7]:
        assert np.array_equal(f.image, spot_image(*truth_xy(f.frame_number)))  # lossless PNG


def test_recorded_pace(tmp_path: Path, small_rig: Rig) -> None:
    session = _record(tmp_path, small_rig)
    rig = _file_rig(session, "recorded")
    src = open_source(rig, rig.cameras[0])
    src.start()
    t0 = time.monotonic()
    n = 0
    while src.read(0.5) is not None:
        n += 1
    dt = time.monotonic() - t0
    src.close()
    assert n == len(FRAMES)
    span = (FRAMES[-1] - FRAMES[0]) / 100.0  # 0.59 s recorded
    assert span - 0.02 < dt < span + 0.4


@pytest.mark.parametrize("sync_mode", ["freerun", "software", "hardware"])
def test_worker_on_file_source_streams_the_recording(tmp_path: Path, small_rig: Rig, zctx: zmq.Context,
                                                     sync_mode: str) -> None:
    """Whatever the rig's sync mode, a recording keeps its own frame numbers (no trigger is awaited)."""
    session = _record(tmp_path, small_rig)
    rig = _file_rig(session, "fast")
    cam = rig.cameras[0]
    pull = zctx.socket(zmq.PULL)
    pull.setsockopt(zmq.LINGER, 0)
    port = pull.bind_to_random_port("tcp://127.0.0.1")
    src = open_source(rig, cam)
    worker = CaptureWorker(cam, src, Detector.from_camera(cam), sync_mode=sync_mode, fps=100.0, ctx=zctx,
                           blobs_endpoint=f"tcp://127.0.0.1:{port}", control_bind=None, queue_frames=len(FRAMES),
                           trigger_endpoint="tcp://127.0.0.1:9")
    t = threading.Thread(target=worker.run, daemon=True)
    t.start()
    t.join(20)
    assert not t.is_alive()  # ends by itself at the end of the recording
    packets = []
    while pull.poll(200):
        packets.append(wire.decode(pull.recv_multipart()))
    pull.close(0)
    worker.close()
    src.close()
    assert [p.frame for p in packets] == FRAMES
    for p in packets:
        x, y = truth_xy(p.frame)
        assert p.blobs.size == 1 and abs(p.blobs["x"][0] - x) < 0.05 and abs(p.blobs["y"][0] - y) < 0.05
    assert worker.stats().drops["device"] == 4  # the recording's own gaps


def test_blobs_only_session_replays_recorded_blobs(tmp_path: Path, small_rig: Rig, zctx: zmq.Context) -> None:
    session = _record(tmp_path, small_rig, with_images=False)
    rig = _file_rig(session, "fast")
    src = open_source(rig, rig.cameras[0])
    src.start()
    f = src.read(0.1)
    src.close()
    assert f is not None and f.image.size == 0 and f.blobs is not None
    assert f.blobs["x"][0] == pytest.approx(truth_xy(FRAMES[0])[0], abs=1e-6)


def test_colour_frames_round_trip_through_a_session(tmp_path: Path) -> None:
    """An RGBa8 camera is recorded as BGR PNG and replayed in RGBa8 again, pixel for pixel."""
    from cagecap.acquire.backends.base import storable

    rig = rig_from_dict({"name": "c", "fps": 50, "cameras": [
        {"id": "c0", "backend": "synthetic", "resolution": [W, H], "pixel_format": "RGBa8"}]})
    rng = np.random.default_rng(1)
    frames = [np.dstack([rng.integers(0, 256, (H, W, 3), dtype=np.uint8), np.full((H, W), 255, np.uint8)])
              for _ in range(3)]
    with SessionWriter(tmp_path / "s", rig) as w:
        for k, img in enumerate(frames):
            w.write("c0", k, T0 + k, storable(img, "RGBa8"), make_blobs([], []))
    replay = rig_from_dict({"name": "r", "fps": 50, "cameras": [
        {"id": "c0", "backend": "file", "resolution": [W, H], "pixel_format": "RGBa8",
         "source": {"session": str(tmp_path / "s"), "pace": "fast"}}]})
    src = open_source(replay, replay.cameras[0])
    src.start()
    got = [src.read(0.1) for _ in range(3)]
    src.close()
    for f, img in zip(got, frames):
        assert f is not None and np.array_equal(f.image, img)
