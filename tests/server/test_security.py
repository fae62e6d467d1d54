"""Token rules: loopback binds are open, any other bind needs `Authorization: Bearer T` everywhere."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
import websockets.exceptions
import websockets.sync.client
from cagecap.server.security import TokenPolicy, is_loopback

from tests.conftest import REPO
from tests.server.harness import client, running_server, stop_process, wait_for

TOKEN = "s3cret-token_value"


def test_policy_for_bind_addresses():
    assert is_loopback("127.0.0.1") and is_loopback("localhost") and is_loopback("::1") and is_loopback("127.0.0.9")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.20") and not is_loopback("::")
    open_, gen = TokenPolicy.for_bind("127.0.0.1", None)
    assert open_.token is None and not gen and open_.check_header(None)
    p, gen = TokenPolicy.for_bind("0.0.0.0", None)
    assert gen and p.token and len(p.token) >= 24
    assert TokenPolicy.for_bind("0.0.0.0", None)[0].token != p.token  # random each time
    given, gen = TokenPolicy.for_bind("10.0.0.5", "abc")
    assert given.token == "abc" and not gen
    assert given.check_header("Bearer abc") and given.check_header("bearer abc")
    assert not given.check_header("Bearer abcd") and not given.check_header("Basic abc") and not given.check_header("")
    assert given.check_subprotocols(["x", "bearer.abc"]) == "bearer.abc"
    assert given.check_subprotocols(["bearer.x"]) is None


def test_every_api_call_and_websocket_need_the_token(offline_config):
    with running_server(offline_config, token=TOKEN) as (base, _):
        with client(base) as anon:
            for method, path, body in [("GET", "/api/status", None), ("GET", "/api/cameras", None),
                                       ("POST", "/api/session/start", {"name": "t1"}),
                                       ("POST", "/api/session/stop", None), ("GET", "/api/sessions", None),
                                       ("POST", "/api/replay", {"session": "t1"}), ("GET", "/api/jobs/x", None),
                                       ("PUT", "/api/cameras/cam0/detector", {"threshold": 1}),
                                       ("GET", "/api/cameras/cam0/preview.jpg", None), ("GET", "/metrics", None)]:
                r = anon.request(method, path, json=body)
                assert r.status_code == 401, (method, path, r.status_code)
                assert r.headers["www-authenticate"] == "Bearer"
            r = anon.get("/api/status", headers={"Authorization": "Bearer wrong"})
            assert r.status_code == 401
            # the dashboard page itself carries no data and loads without the token
            assert anon.get("/").status_code == 200 and anon.get("/static/app.js").status_code == 200
            # the state did not change through any refused call
        with client(base, TOKEN) as c:
            assert c.get("/api/status").json()["state"] == "idle"
            assert c.post("/api/session/start", json={"name": "t1"}).status_code == 200
            assert c.get("/metrics").status_code == 200
        ws_url = base.replace("http://", "ws://") + "/ws/live"
        with pytest.raises(websockets.exceptions.InvalidStatus) as info:
            websockets.sync.client.connect(ws_url, open_timeout=5)
        assert info.value.response.status_code == 401
        with pytest.raises(websockets.exceptions.InvalidStatus):
            websockets.sync.client.connect(ws_url, subprotocols=["bearer.wrong"], open_timeout=5)  # type: ignore[list-item]
        with websockets.sync.client.connect(ws_url, additional_headers={"Authorization": f"Bearer {TOKEN}"},
                                            open_timeout=5) as ws:
            msg = json.loads(ws.recv(timeout=5))
            assert msg["type"] == "stats" and msg["state"] == "live" and len(msg["cameras"]) == 8
        with websockets.sync.client.connect(ws_url, subprotocols=[f"bearer.{TOKEN}"],  # type: ignore[list-item]
                                            open_timeout=5) as ws:
            assert ws.subprotocol == f"bearer.{TOKEN}"
            assert json.loads(ws.recv(timeout=5))["type"] == "stats"


def test_loopback_without_token_is_open(offline_config):
    with running_server(offline_config) as (base, _), client(base) as c:
        assert c.get("/api/status").status_code == 200
        with websockets.sync.client.connect(base.replace("http://", "ws://") + "/ws/live", open_timeout=5) as ws:
            assert json.loads(ws.recv(timeout=5))["type"] == "stats"


def test_serve_on_all_interfaces_generates_and_prints_a_token(tmp_path: Path):
    """`cagecap serve --host 0.0.0.0` without --token: a token is generated, printed and enforced.
    Without CURVE keys it refuses to start, saying how to make them."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    argv = [sys.executable, "-m", "cagecap.server.cli", "serve", "--rig", "synthetic-8cam", "--host",
            "0.0.0.0", "--port", "0", "--no-launch", "--sessions", str(tmp_path / "s"),
            "--run-dir", str(tmp_path / "r")]
    refused = subprocess.run(argv, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60)
    assert refused.returncode == 2 and "without CURVE keys" in refused.stderr
    assert "cagecap keys init" in refused.stderr
    assert subprocess.run([*argv[:3], "keys", "init", str(tmp_path / "keys")], env=env, timeout=60).returncode == 0
    proc = subprocess.Popen([*argv, "--keys", str(tmp_path / "keys")], cwd=tmp_path, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        lines: list[str] = []
        deadline = time.monotonic() + 30
        url = None
        while time.monotonic() < deadline and proc.stdout is not None:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            m = re.search(r"dashboard: (http://\S+)", line)
            if m:
                url = m.group(1)
                break
        assert url, "".join(lines)
        token_line = next(ln for ln in lines if ln.startswith("API token"))
        token = token_line.rsplit(" ", 1)[1].strip()
        assert url.endswith(f"#token={token}") and len(token) >= 24
        base = url.split("#")[0].rstrip("/")
        assert httpx.get(base + "/api/status", timeout=10).status_code == 401
        r = httpx.get(base + "/api/status", headers={"Authorization": f"Bearer {token}"}, timeout=10)
        assert r.status_code == 200 and r.json()["rig"]["name"] == "synthetic-8cam"
    finally:
        stop_process(proc, 15)
    assert proc.returncode == 0


def test_wait_for_reports_timeouts():
    with pytest.raises(AssertionError, match="timed out"):
        wait_for(lambda: False, timeout_s=0.1, what="nothing")


def test_cross_site_pages_and_rebinding_are_refused(offline_config):
    """Without a token a loopback server still refuses other web sites (CSRF) and foreign host names."""
    with running_server(offline_config) as (base, _), client(base) as c:
        host = base.split("//")[1]
        r = c.post("/api/session/start", json={"name": "evil"}, headers={"Origin": "http://evil.example"})
        assert r.status_code == 403
        assert c.post("/api/session/stop", headers={"Origin": "null"}).status_code == 403
        assert c.get("/api/status").json()["state"] == "idle"
        r = c.post("/api/session/start", json={"name": "ok1"}, headers={"Origin": f"http://{host}"})
        assert r.status_code == 200  # the dashboard itself (same origin)
        assert c.get("/api/status", headers={"Host": "evil.example"}).status_code == 421
        assert c.get("/api/status", headers={"Host": f"localhost:{host.split(':')[1]}"}).status_code == 200
        ws_url = base.replace("http://", "ws://") + "/ws/live"
        with pytest.raises(websockets.exceptions.InvalidStatus) as info:
            websockets.sync.client.connect(ws_url, origin="http://evil.example", open_timeout=5)  # type: ignore[arg-type]
        assert info.value.response.status_code == 403
        with websockets.sync.client.connect(ws_url, origin=f"http://{host}", open_timeout=5) as ws:  # type: ignore[arg-type]
            assert json.loads(ws.recv(timeout=5))["type"] == "stats"
