"""Helpers for the synthetic cage tests: small rigs with cameras placed around the actor."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import pytest
from cagecap.core.rig import Rig
from cagecap.synth import cage

K = [[1000.0, 0, 639.5], [0, 1000.0, 511.5], [0, 0, 1]]


def rig_with_cameras(centres: Sequence[Sequence[float]], targets: Sequence[Sequence[float]], **kw: Any) -> Rig:
    """cagecap.synth.cage.rig_with_cameras with these tests' lens (f = 1000 px, no distortion)."""
    return cage.rig_with_cameras(centres, targets, **{"K": K, **kw})


def facing_yaw(take) -> float:  # noqa: ANN001 - a SyntheticTake
    """The actor's heading (rad) at the take's first frame."""
    return float(take.params(take.start_frame)[take.actor.skeleton.param_index("pelvis.rz")])


def unit(v: Sequence[float]) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    return a / np.linalg.norm(a)


@pytest.fixture
def make_rig():  # noqa: ANN201 - returns rig_with_cameras
    return rig_with_cameras


@pytest.fixture
def yaw_of():  # noqa: ANN201 - returns facing_yaw
    return facing_yaw
