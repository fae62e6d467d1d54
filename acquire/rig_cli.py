"""`cagecap rig check RIG` and `cagecap rig convert`: validate a rig, import/export calibrations."""

from __future__ import annotations

import argparse
from pathlib import Path

from cagecap.core.calib_io import export_calibration, import_calibration
from cagecap.core.rig import load_rig, save_rig


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("rig", help="check a rig file; import or export calibrations (OpenCV, Anipose)")
    rs = p.add_subparsers(dest="rig_command", metavar="ACTION", required=True)
    c = rs.add_parser("check", help="validate a rig file and print a summary")
    c.add_argument("rig", help="rig YAML (or a bundled rig name such as synthetic-8cam)")
    c.set_defaults(func=_check)
    i = rs.add_parser("import-calibration", help="put an OpenCV .yml/.xml or Anipose calibration.toml into a rig")
    i.add_argument("rig")
    i.add_argument("calibration", help="calibration.toml (Anipose) or an OpenCV FileStorage .yml/.xml")
    i.add_argument("--camera", help="for an OpenCV file: the camera id it calibrates")
    i.add_argument("--out", required=True, help="rig YAML to write")
    i.set_defaults(func=_import)
    e = rs.add_parser("export-calibration", help="write a rig's calibration as Anipose toml or OpenCV files")
    e.add_argument("rig")
    e.add_argument("--out", required=True, help="calibration.toml, or a folder for one OpenCV .yml per camera")
    e.set_defaults(func=_export)


def _check(args: argparse.Namespace) -> int:
    rig = load_rig(args.rig)
    print(f"{rig.source_path}: rig {rig.name!r}, {len(rig.cameras)} cameras at {rig.fps:g} Hz, sync {rig.sync.mode}")
    for c in rig.cameras:
        state = "calibrated" if c.calibrated else ("intrinsics only" if c.calibration else "not calibrated")
        w, h = c.resolution
        print(f"  {c.id:<12} {c.backend:<10} {w}x{h} {c.pixel_format:<8} {state}")
    return 0


def _import(args: argparse.Namespace) -> int:
    rig = load_rig(args.rig)
    rig = import_calibration(rig, Path(args.calibration), camera=args.camera)
    save_rig(rig, args.out)
    print(f"wrote {args.out}")
    return 0


def _export(args: argparse.Namespace) -> int:
    rig = load_rig(args.rig)
    for path in export_calibration(rig, Path(args.out)):
        print(f"wrote {path}")
    return 0
