"""docs/examples/cagecap_client.py (pyzmq + msgpack only, written from docs/protocol.md) against a live
tracker: every frame it decodes equals what cagecap's own decoder reads from the same stream."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
from cagecap.core import wire
from cagecap.core.rig import load_rig
from cagecap.synth import SyntheticTake

from tests.conftest import REPO, live_tracker
from tests.stream_feed import feed_and_collect, tracker_spec

CLIENT = REPO / "docs" / "examples" / "cagecap_client.py"
N = 80


def test_reference_client_decodes_the_live_stream(tmp_path):
    rig = load_rig("synthetic-8cam")
    take = SyntheticTake(rig, motion="walk", n_frames=N, seed=12)
    spec = tracker_spec(rig, tmp_path, N)
    with live_tracker(spec, (b"frame3d", b"scene")) as lt:
        client = subprocess.Popen([sys.executable, str(CLIENT), lt.svc.frames_endpoint, "--json", "--timeout", "5"],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        time.sleep(1.0)  # the client's SUB is connected (slow joiner)
        out, err = feed_and_collect(lt, take, N, 50.0, client)
    assert client.returncode == 0, err
    theirs = [json.loads(line) for line in out.splitlines()]
    ours = {m.seq: m for m in lt.got if isinstance(m, wire.Frame3D)}
    frames = [m for m in theirs if m["kind"] == "frame3d"]
    assert len(frames) >= N - 2 and "0 malformed" in err
    assert any(m["kind"] == "scene" and m["cameras"] == rig.camera_ids for m in theirs)
    n_markers = 0
    for m in frames:
        o = ours[m["seq"]]
        assert m["frame"] == o.frame and m["exposure_ns"] == o.exposure_ns and m["clock"] == o.clock == "host"
        assert m["ids"] == o.ids.tolist() and m["labels"] == list(o.labels)
        assert np.array_equal(np.array(m["xyz"]).reshape(-1, 3), o.xyz)  # float64 bit for bit
        assert np.array_equal(np.array(m["residual"], np.float32), o.residual)
        assert m["flags"] == o.flags.tolist()
        assert m["cameras"] == [np.flatnonzero(row).tolist() for row in o.camera_mask()]
        n_markers += len(m["ids"])
    assert n_markers > 20 * len(frames)


def test_reference_client_counts_malformed_messages(zctx):
    import zmq

    pub = zctx.socket(zmq.PUB)
    pub.setsockopt(zmq.LINGER, 0)
    port = pub.bind_to_random_port("tcp://127.0.0.1")
    argv = [sys.executable, str(CLIENT), f"tcp://127.0.0.1:{port}", "--count", "1", "--timeout", "5"]
    client = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(1.0)
    good = wire.Frame3D(frame=7, seq=0, exposure_ns=1, received_ns=2, published_ns=3, ids=np.array([5]),
                        xyz=np.array([[1.0, 2.0, 3.0]]), residual=np.array([0.1]), flags=np.zeros(1, np.uint8),
                        cameras=np.array([[3]], np.uint8), labels=("M0005",), n_cameras=2, clock="device")
    frames = wire.encode(good)
    pub.send_multipart([b"frame3d", b"\xc1"])                      # not msgpack
    pub.send_multipart([bytes(f) for f in frames[:3]])             # raw frames missing
    bad_dtype = list(frames)
    bad_dtype[1] = frames[1].replace(b"<f8", b"<f4")               # xyz declared float32
    pub.send_multipart([bytes(f) for f in bad_dtype])
    pub.send_multipart([bytes(f) for f in frames])
    out, err = client.communicate(timeout=20)
    pub.close()
    assert client.returncode == 0
    assert "frame 7 seq 0: 1 markers" in out and "1 frames, 3 malformed" in err
