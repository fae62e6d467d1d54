"""Schema of the rig file's ``tracker:`` section (see docs/rig.md)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from acquire import _validate as v

TRACKER_KEYS = ("epipolar_px", "reprojection_px", "min_cameras", "deadline_periods")


def validate_tracker(p: v.Problems, raw: Mapping[str, Any], path: str) -> None:
    v.mapping(p, raw, path, TRACKER_KEYS)
    v.number(p, raw, "epipolar_px", path, 0, minimum=0)
    v.number(p, raw, "reprojection_px", path, 0, minimum=0)
    v.number(p, raw, "min_cameras", path, 0, minimum=2, integer=True)
    v.number(p, raw, "deadline_periods", path, 0, minimum=0)
