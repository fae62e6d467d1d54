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
from cagecap.track.model_cli import load_trajectories  # noqa: E402


def floor_ms() -> float:
    """A fixed small numpy workload (load gauge): its time says how loaded the machine is."""
    a = np.zeros((23, 3, 3))
    t0 = time.perf_counter()
    for _ in range(2000):
        a @ a
    return (time.perf_counter() - t0) / 2000 * 1e3


def occlude(session: Path, drop: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    for p in sorted(session.glob("*/blobs.csv")):
        lines = p.read_text().splitlines()
        p.write_text("\n".join([lines[0]] + [ln for ln in lines[1:] if rng.random() >= drop]) + "\n")


def under_two_views(truth, drop: float, seed: int) -> float:
    """Fraction of the marker-frames seen by >= 1 camera left in < 2 views by removing ``drop``."""
    vis = truth.visible & (np.random.default_rng(seed).random(truth.visible.shape) >= drop)  # (C, F, M)
    seen = truth.visible.sum(axis=0) >= 1
    return float(np.mean(vis.sum(axis=0)[seen] < 2))


def misses(result: Path, truth, tol_mm: float = 30.0) -> tuple[int, int, int, int]:
    """-> (missed marker-frames seen by >= 1 camera, those seen, labelled rows, rows on their marker)."""
    frames, labels, X = load_trajectories(result)
    fi = np.searchsorted(truth.frames, frames)
    T = truth.markers[fi]
    D = np.linalg.norm(X[:, :, None] - T[:, None], axis=3)
    D = np.where(np.isfinite(D), D, np.inf)
    found = np.zeros(truth.markers.shape[:2], bool)
    near = np.argmin(D, axis=2)
    ok = np.take_along_axis(D, near[..., None], axis=2)[..., 0] <= tol_mm
    for f in range(len(frames)):
        found[fi[f], near[f, ok[f]]] = True
    seen = truth.visible.sum(axis=0) >= 1
    rows = good = 0
    for k, lab in enumerate(labels):
        if lab in truth.labels:
            have = np.all(np.isfinite(X[:, k]), axis=1)
            rows += int(have.sum())
            good += int(np.sum(have & ok[:, k] & (near[:, k] == truth.labels.index(lab))))
    return int((seen & ~found).sum()), int(seen.sum()), rows, good


def joint_rms(result: Path, truth) -> tuple[float, int]:
    rows = np.genfromtxt(result / "joints.csv", delimiter=",", names=True, dtype=None, encoding=None)
    rows = rows[rows["fitted"] == 1]
    fi = np.searchsorted(truth.frames, rows["frame"].astype(int))
    ji = np.array([truth.joint_names.index(str(j)) for j in rows["joint"]])
    err = np.linalg.norm(np.stack([rows["x"], rows["y"], rows["z"]], axis=1) - truth.joints[fi, ji], axis=1)
    return float(np.sqrt(np.mean(err ** 2))), len(rows) // len(truth.joint_names)


def learned_model(rig, actor, seed: int, folder: Path, template: str | None) -> Path:
    """`cagecap model build` (the learned topology, ``--template`` for humans) on a range-of-motion
    take of the same actor: its truth markers with 0.5 mm noise (as a replay's markers.csv) ->
    the model file.  A build the template refuses (a marker set whose learned tree is not the
    template's: upper body, sparse) is built again without it (generated joint names)."""
    from cagecap.server.cli import main as cli

    n = 100 * (len(actor.skeleton.joints) + 1)  # about 1 s per exercised joint
    take = SyntheticTake(rig, motion="rom", n_frames=n, seed=seed + 7919, actor=actor)
    X = take.range_arrays("markers", 0, n)
    X = X + np.random.default_rng(seed).normal(0.0, 0.5, X.shape)
    folder.mkdir(parents=True, exist_ok=True)
    lines = ["frame,label,x,y,z,residual,cameras"]
    for f in range(n):
        lines.extend(f"{f},{lab},{p[0]:.3f},{p[1]:.3f},{p[2]:.3f},0.5000,4" for lab, p in zip(take.labels, X[f]))
    (folder / "markers.csv").write_text("\n".join(lines) + "\n")
    out = folder / "actor.yaml"
    args = ["model", "build", str(folder), "--out", str(out), "--max-frames", "400"]
    if template and cli(args + ["--template", template]) == 0:
        return out
    if template:
        print(f"    (built again without --template {template})")
    if cli(args) != 0:
        raise SystemExit(f"model build refused the range-of-motion take of {actor.skeleton.name}")
    return out


def drop_for(truth_visible: np.ndarray, target: float, seed: int) -> float:
    """The share of blobs to remove so that ``target`` of the seen marker-frames are left in < 2
    views (bisection on :func:`under_two_views`'s estimate)."""
    class _T:
        visible = truth_visible
    lo, hi = 0.0, 0.8
    for _ in range(14):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if under_two_views(_T, mid, seed) < target else (lo, mid)
    return (lo + hi) / 2


def prop_errors(result: Path, truth, model) -> list[str]:
    """Per rigid body of the model: position / angle error of rigid_bodies.csv against the truth
    props.csv (the body's reference frame aligned once to the prop's by its markers: Kabsch of the
    model's reference_mm on the prop's true offsets) -> printable lines."""
    from cagecap.track.rigid import quaternion_matrix

    out = []
    path = result / "rigid_bodies.csv"
    rows_all = np.genfromtxt(path, delimiter=",", names=True, dtype=None, encoding=None) if path.exists() else None
    for body in model.rigid_bodies:
        k = next((i for i, p in enumerate(truth.actor.props) if set(body.labels) <= set(p.labels)), None)
        if k is None:
            out.append(f"rigid body {body.name}: no truth prop carries its markers")
            continue
        prop = truth.actor.props[k]
        off = prop.offset[[prop.labels.index(lab) for lab in body.labels]]          # (n, 3) prop frame
        ref = np.asarray(body.reference_mm, float)                                   # (n, 3) body frame
        a, b = off - off.mean(0), ref - ref.mean(0)
        U, _, Vt = np.linalg.svd(b.T @ a)
        R0 = U @ np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))]) @ Vt                # prop -> body frame
        t0 = ref.mean(0) - R0 @ off.mean(0)
        rows = rows_all[rows_all["name"].astype(str) == body.name] if rows_all is not None else []
        if len(rows) == 0:
            out.append(f"rigid body {body.name}: never posed")
            continue
        fi = np.searchsorted(truth.frames, rows["frame"].astype(int))
        Re = quaternion_matrix(np.stack([rows["qw"], rows["qx"], rows["qy"], rows["qz"]], axis=1))
        te = np.stack([rows["x"], rows["y"], rows["z"]], axis=1)
        Rt, tt = Re @ R0, (Re @ t0[:, None])[..., 0] + te                             # prop frame -> world
        pos = np.linalg.norm(tt - truth.prop_t[fi, k], axis=1)
        cos = (np.einsum("fij,fij->f", Rt, truth.prop_R[fi, k]) - 1) / 2
        ang = np.degrees(np.arccos(np.clip(cos, -1, 1)))
        out.append(f"rigid body {body.name}: {fi.size}/{truth.frames.size} frames posed, position RMS "
                   f"{np.sqrt(np.mean(pos ** 2)):.3f} mm (p99 {np.percentile(pos, 99):.3f}; bar 0.5), angle RMS "
                   f"{np.sqrt(np.mean(ang ** 2)):.3f} deg (p99 {np.percentile(ang, 99):.3f}; bar 0.2)")
    return out


