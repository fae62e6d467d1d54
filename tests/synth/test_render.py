"""Rendering: unbiased spot centroids, size vs distance, noise, reflections, colour markers."""

from __future__ import annotations

import numpy as np
import pytest
from cagecap.synth import SyntheticTake
from cagecap.synth.render import FrameRenderer, RenderOptions


def _centroid(img: np.ndarray, x0: int, y0: int, x1: int, y1: int, background: float = 0.0) -> np.ndarray:
    win = img[y0:y1, x0:x1].astype(np.float64) - background
    ys, xs = np.mgrid[y0:y1, x0:x1]
    w = win.sum()
    return np.array([(win * xs).sum() / w, (win * ys).sum() / w])


@pytest.mark.parametrize("sigma", [0.55, 0.8, 1.3, 2.2, 4.0])
def test_isolated_spot_centroid_is_unbiased(sigma: float) -> None:
    r = FrameRenderer(RenderOptions(160, 120, noise_dn=0.0, black_level_dn=0.0))
    rng = np.random.default_rng(int(sigma * 100))
    # a grid of sub-pixel phases plus random ones, several peak levels
    phases = [(fx, fy) for fx in (-0.5, -0.25, 0.0, 0.25, 0.49) for fy in (-0.5, 0.0, 0.3)]
    phases += [tuple(p) for p in rng.uniform(-0.5, 0.5, size=(10, 2))]
    for k, (fx, fy) in enumerate(phases):
        c = np.array([[80.0 + fx, 60.0 + fy]])
        img = r.render_ir(k, c, np.array([sigma]), np.array([120.0 + 10 * (k % 10)]))
        h = int(np.ceil(5 * sigma)) + 2
        got = _centroid(img, 80 - h, 60 - h, 81 + h, 61 + h)
        assert np.hypot(*(got - c[0])) < 0.05, (sigma, fx, fy, got - c[0])
        assert img.sum() == img[60 - h:61 + h, 80 - h:81 + h].sum()  # the window holds the whole spot


def test_rendered_markers_centroid_at_distorted_projection(rig8) -> None:
    """Through the whole take: spots of isolated markers sit at their true raw (distorted) projection."""
    take = SyntheticTake(rig8, motion="walk", n_frames=60, seed=2, noise_dn=0.0, black_level_dn=0.0)
    checked = 0
    for cam in (0, 3, 6):
        for f in (0, 41):
            img = take.render(cam, f)
            uv = take.projections(cam, f)[take.visible(cam, f)]
            rad = take.spot_radius_px(cam, f)[take.visible(cam, f)]
            for i, (p, r) in enumerate(zip(uv, rad)):
                others = np.delete(uv, i, axis=0)
                h = int(np.ceil(3.5 * max(r / 1.6, 0.55))) + 2
                if others.size and np.min(np.abs(others - p).max(axis=1)) < 2 * h + 2:
                    continue
                x, y = int(round(p[0])), int(round(p[1]))
                if not (h <= x < 1280 - h and h <= y < 1024 - h):
                    continue
                got = _centroid(img, x - h, y - h, x + h + 1, y + h + 1)
                assert np.hypot(*(got - p)) < 0.05, (cam, f, got - p)
                checked += 1
    assert checked >= 60


def test_spot_size_falls_off_with_distance(make_rig) -> None:
    near = make_rig([[2500, 0, 1000]], [[0, 0, 1000]])
    far = make_rig([[5500, 0, 1000]], [[0, 0, 1000]])
    r_near = SyntheticTake(near, motion="gym", n_frames=10, seed=0).spot_radius_px(0, 0)
    r_far = SyntheticTake(far, motion="gym", n_frames=10, seed=0).spot_radius_px(0, 0)
    assert np.nanmedian(r_near) / np.nanmedian(r_far) == pytest.approx(5500 / 2500, rel=0.25)
    t = SyntheticTake(near, motion="gym", n_frames=10, seed=0, noise_dn=0.0, black_level_dn=0.0)
    tf = SyntheticTake(far, motion="gym", n_frames=10, seed=0, noise_dn=0.0, black_level_dn=0.0)
    lit_near = np.count_nonzero(t.render(0, 0) > 60) / max(1, t.visible(0, 0).sum())
    lit_far = np.count_nonzero(tf.render(0, 0) > 60) / max(1, tf.visible(0, 0).sum())
    assert lit_near > 2.5 * lit_far
    # the blob model follows: radius ~ f r / Z, area ~ pi radius^2
    b = t.blobs(0, 0)
    assert np.median(b["radius"]) > 1.8 * np.median(tf.blobs(0, 0)["radius"])


