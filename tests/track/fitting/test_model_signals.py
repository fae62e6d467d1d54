"""The live tracker with an actor model stops within a second on SIGINT and SIGTERM, with a backlog
of frames waiting (a real `cagecap tracker --model` process, real ZeroMQ, real signals)."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest
import zmq
from cagecap.core import wire
from cagecap.core.rig import save_rig
from cagecap.synth import SyntheticTake

FRAMES = 300
SENT = 600  # frames sent (the take twice): more than the tracker fits before the signal


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_tracker_with_model_stops_within_a_second(rig8, tmp_path, sig):
    take = SyntheticTake(rig8, motion="walk", n_frames=FRAMES, seed=17)
    blobs = [[take.blobs(cam.index, f) for cam in take.cameras] for f in range(FRAMES)]
    rig_path = tmp_path / "rig.yaml"
    save_rig(rig8, rig_path)
    model = tmp_path / "actor.yaml"
    take.actor.save(model)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "cagecap.server.cli", "tracker", "--rig", str(rig_path),
                             "--listen", "tcp://127.0.0.1:*", "--publish", "", "--model", str(model),
                             "--out", str(tmp_path / "out"), "--set", "deadline_periods=1000"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    ctx = zmq.Context()
    push = ctx.socket(zmq.PUSH)
    push.setsockopt(zmq.LINGER, 0)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        m = re.search(r"blobs on (tcp://\S+),", line)
        assert m, line
        push.connect(m.group(1))
        # every frame at once: far more than the tracker can fit before the signal
        for f in range(SENT):
            for cam in take.cameras:
                push.send_multipart(wire.encode(wire.BlobPacket(
                    camera_id=cam.id, frame=f, trigger=f, device_timestamp_ns=-1, host_timestamp_ns=time.time_ns(),
                    exposure_us=float("nan"), detect_us=0.0, flags=0, blobs=blobs[f % FRAMES][cam.index],
                    sent_ns=time.time_ns())))
        time.sleep(1.5)
        assert proc.poll() is None, proc.stdout.read()
        t0 = time.monotonic()
        proc.send_signal(sig)
        proc.wait(timeout=10)
        stop_s = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if proc.stdout is not None:
            proc.stdout.close()
        push.close(0)
        ctx.term()
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    done = report["model"]["frames"]
    print(f"{sig.name}: stopped in {stop_s:.2f} s after {done} frames, "
          f"{report.get('frames_dropped_at_stop', 0)} pending frames dropped")
    assert proc.returncode == 0
    assert stop_s <= 1.0
    assert 0 < done < SENT  # it was working through a backlog
    assert (tmp_path / "out" / "joints.csv").is_file()
