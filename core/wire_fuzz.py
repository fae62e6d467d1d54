"""Random and mutated wire messages, for fuzzing a receiver (tests and bench/faults.py).

:class:`Fuzzer` turns a valid :class:`core.wire.BlobPacket` or :class:`core.wire.BlobSet` (several
cameras' packets in one message; a bad element of its per-camera lists) into a hostile message: random bytes,
a byte flipped in any frame, frames cut, dropped or added, a header field set to an extreme
value (frame numbers of 10^12, 2^63 - 1 or 2^64 - 1, negative counts, NaN/inf timings), NaN or
inf blob coordinates, another wire version, an unknown kind or camera.  ``expected(frames)``
says how a receiver must classify a message: the :data:`core.wire.REJECT_REASONS` bucket it is
rejected with, or ``"decodes"`` when it is a well-formed packet (which the receiver must then
count as accepted, late, duplicate, out-of-window or unknown-camera).
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

import msgpack
import numpy as np
from cagecap.core import wire
from cagecap.core.errors import MessageError

M = TypeVar("M", wire.BlobPacket, wire.BlobSet)
_EXTREME_INTS = (10**12, 2**63 - 1, 2**64 - 1, -(2**63), -5, 2**53)
_EXTREME_FLOATS = (math.nan, math.inf, -math.inf)


class Fuzzer:
    """Hostile variants of valid packets, reproducible from ``seed``."""

    def __init__(self, seed: int):
        self.rng = np.random.default_rng(seed)

    def random_bytes(self) -> list[bytes]:
        n = int(self.rng.integers(1, 5))
        out = [self.rng.bytes(int(self.rng.integers(0, 64))) for _ in range(n)]
        if self.rng.random() < 0.5:
            out[0] = b"blobs"  # get past the topic check more often
        return out

    def random_header(self) -> list[bytes]:
        """A msgpack map of random fields under a valid version and kind."""
        kind = "blobs" if self.rng.random() < 0.5 else "blobset"
        keys = ["cam", "frame", "trigger", "dev_ns", "host_ns", "exposure_us", "detect_us", "flags", "blobs", "x"]
        if kind == "blobset":
            keys += ["cams", "counts"]
        head: dict = {"v": wire.WIRE_VERSION, "kind": kind}
        for k in self.rng.choice(keys, size=int(self.rng.integers(0, len(keys))), replace=False):
            head[str(k)] = self._random_value()
        return [kind.encode(), msgpack.packb(head, use_bin_type=True), self.rng.bytes(int(self.rng.integers(0, 48)))]

    def _random_value(self) -> object:
        pick = int(self.rng.integers(0, 6))
        if pick == 0:
            return int(self.rng.choice(np.array(_EXTREME_INTS, dtype=object)))
        if pick == 1:
            return float(self.rng.choice(_EXTREME_FLOATS))
        if pick == 2:
            return "cam" + str(int(self.rng.integers(0, 9)))
        if pick == 3:
            return [1, 2, 3]
        if pick == 4:
            return {"dtype": "<f8", "shape": [int(self.rng.integers(0, 4))]}
        return int(self.rng.integers(-10, 10))

    def mutate(self, pkt: wire.BlobPacket | wire.BlobSet) -> list[bytes]:
        """One mutation of ``pkt``'s encoding (a BlobSet's per-camera lists: one element)."""
        frames = [bytes(f) for f in wire.encode(pkt)]
        pick = int(self.rng.integers(0, 8))
        if pick == 0:  # flip bytes anywhere
            k = int(self.rng.integers(0, len(frames)))
            b = bytearray(frames[k])
            for _ in range(int(self.rng.integers(1, 4))):
                if b:
                    b[int(self.rng.integers(0, len(b)))] ^= 1 << int(self.rng.integers(0, 8))
            frames[k] = bytes(b)
        elif pick == 1:  # cut a frame short
            k = int(self.rng.integers(0, len(frames)))
            frames[k] = frames[k][: int(self.rng.integers(0, max(1, len(frames[k]))))]
        elif pick == 2:  # drop or add a frame
            if self.rng.random() < 0.5 and len(frames) > 1:
                del frames[int(self.rng.integers(0, len(frames)))]
            else:
                frames.append(self.rng.bytes(int(self.rng.integers(0, 32))))
        elif pick in (3, 4):  # an extreme header value
            head = msgpack.unpackb(frames[1], raw=False)
            key = str(self.rng.choice(["frame", "trigger", "dev_ns", "host_ns", "flags", "sent_ns",
                                       "detect_us", "exposure_us"]))
            value = (float(self.rng.choice(_EXTREME_FLOATS)) if key.endswith("_us")
                     else int(self.rng.choice(np.array(_EXTREME_INTS, dtype=object))))
            if isinstance(head.get(key), list) and head[key]:
                head[key][int(self.rng.integers(0, len(head[key])))] = value
            else:
                head[key] = value
            frames[1] = msgpack.packb(head, use_bin_type=True)
        elif pick == 5 and pkt.blobs.size:  # NaN / inf coordinates
            arr = pkt.blobs.copy()
            col = str(self.rng.choice(["x", "y"]))
            arr[col][int(self.rng.integers(0, arr.size))] = self.rng.choice(_EXTREME_FLOATS)
            frames[2] = arr.tobytes()
        elif pick == 6:  # another version or kind
            head = msgpack.unpackb(frames[1], raw=False)
            if self.rng.random() < 0.5:
                head["v"] = wire.WIRE_VERSION + int(self.rng.integers(1, 5))
            else:
                head["kind"] = frames[0].decode() + "x"
            frames[1] = msgpack.packb(head, use_bin_type=True)
        else:  # a camera nobody has
            other = "nocam" + str(int(self.rng.integers(99)))
            if isinstance(pkt, wire.BlobSet):
                ids = list(pkt.camera_ids)
                ids[int(self.rng.integers(0, len(ids)))] = other
                frames = [bytes(f) for f in wire.encode(_with(pkt, camera_ids=tuple(ids)))]
            else:
                frames = [bytes(f) for f in wire.encode(_with(pkt, camera_id=other))]
        return frames

    def message(self, pkt: wire.BlobPacket | wire.BlobSet) -> list[bytes]:
        """A random, random-header or mutated message (1 : 1 : 3)."""
        r = self.rng.random()
        if r < 0.2:
            return self.random_bytes()
        if r < 0.4:
            return self.random_header()
        return self.mutate(pkt)


def expected(frames: Sequence[bytes]) -> str:
    """The REJECT_REASONS bucket a receiver must count ``frames`` in, or ``"decodes"``."""
    try:
        msg = wire.decode(list(frames))
    except MessageError as exc:
        return wire.reject_reason(exc)
    return "decodes" if wire.blob_packets(msg) else "unexpected_kind"


@dataclass
class HostileLog:
    """What :func:`send_hostile` sent: messages by expected class, and how many of those that decode
    name a known camera (the receiver accounts for them) or an unknown one (counted as such)."""

    sent: Counter[str] = field(default_factory=Counter)
    decodes_known: int = 0
    decodes_unknown: int = 0


class PublishedFrames:
    """The frame numbers of the Frame3D messages received on ``sub`` (a SUB socket subscribed to
    ``frame3d``): the fuzz checks that every valid frame is still published."""

    def __init__(self, sub: Any) -> None:
        self.sub = sub
        self.frames: set[int] = set()

    def drain(self, wait_ms: int = 0) -> None:
        """Read what has arrived (waiting up to ``wait_ms`` for the first message)."""
        while self.sub.poll(wait_ms):
            msg = wire.decode(self.sub.recv_multipart())
            if isinstance(msg, wire.Frame3D):
                self.frames.add(msg.frame)
            wait_ms = 0

    def wait_for(self, frame: int, timeout_s: float = 15.0) -> None:
        """Drain until frames 0..``frame`` have all been published, or ``timeout_s`` has passed."""
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end and not set(range(frame + 1)) <= self.frames:
            self.drain(100)


def send_hostile(push: Any, fuzzer: Fuzzer, templates: Sequence[wire.BlobPacket | wire.BlobSet], n: int,
                 cameras: Sequence[str], log: HostileLog) -> None:
    """Send ``n`` hostile variants of packets already sent (``templates``, one drawn per message) on
    the socket ``push``, classifying each into ``log``."""
    for _ in range(n):
        msg = fuzzer.message(templates[int(fuzzer.rng.integers(0, len(templates)))])
        kind = expected(msg)
        log.sent[kind] += 1
        if kind == "decodes":  # every camera packet of it is accounted for, camera by camera
            for p in wire.blob_packets(wire.decode(msg)):
                known = p.camera_id in cameras
                log.decodes_known += known
                log.decodes_unknown += not known
        push.send_multipart(msg)


def _with(pkt: M, **changes: object) -> M:
    from dataclasses import replace

    return replace(pkt, **changes)  # type: ignore[arg-type]
