"""The wire: round trips of every message, and every kind of malformed input rejected and counted."""

from __future__ import annotations

import math
import time

import msgpack
import numpy as np
import pytest
import zmq
from cagecap.core import errors, wire
from cagecap.core.blobs import BLOB_DTYPE, empty_blobs, make_blobs
from cagecap.core.errors import MessageError

pytestmark = pytest.mark.timeout(30)


def _blobs(n: int) -> np.ndarray:
    rng = np.random.default_rng(n)
    return make_blobs(rng.uniform(0, 1280, n), rng.uniform(0, 1024, n), area=rng.uniform(2, 50, n),
                      peak=rng.uniform(60, 255, n), mean=rng.uniform(60, 200, n), roundness=rng.uniform(0.5, 1, n))


def _packet(n: int = 5, **kw) -> wire.BlobPacket:
    fields = dict(camera_id="cam3", frame=123456, trigger=123456, device_timestamp_ns=-1,
                  host_timestamp_ns=1_797_000_000_123_456_789, exposure_us=math.nan, detect_us=812.5,
                  flags=wire.FLAG_TRIGGER_EMULATED | wire.FLAG_GAP_BEFORE, blobs=_blobs(n), sent_ns=42)
    fields.update(kw)
    return wire.BlobPacket(**fields)


@pytest.mark.parametrize("n", [0, 1, 37])
def test_blob_packet_round_trip_bit_exact(n: int) -> None:
    p = _packet(n)
    frames = wire.encode(p)
    assert frames[0] == b"blobs" and len(frames) == 3
    assert bytes(frames[2]) == p.blobs.tobytes()  # one raw buffer, 36 bytes per blob
    assert len(bytes(frames[2])) == BLOB_DTYPE.itemsize * n == 36 * n
    q = wire.decode([bytes(f) for f in frames])
    assert isinstance(q, wire.BlobPacket)
    for f in ("camera_id", "frame", "trigger", "device_timestamp_ns", "host_timestamp_ns", "detect_us", "flags",
              "sent_ns"):
        assert getattr(q, f) == getattr(p, f), f
    assert math.isnan(q.exposure_us)
    assert q.blobs.dtype == BLOB_DTYPE and q.blobs.shape == (n,)
    assert q.blobs.tobytes() == p.blobs.tobytes()


def test_header_is_small() -> None:
    assert len(wire.encode(_packet(0))[1]) < 256


def test_other_messages_round_trip() -> None:
    stats = wire.WorkerStats(camera_id="red", seq=7, time_ns=time.time_ns(), state="running", frames=1000,
                             frames_sent=990, last_frame=1003, fps=99.5,
                             drops={"device": 3, "host": 1, "detect": 2, "network": 10},
                             drop_permille={"device": 10.0, "host": 0.0, "detect": 0.0, "network": 0.5},
                             detect_ms=0.9, detect_ms_p99=1.7, blob_count=31.5, queue_depths={"frames": 2},
                             temperature_c=41.5, host="h", pid=12, control_endpoint="tcp://h:1", backend="genicam",
                             notes=("the device has no ExposureTime node",))
    jpeg = b"\xff\xd8\xff\xe0" + bytes(100)
    msgs = [stats, wire.Trigger(number=5, time_ns=123, fps=120.0),
            wire.Control("set_detector", request_id=3, camera_id="red", params={"threshold": 80, "masks": [[1, 2]]}),
            wire.ControlReply(3, True, "ok", {"exposure_us": "ok"}),
            wire.PreviewReply(3, "red", 17, 320, 256, jpeg, _blobs(3))]
    for m in msgs:
        back = wire.decode(wire.encode(m))
        assert type(back) is type(m)
        for name in m.__dataclass_fields__:
            a, b = getattr(m, name), getattr(back, name)
            if isinstance(a, np.ndarray):
                assert a.tobytes() == b.tobytes()
            else:
                assert a == b, name


def _mutated_header(**changes) -> list[bytes]:
    frames = [bytes(f) for f in wire.encode(_packet(2))]
    head = msgpack.unpackb(frames[1])
    head.update(changes)
    for k, v in list(head.items()):
        if v is _DELETE:
            del head[k]
    frames[1] = msgpack.packb(head)
    return frames


_DELETE = object()
GOOD = [bytes(f) for f in wire.encode(_packet(2))]

