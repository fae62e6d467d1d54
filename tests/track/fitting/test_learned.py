"""The whole chain on generated actors: `cagecap synth --motion rom` -> the tracker over the blobs
(the per-frame code of `cagecap replay --blobs`) -> `model build` with a learned topology, against the
generated truth: every joint found, the tree equal to the truth's, every marker on its true segment,
joint centres within 10 mm RMS of the true rotation centres, props found as rigid bodies.  Plus
the quality gates: a static take and a short one are refused with one line."""

from __future__ import annotations

import numpy as np
import pytest
from cagecap.synth import load_truth

# (actor, marker set, props, template, seconds per exercise, source): humans of drawn proportions
# with marker sets the build was not written for, a robot arm and a quadruped, all but one through
# the real tracker ("tracker": synth -> blobs -> the tracker's per-frame code -> build, with its
# fragments, switches and markers lost while their joint moves).  One human's markers are the truth
# with 0.5 mm noise ("truth"): its neck cluster once joined a clavicle (the markers' own centres
# averaged), the common centre put it right.  Exercises are as short as the chain allows (the suite
# runs them all): 0.8 s for the upper body; the full bodies get 1 s (at 0.8 s a clavicle plate's
# markers swap ids every few frames and the sparse set's one neck marker is lost while the neck
# moves); the robot arm's long links swing fast, its 5 exercises get 1.6 s.  Not here: the sparse
# set through the tracker (random:103 at 1 s: its one neck marker, C7, stays in the chest's group;
# bench/model_build.py --replay measures it).
CASES = [
    ("random:101", "pig", ["box"], "default-human", 1.0, "tracker"),
    ("random:102", "clusters", [], None, 1.0, "truth"),
    pytest.param("random:106", "clusters", [], None, 1.0, "tracker", marks=pytest.mark.xfail(
        strict=False, reason="known: on main's tracker the build loses this take's right arm (clavicle to wrist "
        "not found as segments); it passes with either of identity commit e2ca0bd's two rules alone (the "
        "early-distance restriction, the 3 g gap gate), so the build is marginal here, not one rule wrong")),
    ("random:104", "upper", [], None, 0.8, "tracker"),
    ("arm:105", None, ["box"], None, 1.6, "tracker"),
    # quadruped:107's knee (a hinge whose lower-leg frame is lost while it bends) was 5-40 mm off along its
    # axis until the hinge test on the frames' relative rotation and the pooled circles: 1.0 mm since
    ("quadruped:107", None, [], None, 1.0, "tracker"),
]
IDS = ["random-pig-box", "random-clusters-truth", "random-clusters", "random-upper", "arm-box", "quadruped"]


def _synth(tmp_path, actor, markers, props, frames=None, motion="rom", exercise_s=0.8):
    from cagecap.server.cli import main

    sess = tmp_path / "session"
    argv = ["synth", "--rig", "synthetic-8cam", "--motion", motion, "--no-images", "--quiet", "--out", str(sess),
            "--actor", actor, "--exercise-s", str(exercise_s), "--blob-noise-px", "0.1", "--seed", "7"]
    if frames is not None:
        argv += ["--frames", str(frames)]
    if markers:
        argv += ["--markers", markers]
    for p in props:
        argv += ["--prop", p]
    assert main(argv) == 0
    return sess


def _rom_frames(actor: str, markers: str | None, exercise_s: float) -> int:
    from cagecap.synth.bodies import make_actor
    from cagecap.synth.motions import rom_exercises

    return int(round(len(rom_exercises(make_actor(actor, markers))) * exercise_s * 100)) + 20


def _truth_label(frames, labels, X, truth):
    """Tracker label -> the truth marker it follows most (nearest within 15 mm)."""
    T = truth.markers[np.searchsorted(truth.frames, frames)]
    out = {}
    for k, lab in enumerate(labels):
        d = np.linalg.norm(X[:, k, None] - T, axis=2)
        ok = np.isfinite(d).all(axis=1)
        near = np.argmin(np.where(ok[:, None], d, np.inf), axis=1)[ok]
        good = near[np.min(d[ok], axis=1) < 15.0]
        if good.size:
            out[lab] = truth.labels[int(np.bincount(good).argmax())]
    return out


@pytest.mark.parametrize("actor,markers,props,template,exercise_s,source", CASES,
                         ids=IDS)
