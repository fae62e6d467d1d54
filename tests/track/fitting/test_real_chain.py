"""The real chain: a synthetic gym session -> `cagecap replay --blobs` (the real tracker, with its
fragments and identity switches) -> `cagecap model build` -> joints against the actor's truth."""

from __future__ import annotations

import numpy as np
import pytest
from cagecap.synth import SyntheticTake, load_truth, write_session

FRAMES = 1200  # 12 exercises of 1 s at 100 fps: fast swings, the tracker loses and swaps markers


@pytest.mark.xfail(strict=True, reason="known: through the real tracker's fragments the learned tree of this gym take "
                   "misses or splits leg joints, so the default-human template does not match and the build is "
                   "refused (a template is never forced); the truth-marker tests pass")
def test_model_build_from_a_real_replay_within_10mm(rig8, tmp_path):
    from cagecap.server.cli import main
    from cagecap.track.fitting import load_model
    from cagecap.track.fitting.build import BuildConfig, build_model
    from cagecap.track.model_cli import load_trajectories
    from cagecap.track.skeleton import default_human

    take = SyntheticTake(rig8, motion="gym", n_frames=FRAMES, seed=0, gym_exercise_s=1.0)
    sess = write_session(take, tmp_path / "gym", images=False, blobs=True)
    out = tmp_path / "result"
    assert main(["replay", str(sess), "--out", str(out), "--blobs", "--no-progress"]) == 0
    frames, labels, X = load_trajectories(out)
    assert len(labels) > 80  # the tracker's ids: many more than the 59 markers (fragments)

    res = build_model(X, labels, default_human(), BuildConfig(max_frames=400), source=str(out))
    truth = load_truth(sess)
    J = truth.joints[np.searchsorted(truth.frames, frames)][res.frames]
    sk = res.model.skeleton
    c = [j for j in range(sk.n_joints) if sk.parents[j] >= 0 and sk.joints[j].dofs]  # rotation centres
    err = np.linalg.norm(res.joints[:, c] - J[:, [truth.joint_names.index(sk.joint_names[j]) for j in c]], axis=2)
    rms = float(np.sqrt(np.nanmean(err ** 2)))
    st = res.report["stitching"]
    print(f"real replay: {st['tracks_in']} ids -> {st['tracks_out']} trajectories, {res.model.n_markers} markers, "
          f"joint RMS {rms:.2f} mm, worst joint {np.sqrt(np.nanmean(err ** 2, axis=0)).max():.1f} mm")
    assert rms <= 10.0
    assert 59 <= st["tracks_out"] <= 66 and res.model.n_markers >= 57
    path = tmp_path / "actor.yaml"
    res.model.save(path)
    assert load_model(path).n_markers == res.model.n_markers
