"""Helpers for the synthetic cage tests: small rigs with cameras placed around the actor."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pytest
from cagecap.core.geometry import CameraModel
from cagecap.core.rig import Rig, load_rig, rig_from_dict

K = [[1000.0, 0, 639.5], [0, 1000.0, 511.5], [0, 0, 1]]


def rig_with_cameras(centres: Sequence[Sequence[float]], targets: Sequence[Sequence[float]], *,
                     dist: Sequence[float] = (0, 0, 0, 0, 0), size: tuple[int, int] = (1280, 1024),
                     source: dict | None = None, synthetic: dict | None = None, fps: float = 100.0) -> Rig:
    cams = []
    for i, (c, t) in enumerate(zip(centres, targets)):
        m = CameraModel.look_at(K, c, t, dist=dist, image_size=size)
        cam = {"id": f"c{i}", "backend": "synthetic", "resolution": list(size),
               "calibration": {"K": K, "dist": list(dist), "rvec": m.rvec.tolist(), "tvec": m.tvec.tolist()}}
        if source:
            cam["source"] = dict(source)
        cams.append(cam)
    raw = {"name": "test", "fps": fps, "cameras": cams,
           "volume": {"min_mm": [-2000, -2000, 0], "max_mm": [2000, 2000, 2500]}}
    if synthetic:
        raw["synthetic"] = synthetic
    return rig_from_dict(raw)


def facing_yaw(take) -> float:  # noqa: ANN001 - a SyntheticTake
    """The actor's heading (rad) at the take's first frame."""
    return float(take.params(take.start_frame)[take.actor.skeleton.param_index("pelvis.rz")])


@pytest.fixture(scope="session")
def rig8() -> Rig:
    return load_rig("synthetic-8cam")


def unit(v: Sequence[float]) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    return a / np.linalg.norm(a)


@pytest.fixture
def make_rig():  # noqa: ANN201 - returns rig_with_cameras
    return rig_with_cameras


@pytest.fixture
def yaw_of():  # noqa: ANN201 - returns facing_yaw
    return facing_yaw
