"""Benchmark: wand calibration bundle adjustment of 12 cameras x 3000 wand frames (3 markers, 0.2 px noise).

Prints the time of each stage (wand finding, initialisation, bundle adjustment), the solver's
iterations and function evaluations, the final RMS, and the accuracy against the truth (camera
centres after rigid alignment).  The floor is one residual evaluation of the same problem, so
"BA / floor" says how many residual-equivalents the solve costs.  ``--perturb-deg 2`` starts the
bundle adjustment from poses 2 degrees / 100 mm off the initialisation to show convergence from
a poor start.

    PYTHONPATH=. python bench/calib_ba.py [--cameras 12] [--frames 3000]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

# bench/ holds scripts named like packages (bench/detect.py): keep this folder off the import path
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import numpy as np  # noqa: E402
from cagecap.core.geometry import CameraModel, rodrigues  # noqa: E402
from cagecap.synth.wand import observe, wand_motion  # noqa: E402
from cagecap.track.calib.bundle import BundleOptions, bundle_adjust  # noqa: E402
from cagecap.track.calib.origin import kabsch  # noqa: E402
from cagecap.track.calib.wand import WandSpec, find_wand  # noqa: E402
from cagecap.track.calib.wand_init import initialise, normalise  # noqa: E402


def ring(n: int) -> list[CameraModel]:
    """n cameras on a 4.5 m ring, alternating 2.2 / 2.8 m high, looking at the volume centre."""
    K = np.array([[1050.0, 0, 639.5], [0, 1050.0, 511.5], [0, 0, 1]])
    cams = []
    for i in range(n):
        a = 2 * np.pi * i / n
        C = (4500 * np.cos(a), 4500 * np.sin(a), 2200.0 + 600 * (i % 2))
        cams.append(CameraModel.look_at(K, C, (0, 0, 1000), dist=(-0.06, 0.02, 0, 0, 0), image_size=(1280, 1024)))
    return cams


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cameras", type=int, default=12)
    ap.add_argument("--frames", type=int, default=3000)
    ap.add_argument("--perturb-deg", type=float, default=0.0,
                    help="also perturb the initial poses by this rotation (deg) and 50 mm/deg translation")
    args = ap.parse_args()
    spec = WandSpec((0.0, 200.0, 500.0))
    truth = ring(args.cameras)
    intr = [CameraModel(K=c.K, dist=c.dist, image_size=c.image_size) for c in truth]
    X = wand_motion(args.frames, spec.offsets_mm, seed=0)
    uv = observe(truth, X, noise_px=0.2, seed=1)
    C = len(truth)

    t0 = time.perf_counter()
    obs = np.stack([find_wand([u[~np.isnan(u[:, 0])] for u in uv[:, c]], intr[c], spec) for c in range(C)], axis=1)
    t_find = time.perf_counter() - t0

    t0 = time.perf_counter()
    init = initialise(normalise(obs, intr), spec, np.array([c.K[0, 0] for c in intr]))
    t_init = time.perf_counter() - t0

    if args.perturb_deg:
        rng = np.random.default_rng(9)
        for i in range(C):
            if i != init.reference:
                axis = rng.normal(size=3)
                init.R[i] = rodrigues(axis / np.linalg.norm(axis) * np.radians(args.perturb_deg)) @ init.R[i]
                init.t[i] += rng.normal(0, 50 * args.perturb_deg, 3)

    res = bundle_adjust(obs, intr, init.R, init.t, init.registered, init.reference, init.X, spec,
                        BundleOptions(progress=False))
    rms = float(np.sqrt(np.mean(np.sum(res.residuals ** 2, axis=1))))
    est = np.array([cam.center for cam in res.cameras if cam is not None])
    ref = np.array([cam.center for cam in truth])
    Ra, ta, _ = kabsch(est, ref)
    err = np.linalg.norm(est @ Ra.T + ta - ref, axis=1)

    n_obs = res.obs_f.size
    n_frames = int(np.sum(~np.isnan(res.wand_X[:, 0, 0])))
    print(f"problem: {C} cameras x {n_frames} wand frames, {n_obs} marker observations, "
          f"{2 * n_obs} residuals, {6 * (C - 1) + 5 * n_frames} unknowns")
    print(f"find wand     {t_find:7.2f} s")
    print(f"initialise    {t_init:7.2f} s  ({int(init.registered.sum())}/{C} cameras placed)")
    print(f"bundle adjust {res.seconds:7.2f} s  iterations {res.iterations}, function evaluations {res.nfev}, "
          f"cost {res.cost_initial:.4g} -> {res.cost_final:.4g}")
    print(f"final RMS     {rms:7.3f} px   (noise 0.2 px per axis -> 0.28 px expected)")
    print(f"centres       max {err.max():.3f} mm, mean {err.mean():.3f} mm after rigid alignment")
    t_floor = res.residual_seconds
    print(f"floor         {t_floor * 1e3:7.1f} ms per residual evaluation; BA / floor = {res.seconds / t_floor:.0f}")
    print("budget        60 s for the bundle adjustment:", "OK" if res.seconds < 60 else "OVER")


if __name__ == "__main__":
    main()
