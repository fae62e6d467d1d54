"""Reconstruction + tracking speed per frame on one core (issue: 8 cams x 40 markers <= 1 ms,
16 cams x 100 markers <= 5 ms), with a batched multi-view DLT of the same points as the floor.

Run: PYTHONPATH=. python bench/track.py [--frames N]
Prints wall and CPU (process) time per frame; on a shared machine CPU time is the fairer figure.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
# this file is bench/track.py: keep it from shadowing the track package
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != HERE]

from track.config import TrackerConfig  # noqa: E402
from track.reconstruct import CameraSet  # noqa: E402
from track.tracking import Tracker  # noqa: E402
from track.triangulate import dlt  # noqa: E402


def _testdata():
    """The tracker tests' generator (tests/track/conftest.py): a walking marker cloud in a ring cage."""
    path = HERE.parent / "tests" / "track" / "conftest.py"
    spec = importlib.util.spec_from_file_location("track_testdata", path)
    mod = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
    sys.modules["track_testdata"] = mod
    spec.loader.exec_module(mod)  # type: ignore[union-attr]
    return mod


def bench(n_cams: int, n_markers: int, n_frames: int, warm: int = 20) -> dict:
    data = _testdata()
    take = data.walking_take(n_frames=n_frames + warm, n_markers=n_markers, n_cams=n_cams, seed=1,
                             use_rig=n_cams == 8)
    cfg = TrackerConfig()
    cams = CameraSet.from_models(take.cams, take.volume, cfg.volume_margin_mm)
    xns = [[cams.normalise(c, take.blobs[f][c]) for c in range(cams.n)] for f in range(n_frames + warm)]
    tr = Tracker(cams, cfg)
    wall, cpu, out = [], [], []
    for f in range(n_frames + warm):
        t0, c0 = time.perf_counter(), time.process_time()
        fr = tr.step(xns[f])
        t1, c1 = time.perf_counter(), time.process_time()
        if f >= warm:
            wall.append(t1 - t0)
            cpu.append(c1 - c0)
        m = fr.measured
        out.append((fr.ids[m], fr.X[m]))
    score = data.evaluate(take, out)
    # floor: one batched multi-view DLT of the frame's true points with their visibility
    x = np.stack([cams.normalise(c, cams.models[c].project(take.X[warm])) for c in range(cams.n)])
    mask = take.vis[warm]
    ts = []
    for _ in range(200):
        t0 = time.perf_counter()
        dlt(cams.P, x, mask)
        ts.append(time.perf_counter() - t0)
    return {"cams": n_cams, "markers": n_markers, "wall_ms_p50": 1e3 * np.median(wall),
            "wall_ms_p99": 1e3 * np.percentile(wall, 99), "cpu_ms_mean": 1e3 * np.mean(cpu),
            "dlt_floor_ms": 1e3 * np.median(ts), "recall": score.recall, "rms_mm": score.rms_mm}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=300)
    args = ap.parse_args()
    print(f"load average: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    for cams, markers, bar in ((8, 40, 1.0), (16, 100, 5.0)):
        r = bench(cams, markers, args.frames)
        print(f"{cams:2d} cams x {markers:3d} markers: reconstruction + tracking per frame "
              f"wall p50 {r['wall_ms_p50']:.3f} ms, p99 {r['wall_ms_p99']:.3f} ms, CPU mean {r['cpu_ms_mean']:.3f} ms "
              f"(bar {bar} ms: {'met' if r['cpu_ms_mean'] <= bar else 'NOT met'} on CPU time); "
              f"batched DLT floor {r['dlt_floor_ms']:.3f} ms (ratio {r['cpu_ms_mean'] / r['dlt_floor_ms']:.1f}x); "
              f"recall {100 * r['recall']:.2f} %, RMS {r['rms_mm']:.3f} mm")
    return 0


if __name__ == "__main__":
    sys.exit(main())
