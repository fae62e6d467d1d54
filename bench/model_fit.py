"""Bench: the actor model per frame on generated actors, against the generated truth.

For each generated actor (synth.bodies.make_actor: ``random:SEED`` humans with drawn proportions,
``arm:SEED``, ``quadruped:SEED``, with ``--markers`` sets) and a fresh seed: a walking take
(``--motion``) written as a session with 0.1 px blob noise, a share of the blobs removed so that about
6 % of the marker-frames seen by a camera are left in fewer than 2 views (the fraction is measured
on the truth visibility with the same removal rate and printed), then the tracker's per-frame
pipeline (tests/track/fitting/offline.py: FramePipeline, the same code as `cagecap replay --blobs`)
without and with the actor's model (its truth actor.yaml, or with ``--model learned`` one that
`cagecap model build` learned from a range-of-motion take of the same actor, truth markers + 0.5 mm).  Printed per take:

- misses: marker-frames seen by >= 1 camera with no output point within 30 mm, without / with model
  (the bar: the model cuts them by >= 50 %);
- label purity: model-labelled rows that sit on their marker (within 30 mm) (bar >= 99.9 %);
- joints: RMS distance of the fitted joints (joints.csv, fitted rows) to the true joints (bar 10 mm;
  a learned model: its rotation centres, the joints between two segments that carry markers,
  matched to the true centres by position; by name too when it has the truth's names; true
  centres it did not find and extra learned joints are listed);
- the fit's counts (fitted, lost, re-initialisations, starts) from the model's report;
- model step ms per frame (median, p99, after the start, and after the start's settling frames,
  where a limb search may take a whole frame's deadline) and the whole pipeline's frames per second
  against the 100 Hz of the take (real time), with a load gauge measured in the same run.

    PYTHONPATH=. python bench/model_fit.py [--frames 300] [--seeds 101,102] [--actors random:7,random:8]
        [--markers pig] [--motion walk]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
sys.path.insert(0, str(ROOT))
sys.path.insert(1, str(ROOT / "tests" / "track" / "fitting"))

from cagecap.core.rig import load_rig  # noqa: E402
from cagecap.synth import SyntheticTake, load_truth, write_session  # noqa: E402
from chain import centres, drop_for, learned_model, misses, occlude, prop_errors, under_two_views  # noqa: E402


def floor_ms() -> float:
    """A fixed small numpy workload (load gauge): its time says how loaded the machine is."""
    a = np.zeros((23, 3, 3))
    t0 = time.perf_counter()
    for _ in range(2000):
        a @ a
    return (time.perf_counter() - t0) / 2000 * 1e3


def joint_rms(result: Path, truth) -> tuple[float, int]:
    rows = np.genfromtxt(result / "joints.csv", delimiter=",", names=True, dtype=None, encoding=None)
    rows = rows[rows["fitted"] == 1]
    fi = np.searchsorted(truth.frames, rows["frame"].astype(int))
    ji = np.array([truth.joint_names.index(str(j)) for j in rows["joint"]])
    err = np.linalg.norm(np.stack([rows["x"], rows["y"], rows["z"]], axis=1) - truth.joints[fi, ji], axis=1)
    return float(np.sqrt(np.mean(err ** 2))), len(rows) // len(truth.joint_names)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--seeds", default="101,102")
    ap.add_argument("--actors", default="random:901,random:902")
    ap.add_argument("--markers", default=None, help="marker set of the humans (pig, clusters, sparse, upper)")
    ap.add_argument("--motion", default="walk")
    ap.add_argument("--drop", type=float, default=None,
                    help="share of the blobs removed (default: chosen so that --under2 of the marker-frames "
                         "are left in < 2 views)")
    ap.add_argument("--under2", type=float, default=0.06, help="target share in < 2 views (default 0.06)")
    ap.add_argument("--props", default="", help="props beside the actor (box)")
    ap.add_argument("--model", choices=("truth", "learned"), default="truth",
                    help="the actor's truth actor.yaml, or a model built from a range-of-motion take")
    args = ap.parse_args()
    from offline import run_offline

    rig = load_rig(ROOT / "rig_configs" / "synthetic-8cam.yaml")
    print(f"load gauge {floor_ms() * 1e3:.1f} us (fixed workload); load average {os.getloadavg()[0]:.1f} "
          f"on {os.cpu_count()} cores")
    from cagecap.synth.bodies import make_actor

    for spec in args.actors.split(","):
        for seed in [int(s) for s in args.seeds.split(",")]:
            actor = make_actor(spec, markers=args.markers, props=[p for p in args.props.split(",") if p])
            take = SyntheticTake(rig, motion=args.motion, n_frames=args.frames, seed=seed, actor=actor)
            with tempfile.TemporaryDirectory(prefix="bench-model-") as tmp:
                sess = write_session(take, Path(tmp) / "session", images=False, blobs=True, blob_noise_px=0.1)
                truth = load_truth(sess)
                drop = args.drop if args.drop is not None else drop_for(truth.visible, args.under2, seed)
                occlude(sess, drop, seed)
                frac = under_two_views(truth, drop, seed)
                model = sess / "truth" / "actor.yaml"
                if args.model == "learned":
                    human = actor.skeleton.name == "default-human"
                    model = learned_model(rig, actor, seed, Path(tmp) / "build", "default-human" if human else None)
                t0 = time.perf_counter()
                plain = run_offline(sess, Path(tmp) / "plain")
                t_plain = time.perf_counter() - t0
                t0 = time.perf_counter()
                pipe = run_offline(sess, Path(tmp) / "model", str(model))
                t_model = time.perf_counter() - t0
                stage = pipe.model_stage
                assert stage is not None
                rep = stage.report()["model"]
                m0, seen, _, _ = misses(Path(tmp) / "plain", truth)
                m1, _, rows, good = misses(Path(tmp) / "model", truth)
                centre_note = ""
                if args.model == "learned":
                    cen = centres(Path(tmp) / "model", truth, stage.model)
                    rms, nfit = cen["matched"], int(np.sum(stage.fitted))
                    centre_note = (f"    centres: matched {cen['matched']:.2f} mm RMS, by name "
                                   + ("-" if cen["named"] is None else f"{cen['named']:.2f} mm")
                                   + f"; true centres not found {cen['missing'] or 'none'}; "
                                   f"extra learned joints {cen['extra'] or 'none'}")
                else:
                    rms, nfit = joint_rms(Path(tmp) / "model", truth)
                ms = np.array(stage.process_ms)
                fitted = np.array(stage.fitted, bool)
                k0 = int(np.argmax(fitted)) + 1 if fitted.any() else 0
                after = ms[k0 - 1:] if fitted.any() else ms
                settle = stage.aided.config.limbs.settle_frames if stage.aided is not None else 0
                settled = after[settle:] if after.size > settle else after
                fms_model = np.array(pipe.frame_ms)[k0:]
                fms_plain = np.array(plain.frame_ms)[k0:]
                fl = floor_ms()
                print(f"{spec} {args.markers or ''} ({actor.n_markers} markers, {actor.skeleton.n_joints} joints) "
                      f"seed {seed}: {drop:.0%} of the blobs removed: {frac:.1%} of seen marker-frames in < 2 views; "
                      f"misses {m0} -> {m1} of {seen} ({1 - m1 / max(m0, 1):.0%} fewer); purity "
                      f"{good}/{rows} ({good / max(rows, 1):.3%}); joints {rms:.2f} mm RMS over {nfit} fitted "
                      f"frames; fitted {rep['frames_fitted']}, lost {rep['lost']}, reinit {rep['reinitialisations']}, "
                      f"starts {rep['starts']}, limb searches {rep['limb_searches']} "
                      f"(moved {rep['limb_relocations']}), "
                      f"label swaps {rep['label_swaps']}")
                print(f"    model step after the start: median {np.median(after):.2f} ms, p99 "
                      f"{np.percentile(after, 99):.2f} ms; after its {settle} settling frames: median "
                      f"{np.median(settled):.2f} ms, p99 {np.percentile(settled, 99):.2f} ms (bar 5 ms); "
                      f"pipeline {args.frames / t_model:.0f} fps "
                      f"with the model, {args.frames / t_plain:.0f} fps without, whole runs (real time: 100); "
                      f"after the start {1e3 / np.mean(fms_model):.0f} fps with, {1e3 / np.mean(fms_plain):.0f} "
                      f"without (frame p99 {np.percentile(fms_model, 99):.1f} / "
                      f"{np.percentile(fms_plain, 99):.1f} ms); "
                      f"gauge {fl * 1e3:.1f} us")
                print(f"    frames without a fit {rep['frames_without_fit']}, timeouts {rep['timeouts']}")
                if centre_note:
                    print(centre_note)
                for name, e in prop_errors(Path(tmp) / "model", truth, stage.model).items():
                    if e["prop"] is None:
                        print(f"    rigid body {name}: no truth prop carries its markers")
                    elif e["posed"] == 0:
                        print(f"    rigid body {name}: never posed")
                    else:
                        print(f"    rigid body {name}: {e['posed']}/{e['frames']} frames posed, position RMS "
                              f"{e['pos_rms_mm']:.3f} mm (p99 {e['pos_p99_mm']:.3f}; bar 0.5), angle RMS "
                              f"{e['ang_rms_deg']:.3f} deg (p99 {e['ang_p99_deg']:.3f}; bar 0.2)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
