"""``cagecap keys``: the CURVE key folder of a cage (core.curve).

    cagecap keys init DIR                                  # the server's key pair
    cagecap keys add-worker NAME --keys DIR [--cameras c]  # a worker's pair, admitted for its cameras
    cagecap keys list --keys DIR                           # who is admitted
"""

from __future__ import annotations

import argparse
from typing import Any

from cagecap.core import curve


def register(sub: Any) -> None:
    k = sub.add_parser("keys", help="make CURVE keys for a cage on a network (server pair, worker pairs)",
                       description="CURVE keys encrypt and authenticate every ZeroMQ socket of a cage that is not "
                                   "loopback-only; see docs/cameras.md.")
    ks = k.add_subparsers(dest="keys_command", metavar="ACTION", required=True)
    i = ks.add_parser("init", help="make the server key pair in DIR")
    i.add_argument("dir", metavar="DIR")
    i.add_argument("--force", action="store_true", help="replace an existing server key (workers need the new one)")
    i.set_defaults(func=_init)
    a = ks.add_parser("add-worker", help="make worker NAME's key pair and admit it")
    a.add_argument("name", metavar="NAME", help="the worker's name (by default also the camera it speaks for)")
    a.add_argument("--keys", required=True, metavar="DIR", help="the server key folder (cagecap keys init)")
    a.add_argument("--cameras", help="comma-separated cameras this worker may send for (default: NAME)")
    a.add_argument("--force", action="store_true", help="replace the worker's existing key")
    a.set_defaults(func=_add_worker)
    ls = ks.add_parser("list", help="list the admitted keys and their cameras")
    ls.add_argument("--keys", required=True, metavar="DIR")
    ls.set_defaults(func=_list)


def _init(args: argparse.Namespace) -> int:
    keys = curve.init_keys(args.dir, overwrite=args.force)
    print(f"server key pair in {keys.path} (public key {keys.public.decode()}); keep {curve.SERVER_SECRET} private")
    print(f"next: cagecap keys add-worker NAME --keys {keys.path}  (one per remote worker), then "
          f"cagecap serve --keys {keys.path} ...")
    return 0


def _add_worker(args: argparse.Namespace) -> int:
    cams = [c.strip() for c in (args.cameras or "").split(",") if c.strip()]
    wdir = curve.add_worker(args.keys, args.name, cams, overwrite=args.force)
    print(f"worker {args.name!r} admitted for camera(s) {', '.join(cams or [args.name])}; its keys are in {wdir}")
    print(f"copy that folder to the worker's host (privately) and run: cagecap worker ... --keys {args.name}/")
    return 0


def _list(args: argparse.Namespace) -> int:
    keys = curve.CurveKeys.load(args.keys)
    for name, peer in keys.peers.items():
        cams = "all (the server's own key)" if "*" in peer.cameras else (", ".join(peer.cameras) or "none")
        print(f"{name}\t{peer.public.decode()}\tcameras: {cams}")
    return 0
