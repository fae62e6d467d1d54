"""Shape-based detection: Hough circles for spherical markers of a known radius.

``hough_blobs`` is the ``segmentation: hough`` path (cv2.HoughCircles over the whole plane; a
slower option than the pre-scan path, for markers that intensity or colour alone cannot separate).
``refine_hough`` is ``centre: hough``: each blob found by threshold or colour gets the centre of
the Hough circle fitted in a small crop around it (a loop over blobs: meant for a few markers).
"""

from __future__ import annotations

import cv2
import numpy as np
from cagecap.core.blobs import BLOB_DTYPE, empty_blobs
from cagecap.detect.config import DetectorConfig
from cagecap.detect.segment import Prepared


def _to8(plane: np.ndarray, scale: float) -> np.ndarray:
    if plane.dtype == np.uint8:
        return plane
    return (plane / scale).clip(0, 255).astype(np.uint8)


def _circles(img8: np.ndarray, cfg: DetectorConfig, r_min: float, r_max: float, min_dist: float) -> np.ndarray:
    """(H, W) uint8 -> (K, 3) float64 circles x, y, r in px (pixel-centre origin)."""
    h = cfg.hough
    if h.blur_px > 1:
        img8 = cv2.GaussianBlur(img8, (h.blur_px, h.blur_px), 0)
    found = cv2.HoughCircles(img8, cv2.HOUGH_GRADIENT, dp=1, minDist=max(min_dist, 1.0), param1=h.edge_threshold,
                             param2=h.accumulator_threshold, minRadius=int(np.floor(r_min)),
                             maxRadius=int(np.ceil(r_max)))
    if found is None:
        return np.zeros((0, 3))
    return np.asarray(found, dtype=np.float64).reshape(-1, 3)


def hough_blobs(prep: Prepared, cfg: DetectorConfig, keep: np.ndarray | None,
                scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Prepared plane -> ((K,) BLOB_DTYPE circles with disc peak/mean, (K,) aspect = 1)."""
    h = cfg.hough
    img8 = _to8(prep.plane, scale)
    circ = _circles(img8, cfg, max(h.radius_px - h.radius_tolerance_px, 1.0), h.radius_px + h.radius_tolerance_px,
                    h.min_distance_px or 2.0 * h.radius_px)
    hh, ww = img8.shape
    inside = (circ[:, 0] >= 0) & (circ[:, 0] <= ww - 1) & (circ[:, 1] >= 0) & (circ[:, 1] <= hh - 1)
    circ = circ[inside]
    if keep is not None and circ.size:
        circ = circ[keep[np.round(circ[:, 1]).astype(int), np.round(circ[:, 0]).astype(int)]]
    if circ.size == 0:
        return empty_blobs(), np.zeros(0)
    rr = int(np.ceil(circ[:, 2].max()))
    off = np.arange(-rr, rr + 1)
    cx, cy = np.round(circ[:, 0]).astype(int), np.round(circ[:, 1]).astype(int)
    ys, xs = cy[:, None] + off, cx[:, None] + off
    valid = ((ys >= 0) & (ys < hh))[:, :, None] & ((xs >= 0) & (xs < ww))[:, None, :]
    pix = img8[np.clip(ys, 0, hh - 1)[:, :, None], np.clip(xs, 0, ww - 1)[:, None, :]].astype(np.float64)
    d2 = (ys[:, :, None] - circ[:, 1, None, None]) ** 2 + (xs[:, None, :] - circ[:, 0, None, None]) ** 2
    disc = valid & (d2 <= circ[:, 2, None, None] ** 2)
    n = np.maximum(disc.sum(axis=(1, 2)), 1)
    out = np.zeros(circ.shape[0], dtype=BLOB_DTYPE)
    out["x"], out["y"], out["radius"] = circ[:, 0], circ[:, 1], circ[:, 2]
    out["area"] = np.pi * circ[:, 2] ** 2
    out["peak"] = np.where(disc, pix, 0).max(axis=(1, 2))
    out["mean"] = np.where(disc, pix, 0).sum(axis=(1, 2)) / n
    out["roundness"] = 1.0
    return out, np.ones(out.size)


def refine_hough(blobs: np.ndarray, plane: np.ndarray, cfg: DetectorConfig, scale: float) -> np.ndarray:
    """(N,) blobs -> the same blobs with x, y, radius from a Hough circle in a crop around each (if found)."""
    img8 = _to8(plane, scale)
    hh, ww = img8.shape
    out = blobs.copy()
    for i in range(out.size):
        r = float(out["radius"][i])
        half = int(np.ceil(2.0 * r)) + 4
        x0, y0 = max(int(out["x"][i]) - half, 0), max(int(out["y"][i]) - half, 0)
        x1, y1 = min(int(out["x"][i]) + half + 1, ww), min(int(out["y"][i]) + half + 1, hh)
        circ = _circles(np.ascontiguousarray(img8[y0:y1, x0:x1]), cfg, max(0.6 * r, 1.0), 1.5 * r + 1.0, 2.0 * r)
        if circ.size == 0:
            continue
        d = np.hypot(circ[:, 0] + x0 - out["x"][i], circ[:, 1] + y0 - out["y"][i])
        j = int(np.argmin(d))
        if d[j] <= max(r, 1.0):
            out["x"][i], out["y"][i], out["radius"][i] = circ[j, 0] + x0, circ[j, 1] + y0, circ[j, 2]
    return out
