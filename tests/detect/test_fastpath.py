"""The lit-pixel path (detect/pixels.py): recall of small markers, sub-pixel accuracy over noise and
pixel formats, and the same blobs as the windowed path (prescan.py + measure.py) on the same frames."""

from __future__ import annotations

import os

import cv2
import numpy as np
import pytest
from cagecap.detect import Detector, kernels
from cagecap.detect.measure import measure
from cagecap.detect.pixels import pixel_blobs
from cagecap.detect.prescan import prescan, windows
from cagecap.detect.segment import exact_bounds

W, H = 320, 256
THRESHOLD = 50.0
BACKGROUND = 20.0


@pytest.fixture(params=["compiled", "numpy"])
def labelling(request, monkeypatch):
    """The lit-pixel path labelling with the compiled kernel, or with OpenCV on a mosaic (no numba)."""
    if request.param == "compiled" and not kernels.load():
        pytest.skip("numba not importable")
    compiled = request.param == "compiled"
    monkeypatch.setattr(kernels, "ready", lambda: compiled)
    monkeypatch.setattr(kernels, "start", lambda: None)
    return request.param


def _small_spots(draw, rng, n, radius, fmt, noise_dn):
    """n Gaussian spots whose part above THRESHOLD has the given radius (px) -> (truth (n, 2), frame)."""
    pts = draw.spread_points(rng, n, W, H, border=6, min_sep=14)
    amp = rng.uniform(120, 220, n)
    r = rng.uniform(*radius, n)
    sigma = r / np.sqrt(2 * np.log(amp / (THRESHOLD - BACKGROUND)))
    img = draw.gaussian_image(W, H, pts, sigma, amp, BACKGROUND)
    return pts, draw.to_format(img, fmt, rng, noise_dn)


@pytest.mark.parametrize("fmt", ["Mono8", "Mono12", "Mono16", "BGR8"])
@pytest.mark.parametrize("seed", [11, 12, 13])
def test_every_small_marker_found_radius_1_2_to_2_px(draw, fmt, seed):
    rng = np.random.default_rng(seed)
    det = Detector({"threshold": THRESHOLD}, resolution=(W, H), pixel_format=fmt)
    errs = []
    for _ in range(3):
        truth, frame = _small_spots(draw, rng, 40, (1.2, 2.0), fmt, 2.0)
        blobs = det.detect(frame)
        idx, dist = draw.match(np.c_[blobs["x"], blobs["y"]], truth, 1.0)
        assert (idx >= 0).all(), f"{fmt}: missed {int(np.sum(idx < 0))} of {len(truth)} small markers"
        assert blobs.size == len(truth), f"{fmt}: {blobs.size} blobs for {len(truth)} markers"
        assert len(set(idx.tolist())) == len(truth)
        assert np.all(blobs["radius"] < 2.6)  # they are small: sqrt(area / pi) of the lit pixels
        errs.append(dist)
    rms = float(np.sqrt(np.mean(np.concatenate(errs) ** 2)))
    assert rms <= 0.06, f"{fmt}: small-marker centre RMS {rms:.4f} px"


def test_single_lit_pixels_are_markers(draw):
    rng = np.random.default_rng(21)
    truth = draw.spread_points(rng, 25, W, H, border=1, min_sep=6).round()
    img = np.full((H, W), BACKGROUND)
    img[truth[:, 1].astype(int), truth[:, 0].astype(int)] = 200.0
    blobs = Detector({"threshold": THRESHOLD}, resolution=(W, H)).detect(draw.to_format(img, "Mono8"))
    idx, dist = draw.match(np.c_[blobs["x"], blobs["y"]], truth, 0.01)
    assert blobs.size == 25 and (idx >= 0).all() and np.all(blobs["area"] == 1)


@pytest.mark.parametrize("fmt", ["Mono8", "Mono10", "Mono16", "RGB8"])
@pytest.mark.parametrize("noise_dn,rms_max", [(0.0, 0.02), (1.0, 0.025), (2.0, 0.03), (4.0, 0.06)])
def test_subpixel_centres_of_drawn_spots_over_noise_and_formats(draw, fmt, noise_dn, rms_max):
    # spots with known sub-pixel centres, integrated per pixel; fresh positions, widths and amplitudes
    rng = np.random.default_rng(int(noise_dn * 10) + len(fmt))
    det = Detector({"threshold": THRESHOLD}, resolution=(W, H), pixel_format=fmt)
    errs = []
    for _ in range(4):
        truth = draw.spread_points(rng, 30, W, H, border=8, min_sep=16)
        img = draw.gaussian_image(W, H, truth, rng.uniform(0.8, 2.0, 30), rng.uniform(120, 220, 30), BACKGROUND)
        blobs = det.detect(draw.to_format(img, fmt, rng, noise_dn))
        idx, dist = draw.match(np.c_[blobs["x"], blobs["y"]], truth, 1.0)
        assert (idx >= 0).all() and blobs.size == len(truth)
        errs.append(np.c_[blobs["x"][idx] - truth[:, 0], blobs["y"][idx] - truth[:, 1]])
    e = np.concatenate(errs)
    rms = float(np.sqrt(np.mean(np.sum(e ** 2, axis=1))))
    assert rms <= rms_max, f"{fmt} noise {noise_dn}: RMS {rms:.4f} px"
    assert np.all(np.abs(e.mean(axis=0)) < max(rms_max / 2, 0.005)), f"biased: {e.mean(axis=0)}"


