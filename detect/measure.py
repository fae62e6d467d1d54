"""Blob measurement in the candidate windows of the pre-scan (prescan.py): labelling and moments.

The windows' pixels are stacked vertically with a zero row between them into a small mosaic, where
thresholding, morphology and the labelling run on a few thousand pixels.  When every window holds
exactly one blob (isolated markers: the usual case) its moments are plain reductions over the
(N, sh, sw) window stack (row and column sums, two small matrix products); windows holding
several blobs (markers close together) are measured per label with np.bincount / reduceat.
No Python loop runs per blob.

Pixel coordinates follow docs/architecture.md: origin at the centre of the top-left pixel.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
from cagecap.core.blobs import BLOB_DTYPE
from cagecap.detect.prescan import Windows, nonzero_flat, pixel_threshold, top_value

_nz = nonzero_flat
_SLOTS = np.arange(6)


@dataclass(frozen=True)
class _Grid:
    x: np.ndarray       # (P,) float64 window-local x of each mosaic pixel
    y: np.ndarray       # (P,) float64 window-local y
    window: np.ndarray  # (P,) window index
    local: np.ndarray   # (P,) index into the (n, sh - 1, sw) window stack


@lru_cache(maxsize=64)
def _grid_cached(sh: int, sw: int, n: int) -> _Grid:
    p = np.arange(n * sh * sw)
    row, col = p // sw, p % sw
    k = row // sh
    return _Grid(x=col.astype(np.float64), y=(row - k * sh).astype(np.float64), window=k, local=p - k * sw)


def _mosaic_grid(sh: int, sw: int, n: int) -> _Grid:
    """Per-pixel coordinates of a mosaic of n windows of (sh - 1) x sw px + a separating row; cached
    for n rounded up to a power of two (constants, shared read-only)."""
    return _grid_cached(sh, sw, 1 << max(int(n - 1).bit_length(), 4))


@dataclass(frozen=True)
class Morphology:
    op: str             # none | erode | open
    kernel: np.ndarray | None
    iterations: int


def measure(win: Windows, strength: np.ndarray, value: np.ndarray | None, offset: float = 0.0,
            morph: Morphology | None = None, circle_fit: bool = False, value_scale: float = 1.0,
            want_aspect: bool = True, mean_centre: bool = False
            ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """Windows + (N, sh, sw) strength (> offset = blob pixel) and value (8-bit DN) -> (M,) blobs, (M,) aspect, extra.

    ``strength`` may be the raw plane pixels (intensity: offset = threshold, value None = the
    strength divided by ``value_scale``) or a float score (colour: offset 0).
    Blobs are BLOB_DTYPE with the intensity-weighted centroid (weights strength - offset) in x, y;
    ``roundness`` comes from the weighted second moments.  ``aspect`` is the bounding box's long/short
    side (ones unless ``want_aspect``); ``extra`` holds, when asked, mean_x/mean_y (unweighted pixel
    mean) and fit_x/fit_y/fit_r (circle fit, NaN where degenerate).  Blobs come in no particular order.
    """
    n, sh, sw = win.shape
    # one zero row under each window so that stacked windows never touch
    binary = np.zeros((n, sh + 1, sw), dtype=bool)
    if strength.dtype.kind == "u":  # integer pixels: compared in their dtype
        if offset >= top_value(strength.dtype):
            return _EMPTY
        np.greater(strength, pixel_threshold(strength, offset), out=binary[:, :sh])
    else:
        np.greater(strength, offset, out=binary[:, :sh])
    if win.member is not None:
        binary[:, :sh] &= win.member
    mosaic: np.ndarray = binary.reshape(n * (sh + 1), sw).view(np.uint8)
    if morph is not None and morph.op != "none" and morph.kernel is not None:
        cvop = cv2.MORPH_ERODE if morph.op == "erode" else cv2.MORPH_OPEN
        mosaic = cv2.morphologyEx(mosaic, cvop, morph.kernel, iterations=morph.iterations,
                                  borderType=cv2.BORDER_CONSTANT, borderValue=0)
    # without stats: 3x cheaper; area and window come from the pixels, the box only if filtered on
    count, labels = cv2.connectedComponentsWithAlgorithm(mosaic, 8, cv2.CV_32S, cv2.CCL_BBDT)
    if count <= 1:
        return _EMPTY
    if circle_fit:  # the fit reads every label's boundary in the whole mosaic
        return _labelled(win, strength, value, offset, mosaic, labels, count - 1, value_scale, want_aspect,
                         mean_centre, circle_fit)
    lit = mosaic.view(np.bool_).reshape(n, sh + 1, sw)[:, :sh]
    filled = np.any(lit.reshape(n, -1), axis=1)
    if count - 1 == int(np.count_nonzero(filled)):
        # as many blobs as windows holding a lit pixel: each of those holds exactly one
        if filled.all():
            return _single(win, strength, value, offset, lit, value_scale, want_aspect, mean_centre)
        return _single(win.subset(filled), strength[filled], None if value is None else value[filled], offset,
                       lit[filled], value_scale, want_aspect, mean_centre)
    # a window holds exactly one blob when all its lit pixels carry its largest label
    lab3 = labels.reshape(n, sh + 1, sw)[:, :sh]
    top = lab3.max(axis=(1, 2))
    mine = lab3 == top[:, None, None]
    several = np.logical_xor(mine, lit).any(axis=(1, 2))
    rest = several & (top > 0)
    one = ~several & (top > 0)
    parts = []
    if rest.any():  # windows with several blobs (markers close together): labelled per pixel
        sub = np.ascontiguousarray(mosaic.reshape(n, sh + 1, sw)[rest]).reshape(-1, sw)
        count, labels = cv2.connectedComponentsWithAlgorithm(sub, 8, cv2.CV_32S, cv2.CCL_BBDT)
        parts.append(_labelled(win.subset(rest), strength[rest], None if value is None else value[rest], offset,
                               sub, labels, count - 1, value_scale, want_aspect, mean_centre, False))
    if one.any():
        parts.append(_single(win.subset(one), strength[one], None if value is None else value[one], offset,
                             mine[one], value_scale, want_aspect, mean_centre))
    if not parts:
        return _EMPTY
    blobs = np.concatenate([p[0] for p in parts])
    aspect = np.concatenate([p[1] for p in parts])
    extra = {k: np.concatenate([p[2][k] for p in parts]) for k in parts[0][2]}
    return blobs, aspect, extra


_EMPTY: tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]] = (np.zeros(0, dtype=BLOB_DTYPE), np.zeros(0), {})


@lru_cache(maxsize=256)
def _basis(sh: int, sw: int) -> np.ndarray:
    """(sh * sw, 6) float64 [1, x, y, x^2, y^2, x y] of each window pixel, window-local px (constants,
    shared read-only): the six moment sums of N windows are one (N, sh * sw) @ (sh * sw, 6) product."""
    y, x = np.divmod(np.arange(sh * sw, dtype=np.float64), sw)
    return np.stack([np.ones_like(x), x, y, x * x, y * y, x * y], axis=1)


def _single(win: Windows, strength: np.ndarray, value: np.ndarray | None, offset: float, mine: np.ndarray,
            value_scale: float, want_aspect: bool, mean_centre: bool
            ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """One blob per window, its pixels ``mine`` (N, sh, sw) bool: all moments from one matrix product
    (reductions over the short axes of a small stack cost more than the arithmetic)."""
    n, sh, sw = mine.shape
    basis = _basis(sh, sw)
    wgt = np.subtract(strength, offset, dtype=np.float64).reshape(n, sh * sw)
    member = mine.reshape(n, sh * sw)
    np.multiply(wgt, member, out=wgt)
    sums = (wgt @ basis).T  # (6, n): w, w x, w y, w x^2, w y^2, w x y
    mask = member.astype(np.float64)
    counts = mask @ basis[:, :3]  # (n, 3): pixel count, sum x, sum y
    area = counts[:, 0]
    if value is None:
        peak = (wgt.max(axis=1) + offset) / value_scale
        mean = (sums[0] / area + offset) / value_scale
    else:
        vals = value.reshape(n, sh * sw) * mask
        peak = vals.max(axis=1)
        mean = vals.sum(axis=1) / area
    origin = np.stack([win.x0, win.y0]).astype(np.float64)
    out = centroid_blobs(origin[0], origin[1], sums, area, peak, mean)
    aspect = np.ones(n)
    if want_aspect:
        cany, rany = np.any(mine, axis=1), np.any(mine, axis=2)
        bw = sw - cany[:, ::-1].argmax(axis=1) - cany.argmax(axis=1)
        bh = sh - rany[:, ::-1].argmax(axis=1) - rany.argmax(axis=1)
        aspect = np.maximum(bw, bh) / np.minimum(bw, bh)
    extra: dict[str, np.ndarray] = {}
    if mean_centre:  # the unweighted pixel mean, only when asked for
        extra["mean_x"] = origin[0] + counts[:, 1] / area
        extra["mean_y"] = origin[1] + counts[:, 2] / area
    return out, aspect.astype(np.float64), extra


def centroid_blobs(x0: np.ndarray, y0: np.ndarray, sums: np.ndarray, area: np.ndarray, peak: np.ndarray,
                   mean: np.ndarray) -> np.ndarray:
    """(m,) px window origins x0, y0, (6, m) window-local sums w, w x, w y, w x^2, w y^2, w x y,
    (m,) area px^2, peak and mean DN -> (m,) blobs."""
    mom = sums[1:6] / sums[0]  # weighted mean x, mean y, E[x^2], E[y^2], E[xy]
    mean_xy = mom[0:2]
    var = mom[2:4] - mean_xy * mean_xy
    var += 1.0 / 12.0  # a pixel's own extent
    cov = mom[4] - mom[0] * mom[1]
    half_tr = (var[0] + var[1]) * 0.5
    diff = np.hypot((var[0] - var[1]) * 0.5, cov)
    out = np.empty(area.size, dtype=BLOB_DTYPE)
    out["x"], out["y"], out["area"] = x0 + mean_xy[0], y0 + mean_xy[1], area
    out["peak"], out["mean"] = peak, mean
    out["roundness"] = np.sqrt(np.maximum(half_tr - diff, 0.0) / (half_tr + diff))
    out["radius"] = np.sqrt(area * (1.0 / np.pi))
    return out


def _labelled(win: Windows, strength: np.ndarray, value: np.ndarray | None, offset: float, mosaic: np.ndarray,
              labels: np.ndarray, m: int, value_scale: float, want_aspect: bool, mean_centre: bool,
              circle_fit: bool) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """Per-label sums over the labelled mosaic of the windows (any number of blobs per window)."""
    n, sh, sw = win.shape
    sh += 1
    flat = labels.ravel()
    sel = _nz(mosaic.view(np.bool_))  # 0/1 bytes; nonzero() on bool is the fast path
    lab = flat[sel] - 1
    grid = _mosaic_grid(sh, sw, n)
    local = grid.local[sel]  # index into the (n, sh - 1, sw) inputs (the mosaic has one more row per window)
    # per-label sums: w, w x, w y, w x^2, w y^2, w x y (window-local px, w = weight).
    # Every labelled pixel has strength > offset (morphology only removes pixels): weights are > 0.
    xy = np.empty((2, sel.size))
    np.take(grid.x, sel, out=xy[0])
    np.take(grid.y, sel, out=xy[1])
    cols = np.empty((6, sel.size))
    pix = strength.ravel()[local]
    np.subtract(pix, offset, out=cols[0])
    np.multiply(cols[0:1], xy, out=cols[1:3])
    np.multiply(cols[1:3], xy, out=cols[3:5])
    np.multiply(cols[1], xy[1], out=cols[5])
    val = None if value is None else value.ravel()[local].astype(np.float64)
    # The labels usually come sorted (raster order): then contiguous runs are reduced with reduceat,
    # 3-5x cheaper than bincount/ufunc.at; otherwise the general path.
    if m == 1 or bool((lab[1:] >= lab[:-1]).all()):
        starts = _nz(np.diff(lab, prepend=-1))
        sums = np.add.reduceat(cols, starts, axis=1)
        area = np.diff(np.append(starts, sel.size)).astype(np.float64)
        kwin = grid.window[sel[starts]]
        peak = np.maximum.reduceat(cols[0] if val is None else val, starts)
        vsum = None if val is None else np.add.reduceat(val, starts)
    else:
        sums = np.bincount((lab + _SLOTS[:, None] * m).ravel(), cols.ravel(), 6 * m).reshape(6, m)
        area = np.bincount(lab, minlength=m).astype(np.float64)
        kwin = np.zeros(m, dtype=np.intp)
        np.maximum.at(kwin, lab, grid.window[sel])  # the window each blob lies in (all its pixels agree)
        peak = np.zeros(m)
        np.maximum.at(peak, lab, cols[0] if val is None else val)
        vsum = None if val is None else np.bincount(lab, val, m)
    origin = win.origin[:, kwin]  # (2, m) px
    if vsum is None:  # the value is the strength itself, on the 8-bit scale
        peak = (peak + offset) / value_scale
        mean = (sums[0] / area + offset) / value_scale
    else:
        mean = vsum / area
    out = centroid_blobs(origin[0], origin[1], sums, area, peak, mean)
    aspect = box_aspect(lab, xy[0], xy[1], m) if want_aspect else np.ones(m)
    extra: dict[str, np.ndarray] = {}
    if mean_centre:  # the unweighted pixel mean, only when asked for
        extra["mean_x"] = origin[0] + np.bincount(lab, xy[0], m) / area
        extra["mean_y"] = origin[1] + np.bincount(lab, xy[1], m) / area
    if circle_fit:
        extra.update(_circle_fit(mosaic, labels, win, m))
    return out, aspect.astype(np.float64), extra


def box_aspect(blob: np.ndarray, x: np.ndarray, y: np.ndarray, m: int) -> np.ndarray:
    """(P,) blob index 0..m-1 and px coordinates of each pixel -> (m,) bounding box long side / short side
    (px, inclusive)."""
    box = np.full((4, m), np.inf)
    box[2:] = -np.inf
    np.minimum.at(box[0], blob, x)
    np.minimum.at(box[1], blob, y)
    np.maximum.at(box[2], blob, x)
    np.maximum.at(box[3], blob, y)
    bw, bh = box[2] - box[0] + 1, box[3] - box[1] + 1
    return np.asarray(np.maximum(bw, bh) / np.minimum(bw, bh))


def _circle_fit(mosaic: np.ndarray, labels: np.ndarray, win: Windows, m: int) -> dict[str, np.ndarray]:
    """Kåsa algebraic circle fit to each blob's boundary pixels (batched 3x3 solves); NaN if degenerate."""
    n, sw = win.y0.size, mosaic.shape[1]
    sh = mosaic.shape[0] // n  # window rows + the separating zero row
    inner = cv2.erode(mosaic, cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3)),
                      borderType=cv2.BORDER_CONSTANT, borderValue=0)
    edge = (mosaic > 0) & (inner == 0)
    sel = _nz(edge)
    lab = labels.ravel()[sel] - 1
    row, col = sel // sw, sel % sw
    k = row // sh
    gy = (win.y0[k] + row % sh).astype(np.float64)
    gx = (win.x0[k] + col).astype(np.float64)
    cnt = np.bincount(lab, minlength=m).astype(np.float64)
    ox = np.bincount(lab, gx, m) / np.maximum(cnt, 1)
    oy = np.bincount(lab, gy, m) / np.maximum(cnt, 1)
    x, y = gx - ox[lab], gy - oy[lab]
    z = x * x + y * y
    s = {name: np.bincount(lab, arr, m) for name, arr in
         (("xx", x * x), ("xy", x * y), ("yy", y * y), ("x", x), ("y", y), ("xz", x * z), ("yz", y * z), ("z", z))}
    a = np.stack([np.stack([s["xx"], s["xy"], s["x"]], -1), np.stack([s["xy"], s["yy"], s["y"]], -1),
                  np.stack([s["x"], s["y"], cnt], -1)], -2)
    b = np.stack([s["xz"], s["yz"], s["z"]], -1)
    ok = (cnt >= 5) & (np.abs(np.linalg.det(a)) > 1e-9)
    sol = np.full((m, 3), np.nan)
    if ok.any():
        sol[ok] = np.linalg.solve(a[ok], b[ok][..., None])[..., 0]
    fx, fy = sol[:, 0] / 2.0, sol[:, 1] / 2.0
    r = np.sqrt(np.maximum(sol[:, 2] + fx * fx + fy * fy, 0.0)) + 0.5  # edge pixel centres sit 0.5 px inside
    return {"fit_x": fx + ox, "fit_y": fy + oy, "fit_r": r}
