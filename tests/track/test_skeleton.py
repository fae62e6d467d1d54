"""The skeleton model (track/skeleton.py) and the motions that drive it."""

from __future__ import annotations

import numpy as np
import pytest
from cagecap.core.errors import ConfigError
from cagecap.synth import SyntheticTake, default_actor
from cagecap.synth.motions import GYM_JOINT_GROUPS, MOTIONS, MotionContext, gym_schedule, motion_params
from cagecap.track.skeleton import Joint, Skeleton, axis_rotations, default_human, load_skeleton


def _rot(axis: str, deg: float) -> np.ndarray:
    return axis_rotations("xyz".index(axis), np.radians(np.array([deg])))[0]


def test_fk_matches_hand_computed_chain() -> None:
    sk = Skeleton([Joint("root", None, (0, 0, 0), ("tx", "ty", "tz", "rz")),
                   Joint("a", "root", (100, 0, 0), ("ry", "rx")),
                   Joint("b", "a", (0, 0, -50))])
    q = np.array([10.0, 20.0, 30.0, np.radians(90), np.radians(30), np.radians(-20)])
    G = sk.forward(q)
    R0 = _rot("z", 90)
    Ra = R0 @ _rot("y", 30) @ _rot("x", -20)
    pa = np.array([10, 20, 30]) + R0 @ np.array([100, 0, 0])
    pb = pa + Ra @ np.array([0, 0, -50])
    np.testing.assert_allclose(G[1, :3, :3], Ra, atol=1e-12)
    np.testing.assert_allclose(G[1, :3, 3], pa, atol=1e-9)
    np.testing.assert_allclose(G[2, :3, 3], pb, atol=1e-9)
    # batched over frames == one at a time
    Q = np.random.default_rng(0).normal(size=(7, sk.n_params))
    np.testing.assert_allclose(sk.forward(Q)[3], sk.forward(Q[3]), atol=1e-12)


def test_layout_names_limits_and_points() -> None:
    sk = default_human()
    assert sk.n_joints == 23 and sk.joint_names[0] == "pelvis"
    assert sk.param_names[sk.param_slice("pelvis")] == [f"pelvis.{d}" for d in ("tx", "ty", "tz", "rz", "ry", "rx")]
    assert sk.param_names[sk.param_index("lknee.ry")] == "lknee.ry"
    assert np.all(sk.lower <= sk.upper) and np.isinf(sk.lower[sk.param_index("pelvis.tx")])
    assert sk.upper[sk.param_index("lknee.ry")] == pytest.approx(np.radians(150))
    # parents precede children, so a single forward pass is valid
    assert all(p < j for j, p in enumerate(sk.parents) if p >= 0)
    q = np.random.default_rng(1).uniform(-0.5, 0.5, size=(5, sk.n_params))
    G = sk.forward(q)
    j = sk.joint_index("lelbow")
    local = np.array([[10.0, 20.0, -30.0]])
    want = np.einsum("fij,j->fi", G[:, j, :3, :3], local[0]) + G[:, j, :3, 3]
    np.testing.assert_allclose(sk.points(q, np.array([j]), local)[:, 0], want, atol=1e-9)
    with pytest.raises(ConfigError):
        sk.param_index("lknee.rx")


def test_template_yaml_round_trip(tmp_path) -> None:
    sk = default_human(1650.0)
    sk.save(tmp_path / "human.yaml")
    back = load_skeleton(tmp_path / "human.yaml")
    assert back.joint_names == sk.joint_names and back.param_names == sk.param_names
    q = np.random.default_rng(2).normal(size=(4, sk.n_params))
    np.testing.assert_allclose(back.forward(q), sk.forward(q), atol=1e-9)
    np.testing.assert_allclose(back.lower, sk.lower)
    # the skeleton is scaled to the height: head top = pelvis height + chain + head sphere
    assert sk.bone_lengths()[sk.joint_index("lknee")] == pytest.approx(420 * 1650 / 1770)
    (tmp_path / "bad.yaml").write_text("joints:\n  - {name: a, parent: null, offset_mm: [0, 0], dofs: [qq]}\n")
    with pytest.raises(ConfigError, match=r"joints\[0\]\.offset_mm"):
        load_skeleton(tmp_path / "bad.yaml")


@pytest.mark.parametrize("motion", MOTIONS)
def test_bone_lengths_preserved_over_every_frame(motion: str) -> None:
    actor = default_actor()
    sk = actor.skeleton
    n = 1300
    ctx = MotionContext(actor, n, 100.0, seed=3)
    q = motion_params(motion, ctx, np.arange(n))
    assert q.shape == (n, sk.n_params) and np.all(np.isfinite(q))
    P = sk.positions(q)
    bones = np.linalg.norm(P[:, 1:] - P[:, sk.parents[1:]], axis=2)
    np.testing.assert_allclose(bones, np.broadcast_to(sk.bone_lengths()[1:], bones.shape), atol=1e-9)
    # markers are rigid in their segment: marker-joint distance constant
    X = sk.points(q, actor.marker_joint, actor.marker_offset)
    d = np.linalg.norm(X - P[:, actor.marker_joint], axis=2)
    np.testing.assert_allclose(d, np.broadcast_to(d[0], d.shape), atol=1e-9)
    # the actor stays inside the 4 x 4 m volume and roughly on the floor
    assert np.abs(X[..., :2]).max() < 2000 and X[..., 2].min() > -50 and X[..., 2].max() < 2300
    # the joint limits of the template hold for every motion (except the free root)
    free = np.isinf(sk.lower)
    assert np.all((q >= sk.lower - 1e-9) | free) and np.all((q <= sk.upper + 1e-9) | free)


def test_gym_exercises_every_joint_in_two_axes() -> None:
    actor = default_actor()
    sk = actor.skeleton
    ctx = MotionContext(actor, 2400, 100.0, seed=0)
    per, n_ex = gym_schedule(ctx)
    assert per * n_ex <= 2400
    q = motion_params("gym", ctx, np.arange(per * n_ex))
    for joint in sk.joints:
        rot = [k for k, d in enumerate(joint.dofs) if d[0] == "r"]
        if not rot:
            continue
        cols = [sk.param_slice(joint.name).start + k for k in rot]
        span = np.degrees(q[:, cols].max(axis=0) - q[:, cols].min(axis=0))
        need = min(2, len(rot))
        assert np.sum(span >= 35.0) >= need, f"{joint.name}: ranges {np.round(span)} deg"
    # each exercise moves its own joint group: in exercise k only that group (and the root) varies
    names = sk.param_names
    for e, group in enumerate(GYM_JOINT_GROUPS):
        seg = q[e * per:(e + 1) * per]
        moving = {names[i].split(".")[0] for i in np.flatnonzero(np.ptp(seg, axis=0) > 1e-6)}
        assert {m.lstrip("lr") if m not in ("pelvis",) else m for m in moving} <= {group, "pelvis"}, (group, moving)


def test_take_joints_follow_skeleton(rig8) -> None:
    take = SyntheticTake(rig8, motion="jumps", n_frames=300, seed=5)
    sk = take.actor.skeleton
    for f in (0, 137, 299):
        np.testing.assert_allclose(take.joints(f), sk.positions(take.params(f)), atol=1e-9)
        np.testing.assert_allclose(take.markers(f), sk.points(take.params(f), take.actor.marker_joint,
                                                              take.actor.marker_offset)[0], atol=1e-9)
