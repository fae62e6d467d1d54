"""The lit-pixel path: every pixel above the threshold in two passes, then blobs from those pixels only.

cv2.threshold marks the pixels above the threshold and cv2.findNonZero lists them (two SIMD passes
over the frame, about 2x one read pass together; nothing is subsampled, so a marker of one pixel is
found).  A few thousand pixels remain.  They are grouped by 8-connectivity of their 8x8-px
super-cells (a labelling of a 64x smaller grid), each group gets its exact bounding box, and the
pixels are scattered into a mosaic of those boxes stacked vertically with a zero row between them,
where the 8-connected labelling separates markers close together.  The moments are
np.bincount sums over the pixel list: no window of unlit pixels is gathered and no loop runs per blob.

Used for threshold and colour segmentation without morphology or circle fits; frames whose lit
pixels are many (more than ``MAX_LIT_FRACTION``) or whose groups are large (``MAX_GROUP_PX``) go
through the windowed path (prescan.py + measure.py), which gives the same blobs.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import cast

import cv2
import numpy as np
from cagecap.core.blobs import BLOB_DTYPE
from cagecap.detect import kernels
from cagecap.detect.measure import box_aspect, centroid_blobs
from cagecap.detect.prescan import SUPER_SHIFT, Buffers, Windows, pixel_threshold, top_value
from cagecap.detect.segment import LUMA_BGR, ColourBounds, Prepared, Segmenter

MAX_LIT_FRACTION = 1.0 / 32   # more lit pixels than this: the windowed path (its pre-scan pools cells)
MAX_GROUP_PX = 48             # a group larger than this on a side: the windowed path (batched by size)
_SLOTS = np.arange(6)[:, None]


class LitPixels:
    """(P, 2) int32 x, y (px) of the lit pixels in raster order, as cv2.findNonZero lists them; flat indices
    into the (H, W) frame and int columns on demand."""

    def __init__(self, xy: np.ndarray, width: int):
        self.xy, self.width = xy, width

    @cached_property
    def x(self) -> np.ndarray:
        return self.xy[:, 0].astype(np.intp)

    @cached_property
    def y(self) -> np.ndarray:
        return self.xy[:, 1].astype(np.intp)

    @cached_property
    def flat(self) -> np.ndarray:
        return self.y * self.width + self.x

    def as_windows(self) -> Windows:
        """The pixels as one (1, 1, P) window, for the segmenter's window score."""
        return Windows(y0=_ZERO, x0=_ZERO, idx=self.flat.reshape(1, 1, -1), member=None)


_ZERO = np.zeros(1, dtype=np.intp)


def lit_pixels(plane: np.ndarray, thr: float, keep: np.ndarray | None, bufs: Buffers,
               limit: bool = True) -> LitPixels | None:
    """(H, W) uint8/uint16 plane, threshold (its DN), optional (H, W) bool keep -> the pixels > thr that
    are kept, or (with ``limit``) None when they are more than MAX_LIT_FRACTION of the frame (then use the
    windowed path).
    """
    h, w = plane.shape
    if thr >= top_value(plane.dtype):
        return LitPixels(_NO_XY, w)
    # an 8-bit mask for every dtype (findNonZero on 16-bit is several times slower)
    mask = cv2.compare(plane, float(pixel_threshold(plane, thr)), cv2.CMP_GT,  # type: ignore[call-overload]
                       dst=bufs.get("litmask", plane.shape, np.uint8))
    pts = cv2.findNonZero(mask)
    if pts is None:
        return LitPixels(_NO_XY, w)
    if limit and pts.shape[0] > MAX_LIT_FRACTION * h * w:
        return None
    px = LitPixels(pts.reshape(-1, 2), w)
    if keep is not None:
        px = LitPixels(px.xy[keep.ravel()[px.flat]], w)
    return px


_NO_XY = np.zeros((0, 2), dtype=np.int32)


@dataclass(frozen=True)
class Labelled:
    """Lit pixels labelled into M blobs: (P,) blob index 0..M-1, window-local integer x and y (px) of each
    pixel, (M,) window origin x0, y0 (px)."""

    blob: np.ndarray
    lx: np.ndarray
    ly: np.ndarray
    x0: np.ndarray
    y0: np.ndarray
    count: int


