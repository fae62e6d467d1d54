"""`cagecap serve` (the control server for a rig) and `cagecap demo` (the synthetic cage, live).

The arguments, the HTTP socket (bound before anything else so that ``--port 0`` prints the right
URL) and uvicorn.  Not here: the server itself (controller.py owns the pipeline, app.py the HTTP
routes).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cagecap.core.errors import ConfigError
from cagecap.core.rig import Rig

DEMO_RIG = "synthetic-8cam"
DEMO_FPS = 30.0


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``serve`` and ``demo`` subcommands to the `cagecap` parser."""
    p = sub.add_parser("serve", help="run the control server: supervise workers and tracker, REST API, dashboard",
                       description="Start the local capture workers and the tracker of RIG, supervise them, "
                                   "and serve the REST API (/docs), /metrics, /ws/live and the dashboard (/).")
    p.add_argument("--rig", required=True, help="rig YAML (or a bundled rig name such as synthetic-8cam)")
    _common(p)
    p.set_defaults(func=_serve)
    d = sub.add_parser("demo", help="serve the synthetic 8-camera cage live (no hardware) and print the URL",
                       description="The live demo: the bundled synthetic 8-camera rig, its workers and "
                                   "tracker, and the dashboard.  Stop with Ctrl-C.")
    d.add_argument("--rig", default=DEMO_RIG, help=f"rig to run (default: {DEMO_RIG})")
    d.add_argument("--fps", type=float, default=DEMO_FPS,
                   help=f"frame rate of the demo (default {DEMO_FPS:g}; the rig's own rate, 100 Hz, needs about "
                        "one core per two cameras)")
    _common(d)
    d.set_defaults(func=_demo)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default="127.0.0.1",
                   help="address to bind (default 127.0.0.1; any other address requires a token)")
    p.add_argument("--port", type=int, default=8000, help="HTTP port (default 8000; 0 = any free port)")
    p.add_argument("--token", help="bearer token for the API (generated and printed when binding a "
                                   "non-loopback address without one)")
    p.add_argument("--sessions", type=Path, default=Path("sessions"),
                   help="folder of recordings (default ./sessions)")
    p.add_argument("--run-dir", type=Path, default=Path(".cagecap"),
                   help="folder for process logs and replay outputs (default ./.cagecap)")
    p.add_argument("--remote", default="", metavar="CAMS",
                   help="comma-separated cameras whose workers run on other hosts and connect in")
    p.add_argument("--no-launch", action="store_true",
                   help="start no local workers or tracker (they are started elsewhere)")
    p.add_argument("--model", help="actor model (actor.yaml from `cagecap model build`): model-aided tracking, "
                                   "marker labels and the skeleton, live and in replays")
    p.add_argument("--ports", default="", metavar="NAME=PORT,...",
                   help="pin ZeroMQ ports, e.g. frames=5557,blobs=5555 (names: blobs, frames, stats, trigger, "
                        "status; the demo otherwise takes free ports, serve the rig's network section)")
    p.add_argument("--keys", metavar="DIR", help="CURVE key folder (cagecap keys init; default: the rig's "
                                                 "network.keys); required with a non-loopback --host")
    p.add_argument("--max-body", type=int, default=None, metavar="BYTES",
                   help="largest request body the API accepts (default 1 MiB; refused with 413 before it is read)")
    p.add_argument("--log-level", default="warning", choices=("debug", "info", "warning", "error"))
    from cagecap.track.streams import add_stream_options

    add_stream_options(p)


def _serve(args: argparse.Namespace) -> int:
    return run_server(args, demo=False)


def _demo(args: argparse.Namespace) -> int:
    return run_server(args, demo=True)


