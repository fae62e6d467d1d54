"""Shared fixtures of the skeleton tests: a gym take's truth, the model built from it (once)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from cagecap.synth import SyntheticTake

HERE = Path(__file__).resolve().parent
GYM_FRAMES = 1200  # 12 exercises of 1 s at 100 fps
NOISE_MM = 0.5

if str(HERE) not in sys.path:  # the truth-derived tracker stand-in (sim.py) sits next to the tests
    sys.path.insert(0, str(HERE))


@pytest.fixture(scope="session")
def gym(rig8):
    take = SyntheticTake(rig8, motion="gym", n_frames=GYM_FRAMES, seed=0, gym_exercise_s=GYM_FRAMES / 1200.0)
    X = take.range_arrays("markers", 0, GYM_FRAMES)
    J = take.range_arrays("joints", 0, GYM_FRAMES)
    Xn = X + np.random.default_rng(1).normal(0.0, NOISE_MM, X.shape)
    return take, Xn, J


@pytest.fixture(scope="session")
def gym_csv(gym, tmp_path_factory):
    """The noisy gym truth as a replay-style markers.csv (frame,label,x,y,z,residual,cameras)."""
    take, Xn, _ = gym
    out = tmp_path_factory.mktemp("gym_result")
    lines = ["frame,label,x,y,z,residual,cameras"]
    for f in range(Xn.shape[0]):
        for lab, p in zip(take.labels, Xn[f]):
            lines.append(f"{f},{lab},{p[0]:.3f},{p[1]:.3f},{p[2]:.3f},0.5000,4")
    (out / "markers.csv").write_text("\n".join(lines) + "\n")
    return out


@pytest.fixture(scope="session")
def built_model(gym_csv, tmp_path_factory):
    """`cagecap model build` on the gym take -> the loaded actor model."""
    from cagecap.server.cli import main
    from cagecap.track.fitting import load_model

    path = tmp_path_factory.mktemp("model") / "actor.yaml"
    assert main(["model", "build", str(gym_csv), "--out", str(path), "--max-frames", "400",
                 "--template", "default-human"]) == 0
    return load_model(path)
