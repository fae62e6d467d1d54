"""The REST API over real HTTP (uvicorn on a random port), fed by fake workers over real ZeroMQ."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from tests.server.harness import client, running_server, wait_for


def _cam(rows: list[dict], cam: str) -> dict:
    return next(r for r in rows if r["id"] == cam)


def test_status_lists_rig_and_idle_state(offline_config):
    with running_server(offline_config) as (base, _), client(base) as c:
        s = c.get("/api/status").json()
        assert s["state"] == "idle" and s["session"] is None
        assert s["rig"]["name"] == "synthetic-8cam" and len(s["rig"]["cameras"]) == 8
        assert s["uptime_s"] >= 0
        cams = c.get("/api/cameras").json()
        assert [r["id"] for r in cams] == [f"cam{i}" for i in range(8)]
        assert all(r["state"] == "waiting" for r in cams)
        assert c.get("/docs").status_code == 200 and "/api/session/start" in c.get("/openapi.json").text


def test_frames_counted_and_drops_attributed_by_cause(offline_config, fake_workers):
    with running_server(offline_config) as (base, _), client(base) as c:
        w0, w1 = fake_workers("cam0"), fake_workers("cam1")
        first = wait_for(lambda: _cam(c.get("/api/cameras").json(), "cam0")["frames"] > 0, what="cam0 frames")
        assert first
        f0 = _cam(c.get("/api/cameras").json(), "cam0")["frames"]
        w0.inject("device", 3)
        w0.inject("network", 2)
        w1.inject("detect", 5)

        def dropped() -> list[dict] | None:
            rows = c.get("/api/cameras").json()
            a, b = _cam(rows, "cam0"), _cam(rows, "cam1")
            return rows if a["dropped"]["device"] == 3 and b["dropped"]["detect"] == 5 else None

        rows = wait_for(dropped, what="drops to show")
        a, b = _cam(rows, "cam0"), _cam(rows, "cam1")
        assert a["dropped"] == {"device": 3, "host": 0, "detect": 0, "network": 2, "late": 0}
        assert b["dropped"] == {"device": 0, "host": 0, "detect": 5, "network": 0, "late": 0}
        assert a["dropped_total"] == 5
        # per mille over the last second: 3 lost of ~103 frames
        assert 20 < a["dropped_permille"]["device"] < 40 and a["dropped_permille"]["host"] == 0
        assert a["frames"] > f0 and a["state"] == "running" and a["fps"] == pytest.approx(100.0)
        assert a["detect_ms"] == pytest.approx(0.8) and a["blob_count"] == 3 and a["temperature_c"] == 41.5
        assert a["last_frame_age_s"] is not None and a["last_frame_age_s"] < 1.0
        assert _cam(rows, "cam2")["state"] == "waiting"
        text = c.get("/metrics").text
        assert 'cagecap_camera_dropped_frames_total{camera="cam0",cause="device"} 3.0' in text
        assert 'cagecap_camera_dropped_frames_total{camera="cam1",cause="detect"} 5.0' in text
        assert 'cagecap_camera_fps{camera="cam0"} 100.0' in text
        assert 'cagecap_pipeline_latency_ms_bucket{le="+Inf",stage="end_to_end"} 0.0' in text
        assert "cagecap_tracked_markers 0.0" in text


def test_session_transitions_and_409(offline_config):
    with running_server(offline_config) as (base, _), client(base) as c:
        r = c.post("/api/session/stop")
        assert r.status_code == 409 and "no session is running" in r.json()["detail"]
        r = c.post("/api/session/start", json={"name": "take-1", "record": False})
        assert r.status_code == 200 and r.json()["state"] == "live"
        assert r.json()["session"]["name"] == "take-1"
        r = c.post("/api/session/start", json={"name": "take-2"})
        assert r.status_code == 409 and "already live" in r.json()["detail"]
        r = c.post("/api/session/stop")
        assert r.status_code == 200 and r.json()["state"] == "idle"
        assert r.json()["last_session"]["name"] == "take-1"
        assert c.post("/api/session/stop").status_code == 409


@pytest.mark.parametrize("name, fragment", [
    ("../etc", "separators"), ("a/b", "separators"), ("..", "'..'"), (".hidden", "start with a letter"),
    ("", "empty"), ("x" * 65, "at most 64"), ("a b", "only letters"),
])
def test_bad_session_names_are_422(offline_config, name, fragment):
    with running_server(offline_config) as (base, _), client(base) as c:
        r = c.post("/api/session/start", json={"name": name, "record": True})
        assert r.status_code == 422
        err = r.json()["detail"][0]
        assert err["loc"] == ["body", "name"] and fragment in err["msg"]
        assert c.get("/api/status").json()["state"] == "idle"


def test_bodies_validated_with_clear_422(offline_config):
    with running_server(offline_config) as (base, _), client(base) as c:
        r = c.post("/api/session/start", json={"name": "ok", "record": "maybe"})
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "record"]
        r = c.post("/api/session/start", json={"name": "ok", "colour": 1})
        assert r.status_code == 422 and r.json()["detail"][0]["type"] == "extra_forbidden"
        r = c.post("/api/session/start", content=b"{not json", headers={"content-type": "application/json"})
        assert r.status_code == 422
        r = c.post("/api/replay", json={"session": "../../x"})
        assert r.status_code == 422
        r = c.post("/api/replay", json={"session": "missing"})
        assert r.status_code == 404 and "no recording named 'missing'" in r.json()["detail"]
        r = c.put("/api/cameras/cam0/detector", json={"threshold": -5, "bogus": 1})
        assert r.status_code == 422
        assert any("bogus" in p for p in r.json()["problems"]) and any("threshold" in p for p in r.json()["problems"])
        assert c.get("/api/jobs/nope").status_code == 404


def test_preview_has_blobs_drawn_and_detector_is_forwarded(offline_config, fake_workers):
    with running_server(offline_config) as (base, _), client(base) as c:
        w = fake_workers("cam3")
        wait_for(lambda: _cam(c.get("/api/cameras").json(), "cam3")["state"] == "running", what="cam3 up")
        r = c.get("/api/cameras/cam3/preview.jpg", params={"max_width": 640})
        assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
        assert r.headers["x-cagecap-blobs"] == "3"
        img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (512, 640, 3)
        # a green ring is drawn around each blob (sensor px * 0.5 in the preview)
        green = (img[..., 1].astype(int) - img[..., 2].astype(int)) > 60
        for x, y in zip(w.blobs["x"], w.blobs["y"]):
            cx, cy = int(round((x + 0.5) * 0.5 - 0.5)), int(round((y + 0.5) * 0.5 - 0.5))
            assert green[cy - 8:cy + 9, cx - 8:cx + 9].any(), (x, y)
        assert not green[:60, 300:].any()  # nothing drawn where there is no blob
        r = c.put("/api/cameras/cam3/detector", json={"threshold": 90, "min_area_px": 3})
        assert r.status_code == 200 and r.json()["detector"]["threshold"] == 90
        assert w.detector == {"threshold": 90, "min_area_px": 3}
        assert _cam(c.get("/api/cameras").json(), "cam3")["detector"]["threshold"] == 90
        assert c.get("/api/cameras/cam5/preview.jpg").status_code == 503  # no worker reported
        r = c.get("/api/cameras/nope/preview.jpg")
        assert r.status_code == 404 and "no camera 'nope'" in r.json()["detail"]
        assert c.put("/api/cameras/nope/detector", json={"threshold": 1}).status_code == 404


def test_scene_json_markers_labels_and_skeleton():
    from types import SimpleNamespace

    from cagecap.core import wire
    from cagecap.server.views import scene_to_json

    xyz = np.array([[0.0, 0.0, 1000.0], [np.nan, 0.0, 0.0], [100.0, 200.0, 300.0]])
    msg = SimpleNamespace(frame=7, xyz=xyz, ids=np.array([4, 5, 6]), labels=(),
                          flags=np.array([0, 0, wire.MARKER_PREDICTED], np.uint8), cameras_reported=8)
    desc = SimpleNamespace(markers={"4": "LASI", "6": "RASI"}, models=({"name": "actor", "parents": [-1, 0, 1]},))
    pose = SimpleNamespace(joints=np.array([[0, 0, 900.0], [0, 0, 1400.0], [0, 200.0, 1400.0]]))
    out = scene_to_json(msg, desc, 0.01, pose)
    assert out["frame"] == 7 and out["markers"] == [[0.0, 0.0, 1000.0], [100.0, 200.0, 300.0]]  # NaN dropped
    assert out["ids"] == [4, 6] and out["labels"] == ["LASI", "RASI"] and out["predicted"] == [False, True]
    assert out["joints"][1] == [0.0, 0.0, 1400.0] and out["bones"] == [[0, 1], [1, 2]]
    empty = scene_to_json(SimpleNamespace(frame=1, xyz=np.zeros((0, 3)), ids=np.zeros(0, np.int64)), None, 0.0)
    assert empty["markers"] == [] and "joints" not in empty


def test_recordings_listing(rig8, offline_config):
    from cagecap.core.session import SessionWriter

    root = offline_config.sessions_dir
    with SessionWriter(root / "take-ok", rig8, ["cam0", "cam1"], write_images=False) as w:
        for f in (10, 11, 12, 14):  # frame 13 of cam0 is missing: a dropped frame
            w.write("cam0", f, 1000 * f)
        for f in (10, 11, 12, 13, 14):
            w.write("cam1", f, 1000 * f)
    bad = root / "take-bad"
    bad.mkdir(parents=True)
    (bad / "session.json").write_text('{"format": "something-else"}')
    (root / "not-a-session").mkdir()
    with running_server(offline_config) as (base, _), client(base) as c:
        rows = {r["name"]: r for r in c.get("/api/sessions").json()}
        assert set(rows) == {"take-ok", "take-bad"}
        ok = rows["take-ok"]
        assert ok["ok"] and ok["rig"] == "synthetic-8cam" and ok["fps"] == 100.0
        assert ok["cameras"]["cam0"] == {"frames": 4, "first": 10, "last": 14, "missing": 1, "images": False,
                                         "blobs": True}
        assert ok["cameras"]["cam1"]["missing"] == 0 and ok["first_frame"] == 10 and ok["last_frame"] == 14
        assert ok["duration_s"] == pytest.approx(0.05) and ok["bytes"] > 0 and not ok["in_progress"]
        assert not rows["take-bad"]["ok"] and "format" in rows["take-bad"]["error"]


def test_recording_needs_local_workers(offline_config):
    with running_server(offline_config) as (base, _), client(base) as c:
        r = c.post("/api/session/start", json={"name": "take-x", "record": True})
        assert r.status_code == 409 and "cannot record" in r.json()["detail"]
        assert not (offline_config.sessions_dir / "take-x").exists()


def test_actor_model_goes_to_the_tracker(tmp_path, offline_config):
    from dataclasses import replace

    from cagecap.server.controller import Controller

    model = tmp_path / "actor.yaml"
    model.write_text("# an actor model\n")
    with Controller(replace(offline_config, model=str(model))) as ctl:
        argv = ctl.pipeline.tracker_spec().argv
        assert argv[argv.index("--model") + 1] == str(model.resolve())
        assert "--trigger" in ctl.pipeline.worker_spec("cam0", None).argv  # software sync
    from cagecap.core.errors import ConfigError

    with pytest.raises(ConfigError, match="no such file"):
        Controller(replace(offline_config, model=str(tmp_path / "missing.yaml")))
