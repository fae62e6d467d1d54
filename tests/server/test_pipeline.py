"""The synthetic cage through the server, end to end: real workers (and tracker) as child processes.

A 4-camera cut of the synthetic 8-camera rig at 20 Hz (the machine running the suite has 2 cores),
one camera losing 30 % of its frames on the "device".  Through the HTTP API: frames are counted,
the injected drops show under ``device`` on that camera only, a take is recorded, stopped, listed,
replayed, and the replay's outputs are fetched.
"""

from __future__ import annotations

import csv
import io
import json
import os
import signal
from collections import Counter
from pathlib import Path

import yaml
from cagecap.core.rig import load_rig
from cagecap.server.controller import ServerConfig

from tests.conftest import RIG_CONFIGS
from tests.server.harness import BROWSER_MISSING, chromium_page, client, running_server, wait_for

CAMS = ("cam0", "cam2", "cam4", "cam6")
DROPPY = "cam2"
FPS = 20.0


def small_rig(tmp_path: Path) -> Path:
    raw = yaml.safe_load((RIG_CONFIGS / "synthetic-8cam.yaml").read_text())
    raw["name"] = "synthetic-4cam-test"
    raw["fps"] = FPS
    raw["cameras"] = [c for c in raw["cameras"] if c["id"] in CAMS]
    for c in raw["cameras"]:
        if c["id"] == DROPPY:
            c["source"]["drop_frames"] = 0.3
    path = tmp_path / "rig.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    load_rig(path)  # valid
    return path


def _rows(c) -> dict[str, dict]:
    return {r["id"]: r for r in c.get("/api/cameras").json()}


