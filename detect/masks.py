"""Static masks from the rig (rectangles, polygons) and auto-masks learnt from the empty volume.

A mask is an (H, W) bool image, True = ignore this pixel.  Auto-masking accumulates, over N
frames of the empty volume, how often each pixel is lit (above the detector's threshold or inside
its colour range); pixels lit in at least ``min_fraction`` of the frames are fixed reflections and
are masked, grown by ``dilate_px`` so their flicker at the rim does not leak through.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from cagecap.core.errors import ConfigError
from cagecap.detect.config import AutomaskConfig, MaskShape
from cagecap.detect.prescan import CELL, pad_to_cells


def rasterise(shapes: tuple[MaskShape, ...], resolution: tuple[int, int]) -> np.ndarray | None:
    """Mask shapes in px -> (H, W) bool, True = masked (None when there are no shapes).

    A rect [x, y, w, h] covers the pixels whose centres lie in [x, x + w) x [y, y + h); a polygon
    covers the pixels whose centres it contains (OpenCV fillPoly, vertices rounded to 1/16 px).
    """
    if not shapes:
        return None
    w, h = resolution
    img = np.zeros((h, w), dtype=np.uint8)
    for s in shapes:
        if s.kind == "rect":
            (x, y), (rw, rh) = s.points
            x0, y0 = max(int(np.ceil(x)), 0), max(int(np.ceil(y)), 0)
            x1, y1 = min(int(np.ceil(x + rw)), w), min(int(np.ceil(y + rh)), h)
            if x1 > x0 and y1 > y0:
                img[y0:y1, x0:x1] = 1
        else:
            pts = np.round(np.asarray(s.points) * 16).astype(np.int32)
            cv2.fillPoly(img, [pts], 1, lineType=cv2.LINE_8, shift=4)
    return img.astype(bool)


def keep_maps(masked: np.ndarray | None) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(H, W) bool masked -> (keep (H, W) bool, keep_cells (Hc, Wc) bool: cell has an unmasked pixel)."""
    if masked is None or not masked.any():
        return None, None
    keep = ~masked
    k = pad_to_cells(keep.view(np.uint8))
    hc, wc = k.shape[0] // CELL, k.shape[1] // CELL
    cells = k.reshape(hc, CELL, wc, CELL).max(axis=(1, 3)) > 0
    return keep, cells


class AutomaskLearner:
    """Counts lit pixels over frames of the empty volume; ``mask()`` gives the learnt (H, W) bool mask."""

    def __init__(self, cfg: AutomaskConfig, resolution: tuple[int, int]):
        self.cfg = cfg
        w, h = resolution
        self.counts = np.zeros((h, w), dtype=np.uint16)
        self.frames = 0

    def add(self, lit: np.ndarray) -> None:
        """(H, W) bool lit pixels of one empty frame."""
        self.counts += lit
        self.frames += 1

    @property
    def done(self) -> bool:
        return self.frames >= self.cfg.frames

    def mask(self) -> np.ndarray:
        need = max(1, int(np.ceil(self.cfg.min_fraction * max(self.frames, 1))))
        m: np.ndarray = (self.counts >= need).astype(np.uint8)
        d = self.cfg.dilate_px
        if d > 0 and m.any():
            m = cv2.dilate(m, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * d + 1, 2 * d + 1)))
        return np.asarray(m, dtype=bool)


def load_mask(path: Path, resolution: tuple[int, int], where: str) -> np.ndarray:
    """A mask PNG (non-zero = masked) -> (H, W) bool; ConfigError naming ``where`` if unusable."""
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise ConfigError(f"{where}: cannot read mask image {str(path)!r}")
    w, h = resolution
    if img.shape != (h, w):
        raise ConfigError(f"{where}: mask image {str(path)!r} is {img.shape[1]}x{img.shape[0]}, camera is {w}x{h}")
    return img > 0


def save_mask(mask: np.ndarray, path: str | Path) -> None:
    """(H, W) bool -> PNG, 255 = masked."""
    if not cv2.imwrite(str(path), mask.astype(np.uint8) * 255):
        raise ConfigError(f"cannot write mask image {str(path)!r}")
