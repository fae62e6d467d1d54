"""Bench: per-frame model-aided tracking (identification, skeleton fit, monocular reconstruction,
visibility/occlusion tests, position correction) on one core.

Input: a synthetic walking take, 20 % of marker-camera views removed, turned into tracker-like
frames (tests/track/fitting/sim.py); the model is the synthetic actor's truth model, with all 59 markers
and with 40 of them (the brief's size).  Prints median / p90 / p99 ms per frame and, as a load
gauge measured in the same run, the time of a fixed small numpy workload (its ratio to the quiet-
machine figure would say how loaded the machine was; the per-frame time is also given in units of
that workload, a figure that depends less on the load).

    PYTHONPATH=. python bench/skeleton.py [--frames 600]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
# bench/ holds detect.py etc.: it must not shadow the packages of the same names
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
sys.path.insert(0, str(ROOT))
sys.path.insert(1, str(ROOT / "tests" / "track" / "fitting"))

from cagecap.core.rig import load_rig  # noqa: E402
from cagecap.synth import SyntheticTake, default_actor  # noqa: E402
from cagecap.track.fitting.aided import ModelAidedTracker  # noqa: E402
from cagecap.track.fitting.model import model_from_dict  # noqa: E402


def floor_us() -> float:
    a = np.zeros((23, 3, 3))
    b = np.ones((59, 3))
    t0 = time.perf_counter()
    for _ in range(200):
        for _ in range(10):
            a @ a
            np.linalg.norm(b, axis=1)
            b + b
    return (time.perf_counter() - t0) / 200 * 1e6


def run(model, sim, keep: np.ndarray, frames: int) -> np.ndarray:
    aid = ModelAidedTracker(model, sim.centres, sim.rotations)
    times = []
    lab_index = keep
    for f in range(frames):
        sel = np.isin(sim.truth_index[f], lab_index)
        ids, X, nc = sim.ids[f][sel], sim.X[f][sel], sim.ncam[f][sel]
        t0 = time.perf_counter()
        aid.process(ids, X, nc, sim.unused[f])
        if f > 5:  # after the start search
            times.append((time.perf_counter() - t0) * 1e3)
    return np.array(times)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=600)
    args = ap.parse_args()
    from sim import simulate

    rig = load_rig(ROOT / "rig_configs" / "synthetic-8cam.yaml")
    take = SyntheticTake(rig, motion="walk", n_frames=args.frames, seed=3)
    sim = simulate(take, args.frames, occlude=0.2)
    full = default_actor().to_dict()
    fl = floor_us()
    print(f"load gauge (fixed small numpy workload): {fl:.0f} us; load average {os.getloadavg()[0]:.1f}")
    rng = np.random.default_rng(0)
    for n in (59, 40):
        raw = dict(full)
        idx = np.sort(rng.choice(59, n, replace=False)) if n < 59 else np.arange(59)
        raw["markers"] = [full["markers"][i] for i in idx]
        model = model_from_dict(raw)
        keep = np.array([take.labels.index(m["label"]) for m in raw["markers"]])
        t = run(model, sim, keep, args.frames)
        print(f"{n} markers, {model.skeleton.n_joints} joints, {model.skeleton.n_params} DOFs: "
              f"median {np.median(t):.2f} ms, p90 {np.percentile(t, 90):.2f} ms, p99 {np.percentile(t, 99):.2f} ms "
              f"per frame (budget 5 ms; median = {np.median(t) * 1e3 / fl:.0f} gauge workloads)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
