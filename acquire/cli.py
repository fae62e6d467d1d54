"""`cagecap worker`, `cagecap record` and `cagecap trigger`: the acquisition commands.

    cagecap worker  --rig RIG [--cameras cam0,cam1] [--one-process] --connect tcp://HOST:PORT [--stats tcp://HOST:PORT]
    cagecap record  --rig RIG --seconds S --out SESSION [--frames | --blobs-only] [--store video|png]
    cagecap trigger --rig RIG [--bind tcp://*:5560] [--count N | --seconds S]

`worker` starts one process per camera (spawned, so a slow camera never stalls another), or with
``--one-process`` one process for all its cameras that sends each frame as one BlobSet (one packet
per host), and supervises them until Ctrl-C/SIGTERM; see docs/cameras.md and docs/protocol.md.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

from cagecap.acquire.trigger import TriggerSpec, run_trigger
from cagecap.core.curve import KEYS_HELP, rig_keys_dir
from cagecap.core.errors import ConfigError
from cagecap.core.rig import SYNC_MODES, load_rig, resolve_rig_path
from cagecap.core.session import DEFAULT_STORE, STORES


def register(sub: Any) -> None:
    w = sub.add_parser("worker", help="run capture workers (one process per camera) streaming blob packets",
                       description="Capture, detect and stream: one process per camera.")
    w.add_argument("--rig", required=True, help="rig file or bundled rig name")
    w.add_argument("--cameras", help="comma-separated camera ids (default: every camera of the rig)")
    w.add_argument("--connect", help="blob packets go to this PULL endpoint (default: rig network.blobs_endpoint)")
    w.add_argument("--stats", help="heartbeats go to this SUB endpoint (default: rig network.stats_endpoint)")
    w.add_argument("--control", default="tcp://127.0.0.1:0",
                   help="REP bind address per worker; port 0 = random (default), advertised in heartbeats")
    w.add_argument("--trigger", help="software trigger master's PUB endpoint (default: rig sync.trigger_endpoint)")
    w.add_argument("--sync", choices=SYNC_MODES, help="override the rig's sync.mode")
    w.add_argument("--seconds", type=float, help="stop after this long")
    w.add_argument("--frames", type=int, help="stop after this many frames per camera")
    w.add_argument("--record", metavar="SESSION", help="also record into this existing session folder")
    w.add_argument("--store", choices=STORES, default=DEFAULT_STORE,
                   help="frame store of a new camera folder: video (raw frames in video.mkv, default) or png "
                        "(a resumed folder keeps its own)")
    w.add_argument("--keys", metavar="DIR", help=KEYS_HELP)
    w.add_argument("--one-process", action="store_true",
                   help="serve every camera from one process and send each frame as one BlobSet (one packet per "
                        "host: the tracker wakes once per frame and host, not per camera)")
    w.set_defaults(func=_worker)

    r = sub.add_parser("record", help="record the rig's cameras into a session folder",
                       description="Record a take: frames (video.mkv or PNG), blobs.csv and frames.csv per camera.")
    r.add_argument("--rig", required=True)
    r.add_argument("--seconds", type=float, required=True)
    r.add_argument("--out", required=True, help="session folder to create")
    what = r.add_mutually_exclusive_group()
    what.add_argument("--frames", action="store_true", help="record images and blobs (default)")
    what.add_argument("--blobs-only", action="store_true", help="record blobs.csv and frames.csv, no images")
    r.add_argument("--store", choices=STORES, default=DEFAULT_STORE,
                   help="video: raw frames in <cam>/video.mkv (default; ~1 ms per 1.3 MP frame); png: one PNG "
                        "per frame (small files for sparse frames, tens of ms per frame)")
    r.add_argument("--cameras", help="comma-separated camera ids (default: all)")
    r.add_argument("--sync", choices=SYNC_MODES, help="override the rig's sync.mode")
    r.add_argument("--connect", help="also stream blob packets to this endpoint (a live tracker)")
    r.add_argument("--overwrite", action="store_true", help="allow a non-empty --out")
    r.set_defaults(func=_record)

    t = sub.add_parser("trigger", help="run the software trigger master (numbered triggers over ZeroMQ PUB)")
    t.add_argument("--rig", required=True)
    t.add_argument("--bind", help="PUB bind address (default: the rig's sync.trigger_endpoint)")
    t.add_argument("--fps", type=float, help="trigger rate (default: the rig's fps)")
    g = t.add_mutually_exclusive_group()
    g.add_argument("--count", type=int, help="number of triggers")
    g.add_argument("--seconds", type=float, help="duration")
    t.add_argument("--start-delay", type=float, default=0.5, help="seconds between bind and the first trigger")
    t.add_argument("--keys", metavar="DIR", help=KEYS_HELP)
    t.set_defaults(func=_trigger)


def _stop_on_signals() -> threading.Event:
    """An event set by SIGINT/SIGTERM (only the main thread may install handlers; tests call from others)."""
    stop = threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    return stop


def _rig_path(arg: str) -> str:
    return str(resolve_rig_path(arg))


def _cameras(rig: Any, arg: str | None) -> list[str]:
    cams = [c.strip() for c in arg.split(",") if c.strip()] if arg else rig.camera_ids
    for c in cams:
        rig.camera(c)  # raises ConfigError naming the known ids
    return cams


def _worker(args: argparse.Namespace) -> int:
    from cagecap.acquire.record import spawn_host, spawn_workers, stop_processes
    from cagecap.acquire.worker_process import RecordSpec, WorkerSpec

    path = _rig_path(args.rig)
    rig = load_rig(path)
    cams = _cameras(rig, args.cameras)
    blobs = args.connect or rig.network.get("blobs_endpoint")
    if not blobs:
        raise ConfigError("worker: give --connect tcp://HOST:PORT (or network.blobs_endpoint in the rig)")
    stats = args.stats or rig.network.get("stats_endpoint")
    record = RecordSpec(args.record, store=args.store) if args.record else None
    if record is not None and not (Path(args.record) / "session.json").is_file():
        raise ConfigError(f"--record {args.record}: not a session folder (create it with cagecap record, "
                          "or omit --record)")
    specs = [WorkerSpec(rig_path=path, camera_id=c, blobs_endpoint=blobs, stats_endpoint=stats,
                        control_bind=args.control, trigger_endpoint=args.trigger, record=record,
                        seconds=args.seconds, max_frames=args.frames, sync_mode=args.sync, keys=args.keys)
             for c in cams]
    stop = _stop_on_signals()
    procs = [spawn_host(specs)] if args.one_process else spawn_workers(specs)
    print(f"cagecap worker: {len(procs)} process(es) for {', '.join(cams)} -> {blobs}"
          f"{' (one BlobSet per frame)' if args.one_process else ''}", file=sys.stderr)
    try:
        while not stop.is_set() and any(p.is_alive() for p in procs):
            stop.wait(0.2)
    finally:
        for p in procs:
            if p.is_alive():
                p.terminate()  # SIGTERM: the worker stops its camera and sends a last heartbeat
        stop_processes(procs, 10.0)
    codes = [p.exitcode or 0 for p in procs]
    return max(codes) if codes else 0


def _record(args: argparse.Namespace) -> int:
    from cagecap.acquire.record import RecordJob, run_record, summary

    path = _rig_path(args.rig)
    rig = load_rig(path)
    cams = tuple(_cameras(rig, args.cameras))
    if args.seconds <= 0:
        raise ConfigError("record: --seconds must be > 0")
    job = RecordJob(rig_path=path, out=args.out, seconds=args.seconds, cameras=cams, images=not args.blobs_only,
                    blobs=True, blobs_endpoint=args.connect, sync_mode=args.sync, overwrite=args.overwrite,
                    store=args.store)
    t0 = time.monotonic()
    results = run_record(job, on_event=lambda m: print(f"cagecap record: {m}", file=sys.stderr))
    print(f"recorded {args.out} in {time.monotonic() - t0:.1f} s:\n{summary(results)}")
    return 0


def _trigger(args: argparse.Namespace) -> int:
    rig = load_rig(_rig_path(args.rig))
    fps = args.fps or rig.fps
    bind = args.bind or rig.sync.trigger_endpoint
    count = args.count if args.count is not None else (int(args.seconds * fps) if args.seconds else None)
    stop = _stop_on_signals()

    def bound(endpoint: str) -> None:  # the bound address: with a "*" port, the one the system chose
        print(f"cagecap trigger: {fps:g} Hz on {endpoint}" + (f", {count} triggers" if count else ""),
              file=sys.stderr, flush=True)

    keys = rig_keys_dir(rig.network, rig.source_path, args.keys)
    sent = run_trigger(TriggerSpec(bind, fps, count=count, start_delay_s=args.start_delay, keys=keys), stop,
                       on_bound=bound)
    print(f"sent {sent} triggers")
    return 0
