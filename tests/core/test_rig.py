"""Rig file: strict validation with paths, round trip, shipped rigs."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import yaml
from cagecap.core.errors import ConfigError
from cagecap.core.rig import dump_rig, list_bundled_rigs, load_rig, rig_from_dict, save_rig

GOOD = {
    "name": "example",
    "fps": 100,
    "cameras": [
        {"id": "cam0", "backend": "synthetic", "resolution": [1280, 1024],
         "calibration": {"K": [[1000, 0, 639.5], [0, 1000, 511.5], [0, 0, 1]], "dist": [0, 0, 0, 0, 0],
                         "rvec": [0, 0, 0], "tvec": [0, 0, 3000]}},
        {"id": "cam1", "backend": "synthetic", "resolution": [1280, 1024]},
    ],
}


def problems_of(raw: dict) -> list[str]:
    with pytest.raises(ConfigError) as ei:
        rig_from_dict(raw, "rig.yaml")
    return ei.value.problems


def test_architecture_example_loads() -> None:
    rig = rig_from_dict(copy.deepcopy(GOOD))
    assert rig.camera_ids == ["cam0", "cam1"]
    assert rig.cameras[0].calibrated and not rig.cameras[1].calibrated
    np.testing.assert_allclose(rig.cameras[0].calibration.center, [0, 0, -3000])


@pytest.mark.parametrize("mutate, expected", [
    (lambda r: r["cameras"][0]["calibration"].__setitem__("K", [[1, 0], [0, 1]]),
     "cameras[0].calibration.K: expected 3x3, got shape 2x2"),
    (lambda r: r["cameras"][1].__setitem__("exposure", 100), "cameras[1].exposure: unknown key"),
    (lambda r: r.__setitem__("fps", -5), "fps: must be > 0"),
    (lambda r: r["cameras"][1].__setitem__("backend", "usb"), "cameras[1].backend: expected one of"),
    (lambda r: r["cameras"][1].__setitem__("id", "cam0"), "cameras[1].id: duplicate camera id 'cam0'"),
    (lambda r: r["cameras"][1].__setitem__("id", "bad id!"), "cameras[1].id: 'bad id!' does not match"),
    (lambda r: r["cameras"][0]["calibration"].__setitem__("dist", [0, 0, 0]),
     "cameras[0].calibration.dist: expected 4, 5, 8, 12 or 14 coefficients, got 3"),
    (lambda r: r["cameras"][1].__setitem__("resolution", [640]), "cameras[1].resolution: expected [width, height]"),
    (lambda r: r.pop("cameras"), "cameras: required key is missing"),
    (lambda r: r["cameras"][0]["calibration"].pop("tvec"),
     "cameras[0].calibration: rvec and tvec must be given together"),
    (lambda r: r["cameras"][1].__setitem__("source", {"bogus": 1}), "cameras[1].source.bogus: unknown key"),
])
def test_every_error_names_its_path(mutate, expected: str) -> None:
    raw = copy.deepcopy(GOOD)
    mutate(raw)
    probs = problems_of(raw)
    assert any(p.startswith(expected) for p in probs), probs


def test_all_problems_reported_at_once() -> None:
    raw = copy.deepcopy(GOOD)
    raw["fps"] = "fast"
    raw["cameras"][0]["calibration"]["K"] = [[1, 2, 3]]
    raw["cameras"][1]["colour"] = "red"
    probs = problems_of(raw)
    assert len(probs) == 3
    with pytest.raises(ConfigError, match=r"rig.yaml: 3 problems"):
        rig_from_dict(raw, "rig.yaml")


def test_yaml_syntax_error_names_line(tmp_path) -> None:
    p = tmp_path / "bad.yaml"
    p.write_text("name: x\nfps: [100\ncameras: []\n")
    with pytest.raises(ConfigError, match=r"bad.yaml: not valid YAML at line"):
        load_rig(p)


def test_missing_rig_lists_bundled() -> None:
    with pytest.raises(ConfigError, match="synthetic-8cam"):
        load_rig("no-such-rig")


@pytest.mark.parametrize("name", list_bundled_rigs())
def test_bundled_rigs_round_trip(name: str, tmp_path) -> None:
    rig = load_rig(name)
    out = tmp_path / "rig.yaml"
    save_rig(rig, out, header="saved by test")
    again = load_rig(out)
    assert dump_rig(again) == dump_rig(rig)
    assert yaml.safe_load(out.read_text()) == yaml.safe_load(dump_rig(rig))


def test_synthetic_8cam_rig_sees_the_volume(rig8) -> None:
    assert len(rig8.cameras) == 8 and rig8.fps == 100
    assert all(c.resolution == (1280, 1024) and c.calibrated for c in rig8.cameras)
    lo, hi = np.array(rig8.volume_mm[0]), np.array(rig8.volume_mm[1])
    np.testing.assert_allclose(hi - lo, [4000, 4000, 2500])
    # A person-sized column in the middle of the volume is in view of every camera.
    grid = np.stack(np.meshgrid(np.linspace(-1000, 1000, 5), np.linspace(-1000, 1000, 5),
                                np.linspace(0, 2000, 5)), -1).reshape(-1, 3)
    for cam in rig8.models():
        assert cam.in_image(cam.project(grid)).all()
        assert np.linalg.norm(cam.center[:2]) > 2000 + 500  # outside the volume
