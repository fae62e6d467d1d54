"""BlobSet: several cameras' packets of one host in one wire message -- round trip, typed rejections, fuzz."""

from __future__ import annotations

import math
import os
import time

import msgpack
import numpy as np
import pytest
from cagecap.core import wire
from cagecap.core.blobs import BLOB_DTYPE, make_blobs
from cagecap.core.errors import ArrayError, FieldError, NonFiniteError, RangeError
from cagecap.core.wire_fuzz import Fuzzer, expected


def _packets(rng: np.random.Generator, n_cams: int, frame: int = 77) -> list[wire.BlobPacket]:
    out = []
    for k in range(n_cams):
        n = int(rng.integers(0, 12))  # zero blobs is legal for any camera
        blobs = make_blobs(rng.uniform(0, 1280, n), rng.uniform(0, 1024, n), area=rng.uniform(1, 30, n),
                           peak=rng.uniform(0, 255, n), roundness=rng.uniform(0, 1, n))
        out.append(wire.BlobPacket(f"cam{k}", frame, frame if k % 2 else -1, int(rng.integers(-1, 2**62)),
                                   time.time_ns() + k, math.nan if k == 1 else float(rng.uniform(50, 900)),
                                   float(rng.uniform(0, 900)), int(rng.integers(0, 64)), blobs))
    return out


def _set_frames(**changes: object) -> list[bytes]:
    rng = np.random.default_rng(3)
    frames = [bytes(f) for f in wire.encode(wire.BlobSet.of(_packets(rng, 3), sent_ns=5))]
    head = msgpack.unpackb(frames[1])
    for k, v in changes.items():
        if v is _DELETE:
            head.pop(k)
        else:
            head[k] = v
    frames[1] = msgpack.packb(head)
    return frames


_DELETE = object()


@pytest.mark.parametrize("n_cams", [1, 3, 8, 16])
def test_round_trip_splits_into_the_packets_bit_exact(n_cams: int) -> None:
    seed = int.from_bytes(os.urandom(4), "little")
    rng = np.random.default_rng(seed)
    pkts = _packets(rng, n_cams)
    msg = wire.decode(wire.encode(wire.BlobSet.of(pkts, sent_ns=123)))
    assert isinstance(msg, wire.BlobSet) and msg.camera_ids == tuple(p.camera_id for p in pkts)
    back = wire.blob_packets(msg)
    assert len(back) == n_cams, seed
    for a, b in zip(pkts, back):
        for name in a.__dataclass_fields__:
            va, vb = getattr(a, name), getattr(b, name)
            if name == "blobs":
                assert vb.dtype == BLOB_DTYPE and va.tobytes() == vb.tobytes(), seed
            elif name == "sent_ns":
                assert vb == 123
            elif isinstance(va, float) and math.isnan(va):
                assert math.isnan(vb)
            else:
                assert va == vb, (seed, name)
    # one message instead of n: the blob dtype described once, tens of header bytes per camera
    single = sum(len(wire.encode(p)[1]) for p in pkts)
    assert len(wire.encode(msg)[1]) < (1.2 * single if n_cams == 1 else 0.6 * single)


def test_a_plain_packet_is_its_own_camera_packet() -> None:
    pkt = _packets(np.random.default_rng(1), 1)[0]
    assert wire.blob_packets(pkt) == (pkt,) and wire.blob_packets(None) == ()
    assert wire.blob_packets(wire.Trigger(1, 2, 100.0)) == ()