def label(px: LitPixels, frame_hw: tuple[int, int]) -> Labelled | None:
    """Lit pixels -> their 8-connected blobs, or None when a group exceeds MAX_GROUP_PX (windowed path)."""
    h, w = frame_hw
    ws, hs = (w + 7) >> SUPER_SHIFT, (h + 7) >> SUPER_SHIFT
    sidx = (px.y >> SUPER_SHIFT) * ws + (px.x >> SUPER_SHIFT)
    grid = np.zeros(hs * ws, dtype=np.uint8)
    grid[sidx] = 1
    groups, slab = cv2.connectedComponentsWithAlgorithm(grid.reshape(hs, ws), 8, cv2.CV_32S, cv2.CCL_BBDT)
    g = cast(np.ndarray, slab).ravel()[sidx]  # 1..groups-1
    # exact boxes of the groups (index 0 unused): minima of y, x and -y, -x
    box = np.full((4, groups), h + w, dtype=np.intp)
    np.minimum.at(box[0], g, px.y)
    np.minimum.at(box[1], g, px.x)
    np.minimum.at(box[2], g, -px.y)
    np.minimum.at(box[3], g, -px.x)
    size = 1 - box[2:] - box[:2]  # (2, groups) box height, width; 1 - 2 (h + w) at index 0
    size[:, 0] = 0
    sh, sw = size.max(axis=1)
    if sw > MAX_GROUP_PX or sh > MAX_GROUP_PX:
        return None
    # the mosaic: each group's box, stacked vertically with a zero row under it, width sw
    rows = size[0] + 1
    start = np.cumsum(rows) - rows
    ly, lx = px.y - box[0, g], px.x - box[1, g]
    at = (start[g] + ly) * int(sw) + lx
    mosaic = np.zeros((int(start[-1] + rows[-1]), int(sw)), dtype=np.uint8)
    mosaic.ravel()[at] = 1
    count, labels = cv2.connectedComponentsWithAlgorithm(mosaic, 8, cv2.CV_32S, cv2.CCL_BBDT)
    blob = cast(np.ndarray, labels).ravel()[at] - 1
    group_of = np.empty(count - 1, dtype=np.intp)
    group_of[blob] = g  # every pixel of a blob lies in the same group
    return Labelled(blob, lx, ly, box[1, group_of], box[0, group_of], count - 1)


def moments(lab: Labelled, weight: np.ndarray) -> np.ndarray:
    """(P,) float64 weights (> 0) -> (6, M) window-local sums w, w x, w y, w x^2, w y^2, w x y per blob."""
    m = lab.count
    cols = np.empty((6, weight.size))
    cols[0] = weight
    np.multiply(weight, lab.lx, out=cols[1])
    np.multiply(weight, lab.ly, out=cols[2])
    np.multiply(cols[1], lab.lx, out=cols[3])
    np.multiply(cols[2], lab.ly, out=cols[4])
    np.multiply(cols[1], lab.ly, out=cols[5])
    return np.bincount((lab.blob + _SLOTS * m).ravel(), cols.ravel(), 6 * m).reshape(6, m)


def pixel_blobs(prep: Prepared, seg: Segmenter, keep: np.ndarray | None, bufs: Buffers, tighten: float,
                want_aspect: bool, mean_centre: bool) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]] | None:
    """Prepared frame -> ((M,) blobs in no particular order, (M,) aspect, extra mean_x/mean_y if asked), the
    same as the windowed path's measure(); None when this frame needs the windowed path."""
    if kernels.ready():
        return _compiled(prep, seg, keep, bufs, tighten, want_aspect, mean_centre)
    px = lit_pixels(prep.plane, prep.thr, keep, bufs)
    if px is None:
        return None
    if px.xy.shape[0] == 0:
        return np.zeros(0, dtype=BLOB_DTYPE), np.zeros(0), {}
    lab = label(px, prep.plane.shape)
    if lab is None:
        return None
    strength, value, offset, scale = seg.score(px.as_windows(), prep, tighten)
    m = lab.count
    weight = np.subtract(strength.ravel(), offset, dtype=np.float64)
    sums = moments(lab, weight)
    area = np.bincount(lab.blob, minlength=m).astype(np.float64)
    peak = np.zeros(m)
    if value is None:  # the value is the strength itself, on the 8-bit scale
        np.maximum.at(peak, lab.blob, weight)
        peak = (peak + offset) / scale
        mean = (sums[0] / area + offset) / scale
    else:
        val = value.ravel().astype(np.float64)
        np.maximum.at(peak, lab.blob, val)
        mean = np.bincount(lab.blob, val, m) / area
    blobs = centroid_blobs(lab.x0, lab.y0, sums, area, peak, mean)
    asp = box_aspect(lab.blob, lab.lx, lab.ly, m) if want_aspect else np.ones(m)
    extra: dict[str, np.ndarray] = {}
    if mean_centre:
        extra["mean_x"] = lab.x0 + np.bincount(lab.blob, lab.lx, m) / area
        extra["mean_y"] = lab.y0 + np.bincount(lab.blob, lab.ly, m) / area
    return blobs, asp, extra


