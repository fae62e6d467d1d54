"""Fuzzing the tracker's PULL socket: random and mutated messages between valid frames, real process."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zmq
from cagecap.core import wire
from cagecap.core.blobs import make_blobs
from cagecap.core.wire_fuzz import Fuzzer, HostileLog, PublishedFrames, send_hostile
from cagecap.server.pipeline import free_tcp_ports
from cagecap.synth.small_rig import write_small_synthetic_rig
from cagecap.track.assembly import FrameAssembler

REPO = Path(__file__).resolve().parents[2]


def _packet(cam: str, frame: int, rng: np.random.Generator) -> wire.BlobPacket:
    n = int(rng.integers(1, 6))
    blobs = make_blobs(rng.uniform(0, 320, n), rng.uniform(0, 256, n), radius=np.full(n, 1.5))
    return wire.BlobPacket(cam, frame, frame, -1, time.time_ns(), 100.0, 50.0, 0, blobs, time.time_ns())


def _rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


def _status(ctx: zmq.Context, endpoint: str) -> dict:
    req = ctx.socket(zmq.REQ)
    req.setsockopt(zmq.LINGER, 0)
    req.connect(endpoint)
    try:
        req.send_multipart(wire.encode(wire.Control("status")))
        assert req.poll(5000), "the tracker does not answer its status socket"
        reply = wire.decode(req.recv_multipart())
        assert isinstance(reply, wire.ControlReply) and reply.ok
        return dict(reply.data)
    finally:
        req.close(0)


def test_one_far_packet_never_moves_the_frame_clock() -> None:
    asm = FrameAssembler(["a", "b"], fps=100.0)
    rng = np.random.default_rng(int.from_bytes(os.urandom(4), "little"))
    t = 0
    out = []
    for f in range(50):
        if f == 10:
            asm.add(_packet("a", 10**12, rng), t)      # out of window
            asm.add(_packet("b", f + 900, rng), t)      # in the window, far ahead: waits for the others
        for cam in ("a", "b"):
            asm.add(_packet(cam, f, rng), t)
        t += 10_000_000
        out += [fr.frame for fr in asm.pop_ready(t)]
    assert out == list(range(50)) and asm.counters["a"].late == 0 and asm.counters["b"].late == 0
    assert asm.out_of_window == 1 and asm.pending == 1  # the early packet still waits at frame 949
    # a real jump (a trigger master restarted at 0 long after): agreeing packets move the clock there
    for f in range(5):
        for cam in ("a", "b"):
            asm.add(_packet(cam, 10**7 + f, rng), t)
        t += 10_000_000
        out += [fr.frame for fr in asm.pop_ready(t)]
    assert asm.reanchored == 1 and out[-1] == 10**7 + 4


@pytest.mark.timeout(120)
@pytest.mark.parametrize("as_sets", [False, True], ids=["packets", "sets"])
def test_fuzzing_the_tracker_pull_socket(tmp_path: Path, zctx: zmq.Context, as_sets: bool) -> None:
    """Valid frames (one packet per camera, or one BlobSet of both cameras) between hostile variants
    of what was sent before: every valid frame is published, every rejection counted by reason."""
    seed = int.from_bytes(os.urandom(4), "little")
    rng = np.random.default_rng(seed)
    fuzz = Fuzzer(seed)
    rig = write_small_synthetic_rig(tmp_path / "rig.yaml", n_cameras=2, fps=50.0)
    blobs_ep, frames_ep, status_ep = (f"tcp://127.0.0.1:{p}" for p in free_tcp_ports(3))
    proc = subprocess.Popen([sys.executable, "-m", "cagecap.server.tracker_host", "--rig", str(rig),
                             "--blobs", blobs_ep, "--frames", frames_ep, "--status", status_ep],
                            env={**os.environ, "PYTHONPATH": str(REPO)}, cwd=REPO)
    push = zctx.socket(zmq.PUSH)
    push.setsockopt(zmq.LINGER, 0)
    push.connect(blobs_ep)
    sub = zctx.socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    sub.setsockopt(zmq.SUBSCRIBE, b"frame3d")
    sub.connect(frames_ep)
    published = PublishedFrames(sub)

    try:
        _status(zctx, status_ep)  # up and bound
        time.sleep(0.3)  # slow joiner on the SUB
        n_valid, per_frame = 200, 4
        log = HostileLog()
        rss0 = 0
        prev: list[wire.BlobPacket] | list[wire.BlobSet] = [_packet("cam0", 0, rng), _packet("cam1", 0, rng)]
        for f in range(n_valid):
            pkts: list[wire.BlobPacket] | list[wire.BlobSet] = [_packet("cam0", f, rng), _packet("cam1", f, rng)]
            if as_sets:
                pkts = [wire.BlobSet.of(pkts, sent_ns=time.time_ns())]  # type: ignore[arg-type]
            for p in pkts:
                push.send_multipart(wire.encode(p))
            send_hostile(push, fuzz, prev, per_frame, ("cam0", "cam1"), log)  # variants of packets already sent
            prev = pkts
            published.drain()
            if f == n_valid // 5:  # warmed up; measured once the tracker caught up (nothing queued)
                published.wait_for(f - 1)
                rss0 = _rss_kb(proc.pid)
        published.wait_for(n_valid - 2)
        rss1 = _rss_kb(proc.pid)
        st = _status(zctx, status_ep)
        assert proc.poll() is None, "the tracker died"
    finally:
        proc.terminate()
        proc.wait(10)
        push.close(0)
        sub.close(0)
    missing = sorted(set(range(n_valid - 1)) - published.frames)
    assert not missing, f"valid frames not published (seed {seed}): {missing[:10]}"
    rejected = {k: v for k, v in log.sent.items() if k != "decodes"}
    assert st["rejected_by_reason"] == rejected, f"seed {seed}"
    cams = st["cameras"]
    counted = sum(c["received"] + c["late"] + c["duplicate"] + c["out_of_window"] for c in cams.values())
    assert counted + st["pending_packets"] == 2 * n_valid + log.decodes_known, f"seed {seed}: {st}"
    assert st["unknown_camera"] == log.decodes_unknown
    assert (rss1 - rss0) < 5 * 1024, f"RSS grew {rss1 - rss0} kB"
