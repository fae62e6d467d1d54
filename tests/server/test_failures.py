"""A camera that cannot open: its worker crash-loops under supervision, a recording cannot start
(ERROR with the reason, nothing left recording) and a new start is allowed."""

from __future__ import annotations

from pathlib import Path

import yaml
from cagecap.server.controller import ServerConfig

from tests.conftest import RIG_CONFIGS
from tests.server.harness import client, running_server, wait_for


def broken_rig(tmp_path: Path) -> Path:
    raw = yaml.safe_load((RIG_CONFIGS / "viky.yaml").read_text())
    raw["name"] = "viky-broken"
    raw["cameras"] = [raw["cameras"][0]]
    raw["cameras"][0]["source"]["device_id"] = "VikyTL_DEV_no_such_device"
    path = tmp_path / "rig.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


def test_camera_that_cannot_open(tmp_path, endpoints):
    cfg = ServerConfig(rig=str(broken_rig(tmp_path)), sessions_dir=tmp_path / "sessions", run_dir=tmp_path / "run",
                       endpoints=endpoints, worker_start_timeout_s=4.0)
    with running_server(cfg) as (base, controller), client(base) as c:
        ev = wait_for(lambda: [e for e in c.get("/api/status").json()["process_events"]
                               if e["process"] == "worker-red" and e["event"] == "exited"], timeout_s=30,
                      what="the worker's crash reported")
        assert ev[0]["returncode"] != 0 and "VikyTL_DEV_no_such_device" in ev[0]["log_tail"]
        r = c.post("/api/session/start", json={"name": "doomed", "record": True})
        assert r.status_code == 503 and "did not start within 4 s" in r.json()["detail"]
        s = c.get("/api/status").json()
        assert s["state"] == "error" and "doomed" in s["reason"] and s["session"] is None
        # the workers were put back without --record (the log has one line per start)
        starts = [ln for ln in (tmp_path / "run" / "logs" / "worker-red.log").read_text().splitlines()
                  if ln.startswith("--- ") and " start: " in ln]
        assert any("--record" in ln for ln in starts) and "--record" not in starts[-1]
        r = c.post("/api/session/start", json={"name": "again", "record": False})
        assert r.status_code == 200 and r.json()["state"] == "live"
