"""Static masks from the rig and auto-masking of fixed reflections: no false blob from either."""

from __future__ import annotations

import numpy as np
from cagecap.detect import Detector

W, H = 320, 256
REFLECTIONS = np.array([[40.4, 40.2], [250.7, 60.3], [100.2, 200.8], [300.5, 230.1]])
MASKS = [{"rect": [30, 30, 20, 20]}, {"rect": [240, 50, 22, 22]},
         {"polygon": [[90, 190], [112, 190], [112, 212], [90, 212]]},
         {"polygon": [[285, 215], [318, 218], [312, 248], [288, 246]]}]


def _scene(draw, rng, markers, flicker=True):
    """Markers plus four static reflections (bright, flickering a little in brightness and size)."""
    amp = 200.0 + (rng.uniform(-30, 30, len(REFLECTIONS)) if flicker else 0.0)
    img = draw.gaussian_image(W, H, REFLECTIONS, rng.uniform(1.5, 2.5, len(REFLECTIONS)), amp)
    if len(markers):
        img += draw.gaussian_image(W, H, markers, 1.2, 180.0, background=0.0)
    return draw.to_format(img, "Mono8", rng, 2.0)


def test_rect_and_polygon_masks_remove_static_reflections(draw):
    rng = np.random.default_rng(10)
    markers = np.array([[160.3, 128.7], [60.2, 150.1]])
    det = Detector({"threshold": 50, "masks": MASKS}, resolution=(W, H))
    for _ in range(5):
        blobs = det.detect(_scene(draw, rng, markers))
        idx, dist = draw.match(np.c_[blobs["x"], blobs["y"]], markers, 0.2)
        assert blobs.size == 2 and (idx >= 0).all()
    unmasked = Detector({"threshold": 50}, resolution=(W, H)).detect(_scene(draw, rng, markers))
    assert unmasked.size == 6  # the reflections are real blobs without the masks


def test_marker_next_to_a_masked_region_keeps_its_centre(draw):
    rng = np.random.default_rng(11)
    marker = np.array([[60.3, 40.6]])
    det = Detector({"threshold": 50, "masks": MASKS}, resolution=(W, H))
    blobs = det.detect(_scene(draw, rng, marker))
    idx, dist = draw.match(np.c_[blobs["x"], blobs["y"]], marker, 0.1)
    assert blobs.size == 1 and dist[0] < 0.05


def test_learn_automask_over_empty_frames_then_only_markers(draw):
    rng = np.random.default_rng(12)
    det = Detector({"threshold": 50, "automask": {"frames": 20, "dilate_px": 2}}, resolution=(W, H))
    assert det.detect(_scene(draw, rng, [])).size == 4
    mask = det.learn_automask(_scene(draw, rng, []) for _ in range(20))
    assert mask.shape == (H, W) and mask.dtype == bool
    assert mask.sum() < 0.01 * W * H  # only the reflections, not the volume
    assert all(mask[int(round(y)), int(round(x))] for x, y in REFLECTIONS)
    for _ in range(10):
        markers = draw.spread_points(rng, 10, W, H, 8, 25)
        markers = markers[np.hypot(*(markers[:, None] - REFLECTIONS[None]).transpose(2, 0, 1)).min(1) > 15]
        blobs = det.detect(_scene(draw, rng, markers))
        idx, _ = draw.match(np.c_[blobs["x"], blobs["y"]], markers, 0.2)
        assert blobs.size == len(markers) and (idx >= 0).all(), "a reflection leaked through the auto-mask"
    det.clear_automask()
    assert det.detect(_scene(draw, rng, [])).size == 4


def test_automask_update_learns_incrementally_and_saves(draw, tmp_path):
    rng = np.random.default_rng(13)
    det = Detector({"threshold": 50, "automask": {"frames": 8}}, resolution=(W, H))
    done = [det.automask_update(_scene(draw, rng, [])) for _ in range(8)]
    assert done == [False] * 7 + [True]
    assert det.detect(_scene(draw, rng, [])).size == 0
    det.save_automask(tmp_path / "mask.png")
    again = Detector({"threshold": 50, "automask": {"image": "mask.png"}}, resolution=(W, H), base_dir=tmp_path)
    assert np.array_equal(again.automask, det.automask)
    assert again.detect(_scene(draw, rng, [])).size == 0


def test_masks_change_live_with_update(draw):
    rng = np.random.default_rng(14)
    det = Detector({"threshold": 50}, resolution=(W, H))
    assert det.detect(_scene(draw, rng, [])).size == 4
    det.update({"masks": [{"rect": [0, 0, 160, 256]}]})
    assert det.detect(_scene(draw, rng, [])).size == 2