CASES = {
    "no cameras": (dict(cams=[], counts=[], frame=[], trigger=[], dev_ns=[], host_ns=[], exposure_us=[],
                        detect_us=[], flags=[]), FieldError, "field"),
    "a camera twice": (dict(cams=["cam0", "cam0", "cam2"]), FieldError, "field"),
    "cams not strings": (dict(cams=["cam0", 1, "cam2"]), FieldError, "field"),
    "a list too short": (dict(frame=[77, 77]), FieldError, "field"),
    "a scalar for a list": (dict(host_ns=5), FieldError, "field"),
    "frame as a string": (dict(frame=[77, "77", 77]), FieldError, "field"),
    "a bool for an int": (dict(flags=[0, True, 0]), FieldError, "field"),
    "a frame out of range": (dict(frame=[77, 2**53, 77]), RangeError, "out_of_range"),
    "a negative count": (dict(counts=[-1, 0, 0]), RangeError, "out_of_range"),
    "trigger below -1": (dict(trigger=[-2, 0, 0]), RangeError, "out_of_range"),
    "flags beyond 32 bits": (dict(flags=[0, 0, 2**32]), RangeError, "out_of_range"),
    "detect_us NaN": (dict(detect_us=[1.0, math.nan, 1.0]), NonFiniteError, "non_finite"),
    "exposure_us inf": (dict(exposure_us=[math.inf, 1.0, 1.0]), NonFiniteError, "non_finite"),
    "counts disagree with the blobs": (dict(counts=[0, 0, 0]), ArrayError, "array"),
    "missing counts": (dict(counts=_DELETE), FieldError, "field"),
    "missing sent_ns is fine": (dict(sent_ns=_DELETE), None, None),
}


@pytest.mark.parametrize("name", list(CASES))
def test_malformed_sets_raise_typed_errors_and_are_counted(name: str) -> None:
    changes, err, reason = CASES[name]
    frames = _set_frames(**changes)
    if err is None:
        assert isinstance(wire.decode(frames), wire.BlobSet)
        return
    with pytest.raises(err):
        wire.decode(frames)
    dec = wire.SafeDecoder()
    assert dec(frames) is None and dec.reasons == {reason: 1} and dec.malformed == 1


def test_non_finite_blob_rejects_the_whole_set() -> None:
    frames = _set_frames()
    blobs = np.frombuffer(frames[2], dtype=BLOB_DTYPE).copy()
    assert blobs.size
    blobs["x"][-1] = math.nan
    frames[2] = blobs.tobytes()
    dec = wire.SafeDecoder()
    assert dec(frames) is None and dec.reasons == {"non_finite": 1}


def test_sender_side_checks() -> None:
    pkts = _packets(np.random.default_rng(2), 2)
    good = wire.BlobSet.of(pkts)
    with pytest.raises(wire.MessageError, match="disagree"):
        wire.encode(wire.BlobSet(**{**{f: getattr(good, f) for f in good.__dataclass_fields__}, "counts": (0,)}))
    with pytest.raises(wire.MessageError, match="BLOB_DTYPE"):
        wire.encode(wire.BlobSet(**{**{f: getattr(good, f) for f in good.__dataclass_fields__},
                                    "blobs": np.zeros(3)}))


def test_fuzzed_sets_are_classified_as_the_decoder_counts_them() -> None:
    """Thousands of hostile variants of sets: decode never raises anything but a MessageError, and the
    SafeDecoder's bucket is the one wire_fuzz.expected names."""
    seed = int.from_bytes(os.urandom(4), "little")
    rng = np.random.default_rng(seed)
    fuzz = Fuzzer(seed)
    templates = [wire.BlobSet.of(_packets(rng, int(rng.integers(1, 9)), frame=f), sent_ns=f) for f in range(20)]
    dec = wire.SafeDecoder()
    kinds: dict[str, int] = {}
    for _ in range(3000):
        msg = fuzz.message(templates[int(rng.integers(0, len(templates)))])
        kind = expected(msg)
        kinds[kind] = kinds.get(kind, 0) + 1
        before = dict(dec.reasons)
        out = dec(msg)
        if kind == "decodes":
            assert out is not None and wire.blob_packets(out), seed
        else:
            assert out is None and dec.reasons[kind] == before.get(kind, 0) + 1, (seed, kind)
    assert kinds.get("decodes", 0) > 100 and kinds.get("out_of_range", 0) > 20 and kinds.get("framing", 0) > 20, kinds


