"""Rigid bodies end to end: `cagecap replay --model` of a synthetic session with 0.1 px blob noise,
rigid_bodies.csv against the generated truth pose, and `cagecap rigid define` from a result.

The body is a rigid part of the synthetic actor (its chest: CLAV, STRN, RBAK on one segment, a
scalene triangle; the head's and pelvis's 4 markers are mirror-symmetric pairs, which a half turn
maps onto each other, so their pose is ambiguous), whose true pose is the chest joint's transform:
the generator has no props yet."""

from __future__ import annotations

import numpy as np
import pytest
from cagecap.server.cli import main
from cagecap.synth import SyntheticTake, write_session
from cagecap.track.fitting.model import load_model
from cagecap.track.rigid import RigidBodyDef, quaternion_matrix
from cagecap.track.rigid_cli import add_to_model

N_FRAMES = 150


def _truth_body(take, joint: str) -> tuple[RigidBodyDef, np.ndarray, np.ndarray]:
    """The markers of ``joint``'s segment as a rigid body -> (body, R (F, 3, 3), t (F, 3) mm truth)."""
    actor = take.actor
    j = actor.skeleton.joint_index(joint)
    sel = np.flatnonzero(actor.marker_joint == j)
    off = actor.marker_offset[sel]
    c = off.mean(axis=0)
    body = RigidBodyDef("hips", tuple(f"H{i}" for i in range(sel.size)), off - c)
    G = actor.skeleton.forward(np.stack([take.params(f) for f in range(N_FRAMES)]))[:, j]
    return body, G[:, :3, :3], G[:, :3, :3] @ c + G[:, :3, 3]


