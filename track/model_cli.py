"""`cagecap model build RESULT --out actor.yaml`: the actor model from a replayed range-of-motion take.

RESULT is a replay output folder (its markers.csv: ``frame,label,x,y,z,residual,cameras``) or a
markers.csv file.  See docs/skeleton.md.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np
from cagecap.core.errors import ConfigError, TrackingError

MAX_RMS_MM = 5.0  # BuildConfig.max_rms_mm


def load_trajectories(result: str | Path) -> tuple[np.ndarray, list[str], np.ndarray]:
    """markers.csv (or its folder) -> frames (F,), labels (M,), X (F, M, 3) mm (NaN = missing)."""
    path = Path(result)
    if path.is_dir():
        path = path / "markers.csv"
    try:
        with path.open(newline="") as fh:
            reader = csv.reader(fh)
            header = next(reader, None)
            rows = list(reader)
    except OSError as exc:
        raise ConfigError(f"cannot read marker trajectories: {exc}", str(path)) from exc
    need = ["frame", "label", "x", "y", "z"]
    if header is None or [h.strip() for h in header[:5]] != need:
        raise ConfigError(f"expected a header starting with {','.join(need)}", str(path))
    if not rows:
        raise TrackingError(f"{path}: no markers in the take")
    try:
        fr = np.array([int(r[0]) for r in rows], dtype=np.int64)
        xyz = np.array([[float(r[2]), float(r[3]), float(r[4])] for r in rows])
    except (ValueError, IndexError) as exc:
        raise ConfigError(f"malformed row: {exc}", str(path)) from exc
    names = [r[1] for r in rows]
    labels = sorted(set(names), key=names.index)
    li = {lab: i for i, lab in enumerate(labels)}
    frames = np.unique(fr)
    X = np.full((frames.size, len(labels), 3), np.nan)
    X[np.searchsorted(frames, fr), [li[n] for n in names]] = xyz
    return frames, labels, X


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("model", help="actor model: build from a range-of-motion take",
                       description="Build the skeleton + marker model (actor.yaml) of an actor.")
    act = p.add_subparsers(dest="action", metavar="ACTION")
    b = act.add_parser("build", help="build actor.yaml from a replayed range-of-motion take",
                       description="Segment the markers into rigid groups, learn the joints and the tree from "
                       "consistent rotation centres, fit the skeleton and marker model; groups of 3+ markers "
                       "attached to nothing become rigid bodies. Exit 2 with one line when the take cannot "
                       "support a model.")
    b.add_argument("result", help="replay output folder (markers.csv) of a range-of-motion take")
    b.add_argument("--out", required=True, help="actor model file to write (actor.yaml)")
    b.add_argument("--template", help="name the joints after a skeleton template when the learned topology "
                   "matches it: default-human or a skeleton YAML (default: generated names root, j1, ...)")
    b.add_argument("--force", action="store_true",
                   help=f"write the model even when its marker fit RMS is above {MAX_RMS_MM:g} mm (with a warning)")
    b.add_argument("--tolerance-mm", type=float, default=None, help="rigid-group tolerance (default 10)")
    b.add_argument("--joint-tolerance-mm", type=float, default=None,
                   help="largest rotation-centre residual of a joint (default 15)")
    b.add_argument("--max-frames", type=int, default=600, help="frames used, evenly strided (default 600)")
    b.set_defaults(func=run_build)
    p.set_defaults(func=lambda args: (p.print_help(), 1)[1])


def run_build(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from cagecap.track.fitting.build import BuildConfig, build_model
    from cagecap.track.skeleton import default_human, load_skeleton

    frames, labels, X = load_trajectories(args.result)
    template = None
    if args.template == "default-human":
        template = default_human()
    elif args.template:
        template = load_skeleton(args.template)
    cfg = BuildConfig(max_frames=args.max_frames)
    if args.tolerance_mm is not None:
        cfg = replace(cfg, segmentation=replace(cfg.segmentation, tolerance_mm=args.tolerance_mm))
    if args.joint_tolerance_mm is not None:
        cfg = replace(cfg, topology=replace(cfg.topology, joint_tol_mm=args.joint_tolerance_mm))
    res = build_model(X, labels, template, cfg, source=str(args.result), force=args.force)
    res.model.save(args.out)
    r = res.report
    print(f"model: {res.model.n_markers} markers on {r['segments']} segments (root {r['root']}), "
          f"{len(res.model.rigid_bodies)} rigid bodies, marker fit RMS {r['marker_rms_mm']} mm, "
          f"{r['seconds']} s -> {args.out}")
    for name, j in r["joints"].items():
        dis = "-" if j["disagreement_mm"] is None else f"{j['disagreement_mm']:.2f}"
        print(f"  joint {name:12s} parent {j['parent']:12s} {'hinge' if j['hinge'] else 'ball ':5s} "
              f"fit {j['fit_rms_mm']:.2f} mm, sides disagree {dis} mm, segment RMS {r['segment_rms_mm'][name]} mm")
    for b in res.model.rigid_bodies:
        print(f"  rigid body {b.name}: {', '.join(b.labels)}")
    if r.get("not_placed"):
        print(f"  not placed: {'; '.join(f'{k} ({v})' for k, v in r['not_placed'].items())}")
    if r.get("warning"):
        print(f"warning: {r['warning']}")
    return 0
