"""`cagecap model build RESULT --out actor.yaml`: the actor model from a replayed gym take.

RESULT is a replay output folder (its markers.csv: ``frame,label,x,y,z,residual,cameras``) or a
markers.csv file.  See docs/skeleton.md.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np
from cagecap.core.errors import ConfigError, TrackingError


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
    b = act.add_parser("build", help="build actor.yaml from a replayed gym take",
                       description="Segment the markers into rigid groups, put them on the skeleton template, "
                       "find the joints (local method), scale the skeleton and fit it (global method).")
    b.add_argument("result", help="replay output folder (markers.csv) of a range-of-motion take")
    b.add_argument("--out", required=True, help="actor model file to write (actor.yaml)")
    b.add_argument("--template", help="skeleton template YAML (default: the built-in 23-joint human)")
    b.add_argument("--mapping", help="YAML correcting the association: markers: {LABEL: segment | {segment, label}}")
    b.add_argument("--tolerance-mm", type=float, default=None, help="rigid-group tolerance (default 10)")
    b.add_argument("--max-frames", type=int, default=600, help="frames used, evenly strided (default 600)")
    b.add_argument("--all-frames", action="store_true", help="also run the all-frames fit of bone lengths")
    b.set_defaults(func=run_build)
    p.set_defaults(func=lambda args: (p.print_help(), 1)[1])


def run_build(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from cagecap.track.fitting.association import load_mapping
    from cagecap.track.fitting.build import BuildConfig, build_model
    from cagecap.track.skeleton import default_human, load_skeleton

    frames, labels, X = load_trajectories(args.result)
    template = load_skeleton(args.template) if args.template else default_human()
    mapping = load_mapping(args.mapping) if args.mapping else None
    cfg = BuildConfig(max_frames=args.max_frames, all_frames=args.all_frames)
    if args.tolerance_mm is not None:
        cfg = replace(cfg, segmentation=replace(cfg.segmentation, tolerance_mm=args.tolerance_mm))
    res = build_model(X, labels, template, cfg, mapping, source=str(args.result))
    res.model.save(args.out)
    m = res.model
    print(f"model: {m.n_markers} markers on {len(set(m.marker_joint.tolist()))} segments, "
          f"{len(res.segmentation.groups)} rigid groups, scale {res.report['scale']}, "
          f"marker fit RMS {res.report['marker_rms_mm']} mm -> {args.out}")
    if res.report.get("left_out"):
        print(f"not in the model (no rigid group / segment): {', '.join(res.report['left_out'])}")
    return 0
