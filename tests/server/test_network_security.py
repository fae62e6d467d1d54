"""A cage on a lab network: the server's ZeroMQ sockets bound to 0.0.0.0 with CURVE keys, attacked
from other loopback addresses (127.0.0.3, .4) by clients with no key and with a wrong key, while an
authorised remote worker (connecting from 127.0.0.2) streams.  Real processes: the server's tracker,
trigger master and two local workers, and a `cagecap worker` subprocess for the remote camera."""

from __future__ import annotations

import os
import select
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest
import zmq
from cagecap.core import curve, wire
from cagecap.core.blobs import make_blobs
from cagecap.core.rig import load_rig, save_rig
from cagecap.server.controller import Controller, ServerConfig
from cagecap.server.pipeline import PipelineEndpoints, free_tcp_ports

from tests.conftest import REPO
from tests.server.harness import client, running_server, stop_process, wait_for

TOKEN = "network-test-token-0123456789"
CAMERAS = ("cam0", "cam3", "cam5")  # cam5 runs "on another host"
REMOTE = "cam5"
ATTACKERS = ("none", "wrong")


@dataclass
class Cage:
    base: str
    ctl: Controller
    keys: Path
    ports: dict[str, int]

    def tracker(self) -> dict:
        return wait_for(lambda: self.ctl.aggregator.tracker_stats, what="tracker status")


def _ep(ports: dict[str, int], what: str, source: str) -> str:
    return f"tcp://{source}:0;127.0.0.1:{ports[what]}"


