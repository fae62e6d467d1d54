"""core.curve: key folders (cagecap keys), the shared ZAP handler and identity from the socket."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zmq
from cagecap.core import curve
from cagecap.core.errors import ConfigError

from tests.conftest import REPO


def test_keys_cli_makes_a_server_pair_and_admits_workers(tmp_path: Path):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    cli = [sys.executable, "-m", "cagecap.server.cli", "keys"]
    keys = tmp_path / "keys"
    assert subprocess.run([*cli, "init", str(keys)], env=env, capture_output=True, timeout=60).returncode == 0
    r = subprocess.run([*cli, "init", str(keys)], env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "exists already" in r.stderr  # never replaced by accident
    r = subprocess.run([*cli, "add-worker", "hostB", "--keys", str(keys), "--cameras", "cam4,cam5"], env=env,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "cam4, cam5" in r.stdout, r.stderr
    r = subprocess.run([*cli, "list", "--keys", str(keys)], env=env, capture_output=True, text=True, timeout=60)
    assert "hostB" in r.stdout and "cam4, cam5" in r.stdout
    assert oct((keys / "server.key_secret").stat().st_mode & 0o777) == "0o600"
    server = curve.CurveKeys.load(keys)
    worker = curve.CurveKeys.load(keys / "workers" / "hostB")
    assert server.name == curve.SERVER and worker.name == "hostB"
    assert worker.server_public == server.public and set(worker.peers) == {curve.SERVER}
    assert server.peers["hostB"].public == worker.public and server.peers["hostB"].cameras == ("cam4", "cam5")
    assert not (keys / "workers" / "hostB" / curve.SERVER_SECRET).exists()  # the folder to copy has no server secret
    assert server.may_speak_for("hostB", "cam5") and not server.may_speak_for("hostB", "cam0")
    assert server.may_speak_for(curve.SERVER, "cam0") and not server.may_speak_for("", "cam5")


@pytest.mark.parametrize("bad", ["", "server", "../x", "a/b", "-x"])
def test_worker_names_are_checked(tmp_path: Path, bad: str):
    curve.init_keys(tmp_path)
    with pytest.raises(ConfigError):
        curve.add_worker(tmp_path, bad)


def test_a_missing_folder_says_how_to_make_one(tmp_path: Path):
    with pytest.raises(ConfigError, match="cagecap keys init"):
        curve.CurveKeys.load(tmp_path / "nope")


@pytest.mark.parametrize(("endpoint", "loopback"), [
    ("tcp://127.0.0.1:5555", True), ("tcp://127.0.0.2:0;127.0.0.1:5", True), ("tcp://localhost:1", True),
    ("tcp://[::1]:5", True), ("ipc:///tmp/x", True), ("inproc://x", True), ("tcp://*:5555", False),
    ("tcp://0.0.0.0:5555", False), ("tcp://10.0.0.5:5555", False), ("tcp://host-b:5555", False)])
def test_non_loopback_endpoints_need_keys(tmp_path: Path, endpoint: str, loopback: bool):
    assert curve.is_loopback_endpoint(endpoint) == loopback
    if loopback:
        curve.require_keys(endpoint, None, "test")
    else:
        with pytest.raises(ConfigError, match="without CURVE keys"):
            curve.require_keys(endpoint, None, "test")
    curve.init_keys(tmp_path)
    curve.require_keys(endpoint, curve.CurveKeys.load(tmp_path), "test")  # with keys: anything


def test_zap_admits_known_keys_and_names_each_message(tmp_path: Path):
    """A PULL bound as CURVE server: the admitted worker's packets arrive named by its key, a stranger's
    handshake is denied (counted), a plain client gets nothing through; two handlers share one context."""
    curve.init_keys(tmp_path)
    curve.add_worker(tmp_path, "w1", ["cam1"])
    server = curve.CurveKeys.load(tmp_path)
    ctx, other = zmq.Context(), zmq.Context()
    try:
        zap, zap2 = server.zap(ctx), server.zap(ctx)
        assert zap is zap2
        pull = server.server_socket(ctx.socket(zmq.PULL))
        port = pull.bind_to_random_port("tcp://127.0.0.1")
        good = curve.CurveKeys.load(tmp_path / "workers" / "w1").client_socket(other.socket(zmq.PUSH))
        good.connect(f"tcp://127.0.0.2:0;127.0.0.1:{port}")
        stranger = other.socket(zmq.PUSH)
        pub, sec = zmq.curve_keypair()
        stranger.curve_secretkey, stranger.curve_publickey, stranger.curve_serverkey = sec, pub, server.public
        stranger.connect(f"tcp://127.0.0.1:{port}")
        plain = other.socket(zmq.PUSH)
        plain.connect(f"tcp://127.0.0.1:{port}")
        for s, body in ((good, b"good"), (stranger, b"stranger"), (plain, b"plain")):
            for _ in range(3):
                s.send(body, zmq.NOBLOCK) if s is not good else s.send(body)
        got = []
        deadline = time.monotonic() + 3
        while time.monotonic() < deadline and len(got) < 3:
            if pull.poll(100):
                f = pull.recv(copy=False)
                got.append((f.bytes, curve.user_id(f), curve.peer_address(f)))
        time.sleep(0.3)
        while pull.poll(50):
            got.append((pull.recv(), "", ""))
        assert got[:3] == [(b"good", "w1", "127.0.0.2")] * 3 and len(got) == 3, got
        assert zap.denied >= 1
        zap2.close()
        zap.close()
    finally:
        ctx.destroy(0)
        other.destroy(0)
