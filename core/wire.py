"""The wire: every message cagecap sends over ZeroMQ, and its one encoding.

A message is a multipart ZeroMQ message::

    frame 0   topic   ASCII kind, e.g. b"blobs" (PUB/SUB filters on it)
    frame 1   header  msgpack map: {"v": WIRE_VERSION, "kind": ..., fields...}
    frame 2+  raw     array buffers (C order, little endian) or opaque bytes (JPEG)

``encode(msg) -> list[bytes]`` and ``decode(frames) -> Message``; ``decode`` raises a subclass of
:class:`MessageError` for anything malformed or of another version (``WireVersionError``,
``FramingError``, ``UnknownKindError``, ``FieldError``, ``ArrayError``; branch on the type, never on
the text).  A receiver should use :class:`SafeDecoder`, which counts and drops such messages and
never raises.  Arrays travel as raw buffers described by ``dtype``/``shape`` in the header: a
:class:`BlobPacket` carries its blobs as one ``BLOB_DTYPE`` buffer, never as a Python object per blob.
No pickle, ever.

Every message class is a frozen dataclass registered with ``@_register("kind")`` and implements
``_fields() -> dict`` (msgpack-able header fields), ``_buffers() -> list[bytes-like]`` and
``_from_wire(header, buffers)``.  The tracker (track/) adds its 3D-frame and scene-description
messages *to this module*, in the section marked "3D frames" at the end, so that both sides
import one definition.  The protocol is documented in docs/protocol.md.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from functools import cached_property
from typing import Any, ClassVar, TypeVar

import msgpack
import numpy as np
from cagecap.core.blobs import BLOB_DTYPE, empty_blobs
from cagecap.core.errors import (
    ArrayError,
    FieldError,
    FramingError,
    MessageError,
    NonFiniteError,
    RangeError,
    UnknownKindError,
    WireVersionError,
)

WIRE_VERSION = 1

# Drop causes counted by workers (the tracker adds "late" for packets past the frame deadline).
DROP_CAUSES: tuple[str, ...] = ("device", "host", "detect", "network")

# BlobPacket.flags bits.
FLAG_GAP_BEFORE = 1 << 0        # one or more frames of this camera were lost just before this one
FLAG_BLOBS_TRUNCATED = 1 << 1   # more than max_markers were found: the detector tightened / kept the best
FLAG_DETECT_FAILED = 1 << 2     # the detector raised on this frame; blobs is empty
FLAG_TRIGGER_EMULATED = 1 << 3  # software trigger emulated on the host (the camera has no trigger node)
FLAG_FREE_RUN = 1 << 4          # no trigger: frame numbers come from the device/host sequence
FLAG_REPLAY = 1 << 5            # the frame comes from a recorded session (file) or the synthetic cage

# Integer ranges a receiver accepts (RangeError outside): frame numbers fit a float64 exactly and
# leave room for arithmetic; flags are 32 bits; everything else is int64.
INT64_MIN, INT64_MAX = -(1 << 63), (1 << 63) - 1
FRAME_MAX = (1 << 53) - 1
FLAGS_MAX = (1 << 32) - 1

CONTROL_COMMANDS = ("configure", "start", "stop", "set_detector", "preview", "status", "shutdown")

_BLOB_DESCR = [list(x) for x in BLOB_DTYPE.descr]
# Plain array dtypes a message may declare; anything else is rejected before numpy sees it.
_SIMPLE_DTYPES = frozenset({"|u1", "|i1", "<u2", "<i2", "<u4", "<i4", "<u8", "<i8", "<f4", "<f8", "|b1"})
_MAX_DIMS = 4

M = TypeVar("M", bound="Message")
_KINDS: dict[str, type[Message]] = {}


def _register(kind: str) -> Callable[[type[M]], type[M]]:
    def deco(cls: type[M]) -> type[M]:
        if kind in _KINDS:
            raise RuntimeError(f"wire kind {kind!r} registered twice")
        cls.KIND = kind
        _KINDS[kind] = cls
        return cls
    return deco


class Message:
    """Base of every wire message (subclasses are frozen dataclasses)."""

    KIND: ClassVar[str] = ""

    def _fields(self) -> dict[str, Any]:
        raise NotImplementedError

    def _buffers(self) -> list[Any]:
        return []

    @classmethod
    def _from_wire(cls: type[M], h: _Header, buffers: Sequence[memoryview]) -> M:
        raise NotImplementedError


def encode(msg: Message) -> list[bytes]:
    """Message -> multipart frames ``[topic, header, *buffers]`` (buffers may be memoryviews)."""
    if type(msg).KIND not in _KINDS:
        raise MessageError(f"{type(msg).__name__} is not a registered wire message")
    head = {"v": WIRE_VERSION, "kind": msg.KIND}
    head.update(msg._fields())
    return [msg.KIND.encode(), msgpack.packb(head, use_bin_type=True), *msg._buffers()]


def decode(frames: Sequence[Any]) -> Message:
    """Multipart frames (bytes, memoryview or zmq.Frame) -> Message; MessageError if malformed."""
    if not isinstance(frames, list | tuple) or len(frames) < 2:
        raise FramingError("a message needs at least a topic and a header frame")
    # bytes (what a receiver without keys gets) are used as they are: a view each costs more than the rest
    topic_b, head_b = (f if type(f) is bytes else _view(f) for f in frames[:2])
    bufs = [memoryview(f) if type(f) is bytes else _view(f) for f in frames[2:]]
    try:
        topic = (topic_b if type(topic_b) is bytes else bytes(topic_b)).decode("ascii")
    except UnicodeDecodeError as exc:
        raise FramingError("topic is not ASCII") from exc
    try:
        raw = msgpack.unpackb(head_b, raw=False, strict_map_key=True, max_bin_len=1 << 20,
                              max_str_len=1 << 16, max_array_len=1 << 16, max_map_len=1 << 12)
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        raise FramingError(f"header is not valid msgpack: {exc}") from exc
    if not isinstance(raw, dict):
        raise FramingError("header is not a map")
    version = raw.get("v")
    if version != WIRE_VERSION:
        raise WireVersionError(f"wire version {version!r} is not supported (this cagecap speaks {WIRE_VERSION})")
    kind = raw.get("kind")
    if kind != topic:
        raise FramingError(f"topic {topic!r} does not match header kind {kind!r}")
    cls = _KINDS.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise UnknownKindError(f"unknown message kind {kind!r}")
    try:
        return cls._from_wire(_Header(kind, raw), bufs)
    except MessageError:
        raise
    except (KeyError, TypeError, ValueError, OverflowError) as exc:  # defensive: never leak a crash
        raise MessageError(f"{kind}: malformed ({type(exc).__name__}: {exc})") from exc


# Why a receiver dropped a message (SafeDecoder.reasons), most specific error type first.
_REASONS: tuple[tuple[type[MessageError], str], ...] = (
    (WireVersionError, "wrong_version"), (FramingError, "framing"), (UnknownKindError, "unknown_kind"),
    (RangeError, "out_of_range"), (NonFiniteError, "non_finite"), (FieldError, "field"), (ArrayError, "array"))
REJECT_REASONS: tuple[str, ...] = tuple(r for _, r in _REASONS) + ("malformed", "unexpected_kind")


def reject_reason(exc: MessageError) -> str:
    """The counting bucket of a decode error (``malformed`` when no subclass says more)."""
    return next((r for t, r in _REASONS if isinstance(exc, t)), "malformed")


@dataclass
class SafeDecoder:
    """Decodes for a receiver: malformed or wrong-version messages are counted and dropped (None)."""

    malformed: int = 0
    wrong_version: int = 0
    last_error: str = ""
    reasons: dict[str, int] = field(default_factory=dict)  # rejections by reason (REJECT_REASONS)

    def __call__(self, frames: Sequence[Any]) -> Message | None:
        try:
            return decode(frames)
        except WireVersionError as exc:  # a peer of another release: counted apart from garbage
            self.wrong_version += 1
            self.count(reject_reason(exc), str(exc))
            return None
        except MessageError as exc:
            self.malformed += 1
            self.count(reject_reason(exc), str(exc))
            return None

    def count(self, reason: str, error: str) -> None:
        self.reasons[reason] = self.reasons.get(reason, 0) + 1
        self.last_error = error

    @property
    def rejected(self) -> int:
        return self.malformed + self.wrong_version


def _view(f: Any) -> memoryview:
    if isinstance(f, bytes | bytearray | memoryview):
        return memoryview(f)
    buf = getattr(f, "buffer", None)  # zmq.Frame received with copy=False
    if buf is not None:
        return memoryview(buf)
    raise FramingError(f"a frame of type {type(f).__name__} is not a buffer")


class _Header:
    """Typed, checked access to a decoded header map; every failure is a MessageError."""

    def __init__(self, kind: str, raw: dict):
        self.kind = kind
        self.raw = raw

    def _get(self, key: str, default: Any) -> Any:
        if key not in self.raw:
            if default is _REQUIRED:
                raise FieldError(f"{self.kind}: missing field {key!r}")
            return default
        return self.raw[key]

    def integer(self, key: str, default: Any = None, lo: int = INT64_MIN, hi: int = INT64_MAX) -> int:
        """An int in ``[lo, hi]`` (int64 by default: whatever numpy, csv and C3D writers must hold)."""
        val = self._get(key, _REQUIRED if default is None else default)
        if isinstance(val, bool) or not isinstance(val, int):
            raise FieldError(f"{self.kind}.{key}: expected an integer, got {type(val).__name__}")
        if not lo <= val <= hi:
            raise RangeError(f"{self.kind}.{key}: {val} is outside [{lo}, {hi}]")
        return val

    def number(self, key: str, default: Any = None, finite: bool = False) -> float:
        """A float; ``finite``: NaN and inf are refused (NonFiniteError); otherwise inf is refused, NaN = unknown."""
        val = self._get(key, _REQUIRED if default is None else default)
        if isinstance(val, bool) or not isinstance(val, int | float):
            raise FieldError(f"{self.kind}.{key}: expected a number, got {type(val).__name__}")
        x = float(val)
        if math.isinf(x) or (finite and math.isnan(x)):
            raise NonFiniteError(f"{self.kind}.{key}: {x} is not finite")
        return x

    def opt_number(self, key: str) -> float | None:
        val = self._get(key, None)
        return None if val is None else self.number(key)

    def string(self, key: str, default: Any = None) -> str:
        val = self._get(key, _REQUIRED if default is None else default)
        if not isinstance(val, str):
            raise FieldError(f"{self.kind}.{key}: expected a string, got {type(val).__name__}")
        return val

    def boolean(self, key: str, default: Any = None) -> bool:
        val = self._get(key, _REQUIRED if default is None else default)
        if not isinstance(val, bool):
            raise FieldError(f"{self.kind}.{key}: expected true/false, got {type(val).__name__}")
        return val

    def _list(self, key: str, n: int) -> list:
        val = self._get(key, _REQUIRED)
        if not isinstance(val, list) or len(val) != n:
            raise FieldError(f"{self.kind}.{key}: expected a list of {n} values (one per camera)")
        return val

    def integers(self, key: str, n: int, lo: int = INT64_MIN, hi: int = INT64_MAX) -> tuple[int, ...]:
        """A required list of ``n`` ints, each in ``[lo, hi]`` (as :meth:`integer`; checked by C-level
        builtins: a set decodes per frame)."""
        val = self._list(key, n)
        if not set(map(type, val)) <= _INT_TYPES:  # bool is not int here
            bad = next(x for x in val if type(x) not in _INT_TYPES)
            raise FieldError(f"{self.kind}.{key}: expected integers, got {type(bad).__name__}")
        if val and (min(val) < lo or max(val) > hi):
            bad = next(x for x in val if not lo <= x <= hi)
            raise RangeError(f"{self.kind}.{key}: {bad} is outside [{lo}, {hi}]")
        return tuple(val)

    def numbers(self, key: str, n: int, finite: bool = False) -> tuple[float, ...]:
        """A required list of ``n`` floats (as :meth:`number`: inf refused, NaN too when ``finite``)."""
        val = self._list(key, n)
        if not set(map(type, val)) <= _NUMBER_TYPES:
            bad = next(x for x in val if type(x) not in _NUMBER_TYPES)
            raise FieldError(f"{self.kind}.{key}: expected numbers, got {type(bad).__name__}")
        out = tuple(map(float, val))
        if any(map(math.isinf, out)) or (finite and any(map(math.isnan, out))):
            bad = next(x for x in out if math.isinf(x) or math.isnan(x))
            raise NonFiniteError(f"{self.kind}.{key}: {bad} is not finite")
        return out

    def strings(self, key: str) -> tuple[str, ...]:
        val = self._get(key, [])
        if not isinstance(val, list) or not all(isinstance(x, str) for x in val):
            raise FieldError(f"{self.kind}.{key}: expected a list of strings")
        return tuple(val)

    def mapping(self, key: str, value_type: type | tuple[type, ...] | None = None) -> dict[str, Any]:
        val = self._get(key, {})
        if not isinstance(val, dict) or not all(isinstance(k, str) for k in val):
            raise FieldError(f"{self.kind}.{key}: expected a map with string keys")
        if value_type is not None:
            for k, x in val.items():
                if isinstance(x, bool) or not isinstance(x, value_type):
                    raise FieldError(f"{self.kind}.{key}.{k}: expected a number, got {type(x).__name__}")
        return val


_REQUIRED = object()
_INT_TYPES = frozenset({int})
_NUMBER_TYPES = frozenset({int, float})


def array_meta(a: np.ndarray) -> dict[str, Any]:
    """Header description of a raw array buffer: dtype (descr) and shape."""
    descr = a.dtype.descr if a.dtype.names else a.dtype.str
    return {"dtype": [list(x) for x in descr] if isinstance(descr, list) else descr, "shape": list(a.shape)}


def array_from_wire(kind: str, meta: Any, buf: memoryview, expected_descr: Any = None) -> np.ndarray:
    """Raw buffer + {"dtype", "shape"} -> read-only ndarray view, checked against ``expected_descr``."""
    if not isinstance(meta, dict):
        raise ArrayError(f"{kind}: array description is not a map")
    descr, shape = meta.get("dtype"), meta.get("shape")
    if expected_descr is not None:
        if descr != expected_descr:
            raise ArrayError(f"{kind}: array dtype {descr!r} is not the expected {expected_descr!r}")
        dtype = np.dtype(BLOB_DTYPE) if expected_descr == _BLOB_DESCR else np.dtype(expected_descr)
    elif isinstance(descr, str) and descr in _SIMPLE_DTYPES:
        dtype = np.dtype(descr)
    else:
        raise ArrayError(f"{kind}: array dtype {descr!r} is not allowed on the wire")
    if (not isinstance(shape, list) or len(shape) > _MAX_DIMS
            or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape)):
        raise ArrayError(f"{kind}: bad array shape {shape!r}")
    n = math.prod(shape) if shape else 1
    if n * dtype.itemsize != buf.nbytes:
        raise ArrayError(f"{kind}: array buffer has {buf.nbytes} bytes, shape {shape} of {dtype} needs "
                           f"{n * dtype.itemsize}")
    return np.frombuffer(buf, dtype=dtype).reshape(shape)


def _need(kind: str, buffers: Sequence[memoryview], n: int) -> None:
    if len(buffers) != n:
        raise FramingError(f"{kind}: expected {n} raw frame(s), got {len(buffers)}")


def _ascii_lines(kind: str, buf: memoryview, what: str, count: int, of: str) -> tuple[str, ...]:
    """A raw frame of newline-separated ASCII names -> the names: none, or exactly ``count`` of them."""
    try:
        text = bytes(buf).decode("ascii")
    except UnicodeDecodeError as exc:
        raise FieldError(f"{kind}: {what} are not ASCII") from exc
    names = tuple(text.split("\n")) if text else ()
    if len(names) not in (0, count):
        raise FieldError(f"{kind}: {len(names)} {what} for {count} {of}")
    return names


# --------------------------------------------------------------------------------------------------
# 2D: capture workers -> tracker


@_register("blobs")
@dataclass(frozen=True, eq=False)
class BlobPacket(Message):
    """One camera frame's detections: header + (N,) BLOB_DTYPE px as one raw buffer.

    ``trigger`` is the trigger number (-1 in free run), ``device_timestamp_ns`` the camera's clock
    (-1 when the device gives none), ``host_timestamp_ns`` wall clock when the frame reached the
    host, ``exposure_us`` NaN when unknown, ``detect_us`` the detector's time on this frame,
    ``sent_ns`` wall clock when the packet was handed to ZeroMQ (0 = not stamped).
    """

    camera_id: str
    frame: int
    trigger: int
    device_timestamp_ns: int
    host_timestamp_ns: int
    exposure_us: float
    detect_us: float
    flags: int
    blobs: np.ndarray = field(default_factory=empty_blobs)
    sent_ns: int = 0

    def _fields(self) -> dict[str, Any]:
        if self.blobs.dtype != BLOB_DTYPE or self.blobs.ndim != 1:
            raise MessageError(f"BlobPacket.blobs must be a (N,) BLOB_DTYPE array, got {self.blobs.dtype}")
        return {"cam": self.camera_id, "frame": int(self.frame), "trigger": int(self.trigger),
                "dev_ns": int(self.device_timestamp_ns), "host_ns": int(self.host_timestamp_ns),
                "exposure_us": float(self.exposure_us), "detect_us": float(self.detect_us),
                "flags": int(self.flags), "sent_ns": int(self.sent_ns), "blobs": array_meta(self.blobs)}

    def _buffers(self) -> list[Any]:
        return [np.ascontiguousarray(self.blobs).data]

    @classmethod
    def _from_wire(cls, h: _Header, buffers: Sequence[memoryview]) -> BlobPacket:
        _need(h.kind, buffers, 1)
        fast = _fast_packet(h.raw, buffers[0])
        if fast is not None:
            return fast
        blobs = array_from_wire(h.kind, h.raw.get("blobs"), buffers[0], _BLOB_DESCR)
        if blobs.ndim != 1:
            raise ArrayError(f"{h.kind}: blobs must be one-dimensional")
        _finite_blobs(h.kind, blobs)
        return cls(camera_id=h.string("cam"), frame=h.integer("frame", lo=0, hi=FRAME_MAX),
                   trigger=h.integer("trigger", lo=-1, hi=FRAME_MAX),
                   device_timestamp_ns=h.integer("dev_ns", lo=-1), host_timestamp_ns=h.integer("host_ns", lo=-1),
                   exposure_us=h.number("exposure_us"), detect_us=h.number("detect_us", finite=True),
                   flags=h.integer("flags", lo=0, hi=FLAGS_MAX), blobs=blobs, sent_ns=h.integer("sent_ns", 0, lo=0))


@_register("blobset")
@dataclass(frozen=True, eq=False)
class BlobSet(Message):
    """Several cameras' blob packets in one message: one packet per host when a worker process serves
    several cameras (and the --blobs replay feeder), so the tracker receives and decodes one message
    per frame and host instead of one per camera.

    Per camera ``k`` of ``camera_ids`` (C >= 1, each named once): ``frames[k]``, ``triggers[k]``,
    ``device_timestamps_ns[k]``, ``host_timestamps_ns[k]``, ``exposure_us[k]``, ``detect_us[k]``,
    ``flags[k]`` as in :class:`BlobPacket`, and ``counts[k]`` blobs; ``blobs`` is the (sum counts,)
    BLOB_DTYPE px of all cameras, camera after camera, as one raw buffer.  ``sent_ns`` wall clock
    when handed to ZeroMQ (0 = not stamped).  The same ranges as a BlobPacket's fields; one bad
    field rejects the whole set.  :meth:`packets` splits it into per-camera BlobPackets (views).
    """

    camera_ids: tuple[str, ...]
    frames: tuple[int, ...]
    triggers: tuple[int, ...]
    device_timestamps_ns: tuple[int, ...]
    host_timestamps_ns: tuple[int, ...]
    exposure_us: tuple[float, ...]
    detect_us: tuple[float, ...]
    flags: tuple[int, ...]
    counts: tuple[int, ...]
    blobs: np.ndarray = field(default_factory=empty_blobs)
    sent_ns: int = 0

    @classmethod
    def of(cls, packets: Sequence[BlobPacket], sent_ns: int = 0) -> BlobSet:
        """Per-camera packets (of one frame, one host) -> one set; their blobs copied into one buffer."""
        blobs = (np.concatenate([np.ascontiguousarray(p.blobs).view(np.uint8) for p in packets]).view(BLOB_DTYPE)
                 if packets else empty_blobs())
        return cls(camera_ids=tuple(p.camera_id for p in packets), frames=tuple(p.frame for p in packets),
                   triggers=tuple(p.trigger for p in packets),
                   device_timestamps_ns=tuple(p.device_timestamp_ns for p in packets),
                   host_timestamps_ns=tuple(p.host_timestamp_ns for p in packets),
                   exposure_us=tuple(p.exposure_us for p in packets), detect_us=tuple(p.detect_us for p in packets),
                   flags=tuple(p.flags for p in packets), counts=tuple(p.blobs.size for p in packets),
                   blobs=blobs, sent_ns=sent_ns)

    def packets(self) -> list[BlobPacket]:
        """The per-camera BlobPackets (their blobs are views of this set's buffer).  Their fields were
        checked when the set was decoded (or built), so each packet's frozen ``__dict__`` is filled at
        once: a frozen dataclass's ``__init__`` (one guarded setattr per field) costs 3x more, and a
        tracker splits a set per frame and host."""
        out = []
        at = 0
        new, sent = object.__new__, self.sent_ns
        for cam, f, t, d, h, e, u, g, n in zip(self.camera_ids, self.frames, self.triggers, self.device_timestamps_ns,
                                                self.host_timestamps_ns, self.exposure_us, self.detect_us, self.flags,
                                                self.counts):
            p = new(BlobPacket)
            p.__dict__.update(camera_id=cam, frame=f, trigger=t, device_timestamp_ns=d, host_timestamp_ns=h,
                              exposure_us=e, detect_us=u, flags=g, blobs=self.blobs[at:at + n], sent_ns=sent)
            out.append(p)
            at += n
        return out

    def _fields(self) -> dict[str, Any]:
        C = len(self.camera_ids)
        cols = (self.frames, self.triggers, self.device_timestamps_ns, self.host_timestamps_ns, self.exposure_us,
                self.detect_us, self.flags, self.counts)
        if self.blobs.dtype != BLOB_DTYPE or self.blobs.ndim != 1:
            raise MessageError(f"BlobSet.blobs must be a (N,) BLOB_DTYPE array, got {self.blobs.dtype}")
        if any(len(c) != C for c in cols) or sum(self.counts) != self.blobs.size:
            raise MessageError(f"BlobSet: per-camera fields of {C} cameras and {self.blobs.size} blobs disagree")
        return {"cams": list(self.camera_ids), "frame": [int(x) for x in self.frames],
                "trigger": [int(x) for x in self.triggers], "dev_ns": [int(x) for x in self.device_timestamps_ns],
                "host_ns": [int(x) for x in self.host_timestamps_ns],
                "exposure_us": [float(x) for x in self.exposure_us], "detect_us": [float(x) for x in self.detect_us],
                "flags": [int(x) for x in self.flags], "counts": [int(x) for x in self.counts],
                "sent_ns": int(self.sent_ns), "blobs": array_meta(self.blobs)}

    def _buffers(self) -> list[Any]:
        return [np.ascontiguousarray(self.blobs).data]

    @classmethod
    def _from_wire(cls, h: _Header, buffers: Sequence[memoryview]) -> BlobSet:
        _need(h.kind, buffers, 1)
        fast = _fast_set(h.raw, buffers[0])
        if fast is not None:
            return fast
        cams = h.strings("cams")
        C = len(cams)
        if C == 0 or len(set(cams)) != C:
            raise FieldError(f"{h.kind}.cams: expected one or more distinct camera ids, got {list(cams)!r}")
        counts = h.integers("counts", C, lo=0)
        blobs = array_from_wire(h.kind, h.raw.get("blobs"), buffers[0], _BLOB_DESCR)
        if blobs.ndim != 1 or blobs.size != sum(counts):
            raise ArrayError(f"{h.kind}: {blobs.shape} blobs for counts summing to {sum(counts)}")
        _finite_blobs(h.kind, blobs)
        return cls(camera_ids=cams, frames=h.integers("frame", C, lo=0, hi=FRAME_MAX),
                   triggers=h.integers("trigger", C, lo=-1, hi=FRAME_MAX),
                   device_timestamps_ns=h.integers("dev_ns", C, lo=-1),
                   host_timestamps_ns=h.integers("host_ns", C, lo=-1),
                   exposure_us=h.numbers("exposure_us", C), detect_us=h.numbers("detect_us", C, finite=True),
                   flags=h.integers("flags", C, lo=0, hi=FLAGS_MAX), counts=counts, blobs=blobs,
                   sent_ns=h.integer("sent_ns", 0, lo=0))


def _fast_packet(raw: dict, buf: memoryview) -> BlobPacket | None:
    """A well-formed BlobPacket header and buffer -> the packet, checked in one pass of C-level tests
    (types by identity, ranges by chained comparisons, the blobs' finiteness by their exponent bits);
    None for anything else, which the checked getters then reject with their precise error (or accept:
    an int exposure, a missing sent_ns).  It accepts exactly what they accept, no more: a tracker
    decodes a packet per camera and frame, and a dozen getter calls cost more than the rest."""
    g: Callable[[str], Any] = raw.get
    cam, frame, trig, dev, host, exp, det, flags, sent, meta = (
        g("cam"), g("frame"), g("trigger"), g("dev_ns"), g("host_ns"), g("exposure_us"), g("detect_us"),
        g("flags"), g("sent_ns"), g("blobs"))
    if not (type(cam) is str and type(frame) is int and type(trig) is int and type(dev) is int
            and type(host) is int and type(exp) is float and type(det) is float and type(flags) is int
            and type(sent) is int and type(meta) is dict and 0 <= frame <= FRAME_MAX and -1 <= trig <= FRAME_MAX
            and -1 <= dev <= INT64_MAX and -1 <= host <= INT64_MAX and 0 <= flags <= FLAGS_MAX
            and 0 <= sent <= INT64_MAX and exp != _INF and exp != -_INF and det - det == 0.0):
        return None
    shape = meta.get("shape")
    if (len(meta) != 2 or type(shape) is not list or len(shape) != 1 or type(shape[0]) is not int
            or shape[0] * _BLOB_SIZE != buf.nbytes or meta.get("dtype") != _BLOB_DESCR):
        return None
    blobs = np.frombuffer(buf, BLOB_DTYPE)
    if blobs.size and _maybe_non_finite(blobs):
        return None
    p = _new(BlobPacket)
    p.__dict__.update(camera_id=cam, frame=frame, trigger=trig, device_timestamp_ns=dev, host_timestamp_ns=host,
                      exposure_us=exp, detect_us=det, flags=flags, blobs=blobs, sent_ns=sent)
    return p


def _fast_set(raw: dict, buf: memoryview) -> BlobSet | None:
    """A well-formed BlobSet header and buffer -> the set, as :func:`_fast_packet`: each column's
    types by one set of types, its range by min and max; None for anything else (the checked getters
    then decide, with their precise error)."""
    g: Callable[[str], Any] = raw.get
    cams, frames, trig, dev, host, exp, det, flags, counts, sent, meta = (
        g("cams"), g("frame"), g("trigger"), g("dev_ns"), g("host_ns"), g("exposure_us"), g("detect_us"),
        g("flags"), g("counts"), g("sent_ns"), g("blobs"))
    if type(cams) is not list or type(meta) is not dict or type(sent) is not int or not 0 <= sent <= INT64_MAX:
        return None
    C = len(cams)
    cols = (frames, trig, dev, host, flags, counts)
    if (not C or not all(type(c) is list and len(c) == C for c in (*cols, exp, det))
            or set(map(type, cams)) != _STR or set(map(type, frames + trig + dev + host + flags + counts)) != _INT
            or set(map(type, exp + det)) != _FLOAT or len(set(cams)) != C):
        return None
    if not (0 <= min(frames) and max(frames) <= FRAME_MAX and -1 <= min(trig) and max(trig) <= FRAME_MAX
            and -1 <= min(dev) and max(dev) <= INT64_MAX and -1 <= min(host) and max(host) <= INT64_MAX
            and 0 <= min(flags) and max(flags) <= FLAGS_MAX and 0 <= min(counts) and max(counts) <= INT64_MAX
            and _INF not in exp and -_INF not in exp and all(map(math.isfinite, det))):
        return None
    shape = meta.get("shape")
    n = sum(counts)
    if (len(meta) != 2 or type(shape) is not list or len(shape) != 1 or type(shape[0]) is not int or shape[0] != n
            or n * _BLOB_SIZE != buf.nbytes
            or meta.get("dtype") != _BLOB_DESCR):
        return None
    blobs = np.frombuffer(buf, BLOB_DTYPE)
    if n and _maybe_non_finite(blobs):
        return None
    s = _new(BlobSet)
    s.__dict__.update(camera_ids=tuple(cams), frames=tuple(frames), triggers=tuple(trig),
                      device_timestamps_ns=tuple(dev), host_timestamps_ns=tuple(host), exposure_us=tuple(exp),
                      detect_us=tuple(det), flags=tuple(flags), counts=tuple(counts), blobs=blobs, sent_ns=sent)
    return s


_STR, _INT, _FLOAT = {str}, {int}, {float}
_INF = math.inf
_BLOB_SIZE = BLOB_DTYPE.itemsize
_new = object.__new__
# the 16-bit words of a BLOB_DTYPE record that hold the exponents of x, y (<f8) and radius (<f4), and a
# table of the words whose float32 exponent bits are all ones: a NaN or infinite radius, and every NaN or
# infinite x and y (with the x and y beyond 2^1016 px too: those take the exact path, which accepts them)
_BLOB_WORDS = BLOB_DTYPE.itemsize // 2
_OFFSET = {name: int(f[1]) for name, f in (BLOB_DTYPE.fields or {}).items()}
_EXP_WORD = np.array([(_OFFSET["x"] + 6) // 2, (_OFFSET["y"] + 6) // 2, (_OFFSET["radius"] + 2) // 2])
_EXP_ALL_ONES = (np.arange(1 << 16) & 0x7F80) == 0x7F80
_U2 = np.dtype("<u2")


def _maybe_non_finite(blobs: np.ndarray) -> int:
    """How many of contiguous blobs' x, y, radius may be NaN or infinite (by their bits: no float
    operation, so a signalling NaN raises nothing); 0: none is."""
    return int(np.count_nonzero(_EXP_ALL_ONES.take(blobs.view(_U2).reshape(-1, _BLOB_WORDS).take(_EXP_WORD, axis=1))))


def _finite_blobs(kind: str, blobs: np.ndarray) -> None:
    """NonFiniteError when a blob's x, y or radius is NaN or infinite."""
    if blobs.size and blobs.flags.c_contiguous and not _maybe_non_finite(blobs):
        return
    if blobs.size:
        # each field on its own: concatenating would cast the float32 radius, and a signalling NaN in it
        # raises "invalid value" on the cast (a warning per hostile message, an error under -W error)
        bad = sum(int(np.count_nonzero(~np.isfinite(blobs[f]))) for f in ("x", "y", "radius"))
        if bad:  # a NaN/inf blob would poison triangulation and the output files
            raise NonFiniteError(f"{kind}: {bad} blob coordinate(s) are NaN or infinite")


def blob_packets(msg: Message | None) -> Sequence[BlobPacket]:
    """The camera packets a message carries: a BlobPacket itself, a BlobSet's, else none."""
    if isinstance(msg, BlobPacket):
        return (msg,)
    return msg.packets() if isinstance(msg, BlobSet) else ()


class WorkerState(StrEnum):
    """A capture worker's state, as :class:`WorkerStats` carries it (the wire value is the string)."""

    STARTING = "starting"   # built, the camera not acquiring yet
    RUNNING = "running"     # acquiring
    STOPPED = "stopped"     # told to stop acquiring, or ended cleanly
    ERROR = "error"         # ended by an error; ``WorkerStats.error`` says which


@_register("stats")
@dataclass(frozen=True, eq=False)
class WorkerStats(Message):
    """A worker's heartbeat (about 2 per second on PUB): counters since start, rates over the last second.

    ``drops`` / ``drop_permille`` are keyed by DROP_CAUSES; ``seq`` increases by one per heartbeat, so
    a subscriber sees PUB's silent drops as gaps; ``control_endpoint`` is where the worker's REP listens.
    """

    camera_id: str
    seq: int
    time_ns: int
    state: str                      # a WorkerState value: "starting" | "running" | "stopped" | "error"
    frames: int                     # frames delivered by the camera since start
    frames_sent: int
    last_frame: int
    fps: float                      # over the last second
    drops: Mapping[str, int]
    drop_permille: Mapping[str, float]
    detect_ms: float                # mean over the last second
    detect_ms_p99: float
    blob_count: float               # mean blobs per frame over the last second
    queue_depths: Mapping[str, int]
    temperature_c: float | None = None
    host: str = ""
    pid: int = 0
    control_endpoint: str = ""
    backend: str = ""
    error: str = ""
    notes: tuple[str, ...] = ()     # settings the camera could not apply, said once per worker start
    recording_error: str = ""       # why this worker stopped recording (e.g. disk full) while it streams on

    def _fields(self) -> dict[str, Any]:
        return {"cam": self.camera_id, "seq": int(self.seq), "time_ns": int(self.time_ns), "state": self.state,
                "frames": int(self.frames), "frames_sent": int(self.frames_sent),
                "last_frame": int(self.last_frame), "fps": float(self.fps),
                "drops": {k: int(v) for k, v in self.drops.items()},
                "drop_permille": {k: float(v) for k, v in self.drop_permille.items()},
                "detect_ms": float(self.detect_ms), "detect_ms_p99": float(self.detect_ms_p99),
                "blob_count": float(self.blob_count),
                "queues": {k: int(v) for k, v in self.queue_depths.items()},
                "temperature_c": None if self.temperature_c is None else float(self.temperature_c),
                "host": self.host, "pid": int(self.pid), "control": self.control_endpoint,
                "backend": self.backend, "error": self.error, "notes": [str(n) for n in self.notes],
                "rec_error": self.recording_error}

    @classmethod
    def _from_wire(cls, h: _Header, buffers: Sequence[memoryview]) -> WorkerStats:
        _need(h.kind, buffers, 0)
        return cls(camera_id=h.string("cam"), seq=h.integer("seq"), time_ns=h.integer("time_ns"),
                   state=h.string("state"), frames=h.integer("frames"), frames_sent=h.integer("frames_sent"),
                   last_frame=h.integer("last_frame"), fps=h.number("fps"), drops=h.mapping("drops", int),
                   drop_permille=h.mapping("drop_permille", (int, float)),
                   detect_ms=h.number("detect_ms"), detect_ms_p99=h.number("detect_ms_p99"),
                   blob_count=h.number("blob_count"), queue_depths=h.mapping("queues", int),
                   temperature_c=h.opt_number("temperature_c"), host=h.string("host", ""), pid=h.integer("pid", 0),
                   control_endpoint=h.string("control", ""), backend=h.string("backend", ""),
                   error=h.string("error", ""), notes=h.strings("notes"), recording_error=h.string("rec_error", ""))


@_register("trigger")
@dataclass(frozen=True, eq=False)
class Trigger(Message):
    """A software trigger from the trigger master: ``number`` counts from 0, ``time_ns`` master wall clock."""

    number: int
    time_ns: int
    fps: float

    def _fields(self) -> dict[str, Any]:
        return {"number": int(self.number), "time_ns": int(self.time_ns), "fps": float(self.fps)}

    @classmethod
    def _from_wire(cls, h: _Header, buffers: Sequence[memoryview]) -> Trigger:
        _need(h.kind, buffers, 0)
        return cls(number=h.integer("number"), time_ns=h.integer("time_ns"), fps=h.number("fps"))


# --------------------------------------------------------------------------------------------------
# Control: server -> worker (REQ -> REP), one reply per request


def _plain(value: Any, path: str) -> Any:
    """Check that control params are plain msgpack data (no objects smuggled through)."""
    if value is None or isinstance(value, bool | int | float | str):
        return value
    if isinstance(value, list | tuple):
        return [_plain(x, f"{path}[{i}]") for i, x in enumerate(value)]
    if isinstance(value, dict):
        if not all(isinstance(k, str) for k in value):
            raise MessageError(f"{path}: map keys must be strings")
        return {k: _plain(x, f"{path}.{k}") for k, x in value.items()}
    raise MessageError(f"{path}: {type(value).__name__} cannot travel on the wire")


@_register("control")
@dataclass(frozen=True, eq=False)
class Control(Message):
    """A command to a worker: configure, start, stop, set_detector, preview, status or shutdown.

    ``params``: configure -> camera settings (exposure_us, gain_db, fps); set_detector -> a detector
    mapping (as in the rig file); preview -> {"max_width": px, "quality": 1-100}.
    """

    command: str
    request_id: int = 0
    camera_id: str = ""             # "" = whichever camera the worker runs
    params: Mapping[str, Any] = field(default_factory=dict)

    def _fields(self) -> dict[str, Any]:
        if self.command not in CONTROL_COMMANDS:
            raise MessageError(f"control: unknown command {self.command!r} (one of {', '.join(CONTROL_COMMANDS)})")
        return {"command": self.command, "request_id": int(self.request_id), "cam": self.camera_id,
                "params": _plain(dict(self.params), "params")}

    @classmethod
    def _from_wire(cls, h: _Header, buffers: Sequence[memoryview]) -> Control:
        _need(h.kind, buffers, 0)
        command = h.string("command")
        if command not in CONTROL_COMMANDS:
            raise FieldError(f"control: unknown command {command!r}")
        return cls(command=command, request_id=h.integer("request_id", 0), camera_id=h.string("cam", ""),
                   params=h.mapping("params"))


# Every message class has the same shape (fields, _fields, _from_wire): one pattern per message kind,
# which duplicates pairs by shape.
@_register("reply")
@dataclass(frozen=True, eq=False)
class ControlReply(Message):
    """The answer to a Control that is not a preview: ok, a human message, optional data."""

    request_id: int
    ok: bool
    message: str = ""
    data: Mapping[str, Any] = field(default_factory=dict)

    def _fields(self) -> dict[str, Any]:
        return {"request_id": int(self.request_id), "ok": bool(self.ok), "message": self.message,
                "data": _plain(dict(self.data), "data")}

    @classmethod
    def _from_wire(cls, h: _Header, buffers: Sequence[memoryview]) -> ControlReply:
        _need(h.kind, buffers, 0)
        return cls(request_id=h.integer("request_id"), ok=h.boolean("ok"), message=h.string("message", ""),
                   data=h.mapping("data"))


@_register("preview")
@dataclass(frozen=True, eq=False)
class PreviewReply(Message):
    """The answer to Control("preview"): the latest frame as JPEG bytes (one raw frame)."""

    request_id: int
    camera_id: str
    frame: int
    width: int                      # px of the JPEG (may be downscaled from the sensor)
    height: int
    jpeg: bytes
    blobs: np.ndarray = field(default_factory=empty_blobs)  # detections of that frame, sensor px

    def _fields(self) -> dict[str, Any]:
        return {"request_id": int(self.request_id), "cam": self.camera_id, "frame": int(self.frame),
                "width": int(self.width), "height": int(self.height), "blobs": array_meta(self.blobs)}

    def _buffers(self) -> list[Any]:
        return [self.jpeg, np.ascontiguousarray(self.blobs).data]

    @classmethod
    def _from_wire(cls, h: _Header, buffers: Sequence[memoryview]) -> PreviewReply:
        _need(h.kind, buffers, 2)
        jpeg = bytes(buffers[0])
        if jpeg[:2] != b"\xff\xd8":
            raise FieldError("preview: payload is not a JPEG")
        blobs = array_from_wire(h.kind, h.raw.get("blobs"), buffers[1], _BLOB_DESCR)
        return cls(request_id=h.integer("request_id"), camera_id=h.string("cam"), frame=h.integer("frame"),
                   width=h.integer("width"), height=h.integer("height"), jpeg=jpeg, blobs=blobs)


def kinds() -> tuple[str, ...]:
    """The registered message kinds (topics)."""
    return tuple(_KINDS)


# --------------------------------------------------------------------------------------------------
# 3D frames: tracker -> clients.  The tracker helper adds its messages here (e.g. a 3D frame with
# (M, 3) mm points as a raw "<f8" buffer via array_meta/array_from_wire, and a scene description),
# each a frozen dataclass decorated with @_register("<kind>").

# Frame3D.flags bits per marker: defined here only; the tracker and the model-aided steps set them.
MARKER_PREDICTED = 1 << 0   # no measurement in this frame: extrapolated across a short gap
MARKER_TWO_CAMERA = 1 << 1  # reconstructed from exactly two cameras (less reliable depth)
MARKER_NEW = 1 << 2         # first frame of this marker id
MARKER_PROVISIONAL = 1 << 3  # identity not final yet: may still change within the tracker's decision lag
MARKER_CORRECTED = 1 << 4   # position pulled onto the actor model's sphere around its joint
MARKER_IDENTIFIED = 1 << 5  # bound to this marker id in this frame by the actor model
MARKER_BRIDGED = 1 << 6     # interpolated across a one-frame glitch or a gap (with MARKER_PREDICTED)

# Frame3D.clock: "device" = every packet's camera clock (a replay: the recorded timestamp_ns),
# "host" = every packet's host wall clock (the camera gives no timestamp), "mixed" = some of each.
EXPOSURE_CLOCKS = ("device", "host", "mixed")


@_register("frame3d")
@dataclass(frozen=True, eq=False)
class Frame3D(Message):
    """One tracked 3D frame (K markers), tracker -> clients (PUB -> SUB).

    Arrays, one raw buffer each: ``ids`` (K,) <i8 stable marker ids, ``xyz`` (K, 3) <f8 mm,
    ``residual`` (K,) <f4 mm (RMS distance to the observing rays; -1 when predicted), ``flags``
    (K,) |u1 (MARKER_*), ``cameras`` (K, B) |u1 bit mask of contributing cameras in rig order
    (``np.packbits(..., bitorder="little")``, B = ceil(C / 8)), and ``labels``, the K labels joined by
    ``\\n`` (ASCII).  ``seq`` increases by one per published frame (PUB drops show as gaps);
    ``description`` is the ``revision`` of the :class:`SceneDescription` the labels belong to.
    Timestamps: ``exposure_ns`` (earliest camera timestamp of the frame, on the clock ``clock`` names:
    ``"device"``, ``"host"`` or ``"mixed"``; see EXPOSURE_CLOCKS), ``received_ns`` (wall clock when the
    frame was complete or its deadline passed), ``published_ns`` (wall clock at send).
    """

    frame: int
    seq: int
    exposure_ns: int
    received_ns: int
    published_ns: int
    ids: np.ndarray
    xyz: np.ndarray
    residual: np.ndarray
    flags: np.ndarray
    cameras: np.ndarray
    labels: tuple[str, ...] = ()
    n_cameras: int = 0              # cameras in the rig (bits used in ``cameras``)
    cameras_reported: int = 0       # cameras whose packet made it into this frame
    description: int = 0
    first_sent_ns: int = 0          # earliest BlobPacket.sent_ns of the frame (latency from the workers)
    clock: str = ""                 # the clock of exposure_ns (EXPOSURE_CLOCKS; "" = not said)

    def _checked(self) -> tuple[np.ndarray, ...]:
        K = int(np.asarray(self.ids).shape[0])
        ids = np.ascontiguousarray(self.ids, dtype="<i8").reshape(K)
        xyz = np.ascontiguousarray(self.xyz, dtype="<f8").reshape(K, 3)
        res = np.ascontiguousarray(self.residual, dtype="<f4").reshape(K)
        flags = np.ascontiguousarray(self.flags, dtype="|u1").reshape(K)
        cams = np.ascontiguousarray(self.cameras, dtype="|u1")
        if cams.ndim != 2 or cams.shape[0] != K:
            raise MessageError(f"frame3d: cameras must be (K, B) packed bits, got shape {cams.shape}")
        if len(self.labels) not in (0, K):
            raise MessageError(f"frame3d: {len(self.labels)} labels for {K} markers")
        return ids, xyz, res, flags, cams

    @cached_property
    def _arrays(self) -> tuple[np.ndarray, ...]:
        """The checked arrays, made once per message (an encode asks twice: fields, buffers)."""
        return self._checked()

    def _fields(self) -> dict[str, Any]:
        ids, xyz, res, flags, cams = self._arrays
        return {"frame": int(self.frame), "seq": int(self.seq), "exposure_ns": int(self.exposure_ns),
                "received_ns": int(self.received_ns), "published_ns": int(self.published_ns),
                "n_cameras": int(self.n_cameras), "cameras_reported": int(self.cameras_reported),
                "description": int(self.description), "first_sent_ns": int(self.first_sent_ns),
                "clock": str(self.clock), "ids": array_meta(ids), "xyz": array_meta(xyz), "residual": array_meta(res),
                "flags": array_meta(flags), "cameras": array_meta(cams)}

    def _buffers(self) -> list[Any]:
        ids, xyz, res, flags, cams = self._arrays
        text = "\n".join(self.labels).encode("ascii")
        return [ids.data, xyz.data, res.data, flags.data, cams.data, text]

    @classmethod
    def _from_wire(cls, h: _Header, buffers: Sequence[memoryview]) -> Frame3D:
        _need(h.kind, buffers, 6)
        ids = array_from_wire(h.kind, h.raw.get("ids"), buffers[0], "<i8")
        xyz = array_from_wire(h.kind, h.raw.get("xyz"), buffers[1], "<f8")
        res = array_from_wire(h.kind, h.raw.get("residual"), buffers[2], "<f4")
        flags = array_from_wire(h.kind, h.raw.get("flags"), buffers[3], "|u1")
        cams = array_from_wire(h.kind, h.raw.get("cameras"), buffers[4], "|u1")
        K = ids.shape[0] if ids.ndim == 1 else -1
        if (ids.ndim != 1 or xyz.shape != (K, 3) or res.shape != (K,) or flags.shape != (K,)
                or cams.ndim != 2 or cams.shape[0] != K):
            raise ArrayError(f"{h.kind}: array shapes do not agree (ids {ids.shape}, xyz {xyz.shape}, "
                               f"residual {res.shape}, flags {flags.shape}, cameras {cams.shape})")
        labels = _ascii_lines(h.kind, buffers[5], "labels", K, "markers")
        return cls(frame=h.integer("frame"), seq=h.integer("seq"), exposure_ns=h.integer("exposure_ns"),
                   received_ns=h.integer("received_ns"), published_ns=h.integer("published_ns"),
                   ids=ids, xyz=xyz, residual=res, flags=flags, cameras=cams, labels=labels,
                   n_cameras=h.integer("n_cameras", 0), cameras_reported=h.integer("cameras_reported", 0),
                   description=h.integer("description", 0), first_sent_ns=h.integer("first_sent_ns", 0),
                   clock=h.string("clock", ""))

    def camera_mask(self) -> np.ndarray:
        """(K, C) bool: which rig cameras contributed to each marker."""
        bits = np.unpackbits(self.cameras, axis=1, bitorder="little")
        return bits[:, : self.n_cameras].astype(bool)


@_register("scene")
@dataclass(frozen=True, eq=False)
class SceneDescription(Message):
    """What the 3D frames refer to (sent when it changes and about once a second, for late joiners).

    ``revision`` increases with every change; ``cameras`` the rig's camera ids (the bit order of
    Frame3D.cameras); ``markers`` maps marker id (as a string) -> label; ``models`` lists marker
    sets / skeletons as plain maps (``{"name", "kind", "labels", ...}``), empty without a model.
    """

    revision: int
    rig: str
    fps: float
    cameras: tuple[str, ...]
    markers: Mapping[str, str] = field(default_factory=dict)
    models: tuple[Mapping[str, Any], ...] = ()
    units: str = "mm"

    def _fields(self) -> dict[str, Any]:
        return {"revision": int(self.revision), "rig": self.rig, "fps": float(self.fps),
                "cameras": [str(c) for c in self.cameras],
                "markers": {str(k): str(v) for k, v in self.markers.items()},
                "models": _plain([dict(m) for m in self.models], "models"), "units": self.units}

    @classmethod
    def _from_wire(cls, h: _Header, buffers: Sequence[memoryview]) -> SceneDescription:
        _need(h.kind, buffers, 0)
        cams = h.raw.get("cameras", [])
        models = h.raw.get("models", [])
        markers = h.mapping("markers")
        if not isinstance(cams, list) or not all(isinstance(c, str) for c in cams):
            raise FieldError(f"{h.kind}.cameras: expected a list of strings")
        if not isinstance(models, list) or not all(isinstance(m, dict) for m in models):
            raise FieldError(f"{h.kind}.models: expected a list of maps")
        if not all(isinstance(v, str) for v in markers.values()):
            raise FieldError(f"{h.kind}.markers: expected labels (strings)")
        return cls(revision=h.integer("revision"), rig=h.string("rig", ""), fps=h.number("fps"),
                   cameras=tuple(cams), markers=markers, models=tuple(models), units=h.string("units", "mm"))


@_register("pose")
@dataclass(frozen=True, eq=False)
class Pose(Message):
    """The fitted skeleton of one 3D frame, tracker -> clients (PUB, topic ``pose``), sent right after
    the frame's :class:`Frame3D` when the tracker runs with an actor model.

    Arrays, one raw buffer each: ``joints`` (J, 3) <f8 mm world joint positions (NaN = not fitted
    yet), ``parents`` (J,) <i8 parent joint index (-1 = root); ``names`` the J joint names joined by
    ``\\n`` (ASCII).  ``frame`` / ``seq`` are those of the Frame3D it belongs to; ``skeleton`` the
    skeleton's name.
    """

    frame: int
    seq: int
    joints: np.ndarray
    parents: np.ndarray
    names: tuple[str, ...] = ()
    skeleton: str = ""

    def _checked(self) -> tuple[np.ndarray, np.ndarray]:
        J = int(np.asarray(self.parents).shape[0])
        joints = np.ascontiguousarray(self.joints, dtype="<f8").reshape(J, 3)
        parents = np.ascontiguousarray(self.parents, dtype="<i8").reshape(J)
        if len(self.names) not in (0, J):
            raise MessageError(f"pose: {len(self.names)} names for {J} joints")
        return joints, parents

    def _fields(self) -> dict[str, Any]:
        joints, parents = self._checked()
        return {"frame": int(self.frame), "seq": int(self.seq), "skeleton": self.skeleton,
                "joints": array_meta(joints), "parents": array_meta(parents)}

    def _buffers(self) -> list[Any]:
        joints, parents = self._checked()
        return [joints.data, parents.data, "\n".join(self.names).encode("ascii")]

    @classmethod
    def _from_wire(cls, h: _Header, buffers: Sequence[memoryview]) -> Pose:
        _need(h.kind, buffers, 3)
        joints = array_from_wire(h.kind, h.raw.get("joints"), buffers[0], "<f8")
        parents = array_from_wire(h.kind, h.raw.get("parents"), buffers[1], "<i8")
        J = parents.shape[0] if parents.ndim == 1 else -1
        if parents.ndim != 1 or joints.shape != (J, 3):
            raise ArrayError(f"{h.kind}: array shapes do not agree (joints {joints.shape}, parents {parents.shape})")
        if np.any((parents < -1) | (parents >= J)):
            raise FieldError(f"{h.kind}: parent index out of range")
        names = _ascii_lines(h.kind, buffers[2], "names", J, "joints")
        return cls(frame=h.integer("frame"), seq=h.integer("seq"), joints=joints, parents=parents, names=names,
                   skeleton=h.string("skeleton", ""))


@_register("rigid")
@dataclass(frozen=True, eq=False)
class RigidBody(Message):
    """The 6-DoF pose of one rigid body (a prop, a tool) in one 3D frame, tracker -> clients (PUB,
    topic ``rigid``), one per body of the actor model, sent right after the frame's :class:`Frame3D`.

    Header only: ``name`` the body's name in the model, ``frame`` / ``seq`` those of the Frame3D,
    ``tracked`` whether a pose was found (3 or more of its markers seen), ``position`` [x, y, z] mm
    world (the body frame's origin: its markers' centroid in the model), ``quaternion`` [w, x, y, z]
    unit, body -> world, ``residual`` mm RMS of the markers used, ``markers`` how many were used.
    Untracked: position and quaternion are NaN, residual NaN.
    """

    frame: int
    seq: int
    name: str
    position: tuple[float, float, float]
    quaternion: tuple[float, float, float, float]
    residual: float
    markers: int
    tracked: bool

    def _fields(self) -> dict[str, Any]:
        return {"frame": int(self.frame), "seq": int(self.seq), "name": str(self.name),
                "tracked": bool(self.tracked), "position": [float(x) for x in self.position],
                "quaternion": [float(x) for x in self.quaternion], "residual": float(self.residual),
                "markers": int(self.markers)}

    @classmethod
    def _from_wire(cls, h: _Header, buffers: Sequence[memoryview]) -> RigidBody:
        _need(h.kind, buffers, 0)

        def vec(key: str, n: int) -> tuple[float, ...]:
            val = h.raw.get(key)
            if (not isinstance(val, list) or len(val) != n
                    or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in val)):
                raise MessageError(f"{h.kind}.{key}: expected {n} numbers")
            return tuple(float(x) for x in val)

        p, q = vec("position", 3), vec("quaternion", 4)
        return cls(frame=h.integer("frame"), seq=h.integer("seq"), name=h.string("name"),
                   position=(p[0], p[1], p[2]), quaternion=(q[0], q[1], q[2], q[3]),
                   residual=h.number("residual"), markers=h.integer("markers"), tracked=h.boolean("tracked"))