def _windowed(det, frame):
    """The blobs of the windowed path for the detector's plan (prescan -> windows -> measure), sorted."""
    plan = det._plan
    prep = plan.seg.prepare(frame)
    regions = prescan(prep.plane, prep.thr, plan.keep_cells)
    parts = []
    if regions is not None:
        for win in windows(regions, frame.shape[:2], plan.keep):
            strength, value, offset, scale = plan.seg.score(win, prep)
            parts.append(measure(win, strength, value, offset, None, False, scale, want_aspect=True)[:2])
    blobs = np.concatenate([p[0] for p in parts]) if parts else np.zeros(0)
    aspect = np.concatenate([p[1] for p in parts]) if parts else np.zeros(0)
    order = np.lexsort((blobs["x"], blobs["y"])) if blobs.size else np.zeros(0, int)
    return blobs[order], aspect[order]


def _lit_pixel(det, frame):
    plan = det._plan
    prep = plan.seg.prepare(frame)
    found = pixel_blobs(prep, plan.seg, plan.keep, det._bufs, 0.0, True, False)
    assert found is not None
    blobs, aspect, _ = found
    order = np.lexsort((blobs["x"], blobs["y"]))
    return blobs[order], aspect[order]


def _scene(draw, rng, colour=False):
    """Isolated spots, pairs 3-7 px apart (one group, two blobs), a bar, a disc of radius 12 and spots
    cut by the frame border."""
    pts = draw.spread_points(rng, 20, W, H, border=10, min_sep=25)
    pairs = pts[:6] + rng.uniform(3.0, 7.0, (6, 1)) * np.c_[np.cos(a := rng.uniform(0, np.pi, 6)), np.sin(a)]
    edge = np.array([[0.4, 40.3], [W - 1.2, 90.6], [150.2, 0.3], [60.7, H - 0.8]])
    centres = np.vstack([pts, pairs, edge])
    img = draw.gaussian_image(W, H, centres, rng.uniform(0.7, 1.6, len(centres)), rng.uniform(120, 220, len(centres)),
                              BACKGROUND)
    img += 180.0 * draw.disc_coverage(W, H, np.array([[rng.uniform(40, 280), rng.uniform(40, 216)]]), 12.0)
    y0, x0 = rng.integers(20, H - 30), rng.integers(20, W - 40)
    img[y0:y0 + 2, x0:x0 + 25] += 150.0  # a thin bar: aspect far from 1
    if colour:
        frame = np.zeros((H, W, 3), np.uint8)
        frame[:] = (110, 110, 110)
        level = np.clip(img / 255.0, 0, 1)[..., None]
        frame = (frame * (1 - level) + np.array([20, 115, 245]) * level).astype(np.uint8)
        return frame
    return draw.to_format(img, "Mono8", rng, 2.0)


@pytest.mark.parametrize("seed", range(6))
def test_lit_pixel_path_gives_the_windowed_paths_blobs(draw, seed, labelling):
    rng = np.random.default_rng(100 + seed)
    masks = [] if seed % 2 else [{"rect": [int(rng.integers(0, W - 60)), int(rng.integers(0, H - 60)), 50, 40]},
                                 {"polygon": [[10, 200], [90, 180], [60, 250]]}]
    det = Detector({"threshold": THRESHOLD, "masks": masks}, resolution=(W, H))
    frame = _scene(draw, rng)
    a, asp_a = _lit_pixel(det, frame)
    b, asp_b = _windowed(det, frame)
    assert a.size == b.size >= 20
    for name in a.dtype.names:
        np.testing.assert_allclose(a[name], b[name], rtol=0, atol=1e-9, err_msg=name)
    np.testing.assert_allclose(asp_a, asp_b)