@pytest.fixture(scope="module")
def cage(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Cage]:
    d = tmp_path_factory.mktemp("cage")
    keys = d / "keys"
    curve.init_keys(keys)
    curve.add_worker(keys, "remote5", [REMOTE])
    rig = load_rig("synthetic-8cam")
    rig = replace(rig, fps=20.0, cameras=tuple(c for c in rig.cameras if c.id in CAMERAS))
    rig_path = d / "rig.yaml"
    save_rig(rig, rig_path)
    ports = dict(zip(("blobs", "frames", "stats", "trigger", "status"), free_tcp_ports(5), strict=True))
    eps = PipelineEndpoints(blobs=f"tcp://0.0.0.0:{ports['blobs']}", frames=f"tcp://0.0.0.0:{ports['frames']}",
                            stats_bind=f"tcp://0.0.0.0:{ports['stats']}",
                            stats_connect=f"tcp://127.0.0.1:{ports['stats']}",
                            trigger=f"tcp://0.0.0.0:{ports['trigger']}",
                            tracker_status=f"tcp://127.0.0.1:{ports['status']}")
    cfg = ServerConfig(rig=str(rig_path), sessions_dir=d / "sessions", run_dir=d / "run", host="0.0.0.0",
                       remote_cameras=(REMOTE,), endpoints=eps, keys=str(keys))
    env = dict(os.environ, PYTHONPATH=str(REPO))
    with running_server(cfg, token=TOKEN) as (base, ctl):
        remote = subprocess.Popen(
            [sys.executable, "-m", "cagecap.server.cli", "worker", "--rig", str(rig_path), "--cameras", REMOTE,
             "--connect", _ep(ports, "blobs", "127.0.0.2"), "--stats", _ep(ports, "stats", "127.0.0.2"),
             "--trigger", _ep(ports, "trigger", "127.0.0.2"), "--control", "tcp://127.0.0.2:0",
             "--keys", str(keys / "workers" / "remote5")],
            env=env, cwd=d, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            with client(base, TOKEN) as c:
                wait_for(lambda: all(r["state"] == "running" and r["frames"] > 10
                                     for r in c.get("/api/cameras").json()),
                         timeout_s=90, what="the three cameras running")
                wait_for(lambda: len(c.get("/api/scene").json()["markers"]) >= 5, timeout_s=60, what="3D markers")
            yield Cage(base, ctl, keys, ports)
        finally:
            stop_process(remote, 20)


def _client_socket(ctx: zmq.Context, kind: int, who: str, keys: Path) -> zmq.Socket:
    """A socket of an attacker with no key ("none"), a key the server does not know ("wrong"), or the
    authorised remote worker's key ("remote5")."""
    s = ctx.socket(kind)
    s.setsockopt(zmq.LINGER, 0)
    if who == "wrong":
        pub, sec = zmq.curve_keypair()
        s.curve_secretkey, s.curve_publickey = sec, pub
        s.curve_serverkey = curve.CurveKeys.load(keys).public
    elif who == "remote5":
        curve.CurveKeys.load(keys / "workers" / "remote5").client_socket(s)
    return s


def _received(ctx: zmq.Context, who: str, cage: Cage, what: str, topic: bytes, source: str,
              seconds: float = 2.0) -> list[wire.Message]:
    sub = _client_socket(ctx, zmq.SUB, who, cage.keys)
    sub.setsockopt(zmq.SUBSCRIBE, topic)
    sub.connect(_ep(cage.ports, what, source))
    got: list[wire.Message] = []
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if sub.poll(50):
            got.append(wire.decode(sub.recv_multipart()))
    sub.close(0)
    return got


def test_authorised_remote_worker_streams_and_its_frames_are_reconstructed(cage: Cage):
    with client(cage.base, TOKEN) as c:
        rows = {r["id"]: r for r in c.get("/api/cameras").json()}
        assert set(rows) == set(CAMERAS)
        assert rows[REMOTE]["remote"] and rows[REMOTE]["state"] == "running" and rows[REMOTE]["frames"] > 10
        r = c.get(f"/api/cameras/{REMOTE}/preview.jpg")  # the server reaches the remote REP over CURVE
        assert r.status_code == 200 and r.content[:2] == b"\xff\xd8" and int(r.headers["X-Cagecap-Blobs"]) > 5
    before = cage.tracker()["cameras"][REMOTE]["received"]
    ctx = zmq.Context()
    try:  # a third-party client with an authorised key: 3D frames in which cam5 saw markers
        frames = [m for m in _received(ctx, "remote5", cage, "frames", b"", "127.0.0.3") if m.KIND == "frame3d"]
    finally:
        ctx.destroy(0)
    assert len(frames) >= 10
    # Frame3D.cameras: (K, ceil(C/8)) bytes, bit c of marker k set when camera c saw it
    seen = np.array([np.unpackbits(f.cameras, axis=1, bitorder="little")[:, :len(CAMERAS)].sum(axis=0)
                     for f in frames])  # (frames, C) markers each camera contributed to
    remote = seen[:, CAMERAS.index(REMOTE)]
    assert (remote > 0).mean() >= 0.8 and remote.mean() >= 2, seen.tolist()
    assert np.mean([f.xyz.shape[0] for f in frames]) >= 5
    wait_for(lambda: cage.tracker()["cameras"][REMOTE]["received"] > before + 10, what="cam5 packets")


@pytest.mark.parametrize("who", ATTACKERS)
def test_without_the_right_key_no_frame3d_or_trigger_is_received(cage: Cage, who: str):
    ctx = zmq.Context()
    try:
        assert _received(ctx, who, cage, "frames", b"", "127.0.0.3") == []
        assert _received(ctx, who, cage, "trigger", b"", "127.0.0.3", seconds=1.0) == []
        # the same subscription with the authorised key gets both (the test can fail)
        assert any(m.KIND == "frame3d" for m in _received(ctx, "remote5", cage, "frames", b"", "127.0.0.4", 1.0))
        assert any(m.KIND == "trigger" for m in _received(ctx, "remote5", cage, "trigger", b"", "127.0.0.4", 1.0))
    finally:
        ctx.destroy(0)


def _heartbeat(camera: str, seq: int, **kw: object) -> list:
    fields: dict = dict(camera_id=camera, seq=seq, time_ns=time.time_ns(), state="running", frames=10 ** 6,
                        frames_sent=10 ** 6, last_frame=10 ** 6, fps=100.0, host="attacker", pid=424242,
                        control_endpoint="", backend="synthetic", error="", drops={}, drop_permille={},
                        detect_ms=1.0, detect_ms_p99=1.0, blob_count=20.0, queue_depths={})
    fields.update(kw)
    return wire.encode(wire.WorkerStats(**fields))


def _attack_stats(ctx: zmq.Context, who: str, cage: Cage, messages: list[list], seconds: float = 2.0) -> None:
    pub = _client_socket(ctx, zmq.PUB, who, cage.keys)
    pub.connect(_ep(cage.ports, "stats", "127.0.0.4"))
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        for m in messages:
            pub.send_multipart(m)
        time.sleep(0.02)
    pub.close(0)


@pytest.mark.parametrize("who", [*ATTACKERS, "remote5"])
def test_forged_heartbeats_add_no_camera_and_change_no_state(cage: Cage, who: str):
    """remote5 is authorised, but for cam5 only: its heartbeats for cam0 or `intruder` are refused too."""
    before = cage.ctl.aggregator.counters()
    forged = [_heartbeat("intruder", 1), _heartbeat("cam0", 2, state="error", error="forged")]
    ctx = zmq.Context()
    try:
        import threading
        t = threading.Thread(target=_attack_stats, args=(ctx, who, cage, forged))
        t.start()
        with client(cage.base, TOKEN) as c:
            while t.is_alive():
                rows = {r["id"]: r for r in c.get("/api/cameras").json()}
                assert set(rows) == set(CAMERAS)
                assert rows["cam0"]["state"] == "running" and rows["cam0"]["pid"] != 424242
                assert rows["cam0"]["error"] == ""
                time.sleep(0.1)
        t.join()
    finally:
        ctx.destroy(0)
    after = cage.ctl.aggregator.counters()
    if who == "remote5":  # reached the server, refused by identity
        assert after["rejected_unauthorised"] >= before["rejected_unauthorised"] + 20
    elif who == "wrong":  # refused by ZAP at the handshake
        assert after["keys_denied"] > before["keys_denied"]
    else:  # no CURVE at all: the handshake fails on the mechanism, nothing reaches ZAP or the decoder
        assert after["rejected_unauthorised"] == before["rejected_unauthorised"]
        assert after["keys_denied"] == before["keys_denied"]
    assert after["malformed"] == before["malformed"]


@pytest.mark.parametrize("who", [*ATTACKERS, "remote5"])
def test_the_server_never_dials_a_forged_control_endpoint(cage: Cage, who: str):
    lsock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    lsock.bind(("127.0.0.3", 0))
    lsock.listen(8)
    evil = f"tcp://127.0.0.3:{lsock.getsockname()[1]}"
    before = cage.ctl.aggregator.counters()["rejected_control_endpoint"]
    forged = [_heartbeat("intruder", 1, control_endpoint=evil),
              _heartbeat(REMOTE, 1, control_endpoint=evil, pid=os.getpid())]
    ctx = zmq.Context()
    try:
        _attack_stats(ctx, who, cage, forged, seconds=1.0)
        with client(cage.base, TOKEN) as c:
            assert c.get("/api/cameras/intruder/preview.jpg").status_code in (404, 503)
            r = c.get(f"/api/cameras/{REMOTE}/preview.jpg")
            assert r.status_code in (200, 503, 504)  # the real worker answers (or is busy): never the attacker
            c.put(f"/api/cameras/{REMOTE}/detector", json={"threshold": 61})
        assert select.select([lsock], [], [], 0.5)[0] == [], "the server connected to the attacker"
    finally:
        ctx.destroy(0)
        lsock.close()
    if who == "remote5":  # authorised for cam5, but its endpoint is not where it connects from
        assert cage.ctl.aggregator.counters()["rejected_control_endpoint"] > before
    assert cage.ctl.aggregator.control_endpoint(REMOTE) is not None
    assert cage.ctl.aggregator.control_endpoint(REMOTE).startswith("tcp://127.0.0.2:")


@pytest.mark.parametrize("who", [*ATTACKERS, "remote5"])
def test_injected_blob_packets_never_reach_the_tracker(cage: Cage, who: str):
    before = cage.tracker()
    blobs = make_blobs(np.linspace(100, 1100, 40), np.linspace(100, 900, 40), area=np.full(40, 30.0))
    push = None
    ctx = zmq.Context()
    try:
        push = _client_socket(ctx, zmq.PUSH, who, cage.keys)
        push.setsockopt(zmq.SNDHWM, 10)
        push.connect(_ep(cage.ports, "blobs", "127.0.0.3"))
        deadline = time.monotonic() + 1.5
        n = 0
        while time.monotonic() < deadline:
            for cam in ("cam0", "ghost"):
                pkt = wire.BlobPacket(camera_id=cam, frame=10 ** 7 + n, trigger=10 ** 7 + n, device_timestamp_ns=0,
                                      host_timestamp_ns=time.time_ns(), exposure_us=100.0, detect_us=1.0, flags=0,
                                      blobs=blobs, sent_ns=time.time_ns())
                try:
                    push.send_multipart(wire.encode(pkt), zmq.NOBLOCK)
                except zmq.Again:
                    pass
            n += 1
            time.sleep(0.01)
        time.sleep(1.2)  # the server polls the tracker's counters twice a second
        after = cage.tracker()
    finally:
        ctx.destroy(0)
    assert after["unknown_camera"] == before["unknown_camera"]  # no `ghost` packet was decoded
    # a decoded cam0 packet numbered 10**7 would be counted out of window (the real cameras' own late
    # frames on a loaded machine are not the attacker's: not asserted)
    assert after["out_of_window"] == before["out_of_window"]
    assert after["rejected"] == before["rejected"]
    if who == "remote5":
        assert after["unauthorised"] >= before["unauthorised"] + 100
    elif who == "wrong":
        assert after["keys_denied"] > before["keys_denied"]
    else:
        assert after["unauthorised"] == before["unauthorised"]
    with client(cage.base, TOKEN) as c:  # no ghost: every published marker is inside the volume, frames flow
        scene = c.get("/api/scene").json()
        assert len(scene["markers"]) >= 3 and scene["frame"] < 10 ** 6


def test_a_worker_without_keys_refuses_a_non_loopback_endpoint(tmp_path: Path):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    r = subprocess.run([sys.executable, "-m", "cagecap.server.cli", "worker", "--rig", "synthetic-8cam", "--cameras",
                        "cam0", "--connect", "tcp://127.0.0.1:1", "--control", "tcp://0.0.0.0:0", "--seconds", "1"],
                       env=env, cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "without CURVE keys" in (r.stdout + r.stderr), r.stdout + r.stderr
