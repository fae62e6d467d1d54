"""Bench: the model step's thread CPU per frame, this code against another revision in the same run.

Wall-clock figures of the model step swing 2-3x with a shared machine's load.  This bench runs a
bench/model_fit.py take once (a generated actor's walk, 0.1 px blobs, 6 % of the marker-frames in
< 2 views, the model learned from a range of motion of the same actor), captures every frame's
model-stage inputs (the tracker's output and the blobs), and replays them through a fresh
ModelStage of this code and of ``--against DIR`` (another checkout, e.g. ``git worktree add
--detach DIR main``), alternating, ``--rounds`` times each.  Printed per revision: each frame's
thread CPU (no preemption in it; the smaller over the rounds) after the start's 20 settling
frames (median, p99), the start frame, the settling frames, the whole take, and whether every
frame's skeleton pose is identical to this code's.

    PYTHONPATH=. python bench/model_step.py --actor random:7035 --seed 7035 --markers pig --props box \\
        [--against /path/to/main] [--rounds 2] [--frames 300]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import pickle  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def capture(args: argparse.Namespace, out: Path) -> None:
    sys.path.insert(0, str(ROOT / "tests" / "track" / "fitting"))
    from cagecap.core.rig import load_rig
    from cagecap.synth import SyntheticTake, load_truth, write_session
    from cagecap.synth.bodies import make_actor
    from cagecap.track.fitting import hook
    from chain import drop_for, learned_model, occlude
    from offline import run_offline

    rig = load_rig(ROOT / "rig_configs" / "synthetic-8cam.yaml")
    actor = make_actor(args.actor, markers=args.markers, props=[p for p in args.props.split(",") if p])
    take = SyntheticTake(rig, motion=args.motion, n_frames=args.frames, seed=args.seed, actor=actor)
    frames = []
    orig = hook.ModelStage.process

    def process(self, frame, out_, xn):  # type: ignore[no-untyped-def]
        frames.append((frame, out_, [x.copy() for x in xn]))
        return orig(self, frame, out_, xn)

    hook.ModelStage.process = process  # type: ignore[method-assign]
    with tempfile.TemporaryDirectory(prefix="bench-step-") as tmp:
        sess = write_session(take, Path(tmp) / "session", images=False, blobs=True, blob_noise_px=0.1)
        truth = load_truth(sess)
        occlude(sess, drop_for(truth.visible, 0.06, args.seed), args.seed)
        human = actor.skeleton.name == "default-human"
        model = learned_model(rig, actor, args.seed, Path(tmp) / "build", "default-human" if human else None)
        pipe = run_offline(sess, Path(tmp) / "model", str(model))
        stage = pipe.model_stage
        out.write_bytes(pickle.dumps(dict(frames=frames, cams=stage.cams, fps=stage.fps,
                                          model=model.read_text())))


def replay(cap_path: Path, rounds: int, result: Path) -> None:
    """(in the revision's own process) -> result: per-frame thread CPU ms (min over rounds), poses."""
    from cagecap.track.fitting.hook import ModelStage
    from cagecap.track.fitting.model import load_model

    cap = pickle.loads(cap_path.read_bytes())
    path = result.with_suffix(".yaml")
    path.write_text(cap["model"])
    model = load_model(path)
    runs = []
    for _ in range(rounds):
        st = ModelStage(model, cap["cams"], cap["fps"], realtime=False)
        ms = []
        for f, out, xn in cap["frames"]:
            c0 = time.thread_time()
            st.process(f, out, xn)
            ms.append((time.thread_time() - c0) * 1e3)
        runs.append(ms)
        st.close()
    result.write_bytes(pickle.dumps(dict(ms=np.min(runs, axis=0), poses=np.array(st.poses),
                                         fitted=np.array(st.fitted, bool))))


def run_rev(src: Path | None, cap: Path, rounds: int, result: Path) -> None:
    env = dict(os.environ)
    if src is not None:  # a link tree cagecap/<pkg> -> src/<pkg>: found before this install's editable finder
        link = result.parent / ("tree-" + result.stem) / "cagecap"
        link.mkdir(parents=True, exist_ok=True)
        (link / "__init__.py").write_text("")
        for p in src.iterdir():
            if p.is_dir() and (p / "__init__.py").exists() and not (link / p.name).exists():
                (link / p.name).symlink_to(p.resolve())
        env["PYTHONPATH"] = str(link.parent)
    subprocess.run(["nice", "-n", "5", sys.executable, __file__, "--replay", str(cap), "--rounds", str(rounds),
                    "--result", str(result)], env=env, check=True, cwd=str(result.parent))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--actor", default="random:7035")
    ap.add_argument("--seed", type=int, default=7035)
    ap.add_argument("--markers", default="pig")
    ap.add_argument("--props", default="")
    ap.add_argument("--motion", default="walk")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--rounds", type=int, default=2, help="replays per revision and pass (the minimum is kept)")
    ap.add_argument("--passes", type=int, default=2, help="alternating passes of the revisions")
    ap.add_argument("--against", default=None, help="another checkout (its root folder)")
    ap.add_argument("--replay", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--result", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.replay:
        replay(Path(args.replay), args.rounds, Path(args.result))
        return 0
    with tempfile.TemporaryDirectory(prefix="bench-step-") as tmp:
        cap = Path(tmp) / "capture.pkl"
        capture(args, cap)
        revs: list[tuple[str, Path | None]] = [("this code", None)]
        if args.against:
            revs.append((f"against {args.against}", Path(args.against)))
        got: dict[str, list[dict]] = {name: [] for name, _ in revs}
        for p in range(args.passes):
            for k, (name, src) in enumerate(revs):
                res = Path(tmp) / f"result{k}_{p}.pkl"
                run_rev(src, cap, args.rounds, res)
                got[name].append(pickle.loads(res.read_bytes()))
        ref = got["this code"][0]["poses"]
        print(f"{args.actor} {args.markers} {'+ ' + args.props if args.props else ''} seed {args.seed}, "
              f"{args.frames} frames; load average {os.getloadavg()[0]:.1f}; thread CPU per frame, the smaller of "
              f"{args.rounds} rounds, per pass:")
        for name, _ in revs:
            for p, r in enumerate(got[name]):
                ms, fitted = r["ms"], r["fitted"]
                k0 = int(np.argmax(fitted)) if fitted.any() else 0
                settled = ms[k0 + 21:]
                same = r["poses"].shape == ref.shape and bool(np.array_equal(np.isnan(r["poses"]), np.isnan(ref))
                                                            and np.nanmax(np.abs(r["poses"] - ref), initial=0) == 0)
                print(f"  {name} (pass {p + 1}): after settling median {np.median(settled):.3f} ms, p99 "
                      f"{np.percentile(settled, 99):.3f} ms; start frame {ms[:k0 + 1].sum():.0f} ms, settling "
                      f"{ms[k0 + 1:k0 + 21].sum():.0f} ms, whole take {ms.sum():.0f} ms; skeleton poses identical "
                      f"to this code's: {same}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
