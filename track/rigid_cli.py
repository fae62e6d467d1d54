"""`cagecap rigid define SESSION_OR_RESULT --markers A,B,C --name NAME [--out MODEL]`: a rigid body
(a prop, a tool) from a take in which it is seen.

SESSION_OR_RESULT is a replay output folder (its markers.csv) or markers.csv, or a recorded session
(replayed first, from its blobs when it has them).  ``--markers`` picks the body's markers by their
label in markers.csv; ``--labels`` renames them in the body (default: the same labels).  The
reference shape is each marker's mean position in the body frame over the frames that see them all
(the body may move: frames are aligned first).  The body's residual over the take is printed; a set
of markers that does not move rigidly (RMS above ``--max-rms-mm``) is refused.  With ``--out`` the
body is added to (or replaced by name in) that actor model file, which is created props-only if it
does not exist; without, the ``rigid_bodies:`` entry is printed.  See docs/skeleton.md.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import yaml
from cagecap.core.errors import ConfigError, TrackingError
from cagecap.track.rigid import RigidBodyDef, solve_poses

MIN_FRAMES = 10  # frames that must see every marker of the body


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("rigid", help="rigid bodies (props): define one from a take",
                       description="Rigid bodies of an actor model file (docs/skeleton.md).")
    act = p.add_subparsers(dest="action", metavar="ACTION")
    d = act.add_parser("define", help="define a rigid body from a take that sees its markers",
                       description="Define a rigid body from a session or a replay result.")
    d.add_argument("source", help="replay output folder / markers.csv, or a recorded session folder")
    d.add_argument("--markers", required=True, help="comma-separated labels of the body's markers (3 or more)")
    d.add_argument("--name", required=True, help="the body's name")
    d.add_argument("--labels", help="comma-separated labels for the markers in the body (default: the same)")
    d.add_argument("--out", help="actor model file to add the body to (created if missing)")
    d.add_argument("--max-rms-mm", type=float, default=1.0, help="refuse a body fitting worse (default 1 mm)")
    d.set_defaults(func=run_define)
    p.set_defaults(func=lambda args: (p.print_help(), 1)[1])


def _trajectories(source: Path) -> tuple[np.ndarray, list[str], np.ndarray]:
    from cagecap.track.model_cli import load_trajectories

    if (source / "session.json").is_file():  # a session: replay it first
        from cagecap.core.session import SessionReader
        from cagecap.track.replay import replay

        reader = SessionReader(source)
        blobs = all((reader.path / c / "blobs.csv").is_file() for c in reader.camera_ids)
        with tempfile.TemporaryDirectory(prefix="cagecap-rigid-") as tmp:
            replay(source, tmp, use_blobs=blobs, progress=False)
            return load_trajectories(tmp)
    return load_trajectories(source)


def define(source: str | Path, markers: list[str], name: str, labels: list[str] | None = None,
           max_rms_mm: float = 1.0) -> tuple[RigidBodyDef, float, int]:
    """-> (the body, RMS mm of the body over the frames seeing it, those frames)."""
    frames, names, X = _trajectories(Path(source))
    missing = [m for m in markers if m not in names]
    if missing:
        raise ConfigError(f"--markers: {', '.join(missing)} not in the take (it has {', '.join(names[:12])}"
                          f"{' ...' if len(names) > 12 else ''})")
    if len(set(markers)) != len(markers) or len(markers) < 3:
        raise ConfigError("--markers: give 3 or more distinct labels")
    if labels is not None and len(labels) != len(markers):
        raise ConfigError(f"--labels: {len(labels)} labels for {len(markers)} markers")
    P = X[:, [names.index(m) for m in markers]]
    full = np.all(np.isfinite(P), axis=(1, 2))
    if full.sum() < MIN_FRAMES:
        raise TrackingError(f"{name}: only {int(full.sum())} frames see all of {', '.join(markers)} "
                            f"(need {MIN_FRAMES}); record a take that sees the body whole")
    body = RigidBodyDef.from_points(name, labels or markers, P[full])
    _, _, res, ok = solve_poses(body.reference_mm, P[full])
    rms = float(np.sqrt(np.mean(res[ok] ** 2)))
    if rms > max_rms_mm:
        raise TrackingError(f"{name}: {', '.join(markers)} do not move rigidly (RMS {rms:.2f} mm > "
                            f"{max_rms_mm:g} mm); pick markers of one rigid object")
    return body, rms, int(full.sum())


def add_to_model(path: str | Path, body: RigidBodyDef) -> None:
    """Add ``body`` to the model file at ``path`` (replacing one of the same name); create a
    props-only file when there is none."""
    from dataclasses import replace

    from cagecap.track.fitting.model import MODEL_FORMAT, MODEL_VERSION, load_model

    path = Path(path)
    if path.exists():
        model = load_model(path)
        bodies = tuple(b for b in model.rigid_bodies if b.name != body.name) + (body,)
        replace(model, rigid_bodies=bodies).save(path)
        return
    raw = {"format": MODEL_FORMAT, "version": MODEL_VERSION, "rigid_bodies": [body.to_dict()]}
    path.write_text("# cagecap actor model: rigid bodies only (cagecap rigid define)\n"
                    + yaml.safe_dump(raw, sort_keys=False, default_flow_style=None, width=110))


def run_define(args: argparse.Namespace) -> int:
    markers = [m.strip() for m in args.markers.split(",") if m.strip()]
    labels = [m.strip() for m in args.labels.split(",")] if args.labels else None
    body, rms, n = define(args.source, markers, args.name, labels, args.max_rms_mm)
    print(f"rigid body {args.name}: {len(markers)} markers, RMS {rms:.3f} mm over {n} frames")
    if args.out:
        add_to_model(args.out, body)
        print(f"written to {args.out}")
    else:
        print(yaml.safe_dump({"rigid_bodies": [body.to_dict()]}, sort_keys=False, default_flow_style=None,
                             width=110), end="")
    return 0