@pytest.mark.parametrize("seed", range(3))
def test_lit_pixel_path_gives_the_windowed_paths_colour_blobs(draw, seed, labelling):
    rng = np.random.default_rng(200 + seed)
    det = Detector({"segmentation": "colour", "colour": {"target": [245, 115, 20], "tolerance": 60}},
                   resolution=(W, H), pixel_format="BGR8")
    frame = _scene(draw, rng, colour=True)
    a, _ = _lit_pixel(det, frame)
    b, _ = _windowed(det, frame)
    assert a.size == b.size >= 10
    for name in a.dtype.names:
        np.testing.assert_allclose(a[name], b[name], rtol=0, atol=1e-6, err_msg=name)


def test_large_and_dense_lit_areas_give_the_windowed_paths_blobs(draw, labelling):
    # a disc of radius 30 (larger than the mosaic takes) and a wholly lit frame: the compiled kernel
    # labels them itself, the numpy labelling hands them to the windowed path; the blobs are the same
    truth = np.array([[160.3, 128.6], [30.2, 30.9]])
    img = 10.0 + 200.0 * draw.disc_coverage(W, H, truth, np.array([30.0, 3.0]))
    det = Detector({"threshold": 60}, resolution=(W, H))
    frame = draw.to_format(img, "Mono8")
    plan = det._plan
    found = pixel_blobs(plan.seg.prepare(frame), plan.seg, None, det._bufs, 0.0, True, False)
    assert (found is None) == (labelling == "numpy")
    blobs = det.detect(frame)
    idx, dist = draw.match(np.c_[blobs["x"], blobs["y"]], truth, 0.5)
    assert blobs.size == 2 and dist.max() < 0.05
    ref, _ = _windowed(det, frame)
    for name in blobs.dtype.names:
        np.testing.assert_allclose(blobs[name], ref[name], rtol=0, atol=1e-9, err_msg=name)
    bright = draw.to_format(np.full((H, W), 200.0), "Mono8")
    out = det.detect(bright)
    assert out.size == 1 and out["area"][0] == W * H and abs(out["x"][0] - (W - 1) / 2) < 1e-9


def test_reused_label_image_never_links_pixels_of_an_earlier_frame(draw, labelling):
    # the detectors reuse their scratch buffers between frames: a blob lit in one frame must not join
    # pixels that were lit in the previous frame at a neighbouring position
    det = Detector({"threshold": THRESHOLD}, resolution=(W, H))
    a = np.full((H, W), 20, np.uint8)
    b = a.copy()
    a[50:53, 50:53] = 200   # frame 1: a 3x3 square
    b[53:56, 50:53] = 200   # frame 2: the square just below (touching where frame 1 was)
    b[51, 40] = 200         # and a lone pixel
    first, second = det.detect(a), det.detect(b)
    assert first.size == 1 and first["area"][0] == 9
    assert second.size == 2 and sorted(second["area"].tolist()) == [1.0, 9.0]
    assert abs(second["y"][second["area"] == 9][0] - 54.0) < 1e-12


def test_a_long_running_detector_loads_the_kernels_in_the_background(draw, monkeypatch):
    if not kernels.load():
        pytest.skip("numba not importable")
    started = []
    monkeypatch.setattr(kernels, "start", lambda: started.append(True))
    monkeypatch.setattr(kernels, "ready", lambda: bool(started))
    monkeypatch.setattr(kernels, "LOAD_AFTER_FRAMES", 5)
    rng = np.random.default_rng(31)
    det = Detector({"threshold": THRESHOLD}, resolution=(W, H))
    frame = _scene(draw, rng)
    before = [det.detect(frame) for _ in range(4)]  # the numpy labelling
    assert not started
    after = [det.detect(frame) for _ in range(3)]   # the 5th frame starts the load; then compiled
    assert started == [True]
    ref, _ = _windowed(det, frame)
    for blobs in before + after:
        assert blobs.size == ref.size >= 20
        np.testing.assert_allclose(blobs["x"], ref["x"], atol=1e-9)
        np.testing.assert_allclose(blobs["y"], ref["y"], atol=1e-9)


@pytest.mark.parametrize("sparse", [True, False])
def test_colour_scan_lists_exactly_the_pixels_inrange_marks(sparse):
    """kernels.scan_colour over the interleaved frame == cv2.inRange + findNonZero with the float bounds
    (random sizes, so partial runs; random target and tolerance, fractional too; with and without a keep mask)."""
    if not kernels.load():
        pytest.skip("numba is not available")
    rng = np.random.default_rng(int.from_bytes(os.urandom(4), "little"))
    for _ in range(12):
        h, w = int(rng.integers(1, 40)), int(rng.integers(1, 400))
        target, tol = rng.uniform(0, 255, 3), float(rng.choice([0.0, rng.uniform(0, 90), 12.5]))
        lo, hi = np.clip(target - tol, 0, 255), np.clip(target + tol, 0, 255)
        if sparse:  # far from the target everywhere except a few pixels near it (most runs skipped)
            frame = np.where(target < 128, 255, 0).astype(np.uint8)[None, None, :].repeat(h, 0).repeat(w, 1)
            k = int(rng.integers(0, 6))
            frame[rng.integers(0, h, k), rng.integers(0, w, k)] = np.clip(target + rng.uniform(-tol, tol, 3), 0, 255)
        else:
            frame = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        keep = rng.random((h, w)) > 0.3
        bounds = exact_bounds(lo, hi)
        xy = np.zeros((h * w + 1, 2), dtype=np.int32)
        for use_keep in (False, True):
            n = kernels.scan_colour(frame.reshape(-1), w, *kernels.colour_patterns(bounds.lo, bounds.hi), keep,
                                    use_keep, xy)
            want = cv2.inRange(frame, lo, hi) > 0
            if use_keep:
                want &= keep
            ys, xs = np.nonzero(want)
            assert n == xs.size and np.array_equal(xy[:n], np.column_stack([xs, ys])), (h, w, target, tol)


