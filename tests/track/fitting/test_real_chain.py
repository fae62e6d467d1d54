"""The real chain on a full-body human: `cagecap synth --motion rom --actor random:SEED` -> `cagecap replay
--blobs` (the real tracker, with its fragments: a marker in several ids, whole segments lost and found
again at once, markers missing while their joint moves) -> the model build with the
default-human template (`cagecap model build --template default-human`) -> the model's joints against
the generated truth's rotation centres.  (The refusals of the CLI are in test_learned.)"""

from __future__ import annotations

import numpy as np
import pytest
from cagecap.synth import load_truth

# (actor, seconds per exercise): 19 exercises (the root, then every joint), 1540 frames at 100 Hz; fast
# exercises: markers lost while their joint moves, a switch without a jump (1 s exercises of other
# actors and marker sets through the tracker: test_learned)
CASES = [
    ("random:733", 0.8),
]


@pytest.mark.parametrize("actor,exercise_s", CASES, ids=["random733-0.8s"])
def test_rom_through_the_tracker_builds_the_human_within_10mm(tmp_path, actor, exercise_s):
    from cagecap.server.cli import main
    from cagecap.track.fitting import load_model
    from cagecap.track.fitting.build import BuildConfig, build_model
    from cagecap.track.model_cli import load_trajectories
    from cagecap.track.skeleton import default_human

    sess, out, model = tmp_path / "rom", tmp_path / "result", tmp_path / "actor.yaml"
    frames = int(19 * exercise_s * 100) + 20
    assert main(["synth", "--rig", "synthetic-8cam", "--motion", "rom", "--no-images", "--quiet", "--out", str(sess),
                 "--actor", actor, "--markers", "pig", "--exercise-s", str(exercise_s), "--frames", str(frames),
                 "--blob-noise-px", "0.1", "--seed", "7"]) == 0
    assert main(["replay", str(sess), "--out", str(out), "--blobs", "--no-progress"]) == 0
    fr, labs, X = load_trajectories(out)
    assert len(labs) > 80  # the tracker's ids: many more than the 59 markers (fragments)
    res = build_model(X, labs, default_human(), BuildConfig(), source=str(out))
    m, info = res.model, res.report
    st = info["stitching"]
    assert m.n_markers >= 57 and 59 <= st["tracks_out"] <= 80, st
    assert info["marker_rms_mm"] <= 2.0
    m.save(model)
    assert load_model(model).n_markers == m.n_markers
    truth = load_truth(sess)
    J = truth.joints[np.searchsorted(truth.frames, fr)][res.frames]
    sk = res.model.skeleton
    c = [j for j in range(sk.n_joints) if sk.parents[j] >= 0 and sk.joints[j].dofs]  # rotation centres
    err = np.linalg.norm(res.joints[:, c] - J[:, [truth.joint_names.index(sk.joint_names[j]) for j in c]], axis=2)
    rms = float(np.sqrt(np.nanmean(err ** 2)))
    per = np.sqrt(np.nanmean(err ** 2, axis=0))
    print(f"{actor}: {st['tracks_in']} ids -> {st['tracks_out']} trajectories, {m.n_markers} markers, "
          f"{len(c)} joints, joint RMS {rms:.2f} mm, worst {sk.joint_names[c[int(np.argmax(per))]]} "
          f"{per.max():.1f} mm, "
          f"marker fit {info['marker_rms_mm']} mm, build {info['seconds']} s")
    assert len(c) == 18 and rms <= 10.0
