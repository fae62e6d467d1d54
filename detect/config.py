"""Schema of a camera's ``detector:`` section in the rig file (see docs/rig.md)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from acquire import _validate as v

DETECTOR_KEYS = ("threshold", "min_area_px", "max_area_px", "max_markers")


def validate_detector(p: v.Problems, raw: Mapping[str, Any], path: str) -> None:
    """Append every problem of a detector mapping to ``p``."""
    v.mapping(p, raw, path, DETECTOR_KEYS)
    v.number(p, raw, "threshold", path, 0, minimum=0, maximum=65535)
    v.number(p, raw, "min_area_px", path, 0, minimum=0)
    v.number(p, raw, "max_area_px", path, 0, minimum=0)
    v.number(p, raw, "max_markers", path, 0, minimum=0, integer=True)
