"""Children die with their supervisor: a real `cagecap demo` is SIGKILLed; 2 s later no child is alive."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
import zmq
from cagecap.core import wire
from cagecap.core.orphans import alive, descendants
from cagecap.server.pipeline import free_tcp_ports
from cagecap.synth.small_rig import write_small_synthetic_rig

from .harness import wait_for

REPO = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"}


def _start_demo(tmp_path: Path, rig: Path, *extra: str) -> tuple[subprocess.Popen, str]:
    with open(tmp_path / "serve.log", "wb") as log:  # the child keeps its own descriptor
        proc = subprocess.Popen([sys.executable, "-m", "cagecap.server.cli", "demo", "--rig", str(rig),
                                 "--fps", "20", "--port", "0", "--sessions", str(tmp_path / "sessions"),
                                 "--run-dir", str(tmp_path / "run"), *extra],
                                stdout=log, stderr=subprocess.STDOUT, env=ENV, cwd=tmp_path)
    url = wait_for(lambda: (m := re.search(r"dashboard: (http://\S+)/", (tmp_path / "serve.log").read_text()))
                   and m.group(1), timeout_s=60, every_s=0.2, what="the server's URL")
    return proc, url


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")[:120]
    except OSError:
        return "?"


@pytest.mark.timeout(120)
def test_children_die_with_a_sigkilled_server(tmp_path: Path) -> None:
    rig = write_small_synthetic_rig(tmp_path / "rig.yaml", n_cameras=2, fps=20.0)
    proc, url = _start_demo(tmp_path, rig)
    try:
        with httpx.Client(base_url=url, timeout=10) as c:
            wait_for(lambda: {p["name"] for p in c.get("/api/status").json()["processes"]
                              if p["state"] == "running"} >= {"tracker", "trigger", "worker-cam0", "worker-cam1"},
                     timeout_s=60, every_s=0.3, what="tracker, trigger and both workers running")
            wait_for(lambda: all(r["state"] == "running" for r in c.get("/api/cameras").json()),
                     timeout_s=60, every_s=0.3, what="both cameras streaming")
        kids = descendants(proc.pid)
        assert len(kids) >= 6  # tracker, trigger, 2 x (worker + its camera process)
        proc.send_signal(signal.SIGKILL)
        proc.wait(5)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 2.0 and any(alive(k) for k in kids):
            time.sleep(0.05)
        left = {k: _cmdline(k) for k in kids if alive(k)}
        print(f"all {len(kids)} children gone {time.monotonic() - t0:.2f} s after the server's SIGKILL")
        assert not left, f"alive {time.monotonic() - t0:.1f} s after the server's SIGKILL: {left}"
    finally:
        for k in descendants(proc.pid) if proc.poll() is None else []:
            os.kill(k, signal.SIGKILL)
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)


@pytest.mark.timeout(90)
def test_a_worker_started_by_hand_survives_the_server_and_reconnects(tmp_path: Path, zctx: zmq.Context) -> None:
    """A remote worker (no supervisor) keeps running when its server goes and streams to the next one."""
    rig = write_small_synthetic_rig(tmp_path / "rig.yaml", n_cameras=1, fps=20.0, sync="freerun")
    bport, sport = free_tcp_ports(2)
    worker = subprocess.Popen([sys.executable, "-m", "cagecap.server.cli", "worker", "--rig", str(rig),
                               "--cameras", "cam0", "--connect", f"tcp://127.0.0.1:{bport}",
                               "--stats", f"tcp://127.0.0.1:{sport}"], env=ENV, cwd=tmp_path,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    def server_side() -> zmq.Socket:  # what a server binds: the blobs PULL (tracker)
        pull = zctx.socket(zmq.PULL)
        pull.setsockopt(zmq.LINGER, 0)
        pull.bind(f"tcp://127.0.0.1:{bport}")
        return pull

    def frames_from(pull: zmq.Socket, n: int, timeout_s: float) -> list[int]:
        got: list[int] = []
        t_end = time.monotonic() + timeout_s
        while len(got) < n and time.monotonic() < t_end:
            if pull.poll(200):
                msg = wire.decode(pull.recv_multipart())
                if isinstance(msg, wire.BlobPacket):
                    got.append(msg.frame)
        return got

    try:
        pull = server_side()
        first = frames_from(pull, 10, 60)
        assert len(first) == 10
        pull.close(0)  # the server is gone
        time.sleep(1.5)
        assert worker.poll() is None, "the hand-started worker exited with the server"
        pull = server_side()  # a server comes back on the same endpoint
        again = frames_from(pull, 10, 20)
        pull.close(0)
        assert len(again) == 10 and again[0] > first[-1]
    finally:
        worker.terminate()
        worker.wait(15)