MALFORMED = {
    "empty": [],
    "one frame": [b"blobs"],
    "header not msgpack": [b"blobs", b"\xc1\xc1\xc1", GOOD[2]],
    "header not a map": [b"blobs", msgpack.packb([1, 2]), GOOD[2]],
    "topic mismatch": [b"stats"] + GOOD[1:],
    "topic not ascii": [b"\xff\xfe"] + GOOD[1:],
    "unknown kind": [b"frobnicate", msgpack.packb({"v": 1, "kind": "frobnicate"})],
    "missing blob buffer": GOOD[:2],
    "extra frame": GOOD + [b"x"],
    "truncated blobs": GOOD[:2] + [GOOD[2][:-1]],
    "frame is a string": _mutated_header(frame="12"),
    "frame is a bool": _mutated_header(frame=True),
    "missing camera": _mutated_header(cam=_DELETE),
    "wrong dtype": _mutated_header(blobs={"dtype": "<f8", "shape": [10]}),
    "negative shape": _mutated_header(blobs={"dtype": [list(x) for x in BLOB_DTYPE.descr], "shape": [-2]}),
    "shape lies": _mutated_header(blobs={"dtype": [list(x) for x in BLOB_DTYPE.descr], "shape": [3]}),
    "2-D blobs": _mutated_header(blobs={"dtype": [list(x) for x in BLOB_DTYPE.descr], "shape": [1, 2]}),
    "bad control command": [b"control", msgpack.packb({"v": 1, "kind": "control", "command": "rm -rf"})],
    "stats drops not numbers": [b"stats", msgpack.packb({"v": 1, "kind": "stats", "cam": "a", "seq": 1,
                                                         "drops": {"device": "x"}})],
    "preview not jpeg": [b"preview", msgpack.packb({"v": 1, "kind": "preview", "request_id": 1, "cam": "a",
                                                    "frame": 1, "width": 1, "height": 1,
                                                    "blobs": wire.array_meta(empty_blobs())}), b"GIF89a", b""],
}


@pytest.mark.parametrize("name", sorted(MALFORMED))
def test_malformed_raises_message_error(name: str) -> None:
    with pytest.raises(MessageError):
        wire.decode(MALFORMED[name])


ERROR_TYPE = {
    "empty": errors.FramingError, "one frame": errors.FramingError,
    "header not msgpack": errors.FramingError, "header not a map": errors.FramingError,
    "topic mismatch": errors.FramingError, "topic not ascii": errors.FramingError,
    "unknown kind": errors.UnknownKindError, "missing blob buffer": errors.FramingError,
    "extra frame": errors.FramingError, "truncated blobs": errors.ArrayError,
    "frame is a string": errors.FieldError, "frame is a bool": errors.FieldError,
    "missing camera": errors.FieldError, "wrong dtype": errors.ArrayError, "negative shape": errors.ArrayError,
    "shape lies": errors.ArrayError, "2-D blobs": errors.ArrayError, "bad control command": errors.FieldError,
    "stats drops not numbers": errors.FieldError, "preview not jpeg": errors.FieldError,
}


@pytest.mark.parametrize("name", sorted(MALFORMED))
def test_malformed_raises_a_typed_message_error(name: str) -> None:
    """Each cause has its own MessageError subclass, so receivers branch on the type, not the text."""
    with pytest.raises(ERROR_TYPE[name]):
        wire.decode(MALFORMED[name])
    with pytest.raises(errors.WireVersionError):
        wire.decode(_mutated_header(v=2))


def test_wrong_version_is_rejected_and_counted_separately() -> None:
    dec = wire.SafeDecoder()
    assert dec(_mutated_header(v=2)) is None
    assert dec.wrong_version == 1 and dec.malformed == 0
    assert "version" in dec.last_error


def test_no_pickle_on_the_wire() -> None:
    import pickle

    with pytest.raises(MessageError):
        wire.decode([b"blobs", pickle.dumps({"v": 1, "kind": "blobs"}), b""])
    with pytest.raises(MessageError):
        wire.encode(wire.Control("configure", params={"x": object()}))


def test_receiver_counts_bad_messages_and_keeps_going(zctx: zmq.Context) -> None:
    """A real PUSH/PULL pair: good packets interleaved with every malformed kind."""
    pull = zctx.socket(zmq.PULL)
    pull.setsockopt(zmq.LINGER, 0)
    port = pull.bind_to_random_port("tcp://127.0.0.1")
    push = zctx.socket(zmq.PUSH)
    push.setsockopt(zmq.LINGER, 0)
    push.connect(f"tcp://127.0.0.1:{port}")
    try:
        bad = [m for m in MALFORMED.values() if m]  # ZeroMQ cannot send an empty multipart
        sent_good = 0
        for i, m in enumerate(bad):
            push.send_multipart(m)
            push.send_multipart(wire.encode(_packet(i % 4, frame=i)))
            sent_good += 1
        push.send_multipart(_mutated_header(v=99))
        dec = wire.SafeDecoder()
        good = []
        for _ in range(len(bad) + sent_good + 1):
            assert pull.poll(2000)
            msg = dec(pull.recv_multipart(copy=False))
            if msg is not None:
                good.append(msg)
        assert [p.frame for p in good] == list(range(len(bad)))
        assert dec.malformed == len(bad) and dec.wrong_version == 1
    finally:
        push.close(0)
        pull.close(0)


