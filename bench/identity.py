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
3. End to end (``--baseline COMMIT --e2e N``): bench/e2e_latency.py of both trees alternately, N rounds,
   this tree with ``decision_lag_frames: 0`` (a copy of synthetic-8cam with that tracker setting):
   frame available at the last worker -> published, p50 and p99, and the ratios of the medians.

Fragments that follow a gap longer than the re-link window (the generator's gap and hand-over spells
may join into one) are counted apart: the window says such a marker comes back as a new id.

Run: python bench/identity.py [--seeds 100 101 ...] [--seconds 4] [--baseline main~1 --rounds 3 --e2e 3]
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
_E2E = re.compile(r"last worker -> 3D frame published: p50 ([0-9.]+) ms, p99 ([0-9.]+) ms")
_PACKAGES = ("core", "detect", "acquire", "track", "synth", "server", "rig_configs")


def identity(seeds: list[int], seconds: float) -> bool:
    from cagecap.core.rig import load_rig
    from cagecap.synth.idscore import score, track_take
    from cagecap.synth.trajectories import identity_take

    rig = load_rig("synthetic-8cam")
    tot = {"mislinks": 0, "fragments": 0, "long": 0, "minutes": 0.0}
    worst_recall, worst_ratio = 1.0, 0.0
    for fps in (60, 100, 240):
        for seed in seeds:
            take = identity_take(rig, fps=fps, seconds=seconds, seed=seed)
            s = score(take, track_take(take))
            tot["mislinks"] += s.mislinks
            tot["fragments"] += s.fragments
            tot["long"] += s.long_gap_fragments
            tot["minutes"] += s.marker_minutes
            worst_recall, worst_ratio = min(worst_recall, s.recall), max(worst_ratio, s.rms_ratio)
            print(f"{fps:3d} Hz seed {seed}: {take.n_markers} markers, {take.handovers} hand-overs, "
                  f"{int(take.glitch.sum())} glitches, {int((~take.present).sum())} samples in gaps: "
                  f"mislinks {s.mislinks}, fragments {s.fragments} ({s.fragments_per_marker_minute:.2f} per "
                  f"marker-minute; {s.long_gap_fragments} after gaps > the re-link window), "
                  f"recall {100 * s.recall:.2f} %, RMS {s.rms_mm:.3f} mm = "
                  f"{s.rms_ratio:.3f} x the floor {s.floor_mm:.3f} mm", flush=True)
    fpm = tot["fragments"] / tot["minutes"]
    ok = {"0 mislinks": tot["mislinks"] == 0, "<= 1 fragment per marker-minute": fpm <= 1.0,
          "recall >= 99.5 %": worst_recall >= 0.995, "RMS <= 1.05 x floor": worst_ratio <= 1.05}
    print(f"all: {tot['mislinks']} mislinks, {tot['fragments']} fragments in {tot['minutes']:.1f} marker-minutes "
          f"({fpm:.2f} per marker-minute; {tot['long']} of them after gaps longer than the re-link window, "
          f"{(tot['fragments'] - tot['long']) / tot['minutes']:.2f} per marker-minute without), "
          f"worst recall {100 * worst_recall:.2f} %, worst RMS ratio {worst_ratio:.3f}")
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


def _run(script: str, pythonpath: str | None, args: list[str]) -> str:
    env = dict(os.environ)
    if pythonpath:
        env["PYTHONPATH"] = pythonpath
    run = subprocess.run([sys.executable, script, *args], capture_output=True, text=True, env=env, timeout=1800)
    return run.stdout + run.stderr


def _figure(pattern: re.Pattern, out: str, script: str) -> tuple[float, ...]:
    m = pattern.search(out)
    if not m:
        raise RuntimeError(f"{script}: no figure in its output: {out[-600:]}")
    return tuple(float(g) for g in m.groups())


def _lag0_rig(tmp: str) -> str:
    """A copy of synthetic-8cam whose tracker has decision_lag_frames 0."""
    import yaml
    from cagecap.core.rig import resolve_rig_path

    raw = yaml.safe_load(resolve_rig_path("synthetic-8cam").read_text())
    raw["tracker"] = {**(raw.get("tracker") or {}), "decision_lag_frames": 0}
    path = os.path.join(tmp, "synthetic-8cam-lag0.yaml")
    with open(path, "w") as f:
        yaml.safe_dump(raw, f)
    return path


def speed(commit: str, rounds: int, frames: int, e2e_rounds: int) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        wt = _tree(commit, tmp)
        old_path = os.path.join(tmp, "path")
        try:
            new, old = [], []
            for r in range(rounds):  # alternately: the machine's speed drifts, the ratio stays honest
                script = os.path.join(wt, "bench", "track.py")
                old.append(_figure(_STEP, _run(script, old_path, ["--frames", str(frames)]), script)[0])
                script = str(HERE / "track.py")
                new.append(_figure(_STEP, _run(script, None, ["--frames", str(frames)]), script)[0])
                print(f"round {r + 1}: 8 x 40 step CPU p50 {commit} {old[-1]:.3f} ms, this tree {new[-1]:.3f} ms "
                      f"(load {os.getloadavg()[0]:.1f})", flush=True)
            if rounds:
                ratio = float(np.median(new) / np.median(old))
                verdict = "met" if ratio <= 1.10 else "NOT met"
                print(f"8 cams x 40 markers tracker step, CPU p50 median of {rounds}: {np.median(new):.3f} ms vs "
                      f"{np.median(old):.3f} ms at {commit}: {ratio:.3f}x (bar <= 1.10: {verdict})")
            if not e2e_rounds:
                return
            rig = _lag0_rig(tmp)
            e_new, e_old = [], []
            for r in range(e2e_rounds):
                script = os.path.join(wt, "bench", "e2e_latency.py")
                e_old.append(_figure(_E2E, _run(script, old_path, []), script))
                script = str(HERE / "e2e_latency.py")
                e_new.append(_figure(_E2E, _run(script, None, ["--rig", rig]), script))
                print(f"round {r + 1}: frame at the last worker -> published p50/p99 {commit} {e_old[-1][0]:.2f} / "
                      f"{e_old[-1][1]:.2f} ms, this tree (decision lag 0) {e_new[-1][0]:.2f} / {e_new[-1][1]:.2f} ms "
                      f"(load {os.getloadavg()[0]:.1f})", flush=True)
            n50, n99 = np.median([e[0] for e in e_new]), np.median([e[1] for e in e_new])
            o50, o99 = np.median([e[0] for e in e_old]), np.median([e[1] for e in e_old])
            print(f"end to end, median of {e2e_rounds}: p50 {n50:.2f} vs {o50:.2f} ms ({n50 / o50:.3f}x), "
                  f"p99 {n99:.2f} vs {o99:.2f} ms ({n99 / o99:.3f}x) at {commit}")
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", wt], capture_output=True)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, nargs="*", default=[100, 101, 102, 103, 104])
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--baseline", default=None, help="a commit to time the tracker step against")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--e2e", type=int, default=0, metavar="N", help="with --baseline: N end-to-end rounds each")
    ap.add_argument("--no-identity", action="store_true")
    args = ap.parse_args()
    print(f"load average: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (a shared machine)")
    if not args.no_identity:
        identity(args.seeds, args.seconds)
    if args.baseline:
        speed(args.baseline, args.rounds, args.frames, args.e2e)
    return 0


if __name__ == "__main__":
    sys.exit(main())
