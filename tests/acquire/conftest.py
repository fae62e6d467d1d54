"""Fixtures for acquisition tests: a ZeroMQ context that is always torn down, small rigs, spot images."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from cagecap.core.rig import Rig, rig_from_dict

from tests.conftest import spot_image as shared_spot_image

REPO = Path(__file__).resolve().parents[2]
W, H = 160, 120


def spot_image(x: float, y: float, w: int = W, h: int = H, sigma: float = 1.5) -> np.ndarray:
    """(H, W) uint8 with one Gaussian spot of peak 200 DN centred at (x, y) px on a black background."""
    return shared_spot_image(x, y, w, h, sigma)


def truth_xy(seq: int) -> tuple[float, float]:
    """Where the spot of frame ``seq`` is (moves 0.5 px right and 0.25 px down per frame)."""
    return 20.0 + 0.5 * (seq % 200), 30.0 + 0.25 * (seq % 200)


@pytest.fixture
def render() -> Callable[[int], np.ndarray]:
    return lambda seq: spot_image(*truth_xy(seq))


@pytest.fixture
def small_rig() -> Rig:
    return rig_from_dict({
        "name": "memory", "fps": 100,
        "sync": {"mode": "freerun"},
        "cameras": [{"id": "m0", "backend": "synthetic", "resolution": [W, H],
                     "detector": {"threshold": 40, "min_area_px": 2}}],
    })


def viky_square_centre(frame_id: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N,) Viky device frame ids -> centre (x, y) px of its 20 x 20 square (400 x 400 frame).

    The square moves 1 px per frame on both axes and bounces off the edges: a triangle wave of
    period 760 between 9.5 and 389.5 (measured: x turns at ids 380, 760; y at 341, 721).
    """
    def tri(t: np.ndarray) -> np.ndarray:
        m = np.mod(t, 760)
        return np.where(m <= 380, m, 760 - m)

    ids = np.asarray(frame_id, dtype=np.float64)
    return 9.5 + tri(ids + 1), 9.5 + tri(ids + 40)