def test_a_signalling_nan_radius_is_counted_as_non_finite_without_a_warning() -> None:
    """A hostile packet whose float32 radius is a signalling NaN (a bit pattern a fuzzer or a stranger can
    send): the decoder counts it as non-finite and raises no floating-point warning on the way."""
    import warnings

    blobs = np.zeros(3, dtype=wire.BLOB_DTYPE)
    blobs["x"], blobs["y"] = [1.0, 2.0, 3.0], [4.0, 5.0, 6.0]
    radius = blobs["radius"].view(np.uint32)
    radius[1] = 0x7F800001  # signalling NaN
    dec = wire.SafeDecoder()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert dec(wire.encode(_packet(blobs=blobs))) is None
    assert dec.malformed == 1 and dec.reasons == {"non_finite": 1}, dec.reasons


_ODD_VALUES = (None, True, False, 0, -1, -2, 1, 2**32 - 1, 2**32, 2**53 - 1, 2**53, 2**63 - 1, 2**63, 2**64 - 1,
               -(2**63), 0.0, -0.0, 1.5, math.nan, math.inf, -math.inf, 1e308, "", "cam3", b"x", [], [1], {})


def _decode_checked(frames: list[bytes], monkeypatch: pytest.MonkeyPatch) -> object:
    """The packet (as its fields) or the rejection reason, by the checked getters alone."""
    with monkeypatch.context() as m:
        m.setattr(wire, "_fast_packet", lambda raw, buf: None)
        return _outcome(frames)


def _outcome(frames: list[bytes]) -> object:
    try:
        p = wire.decode(frames)
    except MessageError as exc:
        return wire.reject_reason(exc)
    assert isinstance(p, wire.BlobPacket)
    d = dict(p.__dict__)
    blobs = d.pop("blobs")
    return {k: (type(v), "nan" if isinstance(v, float) and math.isnan(v) else v) for k, v in d.items()}, \
        blobs.dtype, blobs.tobytes()


def test_fast_packet_decode_accepts_and_rejects_exactly_as_the_checked_getters(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Generated headers (every field replaced by odd values, dropped, extra keys, wrong shapes and
    dtypes) and blobs (NaN, inf, signalling NaN, huge x): the fast path gives the same packet or the
    same rejection reason as the checked path, case by case."""
    clean = [bytes(f) for f in wire.encode(_packet(5))]
    assert wire._fast_packet(msgpack.unpackb(clean[1]), memoryview(clean[2])) is not None  # the fast path serves
    rng = np.random.default_rng(1818)
    keys = ("cam", "frame", "trigger", "dev_ns", "host_ns", "exposure_us", "detect_us", "flags", "sent_ns", "blobs")
    accepted = rejected = 0
    for case in range(3000):
        p = _packet(int(rng.integers(0, 8)))
        head = msgpack.unpackb(wire.encode(p)[1])
        buf = bytearray(p.blobs.tobytes())
        for _ in range(int(rng.integers(0, 3))):
            k = keys[int(rng.integers(len(keys)))]
            r = rng.random()
            if r < 0.15:
                head.pop(k, None)
            elif k == "blobs" and r < 0.6 and isinstance(head.get("blobs"), dict):
                meta = dict(head["blobs"])
                choice = int(rng.integers(5))
                if choice == 0:
                    meta["shape"] = [meta["shape"][0] + int(rng.integers(-1, 2))]
                elif choice == 1:
                    meta["shape"] = [meta["shape"][0], 1]
                elif choice == 2:
                    meta["dtype"] = "<f8"
                elif choice == 3:
                    meta["extra"] = 1
                else:
                    meta["shape"] = [True] if meta["shape"] == [1] else meta["shape"]
                head["blobs"] = meta
            else:
                head[k] = _ODD_VALUES[int(rng.integers(len(_ODD_VALUES)))]
        if buf and rng.random() < 0.3:  # a non-finite or huge coordinate
            b = np.frombuffer(buf, BLOB_DTYPE).copy()
            field = ("x", "y", "radius", "area")[int(rng.integers(4))]
            v = (math.nan, math.inf, -math.inf, 1e306 if field in ("x", "y") else 3e38)[int(rng.integers(4))]
            b[field][int(rng.integers(b.size))] = v
            buf = bytearray(b.tobytes())
            if field == "radius" and rng.random() < 0.3:  # a signalling NaN radius
                buf[32:36] = np.array([0x7F800001], "<u4").tobytes()
        frames = [b"blobs", msgpack.packb(head, use_bin_type=True), bytes(buf)]
        fast = _outcome(frames)
        assert fast == _decode_checked(frames, monkeypatch), (case, head)
        accepted += not isinstance(fast, str)
        rejected += isinstance(fast, str)
    assert accepted > 300 and rejected > 300  # both sides of the tests were exercised