@pytest.mark.parametrize("fmt", ["BGR8", "RGB8"])
def test_compiled_colour_score_is_the_segmenters(fmt):
    """kernels.rgb_weights (weight and luma of each lit pixel) == Segmenter.score, value for value, on random
    pixels, targets and tolerances (and the fixed-point luma == cv2's on this machine)."""
    if not kernels.load():
        pytest.skip("numba is not available")
    from cagecap.detect.pixels import LitPixels, luma_is_opencvs

    assert luma_is_opencvs()
    rng = np.random.default_rng(int.from_bytes(os.urandom(4), "little"))
    for _ in range(6):
        target = [int(v) for v in rng.integers(0, 256, 3)]
        tol, tighten = float(rng.uniform(5, 90)), float(rng.choice([0.0, 10.0]))
        det = Detector({"segmentation": "colour", "colour": {"target": target, "tolerance": tol}},
                       resolution=(64, 48), pixel_format=fmt)
        seg = det._plan.seg
        frame = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
        prep = seg.prepare(frame, tighten)
        xy = np.column_stack([rng.integers(0, 64, 500), rng.integers(0, 48, 500)]).astype(np.int32)
        terms = seg.rgb_score_terms(tighten)
        weight, value = np.zeros(500), np.zeros(500)
        kernels.rgb_weights(frame.reshape(-1), 64, xy, terms.target, terms.luma, terms.top, terms.ramp, weight, value)
        strength, want_value, offset, _ = seg.score(LitPixels(xy, 64).as_windows(), prep, tighten, all_lit=True)
        assert offset == 0.0
        np.testing.assert_array_equal(weight, strength.ravel().astype(np.float64))
        np.testing.assert_array_equal(value, want_value.ravel())


@pytest.mark.parametrize("density", [0.05, 0.3, 0.6, 0.9])
def test_run_labelling_is_opencvs_8_connectivity(density):
    """label_moments joins runs, not pixels: on random masks (every shape of touching runs: diagonal
    steps, U shapes that merge late, one-pixel rows) it gives OpenCV's 8-connected components, in raster
    order of their first pixel, with each blob's sums taken over exactly its pixels."""
    if not kernels.load():
        pytest.skip("numba is not available")
    rng = np.random.default_rng(int.from_bytes(os.urandom(4), "little"))
    for _ in range(5):
        h, w = int(rng.integers(1, 60)), int(rng.integers(1, 70))
        plane = (rng.random((h, w)) < density).astype(np.uint8) * 200
        ys, xs = np.nonzero(plane)
        xy = np.column_stack([xs, ys]).astype(np.int32)
        p = xy.shape[0]
        weight = rng.uniform(0.1, 1.0, p)
        out = np.zeros((max(p, 1), kernels.N_SUMS))
        m = kernels.label_moments(xy, plane, 0.0, weight, weight, np.zeros(max(p, 1), np.int64), out)
        n, labels = cv2.connectedComponents(plane, connectivity=8)
        assert m == n - 1
        lab = labels[ys, xs]  # raster order: the first pixel of each label in the order its blob is numbered
        first = np.unique(lab, return_index=True)[1]
        order = lab[np.sort(first)]
        for k, label in enumerate(order):
            mine = lab == label
            assert out[k, 6] == mine.sum()
            assert out[k, 15] == xs[mine][0] and out[k, 16] == ys[mine][0]
            np.testing.assert_allclose(out[k, 0], weight[mine].sum(), rtol=1e-12)
            np.testing.assert_allclose(out[k, 1], (weight[mine] * (xs[mine] - xs[mine][0])).sum(), rtol=1e-12,
                                       atol=1e-9)
            assert out[k, 11] - out[k, 9] == np.ptp(xs[mine]) and out[k, 12] - out[k, 10] == np.ptp(ys[mine])
