"""Noise removal, shape filters, the marker-count limit, temporal correlation and Hough circles."""

from __future__ import annotations

import numpy as np
from cagecap.detect import Detector

W, H = 320, 256


def _spots(draw, rng, n=10, sigma=1.5, amp=200.0):
    pts = draw.spread_points(rng, n, W, H, 10, 25)
    return pts, draw.gaussian_image(W, H, pts, sigma, amp)


def test_opening_removes_specks_and_thin_lines_but_keeps_markers(draw):
    rng = np.random.default_rng(30)
    pts, img = _spots(draw, rng, sigma=2.0)
    speck_y, speck_x = rng.integers(0, H, 40), rng.integers(0, W, 40)
    img[speck_y, speck_x] = 250.0  # hot pixels
    img[5, 20:300] = 250.0         # a one-pixel scratch of light
    frame = draw.to_format(img, "Mono8", rng, 2.0)
    plain = Detector({"threshold": 60}, resolution=(W, H)).detect(frame)
    assert plain.size > len(pts) + 30
    for op in ("open", "erode"):
        det = Detector({"threshold": 60, "morphology": {"op": op, "shape": "ellipse", "size_px": 3}},
                       resolution=(W, H))
        blobs = det.detect(frame)
        idx, dist = draw.match(np.c_[blobs["x"], blobs["y"]], pts, 0.3)
        assert (idx >= 0).all(), op
        far = np.ones(blobs.size, bool)
        far[idx] = False
        assert far.sum() <= 2, f"{op}: {far.sum()} specks survived"  # specks can hit a marker's rim


def test_area_roundness_and_aspect_filters(draw):
    img = np.full((H, W), 10.0)
    img[50:54, 50:54] = 200.0      # 16 px square marker
    img[100:101, 100:130] = 200.0  # a 1x30 line: aspect 30, roundness ~0
    img[150:170, 150:170] = 200.0  # 400 px patch
    img[200:201, 200:201] = 200.0  # 1 px
    frame = draw.to_format(img, "Mono8")
    base = {"threshold": 60}

    def n(**kw):
        return Detector({**base, **kw}, resolution=(W, H)).detect(frame).size

    assert n() == 4
    assert n(min_area_px=2) == 3
    assert n(max_area_px=100) == 3
    assert n(min_roundness=0.5) == 3
    assert n(max_aspect=3) == 3
    assert n(min_area_px=2, max_area_px=100, min_roundness=0.5) == 1


def test_max_markers_tightens_the_threshold_and_keeps_the_strong_ones(draw):
    rng = np.random.default_rng(31)
    strong = draw.spread_points(rng, 8, W, H, 10, 30)
    weak = draw.spread_points(rng, 30, W, H, 10, 8)
    weak = weak[np.hypot(*(weak[:, None] - strong[None]).transpose(2, 0, 1)).min(1) > 15]
    img = draw.gaussian_image(W, H, strong, 1.5, 200.0) + draw.gaussian_image(W, H, weak, 1.5, 60.0, 0.0)
    frame = draw.to_format(img, "Mono8", rng, 2.0)
    assert Detector({"threshold": 50}, resolution=(W, H)).detect(frame).size > 8 + 5
    det = Detector({"threshold": 50, "max_markers": 8, "tighten_step": 10}, resolution=(W, H))
    blobs = det.detect(frame)
    idx, dist = draw.match(np.c_[blobs["x"], blobs["y"]], strong, 0.2)
    assert blobs.size == 8 and (idx >= 0).all()
    assert det.last_tighten_steps >= 1
    empty = draw.to_format(np.full((H, W), 20.0), "Mono8", rng, 2.0)
    for _ in range(det.config.max_tighten_steps + 1):
        det.detect(empty)
    assert det.last_tighten_steps == 0  # relaxes again once the count is fine


def test_max_markers_hard_cap_when_tightening_is_not_enough(draw):
    rng = np.random.default_rng(32)
    pts, img = _spots(draw, rng, n=12)
    det = Detector({"threshold": 50, "max_markers": 5, "max_tighten_steps": 1}, resolution=(W, H))
    assert det.detect(draw.to_format(img, "Mono8", rng, 2.0)).size == 5


def test_temporal_correlation_drops_extras_far_from_the_previous_frame(draw):
    rng = np.random.default_rng(33)
    pts = draw.spread_points(rng, 6, W, H, 20, 40)
    det = Detector({"threshold": 50, "temporal": {"enabled": True, "max_distance_px": 10}}, resolution=(W, H))
    assert det.detect(draw.to_format(draw.gaussian_image(W, H, pts, 1.5, 200.0), "Mono8", rng, 2.0)).size == 6
    moved = pts + 2.0
    flash = np.array([[5.5, 250.2]])  # a new blob far from everything
    img = draw.gaussian_image(W, H, np.r_[moved, flash], 1.5, 200.0)
    blobs = det.detect(draw.to_format(img, "Mono8", rng, 2.0))
    idx, _ = draw.match(np.c_[blobs["x"], blobs["y"]], moved, 0.2)
    assert blobs.size == 6 and (idx >= 0).all()
    # fewer blobs than before: nothing is dropped
    few = draw.gaussian_image(W, H, np.r_[moved[:3] + 1.0, flash], 1.5, 200.0)
    assert det.detect(draw.to_format(few, "Mono8", rng, 2.0)).size == 4
    det.reset()


def test_hough_segmentation_finds_circles_of_the_given_radius(draw):
    rng = np.random.default_rng(34)
    pts = draw.spread_points(rng, 8, W, H, 20, 45)
    img = 30.0 + 150.0 * draw.disc_coverage(W, H, pts, 9.0)
    img[20:60, 250:300] = 180.0  # a bright rectangle: not a circle of radius 9
    det = Detector({"segmentation": "hough", "hough": {"radius_px": 9, "radius_tolerance_px": 2,
                                                       "accumulator_threshold": 15}}, resolution=(W, H))
    blobs = det.detect(draw.to_format(img, "Mono8", rng, 2.0))
    idx, dist = draw.match(np.c_[blobs["x"], blobs["y"]], pts, 1.0)
    assert (idx >= 0).all() and blobs.size == len(pts)
    assert np.sqrt(np.mean(dist ** 2)) < 0.5 and np.all(np.abs(blobs["radius"] - 9.0) < 1.5)
