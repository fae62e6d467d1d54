"""The fitted skeleton on the wire (core.wire.Pose) and as the dashboard draws it."""

from __future__ import annotations

import numpy as np
import pytest
from cagecap.core import wire
from cagecap.core.errors import MessageError
from cagecap.track.skeleton import default_human


def test_pose_round_trips_and_is_drawn_as_bones():
    sk = default_human()
    J = sk.positions(sk.zero_params()) + np.array([0.0, 0.0, 965.0])
    pose = wire.Pose(frame=12, seq=4, joints=J, parents=sk.parents, names=tuple(sk.joint_names), skeleton=sk.name)
    back = wire.decode([bytes(f) for f in wire.encode(pose)])
    assert isinstance(back, wire.Pose) and back.frame == 12 and back.seq == 4
    assert np.array_equal(back.joints, J) and np.array_equal(back.parents, sk.parents)
    assert back.names == tuple(sk.joint_names) and back.skeleton == sk.name

    from cagecap.server.views import scene_to_json

    frame = wire.Frame3D(frame=12, seq=4, exposure_ns=0, received_ns=0, published_ns=0, ids=np.zeros(0, np.int64),
                         xyz=np.zeros((0, 3)), residual=np.zeros(0, np.float32), flags=np.zeros(0, np.uint8),
                         cameras=np.zeros((0, 1), np.uint8), n_cameras=8)
    out = scene_to_json(frame, None, 0.0, back)
    assert len(out["joints"]) == sk.n_joints
    assert len(out["bones"]) == sk.n_joints - 1 and [0, 1] in out["bones"]


def test_malformed_pose_is_a_message_error():
    sk = default_human()
    frames = wire.encode(wire.Pose(frame=1, seq=1, joints=np.zeros((sk.n_joints, 3)), parents=sk.parents))
    frames = [bytes(f) for f in frames]
    with pytest.raises(MessageError):
        wire.decode(frames[:3])                                 # a buffer missing
    bad = frames[:3] + [np.full(sk.n_joints, 99, "<i8").tobytes(), frames[4]]
    bad[2] = np.zeros((sk.n_joints, 3), "<f8").tobytes()
    with pytest.raises(MessageError, match="parent"):
        wire.decode(bad)


def test_rigid_body_round_trips_and_is_drawn_as_axes():
    from cagecap.server.views import scene_to_json

    rb = wire.RigidBody(frame=7, seq=3, name="box", position=(100.0, 200.0, 300.0),
                        quaternion=(np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)), residual=0.12, markers=4,
                        tracked=True)
    back = wire.decode([bytes(f) for f in wire.encode(rb)])
    assert isinstance(back, wire.RigidBody) and back.name == "box" and back.markers == 4 and back.tracked
    assert np.allclose(back.position, rb.position) and np.allclose(back.quaternion, rb.quaternion)
    lost = wire.decode(wire.encode(wire.RigidBody(frame=8, seq=4, name="box", position=(np.nan,) * 3,
                                                  quaternion=(np.nan,) * 4, residual=np.nan, markers=1,
                                                  tracked=False)))
    assert isinstance(lost, wire.RigidBody) and not lost.tracked and np.isnan(lost.position[0])
    frame = type("F", (), {"frame": 7, "xyz": np.zeros((0, 3)), "ids": np.zeros(0, np.int64)})()
    out = scene_to_json(frame, None, 0.0, None, [rb, lost])
    (body,) = out["rigid_bodies"]
    # a 90 deg turn about Z: the body's X axis points along world +Y
    assert np.allclose(body["axes"][0], [100.0, 300.0, 300.0], atol=0.1)
    bad = wire.encode(rb)
    import msgpack

    head = msgpack.unpackb(bad[1])
    head["position"] = [1.0, 2.0]
    with pytest.raises(MessageError, match="position"):
        wire.decode([bad[0], msgpack.packb(head)])
