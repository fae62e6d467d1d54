"""The Viky GenICam rig (three simulated GenTL devices) live through the server: real workers."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest
from cagecap.server.controller import ServerConfig

from tests.conftest import REPO
from tests.server.harness import client, running_server, wait_for

pytest.importorskip("harvesters")


def _rows(c) -> dict[str, dict]:
    return {r["id"]: r for r in c.get("/api/cameras").json()}


def test_viky_rig_live_preview_record(tmp_path, endpoints):
    """red and green are started by the server; blue is a "remote" worker that connects in by itself."""
    cfg = ServerConfig(rig="viky", sessions_dir=tmp_path / "sessions", run_dir=tmp_path / "run",
                       endpoints=endpoints, remote_cameras=("blue",))
    remote = subprocess.Popen([sys.executable, "-m", "cagecap.server.cli", "worker", "--rig", "viky",
                               "--cameras", "blue",
                               "--connect", endpoints.blobs_connect, "--stats", endpoints.stats_connect,
                               "--trigger", endpoints.trigger_connect, "--control", "tcp://127.0.0.1:0"],
                              env=dict(os.environ, PYTHONPATH=str(REPO)), stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    try:
        _run(tmp_path, cfg)
    finally:
        remote.send_signal(signal.SIGINT)
        try:
            remote.wait(timeout=15)
        except subprocess.TimeoutExpired:
            remote.kill()
            remote.wait()


def _run(tmp_path, cfg) -> None:
    with running_server(cfg) as (base, controller), client(base) as c:
        rows = wait_for(lambda: (r := _rows(c)) and all(x["state"] == "running" and x["frames"] > 40
                                                         for x in r.values()) and r,
                        timeout_s=40, what="three Viky cameras running")
        assert set(rows) == {"red", "green", "blue"}
        for r in rows.values():
            assert r["backend"] == "genicam" and r["fps"] == pytest.approx(25, abs=6)
            assert r["blob_count"] == pytest.approx(1.0, abs=0.2)  # the moving square
            assert r["temperature_c"] is None  # Viky has no sensor
        names = {p["name"]: p for p in c.get("/api/status").json()["processes"]}
        assert {"trigger", "worker-red", "worker-green"} <= set(names) and "worker-blue" not in names
        assert rows["blue"]["remote"] and not rows["red"]["remote"]
        status = c.get("/api/status").json()
        assert status["remote_cameras"] == ["blue"]
        # Viky is not calibrated: no tracker (it could not reconstruct), said so instead of a crash loop
        assert "tracker" not in names and any("no calibration" in n for n in status["notes"])
        f0 = rows["red"]["frames"]
        wait_for(lambda: _rows(c)["red"]["frames"] >= f0 + 10, what="red frames to advance")

        # The square bounces off the frame edges at 1 px per frame (25 fps here): it can sit within
        # 30 px of a border for over a second, so space the previews out instead of taking them back to back.
        for attempt in range(20):
            if attempt:
                time.sleep(0.4)
            r = c.get("/api/cameras/green/preview.jpg", params={"max_width": 400})
            assert r.status_code == 200 and r.headers["x-cagecap-blobs"] == "1"
            img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
            assert img.shape == (400, 400, 3)
            dark = img.max(axis=2) < 60  # the black 20x20 square
            ys, xs = np.nonzero(dark)
            if xs.size and 30 < xs.min() and xs.max() < 370 and 30 < ys.min() and ys.max() < 370:
                break
        else:
            pytest.fail("the square stayed at the border in 20 previews over 8 s")
        assert 250 < xs.size < 600
        cy, cx = ys.mean(), xs.mean()
        green = (img[..., 1].astype(int) - img[..., 2].astype(int)) > 60
        gy, gx = np.nonzero(green)
        assert gx.size > 20
        # the blob ring is centred on the square (within 2 px)
        assert abs(gx.mean() - cx) < 2 and abs(gy.mean() - cy) < 2

        r = c.post("/api/session/start", json={"name": "viky-take", "record": True})
        assert r.status_code == 200 and r.json()["state"] == "recording", r.text
        rec_pids = {k: v["pid"] for k, v in _rows(c).items()}
        r = c.post("/api/replay", json={"session": "viky-take"})
        assert r.status_code == 409 and "being recorded" in r.json()["detail"]
        listed = {x["name"]: x for x in c.get("/api/sessions").json()}
        assert listed["viky-take"]["in_progress"]
        wait_for(lambda: all(x["frames"] > 25 for x in _rows(c).values()), timeout_s=20,
                 what="one second of recording")
        r = c.post("/api/session/stop")
        assert r.status_code == 200 and r.json()["state"] == "idle"
        rec = r.json()["recording"]
        assert rec["ok"] and set(rec["cameras"]) == {"red", "green"}  # the remote camera records on its host
        for cam in rec["cameras"].values():
            assert cam["frames"] >= 25 and cam["images"] and cam["blobs"]
        # all three cameras share frame numbers (one software trigger): their ranges overlap
        lo = max(cam["first"] for cam in rec["cameras"].values())
        hi = min(cam["last"] for cam in rec["cameras"].values())
        assert hi - lo >= 20
        listed = c.get("/api/sessions").json()
        assert [s["name"] for s in listed] == ["viky-take"]
        # the local workers were restarted for the recording and again after it; the remote one was not
        now = wait_for(lambda: (r := _rows(c)) and all(r[k]["pid"] != rec_pids[k] and r[k]["state"] == "running"
                                                         for k in ("red", "green")) and r,
                       timeout_s=40, what="live workers back after the recording")
        assert now["blue"]["pid"] == rec_pids["blue"]
        r = c.post("/api/session/start", json={"name": "viky-take", "record": True})
        assert r.status_code == 409 and "exists already" in r.json()["detail"]