def centres(result: Path, truth, model) -> dict:
    """The rotation centres of a learned model against the truth's: the learned joints between two
    segments that carry markers (its root origin and template end sites are conventions, not
    centres), and the true joints between two segments that carry markers.  -> ``named``: RMS by
    joint name (None when the model's names are generated, or a name is not the truth's);
    ``matched``: RMS with the learned centres matched to the true ones one-to-one by their mean
    distance (a learned centre may stay unmatched at 30 mm: an extra joint); ``missing``: true
    centres with no learned centre within 10 mm (mean); ``extra``: learned centres matched to none,
    with their nearest true centre and its mean distance."""
    from scipy.optimize import linear_sum_assignment

    sk = model.skeleton
    centre = [n for j, n in enumerate(sk.joint_names) if sk.parents[j] >= 0 and np.any(model.marker_joint == j)]
    tsk, tmj = truth.actor.skeleton, truth.actor.marker_joint
    has = np.bincount(tmj, minlength=tsk.n_joints) > 0
    tc = [j for j in range(tsk.n_joints) if tsk.parents[j] >= 0 and has[j] and has[tsk.parents[j]]]
    rows = np.genfromtxt(result / "joints.csv", delimiter=",", names=True, dtype=None, encoding=None)
    rows = rows[rows["fitted"] == 1]
    frames = np.unique(rows["frame"].astype(int))
    fi = np.searchsorted(truth.frames, frames)
    P = np.full((len(centre), frames.size, 3), np.nan)
    for c, name in enumerate(centre):
        sel = rows[rows["joint"].astype(str) == name]
        P[c, np.searchsorted(frames, sel["frame"].astype(int))] = np.stack([sel["x"], sel["y"], sel["z"]], axis=1)
    T = truth.joints[fi].transpose(1, 0, 2)                                               # (J, F, 3)
    D = np.linalg.norm(P[:, None] - T[None], axis=3)                                      # (c, J, F)
    out: dict = {"named": None}
    if all(n in truth.joint_names for n in centre):
        err = D[np.arange(len(centre)), [truth.joint_names.index(n) for n in centre]]
        out["named"] = float(np.sqrt(np.nanmean(err ** 2)))
    mean = np.nanmean(D[:, tc], axis=2)                                                   # (c, t)
    cost = np.hstack([mean, np.full((len(centre), len(centre)), 30.0)])    # a column per "extra"
    r, c = linear_sum_assignment(cost)
    pairs = [(i, k) for i, k in zip(r, c) if k < len(tc)]
    err = np.concatenate([D[i, tc[k]] for i, k in pairs]) if pairs else np.zeros(0)
    out["matched"] = float(np.sqrt(np.nanmean(err ** 2))) if err.size else float("nan")
    got = {tc[k] for i, k in pairs if mean[i, k] <= 10.0}
    out["missing"] = [tsk.joint_names[j] for j in tc if j not in got]
    out["extra"] = [f"{centre[i]} ({tsk.joint_names[tc[int(np.argmin(mean[i]))]]} {mean[i].min():.0f} mm)"
                    for i in set(range(len(centre))) - {i for i, _ in pairs}]
    return out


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
                for line in prop_errors(Path(tmp) / "model", truth, stage.model):
                    print("    " + line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