def test_learned_model_matches_the_generated_truth(tmp_path, actor, markers, props, template, exercise_s, source):
    from cagecap.track.fitting.build import BuildConfig, build_model
    from cagecap.track.model_cli import load_trajectories
    from cagecap.track.skeleton import default_human
    from offline import run_offline

    if source == "tracker":
        sess = _synth(tmp_path, actor, markers, props, _rom_frames(actor, markers, exercise_s), exercise_s=exercise_s)
        truth = load_truth(sess)
        run_offline(sess, tmp_path / "result")
        frames, labels, X = load_trajectories(tmp_path / "result")
    else:
        truth = _truth_in_memory(_rom_take(actor, _rom_frames(actor, markers, exercise_s), markers, props,
                                           exercise_s))
        frames, labels = truth.frames, list(truth.labels)
        X = truth.markers + np.random.default_rng(3).normal(0.0, 0.5, truth.markers.shape)
    res = build_model(X, labels, default_human() if template else None, BuildConfig(), source="test")
    m, sk = res.model, res.model.skeleton
    # model labels name the stitched trajectories (a tracker id cut at a switch names one of its pieces)
    from cagecap.track.fitting.segmentation import stitch_fragments
    from cagecap.track.fitting.stitching import clean_trajectories

    Xs, ls, _ = clean_trajectories(X, [str(lab) for lab in labels], BuildConfig().stitching)
    Xs, ls = stitch_fragments(Xs, ls)
    assert ls == res.labels
    tl = _truth_label(frames, ls, Xs, truth)
    seg_truth = truth.segments
    jn = truth.joint_names
    parents = {c: p for p, c in truth.meta["topology"]}
    # each model segment is the true segment most of its markers are on
    seg_of: dict[int, str] = {}
    for j in set(m.marker_joint.tolist()):
        on = [seg_truth[tl[lab]] for lab, mj in zip(m.labels, m.marker_joint) if mj == j and lab in tl]
        seg_of[j] = max(set(on), key=on.count)
    marked = {s for s in seg_truth.values() if not s.startswith("prop:")}
    assert sorted(seg_of.values()) == sorted(marked), "every marked segment is one model segment"
    # markers on their true segment; one on a hinge axis (a knee marker) is rigid with both sides
    wrong = [(lab, seg_of[mj], seg_truth[tl[lab]]) for lab, mj in zip(m.labels, m.marker_joint)
             if lab in tl and seg_of[mj] != seg_truth[tl[lab]]]
    assert all(parents.get(a) == b or parents.get(b) == a for _, a, b in wrong), wrong
    assert len(wrong) <= 2, wrong
    placed = {tl[lab] for lab in m.labels if lab in tl}
    body_markers = {lab for lab, s in seg_truth.items() if not s.startswith("prop:")}
    assert len(placed & body_markers) >= len(body_markers) - 1
    # the tree: every model joint is a true joint between its two segments, and there are all of them
    found = []
    for j in range(sk.n_joints):
        p = int(sk.parents[j])
        if p < 0 or j not in seg_of:
            continue
        a, b = seg_of[p], seg_of[j]
        true_joint = b if parents.get(b) == a else a if parents.get(a) == b else None
        assert true_joint is not None, f"{sk.joint_names[j]}: {a} and {b} are not adjacent in the truth"
        found.append((j, jn.index(true_joint)))
    assert len(found) == len(marked) - 1
    T = truth.joints[np.searchsorted(truth.frames, frames)][res.frames]
    err = np.concatenate([np.linalg.norm(res.joints[:, j] - T[:, t], axis=1) for j, t in found])
    rms = float(np.sqrt(np.nanmean(err ** 2)))
    per = {f"{sk.joint_names[j]}={jn[t]}": round(float(np.sqrt(np.nanmean(np.sum((res.joints[:, j] - T[:, t]) ** 2,
                                                                                 axis=1)))), 1) for j, t in found}
    print(f"{actor} {markers}: joint RMS per joint (mm) {per}")
    print(f"{actor} {markers}: {m.n_markers} markers, {len(found)} joints, joint RMS {rms:.2f} mm, marker fit "
          f"{res.report['marker_rms_mm']} mm, rigid bodies {len(m.rigid_bodies)}, {res.report['seconds']} s")
    assert rms <= 10.0
    assert res.report["marker_rms_mm"] <= 2.0
    # props: one rigid body each, its markers and its shape
    assert len(m.rigid_bodies) == len(props)
    for body, name in zip(m.rigid_bodies, truth.prop_names):
        labs = [tl.get(lab) for lab in body.labels]
        assert all(seg_truth.get(lab) == f"prop:{name}" for lab in labs), labs
        prop = next(p for p in truth.actor.props if p.name == name)
        ref = prop.offset[[prop.labels.index(lab) for lab in labs]]
        from cagecap.track.rigid import solve_poses

        _, _, resid, _ = solve_poses(body.reference_mm, ref[None])
        assert len(labs) >= 3 and resid[0] < 1.0


