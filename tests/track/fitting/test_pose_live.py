"""The live tracker with an actor model publishes the fitted skeleton (wire.Pose) after each frame."""

from __future__ import annotations

import time

import numpy as np
from cagecap.core import wire
from cagecap.synth import SyntheticTake
from cagecap.track.service import TrackerSpec

from tests.conftest import RIG8, live_tracker

FRAMES = 100


def test_tracker_publishes_the_fitted_pose(rig8, tmp_path):
    take = SyntheticTake(rig8, motion="walk", n_frames=FRAMES, seed=3)
    rig_path = RIG8
    model = tmp_path / "actor.yaml"
    take.actor.save(model)              # the synthetic actor's own model (truth/actor.yaml)
    spec = TrackerSpec(rig_path=str(rig_path), blobs_endpoint="tcp://127.0.0.1:*",
                       frames_endpoint="tcp://127.0.0.1:*", out=str(tmp_path / "out"), max_frames=FRAMES,
                       model=str(model), overrides={"deadline_periods": 5.0})
    with live_tracker(spec, (b"pose", b"frame3d", b"scene")) as lt:
        for f in range(FRAMES):
            for cam in take.cameras:
                b = take.blobs(cam.index, f)
                lt.push.send_multipart(wire.encode(wire.BlobPacket(
                    camera_id=cam.id, frame=f, trigger=f, device_timestamp_ns=-1, host_timestamp_ns=time.time_ns(),
                    exposure_us=float("nan"), detect_us=0.0, flags=0, blobs=b, sent_ns=time.time_ns())))
            time.sleep(0.02)
            lt.drain(0)
        lt.thread.join(20)
        lt.drain(300)
    got = lt.got
    poses = [m for m in got if isinstance(m, wire.Pose)]
    frames = {m.seq: m for m in got if isinstance(m, wire.Frame3D)}
    assert len(poses) >= FRAMES - 5
    scenes = [m for m in got if isinstance(m, wire.SceneDescription)]
    skel = [m for m in scenes[-1].models if m["kind"] == "skeleton"]
    assert len(skel) == 1 and skel[0]["joints"] == list(take.joint_names)
    assert skel[0]["parents"] == take.actor.skeleton.parents.tolist()
    assert skel[0]["labels"] == list(take.actor.labels)
    assert all(frames[s].clock == "host" for s in frames)  # the packets carried no device timestamp
    assert all(p.seq in frames and frames[p.seq].frame == p.frame for p in poses)
    last = poses[-1]
    assert last.names == tuple(take.joint_names) and np.array_equal(last.parents, take.actor.skeleton.parents)
    fitted = [p for p in poses if np.all(np.isfinite(p.joints))]
    assert len(fitted) >= 0.3 * FRAMES  # the start search is spread over frames (a loaded machine: more)
    err = np.linalg.norm(fitted[-1].joints - take.joints(fitted[-1].frame), axis=1)
    assert float(np.sqrt(np.mean(err ** 2))) < 10.0  # mm: the published skeleton is the actor's
