"""Sub-pixel accuracy and recall on drawn frames with known centres, over pixel formats and spot shapes."""

from __future__ import annotations

import numpy as np
import pytest
from cagecap.core.blobs import BLOB_DTYPE
from cagecap.detect import Detector

W, H = 320, 256
FORMATS = ["Mono8", "Mono10", "Mono12", "Mono16", "RGB8", "BGRa8", "BayerRG8"]


def _frames(draw, seed, n_frames=3, sigma=(0.8, 2.0), kind="gauss", fmt="Mono8", background=20.0):
    rng = np.random.default_rng(seed)
    for _ in range(n_frames):
        pts = draw.spread_points(rng, 24, W, H, border=8, min_sep=22)
        if kind == "gauss":
            img = draw.gaussian_image(W, H, pts, rng.uniform(*sigma, len(pts)), rng.uniform(120, 220, len(pts)),
                                      background)
        else:
            img = background + rng.uniform(140, 220, (len(pts), 1, 1)).mean() * draw.disc_coverage(
                W, H, pts, rng.uniform(1.5, 5.0, len(pts)))
        yield pts, draw.to_format(img, fmt, rng, noise_dn=2.0)


@pytest.mark.parametrize("fmt", FORMATS)
def test_gaussian_spots_within_005px_rms_every_spot_found(draw, fmt):
    det = Detector({"threshold": 50, "min_area_px": 1}, resolution=(W, H), pixel_format=fmt)
    errs = []
    for truth, frame in _frames(draw, 1, fmt=fmt):
        blobs = det.detect(frame)
        assert blobs.dtype == BLOB_DTYPE
        idx, dist = draw.match(np.c_[blobs["x"], blobs["y"]], truth, 1.0)
        assert (idx >= 0).all(), f"{fmt}: missed {np.sum(idx < 0)} of {len(truth)} spots"
        assert blobs.size == len(truth), f"{fmt}: {blobs.size} blobs for {len(truth)} spots"
        errs.append(dist)
    rms = float(np.sqrt(np.mean(np.concatenate(errs) ** 2)))
    assert rms <= 0.05, f"{fmt}: centre RMS {rms:.4f} px"


def test_disc_spots_within_005px_rms(draw):
    det = Detector({"threshold": 60}, resolution=(W, H))
    errs = []
    for truth, frame in _frames(draw, 2, kind="disc"):
        blobs = det.detect(frame)
        idx, dist = draw.match(np.c_[blobs["x"], blobs["y"]], truth, 1.0)
        assert (idx >= 0).all() and blobs.size == len(truth)
        errs.append(dist)
    assert np.sqrt(np.mean(np.concatenate(errs) ** 2)) <= 0.05


def test_order_is_by_y_then_x_and_fields_are_sane(draw):
    truth, frame = next(_frames(draw, 3))
    blobs = Detector({"threshold": 50}, resolution=(W, H)).detect(frame)
    assert np.all(np.diff(blobs["y"]) >= 0)
    assert np.all(blobs["area"] >= 1) and np.all(blobs["peak"] >= blobs["mean"])
    assert np.all((blobs["roundness"] > 0.6) & (blobs["roundness"] <= 1.0))
    assert np.allclose(blobs["radius"], np.sqrt(blobs["area"] / np.pi))


@pytest.mark.parametrize("fmt", ["Mono8", "Mono12", "RGBa8"])
def test_empty_and_noise_only_frames_give_empty_blob_array(draw, fmt):
    det = Detector({"threshold": 50}, resolution=(W, H), pixel_format=fmt)
    rng = np.random.default_rng(4)
    for img in (np.zeros((H, W)), np.full((H, W), 20.0)):
        out = det.detect(draw.to_format(img, fmt, rng, noise_dn=2.0))
        assert out.shape == (0,) and out.dtype == BLOB_DTYPE


