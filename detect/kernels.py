"""Compiled per-pixel kernels (numba) for the lit-pixel path: 8-connected labelling and moments in one pass.

``label_moments`` takes the lit pixels in raster order (as cv2.findNonZero lists them), splits them
into runs (a row's consecutive lit pixels) and joins each run to the runs of the row above that it
touches, by union-find.  The same call sums the moments of each blob relative to its first pixel.
This is exactly the 8-connectivity of a labelling of the whole mask, at the cost of the lit pixels
only (about 6 ns a pixel), and needs no image of the frame's size.

numba is imported only when a detector has run LOAD_AFTER_FRAMES frames, in a background thread
(``start``): the kernels compile once (a few seconds) and are then cached on disk next to this file
(or in numba's user cache when the folder is not writable).  Until they are ready, or when numba is missing or
CAGECAP_DETECT_KERNELS=0, the lit-pixel path labels with OpenCV on a mosaic of boxes
(pixels.py), which gives the same blobs.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from cagecap.core.jit import KernelLoader

# per blob: w, w dx, w dy, w dx^2, w dy^2, w dx dy, count, sum dx, sum dy, min dx, min dy, max dx, max dy,
# max value, sum value, x, y of the first pixel (dx, dy: px from that pixel)
N_SUMS = 17
DISABLE_ENV = "CAGECAP_DETECT_KERNELS"  # "0": never use the compiled kernels (the numpy path only)
# Loading costs about 1 s of CPU (importing numba, reading the cache) and saves about 0.2 ms per
# 1280x1024 frame: a detector starts it in the background once it has run this many frames, so short
# runs (a CLI over a few frames, tests) never pay it and a capture worker has it after seconds.
LOAD_AFTER_FRAMES = 500


def _label_moments(xy: np.ndarray, plane: np.ndarray, offset: float, weight: np.ndarray, value: np.ndarray,
                   parent: np.ndarray, out: np.ndarray) -> int:  # pragma: no cover - compiled
    """(P, 2) int32 x, y of the lit pixels in raster order (cv2.findNonZero), and either the (H, W) plane
    whose pixel minus ``offset`` is the centroid weight (``weight`` empty) or (P,) float64 weights and
    values; (P,) int64 scratch -> M blobs, with out[:M] (M, N_SUMS) their sums; blobs in raster order of
    their first pixel.

    Labelled by runs (a row's consecutive lit pixels): a run joins every run of the row above that
    overlaps it or touches it diagonally (x range widened by one), by union-find whose root is the
    tree's first run.  A blob's first run holds its first pixel in raster order, so numbering roots in
    run order gives the blobs in that order, and the pixels are summed in their own order (the sums
    equal a pixel-by-pixel labelling's bit for bit).  About 5x cheaper than joining pixel by pixel:
    a marker has a few runs per row and each is looked at once.
    """
    p = xy.shape[0]
    rs = np.empty(p + 1, np.int64)  # first pixel of each run; rs[runs] = P
    nr = 0
    for i in range(p):
        if i == 0 or xy[i, 1] != xy[i - 1, 1] or xy[i, 0] != xy[i - 1, 0] + 1:
            rs[nr] = i
            nr += 1
    rs[nr] = p
    prev0 = 0
    prev1 = 0  # the runs of the row above: [prev0, prev1)
    row0 = 0  # the first run of this row
    j = 0  # the first run above that can still touch this row's next run
    for r in range(nr):
        y = xy[rs[r], 1]
        if r == 0 or y != xy[rs[r - 1], 1]:  # a new row
            if r > 0 and xy[rs[r - 1], 1] == y - 1:
                prev0, prev1 = row0, r
            else:
                prev0, prev1 = r, r
            row0 = r
            j = prev0
        parent[r] = r
        x0 = xy[rs[r], 0]
        x1 = x0 + (rs[r + 1] - rs[r]) - 1
        while j < prev1 and xy[rs[j + 1] - 1, 0] < x0 - 1:
            j += 1
        k = j
        while k < prev1 and xy[rs[k], 0] <= x1 + 1:  # (j stays: the next run may touch run k - 1 too)
            a = np.int64(r)
            while parent[a] != a:
                a = parent[a]
            b = np.int64(k)
            while parent[b] != b:
                parent[b] = parent[parent[b]]
                b = parent[b]
            if a < b:
                parent[b] = a
            elif b < a:
                parent[a] = b
            k += 1
    blob = np.empty(nr, np.int64)
    from_plane = weight.size == 0
    m = 0
    for r in range(nr):
        root = np.int64(r)
        while parent[root] != root:
            root = parent[root]
        parent[r] = root  # flat: the later runs of this tree find it in one step
        i0 = rs[r]
        if root == r:
            k = m
            for s in range(N_SUMS):
                out[k, s] = 0.0
            out[k, 15] = xy[i0, 0]
            out[k, 16] = xy[i0, 1]
            out[k, 9] = 1e18
            out[k, 10] = 1e18
            out[k, 11] = -1e18
            out[k, 12] = -1e18
            out[k, 13] = -1e300
            m += 1
        else:
            k = blob[root]
        blob[r] = k
        fx = out[k, 15]
        dy = float(xy[i0, 1]) - out[k, 16]
        for i in range(i0, rs[r + 1]):
            dx = float(xy[i, 0]) - fx
            if from_plane:
                wt = float(plane[xy[i, 1], xy[i, 0]]) - offset
                val = wt
            else:
                wt = weight[i]
                val = value[i]
            out[k, 0] += wt
            out[k, 1] += wt * dx
            out[k, 2] += wt * dy
            out[k, 3] += wt * dx * dx
            out[k, 4] += wt * dy * dy
            out[k, 5] += wt * dx * dy
            out[k, 6] += 1.0
            out[k, 7] += dx
            out[k, 8] += dy
            out[k, 13] = max(out[k, 13], val)
            out[k, 14] += val
        out[k, 9] = min(out[k, 9], float(xy[i0, 0]) - fx)
        out[k, 10] = min(out[k, 10], dy)
        out[k, 11] = max(out[k, 11], float(xy[rs[r + 1] - 1, 0]) - fx)
        out[k, 12] = max(out[k, 12], dy)
    return m


def _blob_columns(out: np.ndarray, m: int, offset: float, scale: float, from_weight: bool,
                  cols: np.ndarray) -> None:  # pragma: no cover - compiled
    """Sums (M, N_SUMS) -> cols (10, M): x, y px, area px^2, peak, mean DN, roundness, radius px, bounding-box
    aspect, unweighted mean x, y px (the formulas of measure.centroid_blobs, per blob)."""
    for k in range(m):
        o = out[k]
        sw = o[0]
        mx, my = o[1] / sw, o[2] / sw
        vx = o[3] / sw - mx * mx + 1.0 / 12.0  # a pixel's own extent
        vy = o[4] / sw - my * my + 1.0 / 12.0
        cxy = o[5] / sw - mx * my
        half_tr = (vx + vy) * 0.5
        diff = np.hypot((vx - vy) * 0.5, cxy)
        area = o[6]
        cols[0, k] = o[15] + mx
        cols[1, k] = o[16] + my
        cols[2, k] = area
        if from_weight:  # the value is the weight plus the threshold, on the 8-bit scale
            cols[3, k] = (o[13] + offset) / scale
            cols[4, k] = (sw / area + offset) / scale
        else:
            cols[3, k] = o[13]
            cols[4, k] = o[14] / area
        cols[5, k] = np.sqrt(max(half_tr - diff, 0.0) / (half_tr + diff))
        cols[6, k] = np.sqrt(area / np.pi)
        bw, bh = o[11] - o[9] + 1.0, o[12] - o[10] + 1.0
        cols[7, k] = max(bw, bh) / min(bw, bh)
        cols[8, k] = o[15] + o[7] / area
        cols[9, k] = o[16] + o[8] / area


def _scan_lit(plane: np.ndarray, t: int, keep: np.ndarray, use_keep: bool, xy: np.ndarray) -> int:  # pragma: no cover
    """(H, W) plane (contiguous), integer threshold, (H, W) bool keep (if ``use_keep``) -> the number of kept
    pixels > t; the first len(xy) of them go to xy (x, y px) in raster order.

    One pass: the maximum of each run of SCAN_RUN pixels (a reduction the compiler vectorises, at
    about memory speed); only runs holding a lit pixel are read again pixel by pixel.
    """
    w = plane.shape[1]
    flat = plane.ravel()
    kflat = keep.ravel()
    total = flat.size
    cap = xy.shape[0]
    n = 0
    for c0 in range(0, total, SCAN_RUN):
        c1 = min(c0 + SCAN_RUN, total)
        m = flat[c0]
        for j in range(c0, c1):
            m = max(m, flat[j])
        if m > t:
            for j in range(c0, c1):
                if flat[j] > t and (not use_keep or kflat[j]):
                    if n < cap:
                        xy[n, 0] = j % w
                        xy[n, 1] = j // w
                    n += 1
    return n


def _scan_colour(flat: np.ndarray, w: int, lo: np.ndarray, hi: np.ndarray, other: np.ndarray, keep: np.ndarray,
                 use_keep: bool, xy: np.ndarray) -> int:  # pragma: no cover - compiled
    """(3 H W,) uint8 interleaved 3-channel frame, its width, per-byte patterns of one run: ``lo``/``hi``
    (3 SCAN_RUN + 2,) the bounds of each byte's channel, ``other`` (3 SCAN_RUN,) bool True where a byte
    does not start a pixel; (H, W) bool keep (if ``use_keep``) -> the number of kept pixels whose three
    channels are all within their bounds; the first len(xy) go to xy (x, y px) in raster order.

    Per run of SCAN_RUN pixels two loops over its bytes in their memory order (no de-interleaving), both
    vectorised by the compiler: each byte out of its channel's range; then whether some pixel has all
    three in range (its bytes j, j+1, j+2 where ``other[j]`` is False).  Only runs with such a pixel
    are read again pixel by pixel.  The same pixels as cv2.inRange with the bounds these came from,
    at about a third of its cost and without writing a mask.
    """
    npx = flat.size // 3
    kflat = keep.ravel()
    cap = xy.shape[0]
    n = 0
    bad = np.ones(3 * SCAN_RUN + 2, dtype=np.bool_)
    full = npx - npx % SCAN_RUN
    for p0 in range(0, npx, SCAN_RUN):
        if p0 < full:
            blk = flat[3 * p0:3 * p0 + 3 * SCAN_RUN]
            for j in range(3 * SCAN_RUN):
                bad[j] = (blk[j] < lo[j]) | (blk[j] > hi[j])
            all_bad = True
            for j in range(3 * SCAN_RUN):
                all_bad &= bad[j] | bad[j + 1] | bad[j + 2] | other[j]
            if all_bad:
                continue
        # (the listing below repeats scan_lit's: a helper call per pixel would be compiled in, but cost a
        # separate jit global; these four lines are the whole of it)
        for p in range(p0, min(p0 + SCAN_RUN, npx)):
            b = 3 * p
            if lo[0] <= flat[b] <= hi[0] and lo[1] <= flat[b + 1] <= hi[1] and lo[2] <= flat[b + 2] <= hi[2] \
                    and (not use_keep or kflat[p]):
                if n < cap:
                    xy[n, 0] = p % w
                    xy[n, 1] = p // w
                n += 1
    return n


def _rgb_weights(flat: np.ndarray, w: int, xy: np.ndarray, target: np.ndarray, luma: np.ndarray, top: np.float32,
                 ramp: np.float32, weight: np.ndarray, value: np.ndarray) -> None:  # pragma: no cover - compiled
    """The RGB colour score (segment.RgbScore) of the (P, 2) lit pixels xy of the interleaved 3-channel
    frame ``flat`` -> (P,) float64 centroid weight and 8-bit luma value, the segmenter's own arithmetic
    (float32 strength, OpenCV's fixed-point luma) one pixel at a time."""
    one = np.float32(1.0)
    for i in range(xy.shape[0]):
        b = 3 * (xy[i, 1] * w + xy[i, 0])
        x0, x1, x2 = np.int64(flat[b]), np.int64(flat[b + 1]), np.int64(flat[b + 2])
        dev = max(abs(x0 - target[0]), abs(x1 - target[1]), abs(x2 - target[2]))
        s = (top - np.float32(dev)) * ramp
        weight[i] = min(s, one)
        value[i] = (x0 * luma[0] + x1 * luma[1] + x2 * luma[2] + 16384) >> 15


def colour_patterns(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(3,) uint8 per-channel bounds -> scan_colour's per-byte ``lo``, ``hi`` and ``other`` patterns."""
    n = 3 * SCAN_RUN + 2
    other = np.ones(3 * SCAN_RUN, dtype=np.bool_)
    other[::3] = False
    return np.resize(lo.astype(np.uint8), n), np.resize(hi.astype(np.uint8), n), other


def _intensity_blobs(plane: np.ndarray, t: int, offset: float, scale: float, keep: np.ndarray, use_keep: bool,
                     xy: np.ndarray, parent: np.ndarray, out: np.ndarray,
                     cols: np.ndarray) -> tuple[int, int]:  # pragma: no cover - compiled
    """Scan, label and measure in one call (threshold segmentation: the weight is the pixel minus
    ``offset``) -> (lit pixels P, blobs M); when P > len(xy) nothing is labelled (M = 0): grow and repeat."""
    p = _scan_lit_c(plane, t, keep, use_keep, xy)
    if p > xy.shape[0]:
        return p, 0
    m = _label_moments_c(xy[:p], plane, offset, _EMPTY_F8, _EMPTY_F8, parent, out)
    _blob_columns_c(out, m, offset, scale, True, cols)
    return p, m


def _rgb_blobs(flat: np.ndarray, w: int, lo: np.ndarray, hi: np.ndarray, other: np.ndarray, keep: np.ndarray,
               use_keep: bool, target: np.ndarray, luma: np.ndarray, top: np.float32, ramp: np.float32,
               xy: np.ndarray, weight: np.ndarray, value: np.ndarray, parent: np.ndarray,
               out: np.ndarray, cols: np.ndarray) -> tuple[int, int]:  # pragma: no cover - compiled
    """RGB colour segmentation in one call: scan_colour, rgb_weights, label and measure -> (P, M) as
    intensity_blobs (P > len(xy): nothing labelled, grow and repeat)."""
    p = _scan_colour_c(flat, w, lo, hi, other, keep, use_keep, xy)
    if p > xy.shape[0]:
        return p, 0
    _rgb_weights_c(flat, w, xy[:p], target, luma, top, ramp, weight[:p], value[:p])
    m = _label_moments_c(xy[:p], _ONE_PX, 0.0, weight[:p], value[:p], parent, out)
    _blob_columns_c(out, m, 0.0, 1.0, False, cols)
    return p, m


_ONE_PX = np.zeros((1, 1), dtype=np.uint8)  # label_moments reads no plane when it is given weights
SCAN_RUN = 128  # px per run of the scan: shorter runs re-read fewer pixels, longer ones loop less
_EMPTY_F8 = np.zeros(0)

scan_lit: Any = None
scan_colour: Any = None
rgb_weights: Any = None
rgb_blobs: Any = None
_scan_colour_c: Any = None
_rgb_weights_c: Any = None
label_moments: Any = None
blob_columns: Any = None
intensity_blobs: Any = None
_scan_lit_c: Any = None
_label_moments_c: Any = None
_blob_columns_c: Any = None


def _build(numba: Any) -> None:
    """Compile the kernels (or read the disk cache), run each signature once, install them."""
    global scan_lit, scan_colour, rgb_weights, rgb_blobs, label_moments, blob_columns, intensity_blobs
    global _scan_lit_c, _label_moments_c, _blob_columns_c, _scan_colour_c, _rgb_weights_c
    jit = numba.njit(cache=True, nogil=True)
    _scan_lit_c = jit(_scan_lit)
    _label_moments_c = jit(_label_moments)
    _blob_columns_c = jit(_blob_columns)
    fused = jit(_intensity_blobs)
    colour = _scan_colour_c = jit(_scan_colour)
    weights = _rgb_weights_c = jit(_rgb_weights)
    colour_fused = jit(_rgb_blobs)
    _warm_up(_scan_lit_c, _label_moments_c, _blob_columns_c, fused, colour)
    weights(np.zeros(3, np.uint8), 1, np.zeros((1, 2), np.int32), np.zeros(3, np.int64), np.ones(3, np.int64),
            np.float32(1.0), np.float32(1.0), np.zeros(1), np.zeros(1))
    bgr = np.zeros((4, 5, 3), np.uint8)
    pats = colour_patterns(np.zeros(3, np.uint8), np.ones(3, np.uint8))
    for use_keep in (False, True):
        colour_fused(bgr.reshape(-1), 5, *pats, np.ones((4, 5), dtype=bool), use_keep, np.zeros(3, np.int64),
                     np.ones(3, np.int64), np.float32(1.0), np.float32(1.0), np.zeros((64, 2), np.int32),
                     np.zeros(64), np.zeros(64), np.zeros(64, np.int64),
                     np.zeros((64, N_SUMS)), np.zeros((10, 64)))
    rgb_weights, rgb_blobs = weights, colour_fused
    scan_lit, label_moments, blob_columns, intensity_blobs = _scan_lit_c, _label_moments_c, _blob_columns_c, fused
    scan_colour = colour


# start(): in a background thread -- until then the detector uses the numpy path, which gives the
# same blobs, so no frame waits for a compiler; load(): in this thread (idempotent)
LOADER = KernelLoader("detect", DISABLE_ENV, _build, module=__name__, cached_sources=[Path(__file__).resolve()])
ready, start, load = LOADER.ready, LOADER.start, LOADER.load


def _warm_up(scan: Any, label: Any, columns: Any, fused: Any, colour: Any) -> None:
    """One call per signature the detector uses (uint8 and uint16 planes, with and without a keep mask),
    so that no frame pays for compiling."""
    keep = np.ones((8, 8), dtype=bool)
    xy = np.zeros((64, 2), dtype=np.int32)
    parent = np.zeros(64, dtype=np.int64)
    out = np.zeros((64, N_SUMS))
    cols = np.zeros((10, 64))
    for dtype in (np.uint8, np.uint16):
        plane = np.zeros((8, 8), dtype=dtype)
        plane[2:4, 2:4] = 9
        for use_keep in (False, True):
            fused(plane, 1, 1.0, 1.0, keep, use_keep, xy, parent, out, cols)
    plane8 = np.zeros((8, 8), dtype=np.uint8)
    plane8[5, 5] = 255
    p = scan(plane8, 0, keep, False, xy)
    weight = np.ones(p)
    m = label(xy[:p], plane8, 0.0, weight, weight, parent, out)
    columns(out, m, 0.0, 1.0, False, cols)
    bgr = np.zeros((8, SCAN_RUN // 8 + 1, 3), dtype=np.uint8)  # a full run and a partial one
    pats = colour_patterns(np.zeros(3, np.uint8), np.ones(3, np.uint8))
    for use_keep in (False, True):
        colour(bgr.reshape(-1), bgr.shape[1], *pats, np.ones(bgr.shape[:2], dtype=bool), use_keep, xy)
