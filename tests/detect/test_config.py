"""The rig's detector: section: strict validation naming every path, round trip, live update."""

from __future__ import annotations

import numpy as np
import pytest
from cagecap.core.errors import ConfigError, DetectionError
from cagecap.core.rig import rig_from_dict
from cagecap.detect import Detector, DetectorConfig

W, H = 160, 128


def _rig(detector):
    return {"name": "t", "fps": 100, "cameras": [
        {"id": "cam0", "backend": "synthetic", "resolution": [W, H]},
        {"id": "cam1", "backend": "synthetic", "resolution": [W, H], "detector": detector}]}


def test_rig_validation_reports_every_problem_with_its_path():
    bad = {"threshold": 300, "segmentation": "magic", "bogus": 1,
           "colour": {"target": [255, 0], "tolerance": -1},
           "morphology": {"size_px": 4}, "masks": [{"rect": [0, 0, -5, 5]}, {"polygon": [[0, 0], [1, 1]]}, 7],
           "temporal": {"enabled": "yes"}, "background": {"mode": "subtract"}}
    with pytest.raises(ConfigError) as e:
        rig_from_dict(_rig(bad))
    text = "\n".join(e.value.problems)
    for path in ("cameras[1].detector.threshold", "cameras[1].detector.segmentation", "cameras[1].detector.bogus",
                 "cameras[1].detector.colour.target", "cameras[1].detector.colour.tolerance",
                 "cameras[1].detector.morphology.size_px", "cameras[1].detector.masks[0].rect",
                 "cameras[1].detector.masks[1].polygon", "cameras[1].detector.masks[2]",
                 "cameras[1].detector.temporal.enabled", "cameras[1].detector.background.image"):
        assert path in text, f"{path} not reported in:\n{text}"
    assert len(e.value.problems) >= 11


def test_from_camera_and_round_trip():
    det_map = {"threshold": 80, "min_area_px": 3, "colour": {"target": [250, 120, 10]},
               "masks": [{"rect": [1, 2, 3, 4]}, {"polygon": [[0, 0], [10, 0], [5, 8]]}],
               "temporal": {"enabled": True}}
    rig = rig_from_dict(_rig(det_map))
    det = Detector.from_camera(rig.camera("cam1"))
    assert det.config.threshold == 80 and det.resolution == (W, H)
    d = det.config.to_dict()
    assert DetectorConfig.from_mapping(d) == det.config
    assert d["threshold"] == 80 and d["colour"] == {"target": [250, 120, 10]} and d["temporal"] == {"enabled": True}
    assert rig_from_dict(_rig(d)).camera("cam1").detector == d  # it is a valid rig mapping again
    with pytest.raises(AttributeError):
        det.config.threshold = 3  # type: ignore[misc]  # frozen


def test_update_live_is_validated_and_names_the_key():
    det = Detector({"threshold": 60}, resolution=(W, H))
    frame = np.full((H, W), 10, np.uint8)
    frame[50:53, 70:73] = 100
    assert det.detect(frame).size == 1
    det.update({"threshold": 120})
    assert det.config.threshold == 120 and det.detect(frame).size == 0
    with pytest.raises(ConfigError, match=r"detector\.threshold"):
        det.update({"threshold": "high"})
    with pytest.raises(ConfigError, match=r"detector\.colour\.nonsense"):
        det.update({"colour": {"nonsense": 1}})
    assert det.config.threshold == 120  # a rejected update changes nothing
    det.update({"colour": {"tolerance": 20}})
    det.update({"colour": {"target": [1, 2, 3]}})
    assert det.config.colour.tolerance == 20 and det.config.colour.target == (1, 2, 3)  # sections merge


def test_colour_mode_on_a_mono_camera_is_a_config_error():
    with pytest.raises(ConfigError, match="colour"):
        Detector({"segmentation": "colour"}, resolution=(W, H), pixel_format="Mono8")
    with pytest.raises(ConfigError, match="pixel_format"):
        Detector({}, resolution=(W, H), pixel_format="YUV422")
    with pytest.raises(ConfigError, match="background.image"):
        Detector({"background": {"mode": "subtract", "image": "/nonexistent/empty.png"}}, resolution=(W, H))


@pytest.mark.parametrize("fmt,frame,msg", [
    ("Mono8", np.zeros((H, W + 1), np.uint8), "shape"),
    ("Mono8", np.zeros((H, W), np.uint16), "uint8"),
    ("Mono12", np.zeros((H, W), np.uint8), "uint16"),
    ("RGB8", np.zeros((H, W), np.uint8), "shape"),
    ("RGBa8", np.zeros((H, W, 3), np.uint8), "shape"),
    ("Mono8", [[0, 1]], "numpy"),
    ("Mono8", np.zeros(W * H + 3, np.uint8), "shape"),
])
def test_wrong_frames_raise_detection_error(fmt, frame, msg):
    det = Detector({}, resolution=(W, H), pixel_format=fmt)
    with pytest.raises(DetectionError, match=msg):
        det.detect(frame)
    ok = np.zeros((H, W) if fmt.startswith("Mono") else (H, W, 3 if fmt == "RGB8" else 4),
                  np.uint16 if fmt == "Mono12" else np.uint8)
    assert det.detect(ok).size == 0  # the detector carries on after a bad frame


def test_flat_buffer_of_the_right_size_is_accepted():
    det = Detector({"threshold": 50}, resolution=(W, H), pixel_format="RGBa8")
    img = np.zeros((H, W, 4), np.uint8)
    img[20:24, 30:34, :3] = 200
    assert det.detect(img.reshape(-1)).size == 1