def test_noise_level_and_static_reflections(rig8) -> None:
    take = SyntheticTake(rig8, motion="walk", n_frames=20, seed=0, noise_dn=3.0, static_reflections=5)
    img = take.render(2, 7)
    refl = take.static_reflections(2)
    spots = np.vstack([take.projections(2, 7)[take.visible(2, 7)], refl[:, :2]])
    ys, xs = np.mgrid[0:1024:4, 0:1280:4]
    far = np.ones(xs.shape, bool)
    for x, y in spots:  # background pixels: farther than 15 px from every spot
        far &= np.hypot(xs - x, ys - y) > 15
    bg = img[ys[far], xs[far]].astype(np.float64)
    assert bg.std() == pytest.approx(3.0, rel=0.1) and bg.mean() == pytest.approx(4.0, abs=0.3)
    # noise changes frame to frame, reflections stay put
    assert not np.array_equal(take.render(2, 7), take.render(2, 8))
    b7, b8 = take.blobs(2, 7), take.blobs(2, 8)
    for x, y, _r, _peak in refl:
        for b in (b7, b8):
            assert np.min(np.hypot(b["x"] - x, b["y"] - y)) < 1e-6
        assert img[int(round(y)), int(round(x))] > 100
    assert b7.size >= take.visible(2, 7).sum() + 5 - 4  # a few may merge with marker spots


def test_colour_markers_frame(rig8) -> None:
    take = SyntheticTake(rig8, motion="walk", n_frames=10, seed=0, colour_markers=True)
    img = take.render(1, 3)
    assert img.shape == (1024, 1280, 3) and img.dtype == np.uint8
    assert take.actor.marker_radius_mm == 20.0
    uv = take.projections(1, 3)[take.visible(1, 3)]
    rad = take.spot_radius_px(1, 3)[take.visible(1, 3)]
    b, g, r = (img[..., k].astype(int) for k in range(3))
    orange = (r > 150) & (r - b > 90) & (g > 50) & (g < r - 40)
    hits = 0
    for (x, y), rr in zip(uv, rad):
        xi, yi = int(round(x)), int(round(y))
        if orange[yi, xi]:
            hits += 1
        top, bottom = img[int(round(y - 0.6 * rr)), xi].astype(int), img[int(round(y + 0.6 * rr)), xi].astype(int)
        if rr > 4:
            assert top.sum() > bottom.sum()  # lit from above
    assert hits >= 0.9 * len(uv)
    assert orange.mean() < 0.02  # the cluttered background holds no orange
    assert img.reshape(-1, 3).std(axis=0).min() > 20  # cluttered, unevenly lit background


def test_ir_frame_on_a_cluttered_background(rig8) -> None:
    plain = SyntheticTake(rig8, motion="walk", n_frames=5, seed=1, noise_dn=0.0)
    room = SyntheticTake(rig8, motion="walk", n_frames=5, seed=1, noise_dn=0.0, background="cluttered")
    a, b = plain.render(4, 2), room.render(4, 2)
    assert a.ndim == b.ndim == 2
    diff = b.astype(int) - a.astype(int)
    assert diff.min() >= 0 and 5 < diff.mean() < 40 and np.percentile(b, 99) < 60  # dim room, below threshold
    uv = plain.projections(4, 2)[plain.visible(4, 2)]
    assert np.all(b[np.round(uv[:, 1]).astype(int), np.round(uv[:, 0]).astype(int)] > 100)
