"""Drawing helpers for detector tests: spots with known sub-pixel centres, integrated per pixel."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from tests.conftest import gaussian_image  # noqa: F401 (the one spot builder, re-exported)

# 8-bit-scale DN -> native DN per pixel format
SCALE = {"Mono8": 1, "Mono10": 4, "Mono12": 16, "Mono16": 256}


def spread_points(rng: np.random.Generator, n: int, w: int, h: int, border: float, min_sep: float) -> np.ndarray:
    """(n, 2) px random points at least min_sep apart and border away from the edges."""
    pts: list[np.ndarray] = []
    while len(pts) < n:
        p = rng.uniform([border, border], [w - 1 - border, h - 1 - border])
        if all(np.hypot(*(p - q)) >= min_sep for q in pts):
            pts.append(p)
    return np.array(pts)


def disc_coverage(w: int, h: int, centres: np.ndarray, radius: float | np.ndarray, sub: int = 8) -> np.ndarray:
    """(H, W) float 0-1: pixel coverage of discs (sub x sub supersampling)."""
    cov = np.zeros((h, w))
    n = centres.shape[0]
    rad = np.broadcast_to(np.asarray(radius, float), (n,))
    off = (np.arange(sub) + 0.5) / sub - 0.5
    for (cx, cy), r in zip(centres, rad):
        half = int(np.ceil(r)) + 2
        x0, y0 = max(int(round(cx)) - half, 0), max(int(round(cy)) - half, 0)
        x1, y1 = min(int(round(cx)) + half + 1, w), min(int(round(cy)) + half + 1, h)
        ys = (np.arange(y0, y1)[:, None] + off[None, :]).reshape(-1)
        xs = (np.arange(x0, x1)[:, None] + off[None, :]).reshape(-1)
        inside = ((xs[None, :] - cx) ** 2 + (ys[:, None] - cy) ** 2) <= r * r
        c = inside.reshape(y1 - y0, sub, x1 - x0, sub).mean(axis=(1, 3))
        cov[y0:y1, x0:x1] = np.maximum(cov[y0:y1, x0:x1], c)
    return cov


def to_format(img8: np.ndarray, fmt: str, rng: np.random.Generator | None = None,
              noise_dn: float = 0.0) -> np.ndarray:
    """(H, W) float DN on the 8-bit scale (+ Gaussian noise noise_dn, 8-bit scale) -> a frame of ``fmt``."""
    if rng is not None and noise_dn:
        img8 = img8 + rng.normal(0.0, noise_dn, img8.shape)
    if fmt in SCALE:
        s = SCALE[fmt]
        top = 255 if fmt == "Mono8" else (1 << {4: 10, 16: 12, 256: 16}[s]) - 1
        return np.clip(np.round(img8 * s), 0, top).astype(np.uint8 if fmt == "Mono8" else np.uint16)
    g = np.clip(np.round(img8), 0, 255).astype(np.uint8)
    if fmt in ("RGB8", "BGR8"):
        return np.repeat(g[:, :, None], 3, axis=2)
    if fmt in ("RGBa8", "BGRa8"):
        return np.dstack([g, g, g, np.full_like(g, 255)])
    if fmt.startswith("Bayer"):
        return g  # a grey scene has the same value in every Bayer site
    raise ValueError(fmt)


def match(found_xy: np.ndarray, truth_xy: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """-> (index of the nearest found blob per truth point, its distance px); -1 where none within tol."""
    if found_xy.shape[0] == 0:
        return np.full(truth_xy.shape[0], -1), np.full(truth_xy.shape[0], np.inf)
    d = np.hypot(truth_xy[:, None, 0] - found_xy[None, :, 0], truth_xy[:, None, 1] - found_xy[None, :, 1])
    j = d.argmin(axis=1)
    dist = d[np.arange(truth_xy.shape[0]), j]
    return np.where(dist <= tol, j, -1), dist


@pytest.fixture
def draw() -> SimpleNamespace:
    return SimpleNamespace(spread_points=spread_points, gaussian_image=gaussian_image, disc_coverage=disc_coverage,
                           to_format=to_format, match=match, SCALE=SCALE)
