"""Model building on generated actors: joint accuracy against the truth and the build's time.

    .venv/bin/python bench/model_build.py [--seeds 201,202] [--replay] [--seconds 30] [--cache DIR]

Per actor (random humans with every marker set, the robot arm, the quadruped; ``--seeds`` picks
fresh ones): a ``rom`` take of ``--seconds`` (default 30 s at 100 Hz), its markers either the truth
with 0.5 mm noise or, with ``--replay``, the tracker's output over the blobs (0.1 px noise), then
``build_model``.  Printed: segments and joints found against the truth (a learned marker's truth is
that of its stitched trajectory, the build's stitching run again here: the tracker id it keeps, its
first piece's, may have carried another marker for part of the take), joint RMS against the true
rotation centres (over the frames where one of the joint's two segments has a marker seen in the
input: where neither is, a whole limb lost, no data places it; over all frames in brackets, with the
number of joint-frames left out), joints over 10 mm RMS, marker fit RMS, rigid bodies, build
seconds.  The speed bar (a 30 s ROM with 60 markers built in <= 60 s) is judged against the floor
measured in the same run: the time of a fixed numpy workload (batched 60x177x60 matrix products, the
build's inner loop), printed with the ratio, so that a shared machine's load can be read off.
``--cache DIR`` keeps each replay's tracker output (and the truth it is scored against) in DIR and
reuses it: the build measured again on the same tracker output without running the tracker.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "track" / "fitting"))


def floor_seconds() -> float:
    """A fixed workload: 20 batched (200, 60, 177) @ (200, 177, 60) products."""
    rng = np.random.default_rng(0)
    A = rng.random((200, 177, 60))
    t0 = time.perf_counter()
    for _ in range(20):
        A.transpose(0, 2, 1) @ A
    return time.perf_counter() - t0


def run(spec: str, markers: str | None, props: tuple[str, ...], seconds: float, replay: bool, seed: int,
        cache: Path | None = None) -> dict:
    from cagecap.core.rig import load_rig
    from cagecap.synth import SyntheticTake, load_truth, write_session
    from cagecap.synth.bodies import make_actor
    from cagecap.synth.truth import segment_names
    from cagecap.track.fitting.build import build_model

    rig = load_rig("synthetic-8cam")
    actor = make_actor(spec, markers, props)
    n = int(round(seconds * rig.fps))
    take = SyntheticTake(rig, motion="rom", n_frames=n, seed=seed, actor=actor)
    hit = cache / f"{spec.replace(':', '_')}_{markers or 'own'}_{'_'.join(props) or 'none'}_{seconds:g}s.npz" \
        if cache is not None else None
    if replay and hit is not None and hit.exists():
        z = np.load(hit)
        frames, X, T_all, TX, labels = z["frames"], z["X"], z["T_all"], z["TX"], [str(s) for s in z["labels"]]
    elif replay:
        from cagecap.track.model_cli import load_trajectories
        from offline import run_offline

        with tempfile.TemporaryDirectory() as tmp:
            sess = write_session(take, Path(tmp) / "s", images=False, blobs=True, blob_noise_px=0.1)
            run_offline(sess, Path(tmp) / "r")
            frames, labels, X = load_trajectories(Path(tmp) / "r")
            truth = load_truth(sess)
        T_all, TX = truth.joints[np.searchsorted(truth.frames, frames)], truth.markers[np.searchsorted(truth.frames,
                                                                                                       frames)]
        if hit is not None:
            hit.parent.mkdir(parents=True, exist_ok=True)
            np.savez_compressed(hit, frames=frames, X=X, T_all=T_all, TX=TX, labels=np.array(labels))
    else:
        TX = take.range_arrays("markers", 0, n)
        T_all = take.range_arrays("joints", 0, n)
        X = TX + np.random.default_rng(seed).normal(0, 0.5, TX.shape)
        labels = take.labels
    t0 = time.perf_counter()
    res = build_model(X, labels)
    dt = time.perf_counter() - t0
    seg = segment_names(actor)
    # each input label's truth marker: the nearest over its frames
    def truth_names(X: np.ndarray, labels: list) -> dict:
        """Each trajectory's truth marker: the nearest over the frames it is seen in."""
        names = {}
        for k, lab in enumerate(labels):
            d = np.linalg.norm(X[:, k, None] - TX, axis=2)
            ok = np.isfinite(d).all(axis=1)
            if ok.any():
                names[lab] = take.labels[int(np.bincount(np.argmin(d[ok], axis=1)).argmax())]
        return names

    lab_truth = truth_names(X, labels)
    # the model's markers are stitched trajectories, each under its first piece's id (an id that carried
    # another marker for part of the take names the wrong one): their truth from the stitched paths
    from cagecap.track.fitting.build import BuildConfig
    from cagecap.track.fitting.segmentation import stitch_fragments
    from cagecap.track.fitting.stitching import clean_trajectories

    Xs, ls, _ = clean_trajectories(np.asarray(X, dtype=np.float64), list(labels), BuildConfig().stitching)
    Xs, ls = stitch_fragments(Xs, ls)
    model_truth = truth_names(Xs, ls)
    m, sk = res.model, res.model.skeleton
    seg_of = {}
    for j in set(m.marker_joint.tolist()):
        on = [seg[model_truth[lab]] for lab, mj in zip(m.labels, m.marker_joint) if mj == j and lab in model_truth]
        seg_of[j] = max(set(on), key=on.count)
    names = actor.skeleton.joint_names
    par = {names[c]: names[p] for c, p in enumerate(actor.skeleton.parents) if p >= 0}
    # frames where a true segment has a marker seen in the tracker's output: a joint neither of whose
    # segments is seen in a frame (a whole arm lost) is placed by no data there, and is scored apart
    seen_seg: dict[str, np.ndarray] = {}
    for k, lab in enumerate(labels):
        if lab in lab_truth:
            s = seg[lab_truth[lab]]
            seen_seg[s] = seen_seg.get(s, np.zeros(len(X), bool)) | np.isfinite(X[:, k, 0])
    none = np.zeros(len(X), bool)
    errs, all_errs, wrong_edges, per = [], [], 0, {}
    for j in range(sk.n_joints):
        p = int(sk.parents[j])
        if p < 0 or j not in seg_of:
            continue
        a, b = seg_of[p], seg_of[j]
        tj = b if par.get(b) == a else a if par.get(a) == b else None
        if tj is None:
            wrong_edges += 1
            continue
        e = np.linalg.norm(res.joints[:, j] - T_all[res.frames, names.index(tj)], axis=1)
        all_errs.append(e)
        errs.append(e[(seen_seg.get(a, none) | seen_seg.get(b, none))[res.frames]])
        per[tj] = float(np.sqrt(np.nanmean(errs[-1] ** 2))) if errs[-1].size else float("nan")
    marked = {s for s in seg.values() if not s.startswith("prop:")}
    E = np.concatenate(errs) if errs else np.array([np.nan])
    E_all = np.concatenate(all_errs) if all_errs else np.array([np.nan])
    return {"actor": f"{spec} {markers or ''}".strip(), "markers": len(take.labels), "segments": len(seg_of),
            "true_segments": len(marked), "joints": len(errs), "wrong_edges": wrong_edges,
            "true_joints": len(marked) - 1,
            "not_placed": len(res.report.get("not_placed", {})),
            "joint_rms_mm": float(np.sqrt(np.nanmean(E ** 2))), "marker_rms_mm": res.report["marker_rms_mm"],
            "joint_rms_all_mm": float(np.sqrt(np.nanmean(E_all ** 2))), "unseen": int(E_all.size - E.size),
            "rigid": len(m.rigid_bodies), "seconds": dt,
            "worst": ", ".join(f"{k} {v:.1f}" for k, v in sorted(per.items(), key=lambda kv: -kv[1])[:3] if v > 10.0)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="201", help="comma-separated actor seeds (default 201)")
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--replay", action="store_true", help="markers from the tracker over the blobs, not the truth")
    ap.add_argument("--only", help="run only actors whose spec contains this")
    ap.add_argument("--markers", help="run only this marker set (pig, clusters, sparse, upper, own)")
    ap.add_argument("--cache", type=Path, help="keep / reuse the tracker outputs of --replay in this folder")
    args = ap.parse_args()
    from cagecap.track.fitting.topology import ModelRefused

    f0 = floor_seconds()
    print(f"floor (fixed numpy workload): {f0:.2f} s")
    for seed in [int(s) for s in args.seeds.split(",")]:
        cases = [(f"random:{seed}", "pig", ("box",)), (f"random:{seed}", "clusters", ()),
                 (f"random:{seed}", "sparse", ()), (f"random:{seed}", "upper", ()),
                 (f"arm:{seed}", None, ("box",)), (f"quadruped:{seed}", None, ())]
        for spec, mk, props in cases:
            if (args.only and args.only not in spec) or (args.markers and args.markers != (mk or "own")):
                continue
            try:
                r = run(spec, mk, props, args.seconds, args.replay, seed, args.cache)
            except ModelRefused as exc:  # a refusal is a result: say it and go on
                print(f"{spec} {mk or ''}: refused: {exc}", flush=True)
                continue
            print(f"{r['actor']:22s} {r['markers']:3d} markers: segments {r['segments']}/{r['true_segments']}, "
                  f"joints {r['joints']}/{r['true_joints']} (wrong {r['wrong_edges']}), "
                  f"joint RMS {r['joint_rms_mm']:.2f} mm"
                  + (f" (all frames {r['joint_rms_all_mm']:.2f}: {r['unseen']} joint-frames unseen)"
                     if r["unseen"] else "")
                  + f", marker fit {r['marker_rms_mm']:.2f} mm, "
                  f"rigid bodies {r['rigid']}, not placed {r['not_placed']}, "
                  f"build {r['seconds']:.1f} s ({r['seconds'] / f0:.0f} x floor)"
                  + (f"; > 10 mm: {r['worst']}" if r["worst"] else ""), flush=True)
    print(f"floor again: {floor_seconds():.2f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
