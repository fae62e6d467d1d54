"""`cagecap export trc RESULT`: the field's formats for an existing replay result."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def register(sub: Any) -> None:
    p = sub.add_parser("export", help="write a replay result in another format (trc: OpenSim markers)",
                       description="Write the markers of a replay result folder (markers.csv + report.json) in "
                                   "another format.  `cagecap replay` already writes markers.c3d and markers.trc.")
    fmt = p.add_subparsers(dest="format", metavar="FORMAT", required=True)
    t = fmt.add_parser("trc", help="OpenSim TRC (RESULT/markers.trc)",
                       description="markers.csv -> markers.trc (OpenSim's marker format, mm; gaps left empty).")
    t.add_argument("result", type=Path, help="output folder of cagecap replay")
    t.add_argument("--out", type=Path, default=None, help="file to write (default RESULT/markers.trc)")
    t.add_argument("--fps", type=float, default=None, help="frame rate, when RESULT has no report.json")
    t.set_defaults(func=_trc)


def _trc(args: argparse.Namespace) -> int:
    from cagecap.track.trc import export_trc

    path = export_trc(args.result, args.out, args.fps)
    print(f"wrote {path}")
    return 0