def _compiled(prep: Prepared, seg: Segmenter, keep: np.ndarray | None, bufs: Buffers, tighten: float,
              want_aspect: bool, mean_centre: bool) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """The compiled kernels (kernels.py): one scan of the plane for the lit pixels, then labelling and
    moments in one pass over them (threshold segmentation: all in one call)."""
    colour_scan = None
    if seg.mode == "colour" and prep.bounds is not None and prep.colour is not None \
            and prep.colour.flags.c_contiguous:
        frame = prep.colour
        colour_scan = (frame.reshape(-1), frame.shape[1], _patterns(prep.bounds))
        plane, hw, t = _ONE_PX, frame.shape[:2], 0  # label_moments reads no plane when given weights
    else:
        plane = np.ascontiguousarray(prep.plane)
        hw = plane.shape
        if prep.thr >= top_value(plane.dtype):
            return np.zeros(0, dtype=BLOB_DTYPE), np.zeros(0), {}
        t = int(pixel_threshold(plane, prep.thr))
    keep_arr, use_keep = (keep, True) if keep is not None else (_NO_KEEP, False)
    state = bufs.get("k_state", (1,), np.int64)  # scratch capacity
    if bufs.fresh("k_state"):
        state[0] = 4096
    cap = int(state[0])
    while True:
        xy = bufs.get("k_xy", (cap, 2), np.int32)
        parent = bufs.get("k_parent", (cap,), np.int64)
        out = bufs.get("k_out", (cap, kernels.N_SUMS), np.float64)
        cols = bufs.get("k_cols", (10, cap), np.float64)
        if colour_scan is not None and luma_is_opencvs():  # RGB: the colour frame itself, all in one call
            terms = seg.rgb_score_terms(tighten)
            p, m = kernels.rgb_blobs(colour_scan[0], colour_scan[1], *colour_scan[2], keep_arr, use_keep, terms.target,
                                     terms.luma, terms.top, terms.ramp, xy, bufs.get("k_weight", (cap,), np.float64),
                                     bufs.get("k_value", (cap,), np.float64), parent, out, cols)
        elif seg.mode == "colour":
            if colour_scan is not None:  # the colour frame itself (no mask plane)
                p = kernels.scan_colour(colour_scan[0], colour_scan[1], *colour_scan[2], keep_arr, use_keep, xy)
            else:
                p = kernels.scan_lit(plane, t, keep_arr, use_keep, xy)
            if p <= cap:
                strength, value, offset, scale = seg.score(LitPixels(xy[:p], hw[1]).as_windows(), prep, tighten,
                                                           all_lit=colour_scan is not None)
                weight = np.subtract(strength.ravel(), offset, dtype=np.float64)
                vals = weight if value is None else value.ravel().astype(np.float64)
                from_weight = value is None
            if p <= cap:
                m = kernels.label_moments(xy[:p], plane, float(offset), weight, vals, parent, out)
                kernels.blob_columns(out, m, float(offset), float(scale), from_weight, cols)
        else:
            p, m = kernels.intensity_blobs(plane, t, float(prep.thr), float(seg.fmt.scale), keep_arr, use_keep, xy,
                                           parent, out, cols)
        if p <= cap:
            break
        cap = state[0] = 1 << int(p - 1).bit_length()  # more lit pixels than ever: grow the scratch, scan again
    blobs = np.empty(m, dtype=BLOB_DTYPE)
    for i, name in enumerate(_BLOB_COLUMNS):
        blobs[name] = cols[i, :m]
    extra = {"mean_x": cols[8, :m].copy(), "mean_y": cols[9, :m].copy()} if mean_centre else {}
    return blobs, cols[7, :m].copy() if want_aspect else np.ones(m), extra


def _patterns(bounds: ColourBounds) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """kernels.scan_colour's per-byte patterns of ``bounds`` (a few per detector: one per tightening step)."""
    pats = _PATTERNS.get(bounds)  # by identity: the segmenter makes each level's bounds once
    if pats is None:
        if len(_PATTERNS) > 64:
            _PATTERNS.clear()
        pats = _PATTERNS[bounds] = kernels.colour_patterns(bounds.lo, bounds.hi)
    return pats


_PATTERNS: dict[ColourBounds, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

def luma_is_opencvs() -> bool:
    """Whether kernels.rgb_weights' fixed-point luma equals cv2.COLOR_BGR2GRAY here: checked once per
    process on 2^16 random pixels and every gray level (if not, the score takes cv2's, a little slower)."""
    if not _LUMA_CHECK:
        rng = np.random.default_rng(0x1D)
        px = np.concatenate([rng.integers(0, 256, (65536, 3)), np.repeat(np.arange(256), 3).reshape(-1, 3)])
        px = px.astype(np.uint8).reshape(-1, 1, 3)
        want = cv2.cvtColor(px, cv2.COLOR_BGR2GRAY).ravel().astype(np.int64)
        mine = (px.reshape(-1, 3).astype(np.int64) @ np.array(LUMA_BGR, dtype=np.int64) + 16384) >> 15
        _LUMA_CHECK.append(bool(np.array_equal(want, mine)))
    return _LUMA_CHECK[0]


_LUMA_CHECK: list[bool] = []
_ONE_PX = np.zeros((1, 1), dtype=np.uint8)
_BLOB_COLUMNS = ("x", "y", "area", "peak", "mean", "roundness", "radius")
_NO_KEEP = np.ones((1, 1), dtype=bool)
