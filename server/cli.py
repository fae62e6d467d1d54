"""The `cagecap` command: one subcommand per job.

Each job lives in the package that owns it and exposes ``register(subparsers)``, which adds its
subcommand with a ``func(args) -> int`` default.  Errors of the CagecapError tree are printed
as one clear message (exit 2) instead of a traceback.

Not here: any subcommand's own code (see COMMAND_MODULES); each module is imported only to
register its parser, so those imports must stay light.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
from collections.abc import Sequence

from cagecap.core.errors import CagecapError

# Modules contributing subcommands, in the order `cagecap --help` lists them.
COMMAND_MODULES = (
    "cagecap.server.serve_cli",    # serve, demo
    "cagecap.synth.cli",           # synth
    "cagecap.acquire.cli",         # worker, record, trigger
    "cagecap.detect.cli",          # detect
    "cagecap.track.cli",           # tracker, replay
    "cagecap.track.export_cli",    # export trc
    "cagecap.track.calib.cli",     # calibrate intrinsics|extrinsics|wand
    "cagecap.track.model_cli",     # model build
    "cagecap.track.rigid_cli",     # rigid define
    "cagecap.acquire.rig_cli",     # rig check|convert
    "cagecap.core.keys_cli",       # keys init|add-worker|list
)


def _module_exists(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except ModuleNotFoundError:
        return False


def build_parser() -> argparse.ArgumentParser:
    """The `cagecap` parser with the subcommands of every installed module in COMMAND_MODULES."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        ver = version("cagecap")
    except PackageNotFoundError:
        ver = "dev"
    parser = argparse.ArgumentParser(prog="cagecap", description="Live acquisition for optical motion-capture "
                                     "camera cages: capture, detect, reconstruct, track, record, replay.")
    parser.add_argument("--version", action="version", version=f"cagecap {ver}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        if _module_exists(name):
            importlib.import_module(name).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run `cagecap ARGV`; the exit code: 0 ok, 1 no command given, 2 a cagecap error, 130 Ctrl-C."""
    from cagecap.core.orphans import exit_with_supervisor

    exit_with_supervisor()  # a child of `cagecap serve` ends when the server does (no-op otherwise)
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 1
    try:
        return int(args.func(args) or 0)
    except CagecapError as exc:
        print(f"cagecap {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"cagecap {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
