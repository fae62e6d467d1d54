"""The wire rejects what a receiver cannot represent: integer ranges and non-finite coordinates, by reason."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from cagecap.core import wire
from cagecap.core.blobs import make_blobs
from cagecap.core.errors import NonFiniteError, RangeError


def _pkt(**kw: object) -> list[bytes]:
    blobs = make_blobs(np.array([10.0, 20.0]), np.array([5.0, 6.0]), radius=np.array([1.0, 1.0]))
    frames = [bytes(f) for f in wire.encode(wire.BlobPacket("c0", 7, 7, -1, 1, 100.0, 5.0, 0, blobs))]
    head = msgpack.unpackb(frames[1])
    head.update(kw)
    frames[1] = msgpack.packb(head)
    return frames


@pytest.mark.parametrize("field,value", [("frame", 2**63 - 1), ("frame", 2**64 - 1), ("frame", -1),
                                         ("frame", 2**53), ("trigger", -2), ("flags", 2**32), ("dev_ns", -7),
                                         ("sent_ns", 2**64 - 1), ("host_ns", -(2**63))])
def test_integers_out_of_range_are_rejected(field: str, value: int) -> None:
    with pytest.raises(RangeError, match=field):
        wire.decode(_pkt(**{field: value}))
    dec = wire.SafeDecoder()
    assert dec(_pkt(**{field: value})) is None and dec.reasons == {"out_of_range": 1}


def test_in_range_extremes_decode() -> None:
    msg = wire.decode(_pkt(frame=2**53 - 1, trigger=-1, flags=2**32 - 1, dev_ns=2**63 - 1, exposure_us=math.nan))
    assert isinstance(msg, wire.BlobPacket) and msg.frame == 2**53 - 1 and math.isnan(msg.exposure_us)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_blobs_and_timings_are_rejected(bad: float) -> None:
    frames = _pkt()
    blobs = np.frombuffer(frames[2], dtype=wire.BLOB_DTYPE).copy()
    blobs["y"][1] = bad
    frames[2] = blobs.tobytes()
    dec = wire.SafeDecoder()
    assert dec(frames) is None and dec.reasons == {"non_finite": 1}
    with pytest.raises(NonFiniteError):
        wire.decode(_pkt(detect_us=bad))
    if not math.isnan(bad):  # NaN exposure means "unknown"; inf is not a duration
        with pytest.raises(NonFiniteError):
            wire.decode(_pkt(exposure_us=bad))
