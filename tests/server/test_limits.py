"""HTTP limits: a body cap enforced before the body is read, strict types, the API description
behind the token, and /ws/live's message size, rate and slow-client limits (real uvicorn)."""

from __future__ import annotations

import base64
import json
import os
import re
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
import websockets
import websockets.sync.client

from tests.conftest import REPO
from tests.server.fakes import FakeTracker
from tests.server.harness import client, running_server, stop_process, wait_for

TOKEN = "limits-test-token-0123456789abc"
BIG = 50 * 1024 * 1024


def _rss_kb(pid: int) -> int:
    text = Path(f"/proc/{pid}/status").read_text()
    return int(re.search(r"VmRSS:\s+(\d+) kB", text).group(1))  # type: ignore[union-attr]


def _post_big(host: str, port: int, chunked: bool, size: int = BIG, path: str = "/api/session/start",
              method: str = "POST") -> tuple[int, int]:
    """Send a body of ``size`` bytes (declared, or chunked) as fast as the server takes it, from a raw
    socket (a client library may report the server's early close as a reset); (status, bytes sent)."""
    s = socket.create_connection((host, port), timeout=10)
    head = f"{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
    head += "Transfer-Encoding: chunked\r\n\r\n" if chunked else f"Content-Length: {size}\r\n\r\n"
    s.sendall(head.encode())
    piece = b"x" * 65536
    chunk = (b"%x\r\n" % len(piece)) + piece + b"\r\n" if chunked else piece
    sent = 0
    s.settimeout(2.0)
    try:
        while sent < size:
            s.sendall(chunk)
            sent += len(piece)
    except (BrokenPipeError, ConnectionResetError, TimeoutError):
        pass  # the server answered and closed, or stopped reading
    s.settimeout(10)
    data = b""
    try:
        while b"\r\n\r\n" not in data:
            more = s.recv(4096)
            if not more:
                break
            data += more
    except (TimeoutError, ConnectionResetError):
        pass
    s.close()
    status = int(data.split(b" ", 2)[1]) if data.startswith(b"HTTP/1.1") else 0
    return status, sent


