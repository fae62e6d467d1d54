"""The live tracker as the server runs it: ``track.service.run_tracker`` plus a status socket.

``python -m cagecap.server.tracker_host --rig RIG --blobs EP --frames EP --status EP`` runs the same
tracker loop as ``cagecap tracker`` and answers ``Control("status")`` on a REP socket with the
frame assembler's per-camera counters (packets received, late, missing, dead), which the server
polls to show the ``late`` drop cause next to the workers' own causes.  The tracker loop itself is
untouched; the REP thread only reads its counters.

Not here: the tracker (track/service.py); this module only adds the status socket around it.
"""

from __future__ import annotations

import argparse
import sys
import threading
from typing import Any

import zmq
from cagecap.core import wire
from cagecap.core.errors import CagecapError


def _serve_status(svc: Any, endpoint: str, stop: threading.Event) -> None:
    ctx: zmq.Context = zmq.Context.instance()
    rep = ctx.socket(zmq.REP)
    rep.setsockopt(zmq.LINGER, 0)
    rep.bind(endpoint)
    decode = wire.SafeDecoder()
    try:
        while not stop.is_set():
            if not rep.poll(100):
                continue
            msg = decode(rep.recv_multipart())
            rid = msg.request_id if isinstance(msg, wire.Control) else 0
            if isinstance(msg, wire.Control) and msg.command == "status":
                cams = {cid: dict(c.as_dict()) for cid, c in list(svc.assembler.counters.items())}
                data = {"cameras": cams, "frames": int(svc.frames_done),
                        "complete": int(svc.assembler.frames_complete), "markers": int(svc.markers_published),
                        "rejected": int(svc.decoder.rejected), "rejected_by_reason": dict(svc.decoder.reasons),
                        "out_of_window": int(svc.assembler.out_of_window),
                        "pending_packets": int(svc.assembler.pending_packets),
                        "unknown_camera": int(svc.assembler.unknown_camera), "unauthorised": int(svc.unauthorised),
                        "keys_denied": int(svc.zap.denied) if svc.zap is not None else 0}
                reply = wire.ControlReply(rid, True, "ok", data)
            else:
                reply = wire.ControlReply(rid, False, "the tracker answers only 'status'")
            rep.send_multipart(wire.encode(reply))
    finally:
        rep.close(0)


def main(argv: list[str] | None = None) -> int:
    """Run the tracker with its status socket until stopped; returns the tracker's exit code (2 on a cagecap
    error).
    """
    from cagecap.core.orphans import exit_with_supervisor
    from cagecap.track.service import TrackerSpec, run_tracker

    exit_with_supervisor()  # ends when the server does
    p = argparse.ArgumentParser(prog="python -m cagecap.server.tracker_host")
    p.add_argument("--rig", required=True)
    p.add_argument("--blobs", required=True, help="PULL bind endpoint for blob packets")
    p.add_argument("--frames", required=True, help="PUB bind endpoint for 3D frames")
    p.add_argument("--status", required=True, help="REP bind endpoint for the server's status polls")
    p.add_argument("--model", default=None, help="actor model (actor.yaml): model-aided tracking and skeleton")
    p.add_argument("--keys", default=None, help="CURVE key folder (the server's)")
    args = p.parse_args(argv)
    stop = threading.Event()
    threads: list[threading.Thread] = []

    def ready(svc: Any) -> None:
        """Start the status thread once the tracker service exists (the thread reads its counters)."""
        t = threading.Thread(target=_serve_status, args=(svc, args.status, stop), daemon=True)
        t.start()
        threads.append(t)

    try:
        spec = TrackerSpec(rig_path=args.rig, blobs_endpoint=args.blobs, frames_endpoint=args.frames,
                           keys=args.keys, **({"model": args.model} if args.model else {}))
        return run_tracker(spec, on_ready=ready)
    except CagecapError as exc:
        print(f"tracker: error: {exc}", file=sys.stderr)
        return 2
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=1)


if __name__ == "__main__":
    sys.exit(main())
