#!/usr/bin/env python3
"""A reference client of cagecap's 3D stream, written from docs/protocol.md with pyzmq and msgpack only.

    python docs/examples/cagecap_client.py tcp://127.0.0.1:5557 [--count N] [--json]

Subscribes to ``frame3d``, ``scene`` and ``pose`` on the tracker's PUB endpoint (``cagecap demo`` and
``cagecap serve`` print it; GET /api/status has it as ``endpoints.frames``), decodes every message
as the protocol describes it (header checks, array dtypes compared for equality, buffer sizes), and
prints one line per frame, or one JSON object per message with ``--json``.  Malformed messages are
counted and dropped, never fatal.  No cagecap and no numpy needed: a port to any language follows
the same steps.
"""

from __future__ import annotations

import argparse
import json
import struct
import sys

import msgpack
import zmq

WIRE_VERSION = 1
# Frame3D raw frames after the header: name, dtype as on the wire, struct format per element, width
FRAME3D_ARRAYS = (("ids", "<i8", "q", 1), ("xyz", "<f8", "d", 3), ("residual", "<f4", "f", 1),
                  ("flags", "|u1", "B", 1))


class Malformed(Exception):
    pass


def _array(meta, buf, dtype, fmt, width):
    """One raw buffer + its {"dtype", "shape"} header entry -> a list of K values (or K tuples)."""
    if not isinstance(meta, dict) or meta.get("dtype") != dtype:
        raise Malformed(f"dtype {meta.get('dtype') if isinstance(meta, dict) else meta!r} is not {dtype!r}")
    shape = meta.get("shape")
    if not isinstance(shape, list) or not all(isinstance(s, int) and s >= 0 for s in shape):
        raise Malformed(f"bad shape {shape!r}")
    count = 1
    for s in shape:
        count *= s
    if count * struct.calcsize("<" + fmt) != len(buf):
        raise Malformed(f"{len(buf)} bytes for shape {shape} of {dtype}")
    flat = list(struct.unpack(f"<{count}{fmt}", buf))
    if width == 1:
        return flat
    return [tuple(flat[i:i + width]) for i in range(0, len(flat), width)]


def _names(buf, count, what):
    text = bytes(buf).decode("ascii")
    names = text.split("\n") if text else []
    if len(names) not in (0, count):
        raise Malformed(f"{len(names)} {what} for {count}")
    return names


def decode(frames):
    """Multipart frames -> (kind, dict); raises Malformed."""
    if len(frames) < 2:
        raise Malformed("fewer than two frames")
    topic = bytes(frames[0]).decode("ascii", "replace")
    try:
        head = msgpack.unpackb(bytes(frames[1]), raw=False)
    except Exception as exc:  # noqa: BLE001 - any unpack failure is a malformed message
        raise Malformed(f"header: {exc}") from exc
    if not isinstance(head, dict) or head.get("v") != WIRE_VERSION or head.get("kind") != topic:
        raise Malformed(f"bad header for topic {topic!r}")
    raw = [bytes(f) for f in frames[2:]]
    if topic == "frame3d":
        if len(raw) != 6:
            raise Malformed(f"frame3d has {len(raw)} raw frames, not 6")
        out = {k: head[k] for k in ("frame", "seq", "exposure_ns", "received_ns", "published_ns")}
        for k in ("n_cameras", "cameras_reported", "description", "first_sent_ns"):
            out[k] = head.get(k, 0)
        out["clock"] = head.get("clock", "")
        for (name, dtype, fmt, width), buf in zip(FRAME3D_ARRAYS, raw[:4]):
            out[name] = _array(head.get(name), buf, dtype, fmt, width)
        K = len(out["ids"])
        cam = head.get("cameras")
        if not isinstance(cam, dict) or cam.get("dtype") != "|u1" or len(cam.get("shape", [])) != 2:
            raise Malformed("cameras is not a (K, B) |u1 array")
        B = cam["shape"][1]
        if cam["shape"][0] != K or len(raw[4]) != K * B:
            raise Malformed("cameras does not match the markers")
        # bit i of row k (little bit order) = rig camera i contributed to marker k
        out["cameras"] = [[i for i in range(out["n_cameras"]) if raw[4][k * B + i // 8] >> (i % 8) & 1]
                          for k in range(K)]
        if not all(len(out[n]) == K for n in ("xyz", "residual", "flags")):
            raise Malformed("array lengths do not agree")
        out["labels"] = _names(raw[5], K, "labels")
        return topic, out
    if topic == "scene":
        keys = ("revision", "rig", "fps", "cameras", "markers", "models", "units")
        return topic, {k: head.get(k) for k in keys}
    if topic == "pose":
        if len(raw) != 3:
            raise Malformed(f"pose has {len(raw)} raw frames, not 3")
        joints = _array(head.get("joints"), raw[0], "<f8", "d", 3)
        parents = _array(head.get("parents"), raw[1], "<i8", "q", 1)
        return topic, {"frame": head["frame"], "seq": head["seq"], "skeleton": head.get("skeleton", ""),
                       "joints": joints, "parents": parents, "names": _names(raw[2], len(parents), "names")}
    raise Malformed(f"unknown kind {topic!r}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("endpoint", help="the tracker's PUB endpoint, e.g. tcp://127.0.0.1:5557")
    ap.add_argument("--count", type=int, default=0, help="stop after this many frame3d messages (0 = never)")
    ap.add_argument("--timeout", type=float, default=0, help="stop after this many seconds without a message")
    ap.add_argument("--json", action="store_true", help="one JSON object per message on stdout")
    args = ap.parse_args(argv)
    ctx = zmq.Context()
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    for topic in (b"frame3d", b"scene", b"pose"):
        sub.setsockopt(zmq.SUBSCRIBE, topic)
    sub.connect(args.endpoint)
    frames = malformed = 0
    try:
        while args.count == 0 or frames < args.count:
            if not sub.poll(int(args.timeout * 1000) if args.timeout else None):
                break
            try:
                kind, msg = decode(sub.recv_multipart())
            except (Malformed, KeyError, UnicodeDecodeError, struct.error) as exc:
                malformed += 1
                print(f"dropped a malformed message ({exc})", file=sys.stderr)
                continue
            if kind == "frame3d":
                frames += 1
            if args.json:
                print(json.dumps({"kind": kind, **msg}), flush=True)
            elif kind == "frame3d":
                print(f"frame {msg['frame']} seq {msg['seq']}: {len(msg['ids'])} markers", flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        sub.close()
        ctx.term()
    print(f"{frames} frames, {malformed} malformed", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
