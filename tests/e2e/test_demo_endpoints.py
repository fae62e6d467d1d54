"""`cagecap demo --ports ...`: the pinned ZeroMQ endpoints are printed, listed by GET /api/status, and the
reference client (docs/examples) receives 3D frames from the printed one."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time

import httpx
from cagecap.server.pipeline import free_tcp_ports

from tests.conftest import REPO
from tests.server.harness import stop_process, wait_for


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
    frames_port, blobs_port = free_tcp_ports(2)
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


def test_demo_streams_natnet_and_lsl(tmp_path):
    import json
    import socket

    from cagecap.track.lsl_stream import loopback_config

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        data_port = s.getsockname()[1]
    proc, url, eps, lines = start_demo(tmp_path, "--natnet", "--natnet-ports", f"0,{data_port}", "--natnet-group", "",
                                       "--lsl")
    try:
        while not any(line.startswith("streams:") for line in lines):
            lines.append(proc.stdout.readline() if proc.stdout else "")
            assert lines[-1], "".join(lines)
        line = next(x for x in lines if x.startswith("streams:"))
        with httpx.Client(base_url=url, timeout=10) as c:  # the synthetic cage is tracking
            wait_for(lambda: c.get("/api/scene").json()["markers"], timeout_s=90, what="3D markers")
        cmd_port = int(re.search(r"natnet: command udp://127\.0\.0\.1:(\d+)", line).group(1))
        nn = subprocess.Popen([sys.executable, str(REPO / "tests" / "track" / "natnet_client_proc.py"), str(cmd_port),
                               str(data_port), "unicast", "5", "3"], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
        assert json.loads(nn.stdout.readline())["ready"]
        out, err = nn.communicate(timeout=30)  # 3 s of the 10 Hz demo
        lsl = subprocess.run([sys.executable, str(REPO / "tests" / "track" / "lsl_inlet_proc.py"), "synthetic-8cam",
                              "1.0", "0", "3"], capture_output=True, text=True, timeout=90,
                             env=dict(os.environ, LSLAPICFG=loopback_config()))
    finally:
        stop_process(proc, 30)
    assert lsl.returncode == 0, lsl.stdout + lsl.stderr
    head = json.loads(lsl.stdout.splitlines()[0])
    assert head["heads"]["markers"]["labels"][0] == "frame"
    samples = [json.loads(x) for x in lsl.stdout.splitlines()[1:]]
    assert len(samples) >= 5 and all(s["kind"] == "markers" for s in samples)
    frames = [json.loads(x) for x in out.splitlines() if '"kind": "frame"' in x]
    numbers = [f["frame"] for f in frames]
    assert len(numbers) >= 15 and numbers == sorted(numbers)
    assert all(len(f["labeled"]) >= 10 for f in frames[-5:])  # the synthetic actor's markers