def test_odd_resolution_and_spots_cut_by_the_border(draw):
    w, h = 317, 243
    truth = np.array([[0.3, 100.2], [316.4, 20.7], [150.5, 0.2], [160.25, 242.6], [100.3, 120.8]])
    img = draw.gaussian_image(w, h, truth, 1.5, 200.0)
    blobs = Detector({"threshold": 50}, resolution=(w, h)).detect(draw.to_format(img, "Mono8"))
    idx, dist = draw.match(np.c_[blobs["x"], blobs["y"]], truth, 1.5)
    assert (idx >= 0).all() and blobs.size == 5
    assert dist[-1] < 0.02  # the interior one is exact; cut ones are biased inward, but found


def test_dark_markers_on_bright_background(draw):
    rng = np.random.default_rng(5)
    truth = draw.spread_points(rng, 15, W, H, 8, 22)
    img = 230.0 - 180.0 * draw.disc_coverage(W, H, truth, 3.0)
    blobs = Detector({"polarity": "dark", "threshold": 80}, resolution=(W, H)).detect(
        draw.to_format(img, "Mono8", rng, 2.0))
    idx, dist = draw.match(np.c_[blobs["x"], blobs["y"]], truth, 1.0)
    assert (idx >= 0).all() and blobs.size == 15 and np.sqrt(np.mean(dist ** 2)) < 0.05


def test_large_blob_takes_its_own_window(draw):
    truth = np.array([[160.3, 128.6], [30.2, 30.9]])
    img = 10.0 + 200.0 * draw.disc_coverage(W, H, truth, np.array([45.0, 3.0]))
    blobs = Detector({"threshold": 60}, resolution=(W, H)).detect(draw.to_format(img, "Mono8"))
    idx, dist = draw.match(np.c_[blobs["x"], blobs["y"]], truth, 0.5)
    assert (idx >= 0).all() and blobs.size == 2 and dist.max() < 0.05
    assert abs(blobs["radius"][idx[0]] - 45.0) < 0.5


@pytest.mark.parametrize("centre,tol", [("weighted", 0.05), ("mean", 0.12), ("circle_fit", 0.08), ("hough", 0.5)])
def test_other_centre_estimators_on_discs(draw, centre, tol):
    rng = np.random.default_rng(6)
    truth = draw.spread_points(rng, 12, W, H, 15, 30)
    img = 20.0 + 180.0 * draw.disc_coverage(W, H, truth, 7.0)
    det = Detector({"threshold": 110, "centre": centre, "hough": {"radius_px": 7}}, resolution=(W, H))
    blobs = det.detect(draw.to_format(img, "Mono8", rng, 2.0))
    idx, dist = draw.match(np.c_[blobs["x"], blobs["y"]], truth, 1.0)
    assert (idx >= 0).all() and blobs.size == 12
    assert np.sqrt(np.mean(dist ** 2)) <= tol, f"{centre}: RMS {np.sqrt(np.mean(dist ** 2)):.3f} px"
    if centre == "circle_fit":
        assert np.all(np.abs(blobs["radius"] - 7.0) < 0.5)


def test_close_markers_sharing_a_window_are_measured_apart(draw):
    # 7 px apart side by side: one pre-scan region, two blobs whose rows interleave in the window
    truth = np.array([[100.3, 80.6], [107.4, 81.1], [60.2, 150.7], [60.9, 157.8], [200.5, 40.5], [206.5, 46.3]])
    img = draw.gaussian_image(W, H, truth, 1.0, 200.0)
    blobs = Detector({"threshold": 50}, resolution=(W, H)).detect(draw.to_format(img, "Mono8",
                                                                               np.random.default_rng(8), 2.0))
    idx, dist = draw.match(np.c_[blobs["x"], blobs["y"]], truth, 0.5)
    assert blobs.size == 6 and (idx >= 0).all() and len(set(idx.tolist())) == 6
    assert np.sqrt(np.mean(dist ** 2)) < 0.05
