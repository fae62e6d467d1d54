"""Picking a marker's target colour from an image region (for ``colour.target`` in the rig).

``pick_colour(image, (x, y, w, h))`` returns the median RGB of the region and tolerances that
would admit most of its pixels, so a user can point at a marker in a recorded frame
(``cagecap detect SESSION --camera CAM --pick-colour X,Y,W,H``) and paste the result into the rig.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from cagecap.core.errors import DetectionError
from cagecap.detect.formats import format_for_image, pixel_format, to_bgr


@dataclass(frozen=True)
class PickedColour:
    target: tuple[int, int, int]   # RGB median of the region
    tolerance: float               # per-channel DN admitting 95 % of the region's pixels
    hue_tolerance_deg: float       # hue distance admitting 95 % of them
    saturation: float              # median saturation 0-255
    value: float                   # median value 0-255

    def to_dict(self) -> dict:
        """The ``colour:`` rig mapping for these values (rgb space)."""
        return {"space": "rgb", "target": list(self.target), "tolerance": round(self.tolerance, 1),
                "hue_tolerance_deg": round(self.hue_tolerance_deg, 1)}


def pick_colour(image: np.ndarray, roi: tuple[int, int, int, int], pixel_format_name: str | None = None,
                ) -> PickedColour:
    """(H, W, C) image and roi (x, y, w, h) px -> PickedColour of the region's pixels.

    ``pixel_format_name`` gives the image's channel order (default: as OpenCV reads files, BGR).
    """
    fmt = pixel_format(pixel_format_name or format_for_image(image))
    bgr = to_bgr(image, fmt)
    x, y, w, h = (int(v) for v in roi)
    if w <= 0 or h <= 0 or x < 0 or y < 0 or x + w > bgr.shape[1] or y + h > bgr.shape[0]:
        raise DetectionError(f"colour region {x},{y},{w},{h} is not inside the {bgr.shape[1]}x{bgr.shape[0]} image")
    reg = bgr[y:y + h, x:x + w].reshape(-1, 3).astype(np.float64)
    med = np.median(reg, axis=0)
    dev = np.abs(reg - med).max(axis=1)
    hsv = cv2.cvtColor(bgr[y:y + h, x:x + w], cv2.COLOR_BGR2HSV_FULL).reshape(-1, 3).astype(np.float64)
    hue_med = _circular_median(hsv[:, 0])
    dh = np.abs(hsv[:, 0] - hue_med)
    dh = np.minimum(dh, 256.0 - dh) * 360.0 / 256.0
    b, g, r = (int(round(c)) for c in med)
    return PickedColour(target=(r, g, b), tolerance=float(max(np.percentile(dev, 95), 5.0)),
                        hue_tolerance_deg=float(max(np.percentile(dh, 95), 3.0)),
                        saturation=float(np.median(hsv[:, 1])), value=float(np.median(hsv[:, 2])))


def _circular_median(hue: np.ndarray) -> float:
    """Hue values 0-255 per turn -> a median that respects the wrap at red."""
    ang = hue * 2 * np.pi / 256.0
    mean = np.arctan2(np.sin(ang).mean(), np.cos(ang).mean()) * 256.0 / (2 * np.pi)
    shifted = (hue - mean + 128.0) % 256.0
    return float((np.median(shifted) + mean - 128.0) % 256.0)
