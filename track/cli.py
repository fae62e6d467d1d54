"""``cagecap tracker`` (live) and ``cagecap replay`` (a recorded session through the same pipeline)."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

import yaml
from cagecap.core.curve import KEYS_HELP
from cagecap.core.errors import ConfigError


def _overrides(items: list[str] | None) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, val = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set {item!r}: expected KEY=VALUE (a tracker setting, see docs/tracking.md)")
        out[key.strip()] = yaml.safe_load(val)
    return out


def _tracker(args: argparse.Namespace) -> int:
    from cagecap.track.service import TrackerSpec, run_tracker

    spec = TrackerSpec(rig_path=args.rig, blobs_endpoint=args.listen, frames_endpoint=args.publish,
                       stats_endpoint=args.stats, out=args.out, seconds=args.seconds, max_frames=args.frames,
                       overrides=_overrides(args.set), model=args.model, keys=args.keys)

    from cagecap.track.streams import bridge_from_args, configs_from_args, describe

    configs_from_args(args)  # bad stream options fail before anything binds
    bridges: list[Any] = []

    def ready(svc: Any) -> None:
        print(f"tracker: {len(svc.rig.cameras)} cameras, blobs on {svc.blobs_endpoint}, "
              f"3D frames on {svc.frames_endpoint or '(not published)'}", flush=True)
        if svc.frames_endpoint:
            # the streams subscribe to the PUB socket like any client: a thread of their own
            bridge = bridge_from_args(args, svc.frames_endpoint, keys=getattr(svc, "keys", None))
            if bridge is not None:
                bridges.append(bridge)
                print(describe(bridge), flush=True)

    try:
        return run_tracker(spec, on_ready=ready)
    finally:
        for b in bridges:
            b.close()


def _replay(args: argparse.Namespace) -> int:
    from cagecap.track.replay import replay

    report = replay(args.session, args.out, use_blobs=args.blobs, overrides=_overrides(args.set),
                    progress=not args.no_progress, model=args.model)
    fr = report["frames"]
    rp = report.get("replay", {})
    print(f"replay: {fr['assembled']} frames ({fr['complete']} complete), {report['markers']['ids']} marker ids, "
          f"{rp.get('wall_s', 0):.1f} s, streaming {rp.get('streaming_s', 0):.1f} s "
          f"({rp.get('realtime_factor', 0):.1f}x real time) -> {args.out}")
    if args.json:
        print(json.dumps(report, indent=2))
    bad = {c: code for c, code in rp.get("worker_exit_codes", {}).items() if code not in (0, None)}
    if bad:
        print(f"replay: workers failed: {bad}")
        return 3
    damaged = report.get("damaged", {})
    if damaged:
        n = sum(len(v) for v in damaged.values())
        first = next(r for v in damaged.values() for r in v)
        print(f"replay: {n} damaged frame(s) skipped (counted in report.json 'unreadable', listed in "
              f"'damaged'); first: {first['error']}", file=sys.stderr)
        if not args.allow_damaged:
            print("replay: exit 4 (pass --allow-damaged to accept a damaged session)", file=sys.stderr)
            return 4
    return 0


def register(sub: Any) -> None:
    p = sub.add_parser("tracker", help="receive blob packets, reconstruct and track 3D markers, publish them",
                       description="Live tracker: binds a PULL socket for the workers' blob packets and a PUB "
                       "socket for 3D frames (docs/protocol.md); optionally records markers.csv/.c3d.")
    p.add_argument("--rig", required=True, help="rig file or bundled rig name")
    p.add_argument("--listen", default=None, help="blob packets endpoint to bind (default: rig network.blobs_endpoint "
                   "or tcp://127.0.0.1:5555)")
    p.add_argument("--publish", default=None, help="3D frames PUB endpoint to bind ('' = none; default: rig "
                   "network.frames_endpoint or tcp://127.0.0.1:5557)")
    p.add_argument("--stats", default=None, help="bind a SUB for worker heartbeats here (drops by cause in the report)")
    p.add_argument("--out", default=None, help="record markers.csv, markers.c3d and report.json into this folder")
    p.add_argument("--seconds", type=float, default=None, help="stop after this long")
    p.add_argument("--frames", type=int, default=None, help="stop after this many frames")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="tracker setting over the rig's (repeatable)")
    p.add_argument("--model", default=None, help="actor model (actor.yaml from `cagecap model build`): "
                   "model-aided tracking, model labels, skeleton (skeleton.bvh, joints.csv with --out)")
    p.add_argument("--keys", default=None, metavar="DIR", help=KEYS_HELP)
    from cagecap.track.streams import add_stream_options

    add_stream_options(p)
    p.set_defaults(func=_tracker)

    r = sub.add_parser("replay", help="replay a recorded session through the live pipeline",
                       description="File-backend workers (one process per camera) -> ZeroMQ -> tracker; writes "
                       "OUT/markers.c3d, OUT/markers.csv and OUT/report.json.")
    r.add_argument("session", help="recorded session folder")
    r.add_argument("--out", required=True, help="output folder")
    r.add_argument("--blobs", action="store_true", help="use the recorded blobs.csv instead of detecting again")
    r.add_argument("--set", action="append", metavar="KEY=VALUE", help="tracker setting over the rig's (repeatable)")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    r.add_argument("--model", default=None, help="actor model (actor.yaml): model labels, OUT/skeleton.bvh, "
                   "OUT/joints.csv")
    r.add_argument("--json", action="store_true", help="print the report")
    r.add_argument("--allow-damaged", action="store_true",
                   help="exit 0 although frames were skipped as unreadable (missing or corrupt images)")
    r.set_defaults(func=_replay)
