"""Replay start-up and speed: `cagecap replay --blobs` of a synthetic 8-camera take.

Prints, per worker mode (threads, the --blobs default, and processes, as before), in the same run:
- the command's wall time from launch to exit (interpreter start and imports included);
- ``startup_s``: from the replay call to the first blob packet at the tracker;
- the streaming real-time factor (recorded seconds per second of streaming);
and the DLT floor (bench.floors) before and after, since the machine's speed drifts.

    python bench/replay.py [--frames 200] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path[0] = str(HERE.parent)  # the repository: bench.floors

from bench.floors import dlt_floor_ms  # noqa: E402


def _take(folder: Path, frames: int) -> Path:
    from cagecap.core.rig import load_rig
    from cagecap.synth import SyntheticTake, write_session

    rig = load_rig("synthetic-8cam")  # 100 Hz
    take = SyntheticTake(rig, motion="walk", n_frames=frames, seed=11)
    return write_session(take, folder / "take", images=False, blobs=True, blob_noise_px=0.1)


def _run(session: Path, out: Path, workers: str) -> dict:
    code = ("import sys, json; from cagecap.track.replay import replay; "
            f"r = replay(sys.argv[1], sys.argv[2], use_blobs=True, progress=False, workers={workers!r}); "
            "print(json.dumps(r['replay']))")
    t0 = time.monotonic()
    res = subprocess.run([sys.executable, "-c", code, str(session), str(out)], check=True, capture_output=True,
                         text=True)
    wall = time.monotonic() - t0
    rep = json.loads(res.stdout.strip().splitlines()[-1])
    rep["command_s"] = wall
    return rep


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    floor0 = dlt_floor_ms()
    with tempfile.TemporaryDirectory(prefix="cagecap-bench-replay-") as tmp:
        session = _take(Path(tmp), a.frames)
        rows: dict[str, list[dict]] = {"threads": [], "processes": []}
        for r in range(a.repeats):  # interleaved: both modes see the same machine
            for mode in rows:
                rows[mode].append(_run(session, Path(tmp) / f"out-{mode}-{r}", mode))
    floor1 = dlt_floor_ms()
    print(f"replay --blobs, {a.frames} frames at 100 Hz, 8 cameras; DLT floor {floor0:.3f} -> {floor1:.3f} ms "
          f"(0.11 ms = a quiet machine)")
    print(f"{'workers':<10} {'command s':>10} {'startup s':>10} {'streaming s':>12} {'x real time':>12}")
    best = {}
    for mode, reps in rows.items():
        for rep in reps:
            print(f"{mode:<10} {rep['command_s']:>10.2f} {rep['startup_s']:>10.2f} {rep['streaming_s']:>12.2f} "
                  f"{rep['realtime_factor']:>12.2f}")
        best[mode] = min(rep["startup_s"] for rep in reps)
    print(f"best start-up: threads {best['threads']:.2f} s, processes {best['processes']:.2f} s "
          f"(ratio {best['processes'] / max(best['threads'], 1e-9):.1f}x); bar: start-up <= 1 s")


if __name__ == "__main__":
    main()
