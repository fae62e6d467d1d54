"""`cagecap model build` from a gym take against the synthetic actor's truth: joints, segments,
the actor.yaml file, and the BVH export read back by bvhio."""

from __future__ import annotations

import numpy as np
import pytest
from cagecap.core.errors import ConfigError
from cagecap.track.fitting import load_model, model_from_dict
from cagecap.track.fitting.bvh import bvh_positions, write_bvh
from cagecap.track.fitting.globalfit import SolveConfig, track_points
from cagecap.track.fitting.kinematics import Kinematics


@pytest.fixture(scope="module")
def gym_fit(gym, built_model):
    """The gym take's markers fitted frame by frame with the built model -> joints (F, J, 3), poses."""
    take, Xn, J = gym
    m = built_model
    idx = [take.labels.index(lab) for lab in m.labels]
    sub = slice(0, None, 2)
    kin = Kinematics(m.skeleton)
    q0 = _place_root(m.skeleton, J[0])
    # start from the model's rest pose placed (Kabsch) on frame 0's joints
    poses, rms = track_points(kin, q0, Xn[sub][:, idx], m.marker_joint, m.marker_offset, m.marker_weight,
                              SolveConfig(iterations=10))
    _, joints, _, _ = kin.forward(poses)
    return joints, J[sub], poses, rms


def _place_root(skel, targets):
    """(J, 3) mm joints of one frame -> (P,) the rest pose with the root moved and turned onto them."""
    from cagecap.track.fitting.build import euler_zyx
    from cagecap.track.rigid import solve_poses

    rest = skel.positions(skel.zero_params())
    R, t, _, _ = solve_poses(rest - rest.mean(axis=0), targets[None])
    q = skel.zero_params()
    q[:3] = R[0] @ (-rest.mean(axis=0)) + t[0]
    q[3:6] = euler_zyx(R)[0]
    return q


def _centres(skel):
    """Joints that are rotation centres: below the root, with DOFs (the root and bone ends are not)."""
    return np.array([j for j in range(skel.n_joints) if skel.parents[j] >= 0 and skel.joints[j].dofs])


def test_model_build_puts_every_marker_on_its_segment(gym, built_model):
    take, _, _ = gym
    actor = take.actor
    names = actor.skeleton.joint_names
    truth = {lab: names[int(j)] for lab, j in zip(actor.labels, actor.marker_joint)}
    m = built_model
    assert m.n_markers == len(actor.labels)
    got = {lab: m.skeleton.joint_names[int(j)] for lab, j in zip(m.labels, m.marker_joint)}
    wrong = {lab: (got[lab], truth[lab]) for lab in got if got[lab] != truth[lab]}
    # a marker on a hinge axis (KNE on the knee's axis) is rigid with both segments: either is right
    assert all(lab.endswith("KNE") and seg.endswith("knee") for lab, (seg, _) in wrong.items()), wrong


def test_model_build_joints_within_10mm_rms(gym_fit, built_model):
    joints, truth, _, rms = gym_fit
    c = _centres(built_model.skeleton)
    err = np.linalg.norm(joints[:, c] - truth[:, c], axis=2)
    total = float(np.sqrt(np.mean(err ** 2)))
    per_joint = np.sqrt(np.mean(err ** 2, axis=0))
    print(f"gym joint RMS {total:.2f} mm, worst joint {per_joint.max():.1f} mm, marker fit {np.median(rms):.2f} mm")
    assert total <= 10.0
    assert np.median(rms) < 1.5  # the marker model explains the markers to the noise level
    lengths = built_model.skeleton.bone_lengths()
    from cagecap.track.skeleton import default_human

    true_len = default_human().bone_lengths()
    sel = np.zeros(len(true_len), bool)
    sel[c] = built_model.skeleton.parents[c] > 0  # between two rotation centres
    assert np.median(np.abs(lengths[sel] - true_len[sel])) < 3.0


def test_actor_yaml_round_trips_and_is_validated(built_model, tmp_path):
    p = tmp_path / "actor.yaml"
    built_model.save(p)
    text = p.read_text()
    assert text.startswith("# cagecap actor model") and "distance_mm" in text and "LASI" in text
    back = load_model(p)
    assert back.labels == built_model.labels
    assert np.allclose(back.marker_offset, built_model.marker_offset, atol=0.01)
    assert np.allclose(back.skeleton.offsets, built_model.skeleton.offsets, atol=1e-3)
    raw = built_model.to_dict()
    raw["markers"][0]["joint"] = "tail"
    with pytest.raises(ConfigError, match=r"markers\[0\]\.joint"):
        model_from_dict(raw, "actor.yaml")


def test_bvh_is_read_back_by_bvhio(gym_fit, built_model, tmp_path):
    bvhio = pytest.importorskip("bvhio")
    _, _, poses, _ = gym_fit
    poses = poses[:40]
    path = tmp_path / "skeleton.bvh"
    write_bvh(path, built_model.skeleton, poses, fps=50.0)
    root = bvhio.readAsHierarchy(str(path))
    expect = bvh_positions(poses, built_model.skeleton)
    names = built_model.skeleton.joint_names
    seen = 0
    worst = 0.0
    for f in (0, 17, 39):
        root.loadPose(f)
        for joint, _, _ in root.layout():
            if joint.Name in names:
                p = np.array(joint.PositionWorld)
                worst = max(worst, float(np.linalg.norm(p - expect[f, names.index(joint.Name)])))
                seen += 1
    assert seen == 3 * 19  # every joint with DOFs; hands and toes are end sites
    assert worst < 0.01
    head = path.read_text().splitlines()
    assert head[0] == "HIERARCHY" and "Frames: 40" in head and "Frame Time: 0.020000" in head
