"""NatNet (OptiTrack) out of a live tracker, received by the `natnet` PyPI client in another process:
model definitions, every frame, markers equal to ours (mm -> m), skeleton and rigid-body data."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml
from cagecap.core import wire
from cagecap.core.rig import load_rig
from cagecap.synth import SyntheticTake
from cagecap.track.natnet import NatNetConfig
from cagecap.track.streams import StreamBridge

from tests.conftest import REPO, live_tracker
from tests.stream_feed import feed_and_collect, tracker_spec

pytest.importorskip("natnet")
CLIENT = REPO / "tests" / "track" / "natnet_client_proc.py"
BODY = ["LASI", "RASI", "LPSI", "RPSI"]  # the pelvis markers, as a rigid body


def _udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _client(bridge: StreamBridge, data_port: int, mode: str, quiet_s: float) -> subprocess.Popen:
    """The client process; it stops once no frame came for ``quiet_s`` (the model-aided tracker's
    first fit can hold the stream for a few seconds on a loaded machine)."""
    proc = subprocess.Popen([sys.executable, str(CLIENT), str(bridge.natnet_command_port), str(data_port), mode,
                             str(quiet_s)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    line = proc.stdout.readline() if proc.stdout else ""
    assert json.loads(line)["ready"], proc.stderr.read() if proc.stderr else ""
    return proc


def _run(tmp_path, n: int, fps: float, mode: str, version=(4, 1), model: bool = False):
    rig = load_rig("synthetic-8cam")
    take = SyntheticTake(rig, motion="walk", n_frames=n, seed=21)
    kw = {}
    if model:
        path = tmp_path / "actor.yaml"
        take.actor.save(path)
        raw = yaml.safe_load(path.read_text())
        X = take.markers(0)
        ref = X[[take.labels.index(lab) for lab in BODY]]
        raw["rigid_bodies"] = [{"name": "pelvis", "markers": BODY, "reference_mm": ref.tolist()}]
        path.write_text(yaml.safe_dump(raw))
        kw["model"] = str(path)
    spec = tracker_spec(rig, tmp_path, n, **kw)
    data_port = _udp_port()
    cfg = NatNetConfig(command_port=0, data_port=data_port, version=version,
                       multicast_group="239.255.42.99" if mode == "multicast" else "")
    topics = (b"frame3d", b"pose", b"rigid")
    with live_tracker(spec, topics) as lt, StreamBridge(lt.svc.frames_endpoint, natnet=cfg) as br:
        time.sleep(0.3)
        client = _client(br, data_port, mode, 15.0 if model else 3.0)
        out, err = feed_and_collect(lt, take, n, fps, client)
        report = br.report()
    assert client.returncode == 0, err
    assert report["errors"] == 0, report["last_error"]
    msgs = [json.loads(line) for line in out.splitlines()]
    assert "Traceback" not in err, err
    ours = {m.frame: m for m in lt.got if isinstance(m, wire.Frame3D)}
    poses = {m.frame: m for m in lt.got if isinstance(m, wire.Pose)}
    rigid = {m.frame: m for m in lt.got if isinstance(m, wire.RigidBody)}
    return take, msgs, ours, poses, rigid


@pytest.mark.parametrize("mode", ["unicast", "multicast"])
def test_natnet_client_gets_every_frame_at_100hz(tmp_path, mode):
    n = 300
    _, msgs, ours, _, _ = _run(tmp_path, n, 100.0, mode)
    frames = [m for m in msgs if m["kind"] == "frame"]
    numbers = [m["frame"] for m in frames]
    assert len(set(numbers)) >= 0.99 * len(ours) and len(ours) >= 0.99 * n
    assert numbers == sorted(numbers)  # in order
    if mode == "multicast":
        assert len(numbers) == len(set(numbers))  # a multicast client is not also sent unicast
    worst = 0.0
    for m in frames:
        o = ours[m["frame"]]
        pos = np.array([p for _, p, _, _ in m["labeled"]], float).reshape(-1, 3) * 1000.0
        assert pos.shape == o.xyz.shape
        ids = [i & 0xFFFF for i, _, _, _ in m["labeled"]]
        assert ids == [int(i) & 0xFFFF for i in o.ids]
        worst = max(worst, float(np.abs(pos - o.xyz).max()) if pos.size else 0.0)
        assert all(param & 0x10 for _, _, param, _ in m["labeled"])  # no model: every marker unlabelled
        assert len(m["unlabeled"]) == o.ids.size
    assert worst <= 0.001  # mm


@pytest.mark.parametrize("version", [(4, 1), (3, 1)])
def test_natnet_model_definitions_skeleton_and_rigid_body(tmp_path, version):
    n = 120
    take, msgs, ours, poses, rigid = _run(tmp_path, n, 50.0, "unicast", version=version, model=True)
    defs = [m for m in msgs if m["kind"] == "modeldef"]
    assert defs, "no model definitions"
    d = defs[-1]
    sets = dict((name, labels) for name, labels in d["marker_sets"])
    skeleton = take.actor.skeleton
    assert sets[skeleton.name] == list(take.labels)
    (sk_name, sk_id, bones), = d["skeletons"]
    assert sk_name == skeleton.name and [b[0] for b in bones] == list(take.joint_names)
    assert [b[2] for b in bones] == [p + 1 if p >= 0 else 0 for p in skeleton.parents.tolist()]
    (rb_name, rb_id, rb_markers, rb_labels), = d["rigid_bodies"]
    assert rb_name == "pelvis" and len(rb_markers) == 4
    if version >= (4, 0):
        assert rb_labels == BODY
    frames = [m for m in msgs if m["kind"] == "frame"]
    assert len(frames) >= 0.95 * n
    labelled = posed = 0
    model_labels = sets[skeleton.name]
    for m in frames:
        o = ours[m["frame"]]
        by_label = dict(zip(o.labels, o.xyz))
        unique = {lab for lab in o.labels if o.labels.count(lab) == 1}
        for mid, pos, param, _ in m["labeled"]:
            if mid >> 16 == 1:  # named by the model: marker id = the label's index in its marker set + 1
                assert param & 0x08 and not param & 0x10
                lab = model_labels[(mid & 0xFFFF) - 1]
                if lab in unique:
                    np.testing.assert_allclose(np.array(pos) * 1000.0, by_label[lab], atol=1e-3)
                    labelled += 1
        (sid, bones_now), = m["skeletons"]
        assert sid == sk_id and len(bones_now) == len(take.joint_names)
        if m["frame"] in poses and np.all(np.isfinite(poses[m["frame"]].joints)):
            np.testing.assert_allclose(np.array([p for _, p in bones_now]) * 1000.0, poses[m["frame"]].joints,
                                       atol=1e-3)
        (rid, rpos, rrot, valid), = m["rigid_bodies"]
        if m["frame"] in rigid and rigid[m["frame"]].tracked:  # the tracker's pose, as (qx, qy, qz, qw)
            w, x, y, z = rigid[m["frame"]].quaternion
            np.testing.assert_allclose(rrot, [x, y, z, w], atol=1e-6)
        if valid:
            seen = [by_label[lab] for lab in BODY if lab in by_label]
            assert np.linalg.norm(np.array(rpos) * 1000.0 - np.mean(seen, axis=0)) < 20.0  # mm: the body's centre
            assert abs(np.linalg.norm(rrot) - 1.0) < 1e-5
            posed += 1
    assert labelled > 10 * len(frames) and posed > len(frames) // 2