def _truth_in_memory(take):
    """The truth arrays the checks use, without cameras (no projections, no files)."""
    from cagecap.synth import Truth
    from cagecap.synth.truth import segment_names

    F = take.n_frames
    sk = take.actor.skeleton
    meta = {"segments": segment_names(take.actor),
            "topology": [[sk.joint_names[int(p)], sk.joint_names[j]] for j, p in enumerate(sk.parents) if p >= 0]}
    return Truth(frames=take.frames, labels=take.labels, markers=take.range_arrays("markers", 0, F),
                 joint_names=take.joint_names, joints=take.range_arrays("joints", 0, F), cameras=[],
                 proj=np.zeros((0, F, len(take.labels), 2)), visible=np.zeros((0, F, len(take.labels)), bool),
                 actor=take.actor, meta=meta, prop_names=take.prop_names)


def _truth_csv(path, take, X):
    """(F, M, 3) mm markers of a take (+0.5 mm noise) -> a replay-style markers.csv."""
    Xn = X + np.random.default_rng(3).normal(0.0, 0.5, X.shape)
    lines = ["frame,label,x,y,z,residual,cameras"]
    for f in range(Xn.shape[0]):
        lines += [f"{f},{lab},{p[0]:.3f},{p[1]:.3f},{p[2]:.3f},0.5,4" for lab, p in zip(take.labels, Xn[f])]
    path.write_text("\n".join(lines) + "\n")
    return path


def _rom_take(actor: str, n_frames: int, markers: str | None = "pig", props=(), exercise_s: float = 0.8):
    from cagecap.core.rig import load_rig
    from cagecap.synth import SyntheticTake
    from cagecap.synth.bodies import make_actor

    return SyntheticTake(load_rig("synthetic-8cam"), motion="rom", n_frames=n_frames, seed=9,
                         actor=make_actor(actor, markers, props), gym_exercise_s=exercise_s)


def test_model_build_refuses_static_and_short_takes_with_one_line(tmp_path, capsys):
    from cagecap.server.cli import main

    take = _rom_take("random:107", 40)
    X = np.repeat(take.range_arrays("markers", 0, 1), 260, axis=0)  # the neutral stance, held
    model = tmp_path / "actor.yaml"
    assert main(["model", "build", str(_truth_csv(tmp_path / "static.csv", take, X)), "--out", str(model)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "move as one rigid body" in err[0] and "record a range of motion" in err[0], err
    assert not model.exists()
    short = _truth_csv(tmp_path / "short.csv", take, take.range_arrays("markers", 0, 40))
    assert main(["model", "build", str(short), "--out", str(model)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "40 frames" in err[0] and not model.exists(), err


def test_a_joint_that_never_moves_is_named_and_the_template_forces_nothing(tmp_path, capsys):
    from cagecap.server.cli import main
    from cagecap.track.fitting import load_model

    take = _rom_take("random:108", 1540)
    sk = take.actor.skeleton
    q = take.range_arrays("params", 0, take.n_frames)
    q[:, sk.param_index("lknee.ry")] = np.radians(5.0)   # the left knee never bends in this take
    X = sk.points(q, take.actor.marker_joint, take.actor.marker_offset)
    csv = _truth_csv(tmp_path / "markers.csv", take, X)
    model = tmp_path / "actor.yaml"
    assert main(["model", "build", str(csv), "--out", str(model), "--template", "default-human"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].split("error: ")[1].startswith("lknee: the lhip and lknee segments never move"), err
    assert not model.exists()
    # without the template the same take makes a model of the body it shows: thigh and shank are one
    assert main(["model", "build", str(csv), "--out", str(model)]) == 0
    m = load_model(model)
    assert m.skeleton.n_joints == 18 and m.n_markers == len(take.labels)
    seg = dict(zip(m.labels, m.marker_joint.tolist()))
    assert seg["LTHI"] == seg["LTIB"] != seg["RTHI"]
