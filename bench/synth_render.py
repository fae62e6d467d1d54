"""Benchmark: rendering the synthetic cage (8 cameras x 1280x1024) per frame and per camera.

Prints median and p99 per camera-frame for: the full ``take.render`` (IR, noise on, amortised
truth/visibility included), its parts (truth+visibility per chunk, noise base frame, spots),
``take.blobs``, colour-marker frames, and the floor: copying one 1280x1024 uint8 frame.
Run: PYTHONPATH=. python bench/synth_render.py [--frames 200]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

# running as `python bench/synth_render.py` puts bench/ first on sys.path, where bench/detect.py would
# shadow the detect package
_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _HERE]

import numpy as np  # noqa: E402
from cagecap.core.rig import load_rig  # noqa: E402
from cagecap.synth import SyntheticTake  # noqa: E402
from cagecap.synth.take import CHUNK  # noqa: E402


def _stats(samples: list[float]) -> str:
    a = np.array(samples) * 1e3
    return f"median {np.median(a):7.3f} ms  p99 {np.percentile(a, 99):7.3f} ms"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=200)
    args = ap.parse_args()
    rig = load_rig("synthetic-8cam")
    n = args.frames
    C = len(rig.cameras)

    floor = []
    src = np.zeros((1024, 1280), np.uint8)
    for _ in range(200):
        t = time.perf_counter()
        src.copy()
        floor.append(time.perf_counter() - t)
    floor_ms = float(np.median(floor)) * 1e3
    print(f"floor: copy one 1280x1024 uint8 frame           {_stats(floor)}")

    for motion in ("walk", "jumps"):
        take = SyntheticTake(rig, motion=motion, n_frames=n, seed=0, static_reflections=3)
        for c in range(C):  # build the noise tiles outside the timing (done once per camera)
            take.renderer(c)
        t = time.perf_counter()
        for k in range(0, n, CHUNK):
            for c in range(C):
                take.visible(c, k)
        truth_per = (time.perf_counter() - t) / (n * C)
        full = []
        for f in range(n):
            for c in range(C):
                t = time.perf_counter()
                take.render(c, f)
                full.append(time.perf_counter() - t)
        med = float(np.median(full)) * 1e3
        print(f"{motion:5s} render (IR, noise 2 DN, 3 reflections)    {_stats(full)}  "
              f"= {med / floor_ms:.1f}x floor; 8 cameras: {8 * med:.2f} ms per frame")
        print(f"{motion:5s} truth + visibility (per chunk of {CHUNK}, amortised per camera-frame) "
              f"{truth_per * 1e3:.3f} ms")
        base, bl = [], []
        r0 = take.renderer(0)
        for f in range(n):
            t = time.perf_counter()
            r0.base(f)
            base.append(time.perf_counter() - t)
            t = time.perf_counter()
            take.blobs(f % C, f)
            bl.append(time.perf_counter() - t)
        print(f"{motion:5s}   of which base frame (noise tile copy) {_stats(base)}")
        print(f"{motion:5s} blobs (ideal detections)                {_stats(bl)}")

    take = SyntheticTake(rig, motion="walk", n_frames=n, seed=0, colour_markers=True)
    for c in range(C):
        take.renderer(c)
    col = []
    for f in range(min(n, 60)):
        for c in range(C):
            t = time.perf_counter()
            take.render(c, f)
            col.append(time.perf_counter() - t)
    print(f"walk  render (colour balls, cluttered BGR)      {_stats(col)}")


if __name__ == "__main__":
    main()