def test_a_50_mb_body_is_refused_without_being_read(tmp_path: Path):
    """`cagecap demo` (no processes launched): the server's RSS grows by less than 5 MB."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, "-m", "cagecap.server.cli", "demo", "--port", "0", "--no-launch"],
                            cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        url = None
        deadline = time.monotonic() + 60
        while url is None and time.monotonic() < deadline and proc.stdout is not None:
            m = re.search(r"dashboard: http://127\.0\.0\.1:(\d+)/", proc.stdout.readline())
            url = m and int(m.group(1))
        assert url
        port = int(url)
        with client(f"http://127.0.0.1:{port}") as c:  # warm up the request path (imports, validation)
            assert c.post("/api/session/start", json={"name": "x", "record": "yes"}).status_code == 422
        rss0 = _rss_kb(proc.pid)
        for chunked in (False, True):
            status, sent = _post_big("127.0.0.1", port, chunked)
            assert status == 413, (chunked, status)
            assert sent < BIG // 2, sent  # the server stopped taking the body long before its end
        growth_kb = _rss_kb(proc.pid) - rss0
        assert growth_kb < 5 * 1024, growth_kb
        with client(f"http://127.0.0.1:{port}") as c:  # and it still serves
            assert c.get("/api/status").json()["state"] == "idle"
    finally:
        stop_process(proc, 20)


def test_bodies_over_the_cap_are_refused_and_under_it_served(offline_config):
    with running_server(offline_config) as (base, _), client(base) as c:
        port = int(base.rsplit(":", 1)[1])
        for chunked in (False, True):
            assert _post_big("127.0.0.1", port, chunked, (1 << 20) + 1, "/api/cameras/cam0/detector", "PUT")[0] == 413
            assert _post_big("127.0.0.1", port, chunked, 4 << 20)[0] == 413
        r = c.post("/api/session/start", json={"name": "ok-" + "a" * 40, "record": False, })
        assert r.status_code == 200
        r = c.put("/api/cameras/cam9/detector", content=json.dumps({"threshold": 1, "x": "y" * 900_000}),
                  headers={"Content-Type": "application/json"})
        assert r.status_code != 413  # under the cap: the API answers (here: no such camera)


@pytest.mark.parametrize("value", ["yes", "true", 1, 0, "1", None, [True]])
def test_strict_types(offline_config, value):
    with running_server(offline_config) as (base, _), client(base) as c:
        r = c.post("/api/session/start", json={"name": "t1", "record": value})
        assert r.status_code == 422, r.text
        assert c.get("/api/status").json()["state"] == "idle"
        r = c.post("/api/replay", json={"session": "t1", "blobs": value})
        assert r.status_code == 422, r.text


def test_api_description_needs_the_token(offline_config):
    with running_server(offline_config, token=TOKEN) as (base, _), client(base) as c:
        for path in ("/docs", "/redoc", "/openapi.json"):
            assert c.get(path).status_code == 401, path
            assert c.get(path, headers={"Authorization": "Bearer wrong"}).status_code == 401, path
            assert c.get(path, headers={"Authorization": f"Bearer {TOKEN}"}).status_code == 200, path
        spec = c.get("/openapi.json", headers={"Authorization": f"Bearer {TOKEN}"}).json()
        assert "/api/session/start" in spec["paths"]
    with running_server(offline_config) as (base, _), client(base) as c:  # loopback without a token: open
        assert c.get("/openapi.json").status_code == 200


def test_websocket_message_size_and_rate_limits(offline_config):
    with running_server(offline_config) as (base, _):
        url = base.replace("http://", "ws://") + "/ws/live"
        with websockets.sync.client.connect(url, open_timeout=5) as ws:
            ws.send("x" * 10_000)
            with pytest.raises(websockets.exceptions.ConnectionClosed) as info:
                for _ in range(100):
                    ws.recv(timeout=5)
            assert info.value.rcvd is not None and info.value.rcvd.code == 1009
        with websockets.sync.client.connect(url, open_timeout=5) as ws:
            with pytest.raises(websockets.exceptions.ConnectionClosed) as info:
                for _ in range(200):
                    ws.send("{}")
                for _ in range(100):
                    ws.recv(timeout=5)
            assert info.value.rcvd is not None and info.value.rcvd.code == 1008
        with websockets.sync.client.connect(url, open_timeout=5) as ws:  # a polite client stays
            for _ in range(5):
                ws.send("{}")
                assert json.loads(ws.recv(timeout=5))["type"] in ("stats", "frame")
                time.sleep(0.2)
        with client(base) as c:
            live = c.get("/api/status").json()["live"]
        assert live["closed_too_big"] == 1 and live["closed_too_fast"] == 1


def _ws_open_raw(port: int) -> socket.socket:
    """A WebSocket to /ws/live that reads nothing unless told (a small receive buffer: a slow reader)."""
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.connect(("127.0.0.1", port))
    key = base64.b64encode(os.urandom(16)).decode()
    s.sendall(f"GET /ws/live HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
              f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n".encode())
    head = b""
    while b"\r\n\r\n" not in head:
        head += s.recv(1)
    assert head.startswith(b"HTTP/1.1 101"), head
    return s


def _ws_read_raw(s: socket.socket) -> str:
    """One unmasked text frame from the server (RFC 6455 framing: 7-bit, 16-bit or 64-bit length)."""
    def exact(n: int) -> bytes:
        buf = b""
        while len(buf) < n:
            more = s.recv(n - len(buf))
            assert more, "closed"
            buf += more
        return buf
    b0, b1 = exact(2)
    n = b1 & 0x7F
    if n == 126:
        n = struct.unpack(">H", exact(2))[0]
    elif n == 127:
        n = struct.unpack(">Q", exact(8))[0]
    return exact(n).decode()


def test_a_slow_websocket_client_costs_a_bounded_queue(offline_config, endpoints):
    """3000 markers a frame (~140 kB of JSON) at 30 Hz to a client that reads nothing for 4 s: the
    server drops the oldest messages (counted) instead of buffering them, and the client then gets
    current frames."""
    with FakeTracker(endpoints.frames, n=3000, fps=30) as tracker, \
            running_server(offline_config) as (base, _), client(base) as c:
        wait_for(lambda: c.get("/api/scene").json()["frame"] is not None, what="3D frames")
        ws = _ws_open_raw(int(base.rsplit(":", 1)[1]))
        try:
            rss0 = _rss_kb(os.getpid())
            time.sleep(4.0)  # about 16 MB of frames were due
            dropped = c.get("/api/status").json()["live"]["dropped"]
            growth_kb = _rss_kb(os.getpid()) - rss0
            assert dropped > 10, dropped  # (about 100 when the machine is idle)
            ws.settimeout(10)
            frames: list[int] = []
            deadline = time.monotonic() + 15
            while time.monotonic() < deadline and len(frames) < 30:
                msg = json.loads(_ws_read_raw(ws))
                if msg["type"] == "frame":
                    frames.append(msg["frame"])
            assert len(frames) == 30
            assert tracker.published - frames[-1] < 30, (tracker.published, frames)  # current, not a backlog
        finally:
            ws.close()
    # the server (uvicorn in this process) held the queue of 8 and the socket buffers, not 16 MB
    assert growth_kb < 8 * 1024, growth_kb
