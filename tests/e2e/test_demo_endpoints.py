"""`cagecap demo --ports ...`: the pinned ZeroMQ endpoints are printed, listed by GET /api/status, and the
reference client (docs/examples) receives 3D frames from the printed one."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time

import httpx
from cagecap.server.pipeline import free_tcp_port

from tests.conftest import REPO
from tests.server.harness import stop_process


def start_demo(tmp_path, *extra: str) -> tuple[subprocess.Popen, str, dict[str, str], list[str]]:
    """Run `cagecap demo` with ``extra`` options; -> (process, dashboard URL, printed zeromq endpoints, lines)."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, "-m", "cagecap.server.cli", "demo", "--port", "0", "--fps", "10", *extra],
                            cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    url, zmq_eps, lines = None, None, []
    deadline = time.monotonic() + 60
    while (url is None or zmq_eps is None) and time.monotonic() < deadline and proc.stdout is not None:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        if m := re.search(r"dashboard: (http://127\.0\.0\.1:\d+/)$", line.strip()):
            url = m.group(1)
        if line.startswith("zeromq:"):
            zmq_eps = dict(item.split("=", 1) for item in line.split()[1:])
    if url is None or zmq_eps is None:
        stop_process(proc, 30)
        raise AssertionError("".join(lines))
    return proc, url, zmq_eps, lines


def test_demo_pins_prints_and_lists_its_endpoints(tmp_path):
    frames_port, blobs_port = free_tcp_port(), free_tcp_port()
    proc, url, eps, _ = start_demo(tmp_path, "--ports", f"frames={frames_port},blobs={blobs_port}")
    try:
        assert eps["frames"] == f"tcp://127.0.0.1:{frames_port}" and eps["blobs"] == f"tcp://127.0.0.1:{blobs_port}"
        with httpx.Client(base_url=url, timeout=10) as c:
            status = c.get("/api/status").json()
        assert status["endpoints"] == eps
        client = subprocess.run([sys.executable, str(REPO / "docs" / "examples" / "cagecap_client.py"), eps["frames"],
                                 "--count", "5", "--timeout", "30"], capture_output=True, text=True, timeout=90)
        assert client.returncode == 0 and "5 frames, 0 malformed" in client.stderr, client.stderr
        assert len(re.findall(r"^frame \d+ seq \d+: \d+ markers$", client.stdout, re.M)) == 5
    finally:
        stop_process(proc, 30)
    assert proc.returncode == 0


def test_bad_ports_are_one_clear_error(tmp_path):
    res = subprocess.run([sys.executable, "-m", "cagecap.server.cli", "demo", "--port", "0", "--ports", "frames=x"],
                         cwd=tmp_path, capture_output=True, text=True, timeout=60,
                         env=dict(os.environ, PYTHONPATH=str(REPO)))
    assert res.returncode == 2 and "--ports 'frames=x'" in res.stderr and len(res.stderr.strip().splitlines()) == 1