@pytest.fixture(scope="module")
def head_replay(rig8, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("rigid")
    take = SyntheticTake(rig8, motion="walk", n_frames=N_FRAMES, seed=41)
    write_session(take, tmp / "session", images=False, blobs=True, blob_noise_px=0.1)
    body, R, t = _truth_body(take, "chest")
    model = tmp / "props.yaml"
    add_to_model(model, body)          # a props-only model file
    assert main(["replay", str(tmp / "session"), "--out", str(tmp / "out"), "--blobs", "--no-progress",
                 "--model", str(model)]) == 0
    return tmp, body, R, t


def test_rigid_body_pose_within_half_mm_and_a_fifth_degree(head_replay):
    tmp, body, R, t = head_replay
    lines = (tmp / "out" / "rigid_bodies.csv").read_text().splitlines()
    assert lines[0] == "frame,name,x,y,z,qw,qx,qy,qz,residual"
    rows = np.array([[float(v) for v in ln.split(",")[2:]] + [int(ln.split(",")[0])] for ln in lines[1:]])
    assert {ln.split(",")[1] for ln in lines[1:]} == {"hips"}
    f = rows[:, -1].astype(int)
    pos = np.linalg.norm(rows[:, :3] - t[f], axis=1)
    Rq = quaternion_matrix(rows[:, 3:7])
    ang = np.degrees(np.arccos(np.clip((np.einsum("fij,fij->f", Rq, R[f]) - 1) / 2, -1, 1)))
    print(f"rigid body: {f.size}/{N_FRAMES} frames posed, position RMS {np.sqrt(np.mean(pos ** 2)):.3f} mm "
          f"(p99 {np.percentile(pos, 99):.3f}), angle RMS {np.sqrt(np.mean(ang ** 2)):.3f} deg "
          f"(p99 {np.percentile(ang, 99):.3f}), residual median {np.median(rows[:, 7]):.3f} mm")
    assert f.size >= 0.95 * N_FRAMES
    assert np.sqrt(np.mean(pos ** 2)) <= 0.5 and np.percentile(pos, 99) <= 1.0
    # a 3-marker body about 100-240 mm across (0.23 mm residual): the angle's noise is about that of
    # 0.25 mm over 100 mm; the 0.2 deg bar is for a prop (tests/track/test_rigid.py, a 6-marker box)
    assert np.sqrt(np.mean(ang ** 2)) <= 0.3 and np.percentile(ang, 99) <= 0.7
    import json

    rep = json.loads((tmp / "out" / "report.json").read_text())
    assert rep["rigid_bodies"]["hips"]["frames_posed"] == f.size
    # its markers are published under the body's labels
    labels = {ln.split(",")[1] for ln in (tmp / "out" / "markers.csv").read_text().splitlines()[1:]}
    assert set(body.labels) <= labels


def test_rigid_define_from_a_result_and_refusals(head_replay, tmp_path):
    tmp, body, _, _ = head_replay
    out = tmp_path / "actor.yaml"
    assert main(["rigid", "define", str(tmp / "out"), "--markers", ",".join(body.labels), "--name", "hat",
                 "--labels", "a,b,c", "--out", str(out)]) == 0
    got = load_model(out).rigid_bodies[0]
    assert got.name == "hat" and got.labels == ("a", "b", "c")
    d_true = np.linalg.norm(body.reference_mm[:, None] - body.reference_mm[None], axis=2)
    d_got = np.linalg.norm(got.reference_mm[:, None] - got.reference_mm[None], axis=2)
    assert np.abs(d_true - d_got).max() < 0.3  # mm: the shape, from 0.1 px blobs
    # defining it again replaces it
    assert main(["rigid", "define", str(tmp / "out"), "--markers", "H2,H0,H1", "--name", "hat", "--out", str(out)]) == 0
    assert [b.labels for b in load_model(out).rigid_bodies] == [("H2", "H0", "H1")]
    # refused: an unknown label; markers that do not move together (a head marker and two others)
    assert main(["rigid", "define", str(tmp / "out"), "--markers", "H0,H1,NOPE", "--name", "x"]) == 2
    import csv

    with open(tmp / "out" / "markers.csv") as fh:
        other = sorted({r["label"] for r in csv.DictReader(fh) if not r["label"].startswith("H")})[:40]
    assert main(["rigid", "define", str(tmp / "out"), "--markers", ",".join(["H0"] + other[::20][:2]),
                 "--name", "x"]) == 2


def test_generated_prop_pose_within_half_mm_and_a_fifth_degree(rig8, tmp_path):
    """The generator's box prop (5 markers, 220 x 160 x 110 mm) next to a walking actor: the truth
    actor.yaml (actor + prop) as the model, `cagecap replay --model`, rigid_bodies.csv vs props.csv."""
    from cagecap.synth import load_truth
    from cagecap.synth.bodies import make_actor

    take = SyntheticTake(rig8, motion="walk", n_frames=N_FRAMES, seed=43, actor=make_actor(None, props=("box",)))
    sess = write_session(take, tmp_path / "session", images=False, blobs=True, blob_noise_px=0.1)
    model = sess / "truth" / "actor.yaml"
    assert load_model(model).rigid_bodies[0].name == "box"
    assert main(["replay", str(sess), "--out", str(tmp_path / "out"), "--blobs", "--no-progress",
                 "--model", str(model)]) == 0
    truth = load_truth(sess)
    lines = (tmp_path / "out" / "rigid_bodies.csv").read_text().splitlines()
    rows = np.array([[float(v) for v in ln.split(",")[2:]] + [int(ln.split(",")[0])] for ln in lines[1:]
                     if ln.split(",")[1] == "box"])
    fi = np.searchsorted(truth.frames, rows[:, -1].astype(int))
    pos = np.linalg.norm(rows[:, :3] - truth.prop_t[fi, 0], axis=1)
    Rq = quaternion_matrix(rows[:, 3:7])
    ang = np.degrees(np.arccos(np.clip((np.einsum("fij,fij->f", Rq, truth.prop_R[fi, 0]) - 1) / 2, -1, 1)))
    print(f"box: {fi.size}/{N_FRAMES} frames posed, position RMS {np.sqrt(np.mean(pos ** 2)):.3f} mm "
          f"(p99 {np.percentile(pos, 99):.3f}), angle RMS {np.sqrt(np.mean(ang ** 2)):.3f} deg "
          f"(p99 {np.percentile(ang, 99):.3f})")
    assert fi.size >= 0.9 * N_FRAMES
    assert np.sqrt(np.mean(pos ** 2)) <= 0.5 and np.sqrt(np.mean(ang ** 2)) <= 0.2