def test_synthetic_session_live_record_replay(tmp_path, endpoints):
    cfg = ServerConfig(rig=str(small_rig(tmp_path)), sessions_dir=tmp_path / "sessions", run_dir=tmp_path / "run",
                       endpoints=endpoints)
    with running_server(cfg) as (base, controller), client(base) as c:
        rows = wait_for(lambda: (r := _rows(c)) and all(x["state"] == "running" and x["frames"] >= 60
                                                         for x in r.values()) and r,
                        timeout_s=60, what="four synthetic cameras with 3 s of frames")
        assert set(rows) == set(CAMS)
        for cam, r in rows.items():
            assert FPS * 0.4 < r["fps"] <= FPS * 1.2, cam  # (a loaded machine renders slower)
            assert r["blob_count"] > 10  # the virtual actor's markers
            assert r["detect_ms"] > 0
        # injected device drops on cam2, attributed to "device" on cam2; the other cameras lose frames
        # only when the loaded machine renders too slowly (also "device", like a camera that cannot keep up)
        d = rows[DROPPY]
        lost = d["dropped"]["device"]
        ratio = lost / (lost + d["frames"])
        assert 0.1 < ratio < 0.6, d["dropped"]
        assert d["dropped"]["host"] == 0  # (late packets can happen on a loaded machine: not asserted)
        others = sorted(rows[x]["dropped"]["device"] / (rows[x]["dropped"]["device"] + rows[x]["frames"])
                        for x in CAMS if x != DROPPY)
        assert ratio - others[1] > 0.1, (ratio, others)
        # and they show per mille over the last second while they happen
        wait_for(lambda: _rows(c)[DROPPY]["dropped_permille"]["device"] > 20, timeout_s=10,
                 what="device drops per mille on cam2")
        metrics = c.get("/metrics").text
        assert f'cagecap_camera_dropped_frames_total{{camera="{DROPPY}",cause="device"}}' in metrics

        # the scene: 3D markers from the tracker
        # (4 cameras of the ring see most of the ~40 markers; tracks are confirmed over a few frames)
        scene = wait_for(lambda: len((s := c.get("/api/scene").json())["markers"]) > 10 and s, timeout_s=30,
                         what="more than 10 3D markers from the tracker")
        assert all(-2500 < m[0] < 2500 and -2500 < m[1] < 2500 and -100 < m[2] < 2600 for m in scene["markers"])

        # the dashboard in a real browser shows the live cameras and draws the markers
        if BROWSER_MISSING is None:  # the browser part is tests/e2e/test_dashboard.py's to require
            errors: list[str] = []
            with chromium_page(str(tmp_path / "chrome"), errors) as page:
                page.goto(base + "/")  # type: ignore[attr-defined]
                page.wait_for_selector('.tile[data-camera="cam6"]', timeout=20000)  # type: ignore[attr-defined]
                frames = page.locator('.tile[data-camera="cam0"] [data-k="frames"]')  # type: ignore[attr-defined]
                n0 = wait_for(lambda: int(frames.inner_text() or 0), what="frames in a tile")
                wait_for(lambda: int(frames.inner_text()) > n0, what="the tile's frame counter to move")
                canvas = page.locator("canvas#scene")  # type: ignore[attr-defined]
                wait_for(lambda: int(canvas.get_attribute("data-markers") or 0) > 10, what="markers drawn")
                page.wait_for_function("""() => [...document.querySelectorAll('.tile img')]  // previews
                    .filter(i => i.complete && i.naturalWidth > 0).length === 4""", timeout=20000)
                if os.environ.get("CAGECAP_SCREENSHOT"):
                    page.screenshot(path=os.environ["CAGECAP_SCREENSHOT"].replace(".png", "-live.png"))
            assert errors == []

        # supervision: the tracker crashes, it is restarted and reported, 3D frames come back
        pid = wait_for(lambda: controller.supervisor.pid("tracker"), what="a running tracker")
        os.kill(pid, signal.SIGKILL)
        ev = wait_for(lambda: [e for e in c.get("/api/status").json()["process_events"]
                               if e["process"] == "tracker" and e["event"] == "exited"
                               and e["returncode"] == -signal.SIGKILL],
                      timeout_s=20, what="the crash reported")
        assert ev
        wait_for(lambda: controller.supervisor.pid("tracker") not in (None, pid), timeout_s=20,
                 what="the tracker restarted")
        assert next(p for p in c.get("/api/status").json()["processes"] if p["name"] == "tracker")["restarts"] >= 1
        seen = c.get("/api/scene").json()["frame"]
        wait_for(lambda: (f := c.get("/api/scene").json()["frame"]) is not None and f > seen, timeout_s=30,
                 what="3D frames after the restart")

        # record a take
        r = c.post("/api/session/start", json={"name": "synth-take", "record": True})
        assert r.status_code == 200 and r.json()["state"] == "recording", r.text
        start = {k: v["frames"] for k, v in _rows(c).items()}
        wait_for(lambda: all(_rows(c)[k]["frames"] >= 40 for k in start), timeout_s=40,
                 what="two seconds recorded")
        r = c.post("/api/session/stop")
        assert r.status_code == 200, r.text
        rec = r.json()["recording"]
        assert rec["ok"] and set(rec["cameras"]) == set(CAMS) and rec["fps"] == FPS
        for cam, info in rec["cameras"].items():
            assert info["frames"] >= 30 and info["images"] and info["blobs"], cam
        assert rec["cameras"][DROPPY]["missing"] > 0  # dropped frames are gaps in frames.csv
        # SESSION/capture.json: every camera's account from the session folder, balanced
        cap = json.loads((tmp_path / "sessions" / "synth-take" / "capture.json").read_text())
        assert cap["format"] == "cagecap.capture" and set(cap["cameras"]) == set(CAMS)
        assert cap["complete"] and cap["balanced"] and cap["unaccounted"] == 0
        for cam, info in cap["cameras"].items():
            assert info["recording_error"] == "" and info["balanced"], (cam, info)
            assert info["recorded"] == rec["cameras"][cam]["frames"], (cam, info)
            assert info["recorded"] + sum(info["drops"].values()) == info["triggered"], (cam, info)
        assert cap["cameras"][DROPPY]["drops"]["device"] > 0
        listed = c.get("/api/sessions").json()
        assert [s["name"] for s in listed] == ["synth-take"]

        # replay it through the API and fetch the results
        r = c.post("/api/replay", json={"session": "synth-take", "blobs": True})
        assert r.status_code == 202, r.text
        job = r.json()
        done = wait_for(lambda: (j := c.get(f"/api/jobs/{job['id']}").json())["state"] in ("done", "failed") and j,
                        timeout_s=120, every_s=0.5, what="the replay job")
        assert done["state"] == "done", done.get("error")
        names = {f["name"] for f in done["files"]}
        assert {"markers.c3d", "markers.csv", "report.json"} <= names
        report = done["report"]
        assert report["format"] == "cagecap.report" and set(report["cameras"]) == set(CAMS)
        assert report["frames"]["assembled"] >= 30
        assert all(report["cameras"][cam]["frames_received"] >= 25 for cam in CAMS)
        text = c.get(f"/api/jobs/{job['id']}/files/markers.csv").text
        rows_csv = list(csv.DictReader(io.StringIO(text)))
        assert rows_csv and set(rows_csv[0]) >= {"frame", "label", "x", "y", "z", "residual", "cameras"}
        frames = {int(x["frame"]) for x in rows_csv}
        # the frames that at least three cameras recorded (the tracker's min_cameras for a new marker)
        # are the ones it must reconstruct: a loaded machine records fewer frames than it triggers
        session = tmp_path / "sessions" / "synth-take"
        per_cam = [{int(r["frame"]) for r in csv.DictReader(io.StringIO((session / cam / "frames.csv").read_text()))}
                   for cam in CAMS]
        views = {f: sum(f in s for s in per_cam) for f in set().union(*per_cam)}
        three = {f for f, n in views.items() if n >= 3}
        why = (f"markers in {len(frames)} frames; frames by number of views {Counter(views.values())}, "
               f"with markers {Counter(views[f] for f in frames if f in views)}; "
               f"report frames {report['frames']}, markers {report['markers'].get('ids')} ids, "
               f"received {[report['cameras'][c]['frames_received'] for c in CAMS]}")
        assert len(three) >= 10, why
        assert len(frames & three) >= 0.8 * len(three), why
        raw = c.get(f"/api/jobs/{job['id']}/files/report.json").json()
        assert raw == json.loads(json.dumps(report))
        assert c.get(f"/api/jobs/{job['id']}/files/../../etc/passwd").status_code == 404
    # the lifespan closed the controller: every child is gone
    assert controller.supervisor.status() == []

