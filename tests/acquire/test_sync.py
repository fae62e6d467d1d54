"""Sync: trigger master over real ZeroMQ, trigger numbering (native and emulated), software-synced workers."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest
import zmq
from cagecap.acquire.backends import MemorySource
from cagecap.acquire.backends.base import CapturedFrame, stamp
from cagecap.acquire.trigger import EmulatedTriggerNumbering, TriggeredNumbering, TriggerSpec, run_trigger
from cagecap.acquire.worker import CaptureWorker
from cagecap.core import wire
from cagecap.core.rig import Rig

pytestmark = pytest.mark.timeout(60)

IMG = np.zeros((2, 2), np.uint8)


def _frame(mono_ns: int, lost: int = 0) -> CapturedFrame:
    return replace(stamp(IMG, 0, lost_before=lost), host_monotonic_ns=mono_ns)


def test_trigger_master_numbers_and_rate(zctx: zmq.Context) -> None:
    sub = zctx.socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    sub.setsockopt(zmq.SUBSCRIBE, b"trigger")
    bound: list[str] = []
    ev = threading.Event()
    t = threading.Thread(target=run_trigger, args=(TriggerSpec("tcp://127.0.0.1:*", 100.0, count=50,
                                                               start_number=7, start_delay_s=0.3),),
                         kwargs={"on_bound": lambda ep: (bound.append(ep), ev.set())}, daemon=True)
    t.start()
    assert ev.wait(5)
    sub.connect(bound[0])
    got = []
    while len(got) < 50 and sub.poll(2000):
        m = wire.decode(sub.recv_multipart())
        got.append((m.number, m.time_ns))  # the master's clock when it sent trigger m
    t.join(5)
    sub.close(0)
    nums = [n for n, _ in got]
    assert nums == list(range(7, 57))
    sent = np.array([t for _, t in got], dtype=np.float64)
    slope_ms = np.polyfit(np.arange(50), sent, 1)[0] / 1e6
    assert slope_ms == pytest.approx(10.0, abs=0.5)  # a fixed schedule: late ticks catch up, no drift


def test_triggered_numbering_skips_lost_frames() -> None:
    num = TriggeredNumbering()
    for n in range(10, 15):
        num.fired(n)
    assert num.number(_frame(0)).frame_number == 10
    f = num.number(_frame(0, lost=2))  # frames of triggers 11 and 12 never came
    assert f.frame_number == 13 and f.trigger == 13
    assert num.device_lost == 2
    assert num.number(_frame(0)).frame_number == 14
    assert num.number(_frame(0)) is None  # nobody triggered this one


def test_emulated_trigger_claims_first_frame_after_each_trigger() -> None:
    ms = 1_000_000
    num = EmulatedTriggerNumbering(fps=100.0)  # 10 ms period, a trigger waits at most 30 ms for its frame
    assert num.number(_frame(1 * ms)) is None  # free-running frame before any trigger: discarded
    num.arrived(0, 2 * ms)
    assert num.number(_frame(3 * ms)).frame_number == 0
    assert num.number(_frame(5 * ms)) is None  # a second frame for the same trigger: not a drop
    # a stall: triggers 1 and 2 arrive, then buffered frames come in a burst; each trigger gets its own
    num.arrived(1, 12 * ms)
    num.arrived(2, 22 * ms)
    assert [num.number(_frame(t * ms)).frame_number for t in (24, 25)] == [1, 2]
    assert num.device_lost == 0
    num.arrived(3, 32 * ms)
    num.arrived(4, 60 * ms)
    f = num.number(_frame(70 * ms))  # trigger 3 waited 38 ms > 30 ms: lost on the device; 4 gets this frame
    assert f.frame_number == 4 and f.trigger == 4 and num.device_lost == 1
    assert num.unclaimed == 2


def test_software_sync_workers_agree_on_frame_numbers(small_rig: Rig, render: Callable[[int], np.ndarray],
                                                      zctx: zmq.Context) -> None:
    """Two workers (native and emulated trigger) on one trigger master: same frame numbers."""
    cam = small_rig.cameras[0]
    bound: list[str] = []
    ev = threading.Event()
    stop = threading.Event()
    pub = threading.Thread(target=run_trigger, args=(TriggerSpec("tcp://127.0.0.1:*", 50.0, count=40,
                                                                 start_number=100, start_delay_s=0.5), stop),
                           kwargs={"on_bound": lambda ep: (bound.append(ep), ev.set())}, daemon=True)
    pub.start()
    assert ev.wait(5)
    pull = zctx.socket(zmq.PULL)
    pull.setsockopt(zmq.LINGER, 0)
    port = pull.bind_to_random_port("tcp://127.0.0.1")
    native = MemorySource(cam, 50.0, render, triggered=True)
    emulated = MemorySource(cam, 200.0, render, paced=True)  # free-runs 4x faster, no trigger used
    emulated.capabilities = type(emulated.capabilities)(software_trigger=False, paced=True)
    workers = [CaptureWorker(cam, s, None, sync_mode="software", fps=50.0, ctx=zctx,
                             blobs_endpoint=f"tcp://127.0.0.1:{port}", control_bind=None,
                             trigger_endpoint=bound[0]) for s in (native, emulated)]
    threads = [threading.Thread(target=w.run, daemon=True) for w in workers]
    for t in threads:
        t.start()
    pub.join(10)
    time.sleep(0.2)
    for w in workers:
        w._stop.set()
    for t in threads:
        t.join(5)
    packets = []
    while pull.poll(200):
        packets.append(wire.decode(pull.recv_multipart()))
    pull.close(0)
    for w in workers:
        w.close()
    by_src = [[p.frame for p in packets if p.flags & wire.FLAG_TRIGGER_EMULATED == flag]
              for flag in (0, wire.FLAG_TRIGGER_EMULATED)]
    for frames, w in zip(by_src, workers):
        s = w.stats()
        assert frames == sorted(frames) and set(frames) <= set(range(100, 140))
        assert len(frames) + sum(s.drops.values()) == 40  # every trigger accounted for
        assert len(frames) >= 30  # a few may be lost (and counted) when the machine is overloaded
        assert all(p.trigger == p.frame for p in packets)
    assert len(set(by_src[0]) & set(by_src[1])) >= 25


def test_trigger_numbers_missing_on_the_wire_are_network_drops(small_rig: Rig,
                                                              render: Callable[[int], np.ndarray],
                                                              zctx: zmq.Context) -> None:
    cam = small_rig.cameras[0]
    pub = zctx.socket(zmq.PUB)
    pub.setsockopt(zmq.LINGER, 0)
    port = pub.bind_to_random_port("tcp://127.0.0.1")
    src = MemorySource(cam, 100.0, render, triggered=True)
    worker = CaptureWorker(cam, src, None, sync_mode="software", fps=100.0, ctx=zctx, control_bind=None,
                           trigger_endpoint=f"tcp://127.0.0.1:{port}")
    t = threading.Thread(target=worker.run, daemon=True)
    t.start()
    try:
        time.sleep(0.5)  # slow joiner: let the subscription reach the publisher
        sent = [0, 1, 2, 5, 6, 7, 10]  # 3, 4, 8, 9 never sent
        for n in sent:
            pub.send_multipart(wire.encode(wire.Trigger(number=n, time_ns=time.time_ns(), fps=100.0)))
            time.sleep(0.01)
        pub.send_multipart([b"trigger", b"not msgpack"])  # counted by the listener, ignored
        assert _wait(lambda: worker.frames == len(sent), 5)
        time.sleep(0.1)
    finally:
        worker._stop.set()
        t.join(5)
        pub.close(0)
        worker.close()
    s = worker.stats()
    assert s.drops["network"] == 4 and s.drops["device"] == 0
    assert s.last_frame == 10
    assert worker.listener is not None and worker.listener.malformed.malformed == 1


def _wait(cond: Callable[[], bool], timeout_s: float) -> bool:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if cond():
            return True
        time.sleep(0.02)
    return cond()


def test_sequence_numbering_never_repeats_after_restart() -> None:
    from cagecap.acquire.trigger import SequenceNumbering

    num = SequenceNumbering(free_run=False)
    seqs = [0, 1, 2, 4, 0, 1, 3]  # a gap, then the device restarted its count
    out = [num.number(replace(stamp(IMG, s, lost_before=1 if s in (3, 4) else 0), sequence=s)).frame_number
           for s in seqs]
    assert out == [0, 1, 2, 4, 5, 6, 8]
    assert num.device_lost == 2