def run_server(args: argparse.Namespace, demo: bool) -> int:
    """Serve parsed ``args`` until Ctrl-C; returns the exit code (1 if uvicorn never started).

    Binds the HTTP socket first (so the printed URL is right with ``--port 0``), then builds the controller.
    ``demo``: free loopback ports for the ZeroMQ sockets and the rig at ``--fps``.
    """
    import socket

    import uvicorn
    from cagecap.core.rig import load_rig
    from cagecap.server.app import create_app
    from cagecap.server.controller import Controller, ServerConfig
    from cagecap.server.pipeline import PipelineEndpoints, parse_ports
    from cagecap.server.security import Limits, TokenPolicy

    if not 0 <= args.port <= 65535:
        raise ConfigError(f"--port {args.port}: expected 0..65535")
    limits = Limits(max_body_bytes=args.max_body) if args.max_body is not None else Limits()
    if limits.max_body_bytes < 1024:
        raise ConfigError(f"--max-body {limits.max_body_bytes}: expected at least 1024 bytes")
    rig = load_rig(args.rig)  # fail early, with the rig's own error message
    if demo and args.fps and args.fps != rig.fps:
        args.rig = str(_rig_at_rate(rig, args.fps, args.run_dir))
    policy, generated = TokenPolicy.for_bind(args.host, args.token)
    remote = tuple(c for c in args.remote.split(",") if c)
    # bind the HTTP socket first so that the printed URL is right even with --port 0
    family = socket.AF_INET6 if ":" in args.host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((args.host, args.port))
    except OSError as exc:
        sock.close()
        raise ConfigError(f"cannot listen on {args.host}:{args.port}: {exc.strerror} "
                          "(is another cagecap running? choose --port)") from exc
    port = sock.getsockname()[1]
    # the demo runs on one machine: free ports for its ZeroMQ sockets, so it never clashes with a server
    endpoints = PipelineEndpoints.random() if demo else None
    if args.ports:
        base = endpoints or PipelineEndpoints.from_rig(rig, args.host)
        endpoints = base.with_ports(parse_ports(args.ports))
    cfg = ServerConfig(rig=args.rig, sessions_dir=args.sessions, run_dir=args.run_dir, host=args.host,
                       port=port, launch=not args.no_launch, remote_cameras=remote, endpoints=endpoints,
                       model=args.model, keys=args.keys)
    from cagecap.track.streams import bridge_from_args, configs_from_args, describe

    try:
        configs_from_args(args, args.host)  # bad stream options fail before anything starts
        controller = Controller(cfg)  # binds the ZeroMQ sockets: fail here with a clear message
    except BaseException:
        sock.close()
        raise
    try:
        # NatNet / LSL: a thread of this process subscribed to the tracker's PUB (not in the tracker)
        bridge = bridge_from_args(args, controller.endpoints.frames_connect, args.host, controller.keys)
    except BaseException:
        sock.close()
        controller.close()
        raise
    shown = "127.0.0.1" if args.host in ("0.0.0.0", "::") else args.host
    url = f"http://{'[' + shown + ']' if ':' in shown else shown}:{port}/"
    if policy.token:
        url += f"#token={policy.token}"

    def ready(ctl: Controller) -> None:
        """Print what runs and where: the URL (with the token), the API docs, how remote workers connect."""
        what = "demo: synthetic cage" if demo else "serving"
        print(f"cagecap {what} {ctl.rig.name!r}: {len(ctl.local_cameras)} local camera(s), "
              f"{len(ctl.remote_cameras)} remote; sessions in {ctl.sessions_dir}", flush=True)
        if generated:
            print(f"API token (send 'Authorization: Bearer <token>'): {policy.token}", flush=True)
        print(f"dashboard: {url}", flush=True)
        print(f"API docs:  {url.split('#')[0]}docs    metrics: {url.split('#')[0]}metrics", flush=True)
        # the ZeroMQ endpoints (as GET /api/status "endpoints"): clients subscribe to "frames"
        ep = ctl.endpoints.public()
        print("zeromq:    " + "  ".join(f"{k}={v}" for k, v in ep.items()), flush=True)
        if bridge is not None:
            print("streams:   " + describe(bridge), flush=True)
        if ctl.remote_cameras:
            ep = ctl.endpoints.public()
            trig = f" --trigger {ep['trigger']}" if ctl.rig.sync.mode == "software" else ""
            keys = " --keys KEYS/workers/NAME" if ctl.keys is not None else ""
            print(f"remote workers: cagecap worker --rig RIG --cameras CAM --connect {ep['blobs']} "
                  f"--stats {ep['stats']}{trig} --control 'tcp://*:0'{keys}  (with this host's address for *)",
                  flush=True)
        print("stop with Ctrl-C", flush=True)

    app = create_app(lambda: controller, policy, on_ready=ready, bind_host=args.host, limits=limits)
    # a WebSocket frame over the limit is refused by the protocol layer before it is buffered
    server = uvicorn.Server(uvicorn.Config(app, log_level=args.log_level, lifespan="on", ws="websockets-sansio"
                                           if _has_sansio() else "auto",
                                           ws_max_size=limits.ws_max_message_bytes * 4, ws_max_queue=4))
    try:
        server.run(sockets=[sock])
    except KeyboardInterrupt:  # uvicorn re-raises the Ctrl-C it handled; stopping is the normal end
        pass
    finally:
        if bridge is not None:
            bridge.close()
    return 0 if server.started else 1


def _rig_at_rate(rig: Rig, fps: float, run_dir: Path) -> Path:
    """The rig with another frame rate, written to the run folder (cameras follow the rig's rate)."""
    from dataclasses import replace

    from cagecap.core.rig import save_rig

    if not 1 <= fps <= 1000:
        raise ConfigError(f"--fps {fps:g}: expected 1..1000 Hz")
    slow = replace(rig, fps=float(fps), cameras=tuple(replace(c, fps=None) for c in rig.cameras))
    run_dir.mkdir(parents=True, exist_ok=True)
    out = run_dir / f"{rig.name}-{fps:g}hz.yaml"
    save_rig(slow, out, header=f"{rig.name} at {fps:g} Hz for cagecap demo (from {rig.source_path})")
    return out


def _has_sansio() -> bool:
    try:
        import uvicorn.protocols.websockets.websockets_sansio_impl  # noqa: F401
    except ImportError:
        return False
    return True


if __name__ == "__main__":
    from cagecap.server.cli import main

    sys.exit(main())
