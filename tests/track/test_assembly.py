"""Frame assembly: complete frames, deadlines, late packets, dead cameras, free run, replay mode."""

from __future__ import annotations

import math

from cagecap.core.wire import BlobPacket
from cagecap.track.assembly import FrameAssembler

MS = 1_000_000


def pkt(cam: str, frame: int, ts_ns: int = -1) -> BlobPacket:
    return BlobPacket(camera_id=cam, frame=frame, trigger=frame, device_timestamp_ns=ts_ns,
                      host_timestamp_ns=max(ts_ns, 0), exposure_us=float("nan"), detect_us=0.0, flags=0)


CAMS = ["a", "b", "c"]


def test_a_frame_is_out_when_every_camera_reported():
    asm = FrameAssembler(CAMS, fps=100)
    asm.add(pkt("a", 5), 0)
    asm.add(pkt("b", 5), 1 * MS)
    assert asm.pop_ready(2 * MS) == []
    asm.add(pkt("c", 5), 3 * MS)
    (fr,) = asm.pop_ready(3 * MS)
    assert fr.frame == 5 and fr.complete and fr.cameras_reported == 3


def test_deadline_closes_an_incomplete_frame_and_late_packets_are_counted():
    asm = FrameAssembler(CAMS, fps=100, deadline_periods=2.0)
    asm.add(pkt("a", 1), 0)
    asm.add(pkt("b", 1), 0)
    assert asm.next_deadline_ns() == 20 * MS
    assert asm.pop_ready(19 * MS) == []
    (fr,) = asm.pop_ready(20 * MS)
    assert not fr.complete and fr.packets[2] is None
    asm.add(pkt("c", 1), 25 * MS)  # too late
    assert asm.counters["c"].late == 1 and asm.counters["c"].missing == 1
    assert asm.counters["a"].received == 1


def test_frames_come_out_in_order():
    asm = FrameAssembler(CAMS, fps=100)
    for f in (3, 2):
        for c in CAMS:
            asm.add(pkt(c, f), 0)
    assert [fr.frame for fr in asm.pop_ready(0)] == [2, 3]


def test_a_dead_camera_does_not_stall_the_others_and_comes_back():
    asm = FrameAssembler(CAMS, fps=100, deadline_periods=2.0, dead_after_frames=3)
    t = 0
    waits = []
    for f in range(10):
        asm.add(pkt("a", f), t)
        asm.add(pkt("b", f), t)
        out = asm.pop_ready(t)
        if not out:  # camera c is still waited for: the deadline closes the frame
            t += 20 * MS
            out = asm.pop_ready(t)
            waits.append(f)
        assert [fr.frame for fr in out] == [f]
        t += 10 * MS
    assert waits == [0, 1, 2]  # after 3 missing frames c is dead: no more waiting
    assert asm.counters["c"].dead and asm.counters["c"].missing == 10
    asm.add(pkt("c", 10), t)
    assert not asm.counters["c"].dead
    asm.add(pkt("a", 10), t)
    asm.add(pkt("b", 10), t)
    (fr,) = asm.pop_ready(t)
    assert fr.complete


def test_free_run_groups_by_timestamp_within_half_a_period():
    asm = FrameAssembler(CAMS, fps=100, by_timestamp=True)
    base = 1_000_000_000_000
    for k in range(3):
        asm.add(pkt("a", 100 + k, base + k * 10 * MS + 1 * MS), 0)
        asm.add(pkt("b", 7 + k, base + k * 10 * MS - 3 * MS), 0)  # own numbering, 3 ms early
        asm.add(pkt("c", 0 + k, base + k * 10 * MS + 4 * MS), 0)
    out = asm.pop_ready(0)
    assert [fr.frame for fr in out] == [0, 1, 2]
    assert all(fr.complete for fr in out)


def test_replay_mode_waits_for_exactly_the_recorded_cameras():
    expected = {"a": {0, 1, 2}, "b": {0, 2}, "c": {0, 1, 2}}  # b dropped frame 1 when recording
    asm = FrameAssembler(CAMS, fps=100, deadline_periods=math.inf, expected=expected)
    asm.add(pkt("a", 1), 0)
    asm.add(pkt("c", 1), 0)
    for c in CAMS:
        asm.add(pkt(c, 0), 10**12)
    out = asm.pop_ready(10**15)  # no deadline: only completeness counts
    assert [fr.frame for fr in out] == [0, 1]
    assert out[1].complete and asm.counters["b"].missing == 0
    asm.add(pkt("a", 2), 0)
    assert asm.pop_ready(10**15) == []
    (fr,) = asm.flush(0)
    assert fr.frame == 2 and not fr.complete


def test_duplicates_and_unknown_cameras_are_counted():
    asm = FrameAssembler(CAMS, fps=100)
    asm.add(pkt("a", 0), 0)
    asm.add(pkt("a", 0), 0)
    asm.add(pkt("zz", 0), 0)
    assert asm.counters["a"].duplicate == 1 and asm.unknown_camera == 1
