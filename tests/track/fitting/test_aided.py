"""Model-aided tracking through the real tracker on synthetic walking and jumping takes with 20 % of
the marker-camera views removed: misses with and without the model, labels, joints, outputs."""

from __future__ import annotations

import json

import numpy as np
import pytest
from cagecap.synth import SyntheticTake, load_truth, write_session

N_FRAMES = 300
OCCLUDE = 0.2


def _session(rig, motion, folder):
    take = SyntheticTake(rig, motion=motion, n_frames=N_FRAMES, seed=3)
    write_session(take, folder, images=False, blobs=True, blob_noise_px=0.1)
    rng = np.random.default_rng(5)
    for p in sorted(folder.glob("*/blobs.csv")):  # occlude: drop a fifth of the marker-camera views
        lines = p.read_text().splitlines()
        p.write_text("\n".join([lines[0]] + [ln for ln in lines[1:] if rng.random() >= OCCLUDE]) + "\n")
    return folder


@pytest.fixture(scope="module")
def model_file(built_model, tmp_path_factory):
    path = tmp_path_factory.mktemp("aided") / "actor.yaml"
    built_model.save(path)
    return path


@pytest.mark.parametrize("motion", ["walk", "jumps"])
def test_model_aided_tracking_misses_fewer_and_labels_right(rig8, built_model, model_file, tmp_path, motion):
    from evaluate import score
    from offline import run_offline

    sess = _session(rig8, motion, tmp_path / "session")
    truth = load_truth(sess)
    run_offline(sess, tmp_path / "plain")
    if motion == "walk":  # the real thing: `cagecap replay --model` (worker processes, ZeroMQ)
        from cagecap.server.cli import main

        assert main(["replay", str(sess), "--out", str(tmp_path / "model"), "--blobs", "--no-progress",
                     "--model", str(model_file)]) == 0
        report = json.loads((tmp_path / "model" / "report.json").read_text())
        assert report["model"]["frames"] == N_FRAMES
    else:
        run_offline(sess, tmp_path / "model", str(model_file))
    # from the frame the model found the actor on (the start search is spread over frames; on a
    # loaded machine it takes more of them): the misses the model can cut
    found = int(np.genfromtxt(tmp_path / "model" / "joints.csv", delimiter=",", names=True, dtype=None,
                              encoding=None)["frame"][0])
    whole = score(tmp_path / "plain", truth)["missed"], score(tmp_path / "model", truth)["missed"]
    plain = score(tmp_path / "plain", truth, first_frame=found)
    aided = score(tmp_path / "model", truth, first_frame=found)
    frac = aided["labelled_correct"] / max(aided["labelled_rows"], 1)
    print(f"{motion}: actor found at frame {found}; from then missed marker-frames without model "
          f"{plain['missed']}, with model {aided['missed']} of {plain['marker_frames']} "
          f"({1 - aided['missed'] / plain['missed']:.0%} fewer; whole take {whole[0]} -> {whole[1]}); "
          f"labels {aided['labelled_correct']}/{aided['labelled_rows']} correct ({frac:.4%})")
    assert aided["missed"] <= 0.5 * plain["missed"]

    # the skeleton: joints.csv (from the first fitted frame on) against the true joints, and a BVH
    # with the same frames.  The bar is on the rotation centres: joints between two segments that
    # carry markers.  The root's origin and the end sites (template joints without markers of their
    # own: hands, toes) are a convention of the template, not a centre the take can show: reported.
    rows = np.genfromtxt(tmp_path / "model" / "joints.csv", delimiter=",", names=True, dtype=None, encoding=None)
    jn = truth.joint_names
    fitted = rows["fitted"] == 1
    sk = built_model.skeleton
    centre = {n for j, n in enumerate(sk.joint_names) if sk.parents[j] >= 0 and np.any(built_model.marker_joint == j)}
    err = {True: [], False: []}
    for r in rows[fitted]:
        T = truth.joints[int(r["frame"]), jn.index(str(r["joint"]))]
        err[str(r["joint"]) in centre].append(np.linalg.norm(np.array([r["x"], r["y"], r["z"]]) - T))
    rms = float(np.sqrt(np.mean(np.square(err[True]))))
    rms_other = float(np.sqrt(np.mean(np.square(err[False])))) if err[False] else 0.0
    first = int(rows["frame"][0]) - int(truth.frames[0])
    n_rows = len(rows) // len(jn)
    print(f"{motion}: joint RMS {rms:.2f} mm over {len(centre)} rotation centres in {int(fitted.sum()) // len(jn)} "
          f"fitted frames of {n_rows}, found at frame {first}; root and end sites {rms_other:.1f} mm RMS")
    # the start search is spread over frames (100 ms of each): it found the actor at frames 57-133
    # with the machine at load 25 on 2 cores; then every frame is in the outputs
    assert first <= 200 and n_rows == N_FRAMES - first
    assert fitted.sum() >= 0.98 * len(rows)
    assert aided["labelled_rows"] >= 0.85 * aided["marker_frames"]  # 0.89-0.9 measured (built model)
    bvh = (tmp_path / "model" / "skeleton.bvh").read_text()
    assert f"Frames: {N_FRAMES - first}" in bvh
    # the bars (on the rotation centres of the learned model; with the per-limb check, walk 8.1 mm /
    # 99.98 %, jumps 2.2 mm / 99.96 % measured; fresh actors in bench/model_fit.py --model learned)
    assert rms <= 10.0
    assert frac >= 0.999
