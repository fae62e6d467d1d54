"""Identity bars on generated takes the tracker was not tuned on, and the tracker step's speed against
an older commit measured in the same run.

1. Identity: cagecap.synth.trajectories takes (35 markers in rigid clusters on a walking body, hand and
   foot clusters 20-40 mm apart at 2-4 m/s, gaps, hand-overs, 10-50 mm one-frame glitches, merged blobs,
   0.1 px noise) at 60, 100 and 240 Hz for ``--seeds`` (default 100-104: never used in development),
   scored by cagecap.synth.idscore: mislinks, fragments per marker-minute, recall, RMS / noise floor.
2. Speed (``--baseline COMMIT``): bench/track.py of this tree and of COMMIT (a detached ``git worktree``
   in a temporary folder, its own copy of the package first on PYTHONPATH), run alternately
   ``--rounds`` times; the 8 cams x 40 markers step's CPU p50 of each run and the ratio new / old of
   the medians (the machine is shared: the ratio is the figure, not the milliseconds).

Run: python bench/identity.py [--seeds 100 101 ...] [--seconds 4] [--baseline main~1 --rounds 3]
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path[0] = str(ROOT)

import numpy as np  # noqa: E402

_STEP = re.compile(r" 8 cams x  40 markers .*?CPU p50 ([0-9.]+) ms")
_PACKAGES = ("core", "detect", "acquire", "track", "synth", "server", "rig_configs")


def identity(seeds: list[int], seconds: float) -> bool:
    from cagecap.core.rig import load_rig
    from cagecap.synth.idscore import score, track_take
    from cagecap.synth.trajectories import identity_take

    rig = load_rig("synthetic-8cam")
    tot = {"mislinks": 0, "fragments": 0, "minutes": 0.0}
    worst_recall, worst_ratio = 1.0, 0.0
    for fps in (60, 100, 240):
        for seed in seeds:
            take = identity_take(rig, fps=fps, seconds=seconds, seed=seed)
            s = score(take, track_take(take))
            tot["mislinks"] += s.mislinks
            tot["fragments"] += s.fragments
            tot["minutes"] += s.marker_minutes
            worst_recall, worst_ratio = min(worst_recall, s.recall), max(worst_ratio, s.rms_ratio)
            print(f"{fps:3d} Hz seed {seed}: {take.n_markers} markers, {take.handovers} hand-overs, "
                  f"{int(take.glitch.sum())} glitches, {int((~take.present).sum())} samples in gaps: "
                  f"mislinks {s.mislinks}, fragments {s.fragments} ({s.fragments_per_marker_minute:.2f} per "
                  f"marker-minute), recall {100 * s.recall:.2f} %, RMS {s.rms_mm:.3f} mm = "
                  f"{s.rms_ratio:.3f} x the floor {s.floor_mm:.3f} mm", flush=True)
    fpm = tot["fragments"] / tot["minutes"]
    ok = {"0 mislinks": tot["mislinks"] == 0, "<= 1 fragment per marker-minute": fpm <= 1.0,
          "recall >= 99.5 %": worst_recall >= 0.995, "RMS <= 1.05 x floor": worst_ratio <= 1.05}
    print(f"all: {tot['mislinks']} mislinks, {tot['fragments']} fragments in {tot['minutes']:.1f} marker-minutes "
          f"({fpm:.2f} per marker-minute), worst recall {100 * worst_recall:.2f} %, worst RMS ratio {worst_ratio:.3f}")
    for k, v in ok.items():
        print(f"  bar {k}: {'met' if v else 'NOT met'}")
    return all(ok.values())


def _tree(commit: str, tmp: str) -> str:
    """A detached worktree of ``commit`` and a folder whose ``cagecap`` maps its packages."""
    wt = os.path.join(tmp, "tree")
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", wt, commit], check=True,
                   capture_output=True)
    pkg = os.path.join(tmp, "path", "cagecap")
    os.makedirs(pkg)
    for p in _PACKAGES:
        os.symlink(os.path.join(wt, p), os.path.join(pkg, p))
    return wt


def _step_ms(bench: str, pythonpath: str | None, frames: int) -> float:
    env = dict(os.environ)
    if pythonpath:
        env["PYTHONPATH"] = pythonpath
    run = subprocess.run([sys.executable, bench, "--frames", str(frames)], capture_output=True, text=True,
                         env=env, timeout=1800)
    m = _STEP.search(run.stdout)
    if not m:
        raise RuntimeError(f"{bench}: no 8 x 40 figure in its output: {run.stdout[-400:]} {run.stderr[-400:]}")
    return float(m.group(1))


def speed(commit: str, rounds: int, frames: int) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        wt = _tree(commit, tmp)
        try:
            new, old = [], []
            for r in range(rounds):  # alternately: the machine's speed drifts, the ratio stays honest
                old.append(_step_ms(os.path.join(wt, "bench", "track.py"), os.path.join(tmp, "path"), frames))
                new.append(_step_ms(str(HERE / "track.py"), None, frames))
                print(f"round {r + 1}: 8 x 40 step CPU p50 {commit} {old[-1]:.3f} ms, this tree {new[-1]:.3f} ms "
                      f"(load {os.getloadavg()[0]:.1f})", flush=True)
            ratio = float(np.median(new) / np.median(old))
            verdict = "met" if ratio <= 1.10 else "NOT met"
            print(f"8 cams x 40 markers tracker step, CPU p50 median of {rounds}: {np.median(new):.3f} ms vs "
                  f"{np.median(old):.3f} ms at {commit}: {ratio:.3f}x (bar <= 1.10: {verdict})")
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", wt], capture_output=True)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, nargs="*", default=[100, 101, 102, 103, 104])
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--baseline", default=None, help="a commit to time the tracker step against")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--no-identity", action="store_true")
    args = ap.parse_args()
    print(f"load average: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (a shared machine)")
    if not args.no_identity:
        identity(args.seeds, args.seconds)
    if args.baseline:
        speed(args.baseline, args.rounds, args.frames)
    return 0


if __name__ == "__main__":
    sys.exit(main())