def _outcome(frames: list[bytes]) -> object:
    """The decoded set (its fields, NaN as a word, the blobs as bytes) or the rejection reason."""
    try:
        s = wire.decode(frames)
    except wire.MessageError as exc:
        return wire.reject_reason(exc)
    d = dict(s.__dict__)
    blobs = d.pop("blobs")
    return ({k: (type(v), tuple((type(x), "nan" if isinstance(x, float) and math.isnan(x) else x) for x in v)
                 if isinstance(v, tuple) else v) for k, v in d.items()}, blobs.dtype, blobs.tobytes())


_ODD = (None, True, 0, -1, -2, 2**32, 2**53, 2**63 - 1, 2**63, 2**64 - 1, -(2**63), 0.0, 1.5, math.nan, math.inf,
        -math.inf, 1e308, "", "cam0", [], {})


def test_fast_set_decode_accepts_and_rejects_exactly_as_the_checked_getters(monkeypatch: pytest.MonkeyPatch) -> None:
    """Generated sets with one or two per-camera values (or whole columns, the shape, the dtype, a camera
    id) replaced by odd values, non-finite or huge blobs, and the wire fuzzer's messages: the fast
    path gives the same set or the same rejection reason as the checked getters, case by case."""
    rng = np.random.default_rng(1819)
    fuzz = Fuzzer(1819)
    cols = ("cams", "frame", "trigger", "dev_ns", "host_ns", "exposure_us", "detect_us", "flags", "counts")
    accepted = rejected = 0
    good = [bytes(f) for f in wire.encode(wire.BlobSet.of(_packets(rng, 3)))]
    assert wire._fast_set(msgpack.unpackb(good[1]), memoryview(good[2])) is not None  # the fast path serves
    for case in range(3000):
        st = wire.BlobSet.of(_packets(rng, int(rng.integers(1, 9))), sent_ns=int(rng.integers(0, 2**40)))
        if case % 4 == 3:
            frames = fuzz.message(st)
        else:
            frames = [bytes(f) for f in wire.encode(st)]
            head = msgpack.unpackb(frames[1])
            for _ in range(int(rng.integers(0, 3))):
                r, odd = rng.random(), _ODD[int(rng.integers(len(_ODD)))]
                if r < 0.6:
                    col = head.get(cols[int(rng.integers(len(cols)))])
                    if isinstance(col, list) and col:
                        col[int(rng.integers(len(col)))] = odd
                elif r < 0.75:
                    head[cols[int(rng.integers(len(cols)))]] = odd
                elif r < 0.85:
                    head.pop(("sent_ns", "counts", "cams")[int(rng.integers(3))], None)
                elif isinstance(head.get("blobs"), dict):
                    meta = dict(head["blobs"])
                    meta[("shape", "dtype", "extra")[int(rng.integers(3))]] = (
                        [True] if meta["shape"] == [1] and rng.random() < 0.5 else odd)
                    head["blobs"] = meta
            frames[1] = msgpack.packb(head, use_bin_type=True)
            if st.blobs.size and rng.random() < 0.3:
                b = st.blobs.copy()
                field = ("x", "y", "radius", "area")[int(rng.integers(4))]
                b[field][int(rng.integers(b.size))] = (math.nan, math.inf, 1e306 if field in "xy" else 3e38)[
                    int(rng.integers(3))]
                frames[2] = b.tobytes()
        fast = _outcome(frames)
        with monkeypatch.context() as m:
            m.setattr(wire, "_fast_set", lambda raw, buf: None)
            assert fast == _outcome(frames), (case, frames[1])
        accepted += not isinstance(fast, str)
        rejected += isinstance(fast, str)
    assert accepted > 300 and rejected > 300, (accepted, rejected)
