"""Replay start-up and speed: `cagecap replay --blobs` of a synthetic 8-camera take.

Prints, per worker mode (the feeder, the --blobs default: one thread sending one BlobSet per frame;
worker threads; worker processes), in the same run:
- the command's wall time from launch to exit (interpreter start and imports included);
- ``startup_s``: from the replay call to the first blob packet at the tracker, and ``first_frame_s`` to
  the first frame tracked (a take of >= 500 frames waits for the tracker's compiled kernels);
- the streaming real-time factor (recorded seconds per second of streaming, from the first packet), and
  the same from the first frame tracked on (``tracking_s``: the pipeline's pace once the kernels are
  loaded; their load is in ``first_frame_s``, the start-up before the first frame);
- the CPU seconds of the command and its children (on a shared machine the wall-clock figures depend on
  how many threads compete for the cores; the CPU does not);
and the DLT floor (bench.floors) before and after, since the machine's speed drifts.

    python bench/replay.py [--frames 200] [--repeats 3] [--against DIR]

``--against DIR``: DIR holds a ``cagecap`` package of another revision (e.g. ``git archive REV`` unpacked
and its top-level folders linked as DIR/cagecap/core, ...); the --blobs replay with worker threads then
runs with this code (the feeder) and with that one (``--other-workers``: its default, or worker threads
for a revision before the feeder), interleaved, instead of the modes against each other, and their
markers.csv are compared byte for byte.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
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


def _run(session: Path, out: Path, workers: str, pythonpath: str | None = None) -> dict:
    code = ("import sys, json; from cagecap.track.replay import replay; "
            f"r = replay(sys.argv[1], sys.argv[2], use_blobs=True, progress=False, workers={workers!r}); "
            "print(json.dumps(r['replay']))")
    t0 = time.monotonic()
    c0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    # bytecode caches written, as on a user's machine (an environment that forbids them recompiles every
    # module at each start: seconds of start-up that no user sees)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    if pythonpath:
        env["PYTHONPATH"] = pythonpath
    res = subprocess.run([sys.executable, "-c", code, str(session), str(out)], check=True, capture_output=True,
                         text=True, env=env, cwd=pythonpath or None)
    wall = time.monotonic() - t0
    c1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    rep = json.loads(res.stdout.strip().splitlines()[-1])
    rep["command_s"] = wall
    # CPU of the command and its children (the feeder, worker processes): what a busy machine cannot hide
    rep["cpu_s"] = (c1.ru_utime - c0.ru_utime) + (c1.ru_stime - c0.ru_stime)
    return rep


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--against", default=None, help="a folder with another revision's cagecap package")
    ap.add_argument("--other-workers", default="auto",
                    help="the other revision's replay workers (auto: its --blobs default; threads for a revision "
                         "before the feeder)")
    a = ap.parse_args()
    floor0 = dlt_floor_ms()
    with tempfile.TemporaryDirectory(prefix="cagecap-bench-replay-") as tmp:
        session = _take(Path(tmp), a.frames)
        if a.against:
            return _against(a, session, Path(tmp), floor0)
        rows: dict[str, list[dict]] = {"feeder": [], "threads": [], "processes": []}
        for r in range(a.repeats):  # interleaved: every mode sees the same machine
            for mode in rows:
                rows[mode].append(_run(session, Path(tmp) / f"out-{mode}-{r}", mode))
        same = len({(Path(tmp) / f"out-{m}-0" / "markers.csv").read_bytes() for m in rows}) == 1
    floor1 = dlt_floor_ms()
    print(f"replay --blobs, {a.frames} frames at 100 Hz, 8 cameras; DLT floor {floor0:.3f} -> {floor1:.3f} ms "
          f"(0.11 ms = a quiet machine); load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    _table(rows)
    best = {mode: min(rep["startup_s"] for rep in reps) for mode, reps in rows.items()}
    first = {mode: min(rep.get("first_frame_s") or float("nan") for rep in reps) for mode, reps in rows.items()}
    print("best start-up to the first packet: " + ", ".join(f"{m} {v:.2f} s" for m, v in best.items())
          + "; to the first frame tracked: " + ", ".join(f"{m} {v:.2f} s" for m, v in first.items())
          + f"; bars: start-up <= 1 s, >= 10x real time; markers.csv byte-identical across the modes: {same}")


def _table(rows: dict[str, list[dict]]) -> None:
    print(f"{'code':<15} {'command s':>10} {'CPU s':>7} {'startup s':>10} {'1st frame s':>12} {'streaming s':>12} "
          f"{'x real time':>12} {'tracking s':>11} {'x real time':>12}")
    print(f"{'':<15} {'':>10} {'':>7} {'(1st packet)':>10} {'':>12} {'(1st packet on)':>12} {'':>12} "
          f"{'(1st frame on)':>11}")
    for name, reps in rows.items():
        for rep in reps:
            ff, tr, tf = rep.get("first_frame_s"), rep.get("tracking_s"), rep.get("tracking_realtime_factor")
            if tr is None and ff is not None:  # a revision before these fields: the same from its stamps
                tr = rep["streaming_s"] - (ff - rep["startup_s"])
                tf = rep["realtime_factor"] * rep["streaming_s"] / tr if tr > 0 else None
            print(f"{name:<15} {rep['command_s']:>10.2f} {rep['cpu_s']:>7.2f} {rep['startup_s']:>10.2f} "
                  f"{'-' if ff is None else f'{ff:.2f}':>12} {rep['streaming_s']:>12.2f} "
                  f"{rep['realtime_factor']:>12.2f} {'-' if tr is None else f'{tr:.2f}':>11} "
                  f"{'-' if tf is None else f'{tf:.2f}':>12}")
    cpu = {k: sorted(r["cpu_s"] for r in v)[len(v) // 2] for k, v in rows.items()}
    print("median CPU of the command: " + ", ".join(f"{k} {v:.2f} s" for k, v in cpu.items()))


def _against(a: argparse.Namespace, session: Path, tmp: Path, floor0: float) -> None:
    """This code (the --blobs default) and another revision's (``--other-workers``), interleaved repeats."""
    rows: dict[str, list[dict]] = {"this code": [], "other revision": []}
    for r in range(a.repeats):
        for name in rows if r % 2 == 0 else list(rows)[::-1]:
            other = name == "other revision"
            rows[name].append(_run(session, tmp / f"out-{r}-{name[:4]}", a.other_workers if other else "auto",
                                   a.against if other else None))
    text = {n: [(tmp / f"out-{r}-{n[:4]}" / "markers.csv").read_bytes() for r in range(a.repeats)] for n in rows}
    same = text["this code"] == text["other revision"]
    print(f"replay --blobs, {a.frames} frames at 100 Hz, 8 cameras; DLT floor {floor0:.3f} -> "
          f"{dlt_floor_ms():.3f} ms (0.11 ms = a quiet machine); load average {os.getloadavg()[0]:.1f} "
          f"on {os.cpu_count()} cores, the machine shared; other revision: {a.against}")
    _table(rows)
    med = {k: sorted(r["realtime_factor"] for r in v)[len(v) // 2] for k, v in rows.items()}
    print(f"median x real time: this code {med['this code']:.2f}, other revision {med['other revision']:.2f} "
          f"(x{med['this code'] / med['other revision']:.2f}; bar: >= 10x real time at 100 Hz, 8 cameras; start-up "
          f"<= 1 s); markers.csv byte-identical to the other revision's: {same}")


if __name__ == "__main__":
    main()
