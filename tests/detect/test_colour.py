"""Colour segmentation (RGB per-channel tolerance, HSV hue distance), chroma and background subtraction."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from cagecap.detect import Detector, pick_colour

W, H = 480, 360
ORANGE = np.array([245.0, 115.0, 20.0])  # RGB of a table-tennis ball under full light
CLUTTER = np.array([[200, 30, 30], [230, 220, 40], [90, 52, 22], [40, 60, 200], [40, 160, 60],
                    [170, 170, 170], [200, 60, 120], [30, 30, 30]], dtype=float)


def _illumination(w, h):
    yy, xx = np.mgrid[0:h, 0:w]
    vign = 1.0 - 0.3 * (((xx - w / 2) / w) ** 2 + ((yy - h / 2) / h) ** 2)
    return (0.88 + 0.2 * xx / w) * vign  # uneven: darker on the left, vignetted


def orange_ball_scene(draw, seed, n=12):
    """-> (H, W, 3) uint8 RGB frame, (n, 2) px ball centres: shaded balls (top lighter) on clutter."""
    rng = np.random.default_rng(seed)
    img = np.full((H, W, 3), 110.0)
    for _ in range(40):  # clutter: rectangles and discs of non-orange colours
        col = CLUTTER[rng.integers(len(CLUTTER))]
        x, y = rng.integers(0, W - 20), rng.integers(0, H - 20)
        if rng.random() < 0.5:
            img[y:y + rng.integers(8, 60), x:x + rng.integers(8, 60)] = col
        else:
            cov = draw.disc_coverage(W, H, np.array([[x, y]], float), rng.uniform(4, 20))[..., None]
            img = img * (1 - cov) + col * cov
    centres = draw.spread_points(rng, n, W, H, 20, 40)
    radius = rng.uniform(8.0, 13.0, n)
    yy, xx = np.mgrid[0:H, 0:W]
    for (cx, cy), r in zip(centres, radius):
        cov = draw.disc_coverage(W, H, np.array([[cx, cy]]), r)[..., None]
        shade = np.clip(1.0 - 0.12 * (yy - cy) / r, 0.88, 1.12)[..., None]  # lit from above
        img = img * (1 - cov) + np.clip(ORANGE * shade, 0, 255) * cov
    img = img * _illumination(W, H)[..., None] + rng.normal(0, 2.0, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8), centres, radius


def _check(draw, blobs, centres, rms_px=0.5, max_px=1.0):
    idx, dist = draw.match(np.c_[blobs["x"], blobs["y"]], centres, 2.0)
    assert (idx >= 0).all(), f"missed {np.sum(idx < 0)} balls"
    assert blobs.size == len(centres), f"{blobs.size} blobs for {len(centres)} balls (false colour blobs)"
    rms = float(np.sqrt(np.mean(dist ** 2)))
    assert rms <= rms_px and dist.max() <= max_px, f"centre RMS {rms:.3f} px, max {dist.max():.3f} px"


def test_pick_colour_from_a_region(draw):
    rgb, centres, _ = orange_ball_scene(draw, 20)
    cx, cy = np.round(centres[0]).astype(int)
    picked = pick_colour(rgb, (cx - 4, cy - 4, 9, 9), "RGB8")
    light = _illumination(W, H)[cy, cx]
    assert np.all(np.abs(np.array(picked.target) - np.clip(ORANGE * light, 0, 255)) < 25)
    assert 5.0 <= picked.tolerance < 60.0 and picked.hue_tolerance_deg < 15.0
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)  # as read from a PNG: same colour
    assert pick_colour(bgr, (cx - 4, cy - 4, 9, 9)).target == picked.target


@pytest.mark.parametrize("fmt", ["RGB8", "BGR8", "RGBa8"])
def test_orange_balls_by_rgb_tolerance_on_cluttered_unevenly_lit_scene(draw, fmt):
    rgb, centres, _ = orange_ball_scene(draw, 21)
    cx, cy = np.round(centres[0]).astype(int)
    target = pick_colour(rgb, (cx - 4, cy - 4, 9, 9), "RGB8").target
    frame = {"RGB8": rgb, "BGR8": rgb[..., ::-1].copy(),
             "RGBa8": np.dstack([rgb, np.full((H, W), 255, np.uint8)])}[fmt]
    det = Detector({"segmentation": "colour", "colour": {"target": list(target), "tolerance": 70},
                    "min_area_px": 30, "min_roundness": 0.7}, resolution=(W, H), pixel_format=fmt)
    _check(draw, det.detect(frame), centres)


def test_orange_balls_by_hsv_hue_distance(draw):
    rgb, centres, _ = orange_ball_scene(draw, 22)
    cx, cy = np.round(centres[0]).astype(int)
    picked = pick_colour(rgb, (cx - 4, cy - 4, 9, 9), "RGB8")
    det = Detector({"segmentation": "colour", "min_area_px": 30,
                    "colour": {"space": "hsv", "target": list(picked.target), "hue_tolerance_deg": 10,
                               "min_saturation": 120, "min_value": 130}},
                   resolution=(W, H), pixel_format="RGB8")
    _check(draw, det.detect(rgb), centres)


def test_colour_on_demosaiced_bayer(draw):
    rgb, centres, _ = orange_ball_scene(draw, 23)
    raw = np.zeros((H, W), np.uint8)  # GenICam BayerRG8: R G / G B
    raw[0::2, 0::2], raw[0::2, 1::2] = rgb[0::2, 0::2, 0], rgb[0::2, 1::2, 1]
    raw[1::2, 0::2], raw[1::2, 1::2] = rgb[1::2, 0::2, 1], rgb[1::2, 1::2, 2]
    det = Detector({"segmentation": "colour", "bayer": "demosaic", "min_area_px": 30, "min_roundness": 0.7,
                    "colour": {"target": [235, 120, 25], "tolerance": 60}}, resolution=(W, H),
                   pixel_format="BayerRG8")
    _check(draw, det.detect(raw), centres, rms_px=0.6, max_px=1.5)  # demosaicing blurs the rim


def test_chroma_background_keys_out_a_lit_screen(draw):
    rng = np.random.default_rng(24)
    screen = np.array([20.0, 40.0, 200.0])
    img = np.tile(screen, (H, W, 1))
    img[100:200, 300:420] = [40, 70, 250]  # a hot spot of the light on the blue screen
    markers = draw.spread_points(rng, 10, W, H, 10, 30)
    markers = markers[~((markers[:, 0] > 290) & (markers[:, 0] < 430) & (markers[:, 1] > 90) & (markers[:, 1] < 210))]
    cov = draw.disc_coverage(W, H, markers, 3.0)[..., None]
    img = img * (1 - cov) + 240.0 * cov + rng.normal(0, 2.0, img.shape)
    frame = np.clip(np.round(img), 0, 255).astype(np.uint8)
    plain = Detector({"threshold": 60}, resolution=(W, H), pixel_format="RGB8").detect(frame)
    assert plain.size == len(markers) + 1  # the hot spot is a false blob without keying
    det = Detector({"threshold": 60, "background": {"mode": "chroma", "colour": [20, 40, 200], "tolerance": 60}},
                   resolution=(W, H), pixel_format="RGB8")
    blobs = det.detect(frame)
    idx, dist = draw.match(np.c_[blobs["x"], blobs["y"]], markers, 0.5)
    assert blobs.size == len(markers) and (idx >= 0).all()


def test_background_subtraction_with_stored_empty_scene(draw, tmp_path):
    rng = np.random.default_rng(25)
    yy, xx = np.mgrid[0:H, 0:W]
    scene = 40.0 + 60.0 * xx / W
    scene[50:90, 60:200] = 210.0     # a bright static object (lamp, window)
    scene[250:300, 300:330] = 180.0
    empties = [draw.to_format(scene, "Mono8", rng, 2.0) for _ in range(9)]
    markers = draw.spread_points(rng, 40, W, H, 10, 30)
    on_lamp = ((markers[:, 0] > 50) & (markers[:, 0] < 210) & (markers[:, 1] > 40) & (markers[:, 1] < 100)) | (
        (markers[:, 0] > 290) & (markers[:, 0] < 340) & (markers[:, 1] > 240) & (markers[:, 1] < 310))
    markers = markers[~on_lamp][:15]
    img = scene + draw.gaussian_image(W, H, markers, 1.5, 120.0, background=0.0)
    frame = draw.to_format(img, "Mono8", rng, 2.0)
    assert Detector({"threshold": 60}, resolution=(W, H)).detect(frame).size > len(markers)
    cv2.imwrite(str(tmp_path / "empty.png"), np.median(np.stack(empties), axis=0).astype(np.uint8))
    det = Detector({"threshold": 40, "background": {"mode": "subtract", "image": "empty.png"}},
                   resolution=(W, H), base_dir=tmp_path)
    blobs = det.detect(frame)
    idx, dist = draw.match(np.c_[blobs["x"], blobs["y"]], markers, 0.5)
    assert blobs.size == len(markers) and (idx >= 0).all()
    assert np.sqrt(np.mean(dist ** 2)) < 0.05  # the gradient and the lamp are gone from the weights
    learnt = Detector({"threshold": 40, "background": {"mode": "subtract", "image": "empty.png"}},
                      resolution=(W, H), base_dir=tmp_path)
    learnt.learn_background(empties)
    assert learnt.detect(frame).size == len(markers)
