"""A full disk is a session error, not a restart loop: a real server records onto a small tmpfs."""

from __future__ import annotations

import json
import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest
from cagecap.core.recovery import stored_frames
from cagecap.core.session import SessionReader
from cagecap.server.controller import ServerConfig
from cagecap.server.pipeline import PipelineEndpoints
from cagecap.synth.small_rig import write_small_synthetic_rig

from tests.conftest import mounted_tmpfs

from .harness import client, running_server, wait_for


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    with mounted_tmpfs(tmp_path / "small", "4m") as mnt:
        yield mnt


@pytest.mark.timeout(180)
def test_disk_full_ends_the_recording_not_the_service(tmp_path: Path, small_disk: Path) -> None:
    rig = write_small_synthetic_rig(tmp_path / "rig.yaml", n_cameras=2, fps=20.0)
    cfg = ServerConfig(rig=str(rig), sessions_dir=small_disk, run_dir=tmp_path / "run",
                       endpoints=PipelineEndpoints.random())
    with running_server(cfg) as (base, controller), client(base) as c:
        wait_for(lambda: all(r["state"] == "running" for r in c.get("/api/cameras").json()), timeout_s=60,
                 every_s=0.3, what="both cameras streaming")
        r = c.post("/api/session/start", json={"name": "full", "record": True})
        assert r.status_code == 200, r.text
        restarts0 = {p["name"]: p["restarts"] for p in c.get("/api/status").json()["processes"]}
        st = wait_for(lambda: (s := c.get("/api/status").json())["reason"] and s, timeout_s=60, every_s=0.3,
                      what="the disk-full reason")
        assert "disk full on" in st["reason"] and "at frame" in st["reason"], st["reason"]
        assert st["state"] == "recording" and st["disk"]["warning"]
        # the workers stream on (not restarted into the same failure)
        f0 = {r["id"]: r["frames"] for r in c.get("/api/cameras").json()}
        wait_for(lambda: all(r["frames"] > f0[r["id"]] + 10 and r["state"] == "running"
                             for r in c.get("/api/cameras").json()), timeout_s=20, what="blobs streaming on")
        assert {p["name"]: p["restarts"] for p in c.get("/api/status").json()["processes"]} == restarts0
        assert 'cagecap_sessions_disk_low 1.0' in c.get("/metrics").text
        r = c.post("/api/session/stop")
        assert r.status_code == 200, r.text
        listed = {s["name"]: s for s in c.get("/api/sessions").json()}
        full = listed["full"]
        assert full["complete"] is False and "disk full" in full["reason"]
        assert all(v["frames"] > 0 for v in full["cameras"].values())
        path = small_disk / "full"
        reader = SessionReader(path)
        for take in reader.cameras():  # everything written before the disk filled: listed and readable
            assert stored_frames(path / take.id) == set(take.frames.tolist())  # nothing torn, nothing unlisted
            for f in take.frames.tolist():
                assert take.image(f).shape == (256, 320)
        cap = json.loads((path / "capture.json").read_text())
        assert cap["complete"] is False and cap["balanced"] and cap["unaccounted"] == 0, cap
        assert any(v["drops"].get("disk_full", 0) > 0 for v in cap["cameras"].values())
        # the service is up and records the next session once there is room again
        shutil.rmtree(path)
        r = c.post("/api/session/start", json={"name": "next", "record": True})
        assert r.status_code == 200 and r.json()["state"] == "recording", r.text
        wait_for(lambda: SessionReader(small_disk / "next").camera("cam0").frames.size > 5, timeout_s=30,
                 what="the next session recording")
        r = c.post("/api/session/stop")
        assert r.status_code == 200, r.text
        nxt = {s["name"]: s for s in c.get("/api/sessions").json()}["next"]
        assert nxt["complete"] is True and nxt["ok"], nxt
