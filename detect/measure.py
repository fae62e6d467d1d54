"""The fast path: a 4x4 max-pool pre-scan for candidate regions, then blob measurement in windows.

Whole-frame labelling costs about 9 ms at 1280x1024; reading the frame once costs about 0.1 ms.
So the frame is read once by a max-pool (4 rows with cv2.max, then 4 columns at once by viewing
4 adjacent booleans as one uint32), the few lit cells are labelled on the 80x smaller cell grid,
and only the pixels of those cells are gathered (one fancy-index per batch) into a mosaic of
windows stacked vertically with a zero margin, where labelling, morphology and the moment sums
(np.bincount) run on a few thousand pixels.  No Python loop runs per blob.

Pixel coordinates follow docs/architecture.md: origin at the centre of the top-left pixel.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
from cagecap.core.blobs import BLOB_DTYPE

CELL = 4          # pre-scan cell side, px; the max-pool keeps every lit pixel (no subsampling)
SUPER = 2         # cells per super-cell side for grouping lit cells
SMALL_PX = 16     # windows up to this side form the small batch (most single markers)
BATCH_CAP_PX = 48  # windows up to this side share the medium batch; larger regions get their own


def pad_to_cells(plane: np.ndarray) -> np.ndarray:
    """Pad (H, W) to multiples of CELL with zeros (copies; only for odd sizes)."""
    h, w = plane.shape
    ph, pw = (-h) % CELL, (-w) % CELL
    if ph or pw:
        plane = np.pad(plane, ((0, ph), (0, pw)))
    return plane


_TOP = {np.dtype(np.uint8).char: 255, np.dtype(np.uint16).char: 65535}


def _nz(a: np.ndarray) -> np.ndarray:
    """Flat indices of the non-zero elements (np.flatnonzero without its Python wrappers)."""
    return a.ravel().nonzero()[0]


class Buffers:
    """Reusable per-frame arrays by name.  Frame-sized temporaries allocated per call cost page faults
    (glibc returns big blocks to the OS), which at 1280x1024 cost more than the arithmetic."""

    def __init__(self) -> None:
        self._arrays: dict[str, np.ndarray] = {}

    def get(self, name: str, shape: tuple[int, ...], dtype: np.dtype | type) -> np.ndarray:
        a = self._arrays.get(name)
        if a is None or a.shape != shape or a.dtype != np.dtype(dtype):
            a = self._arrays[name] = np.empty(shape, dtype=dtype)
        return a


def _pool_rows(plane: np.ndarray, bufs: Buffers, full_rows: int) -> np.ndarray:
    """(4k, W) -> (k, W) max over each 4 rows, into reused buffers (views of full-frame-sized ones)."""
    h, w = plane.shape
    k = h // CELL

    def buf(name: str) -> np.ndarray:
        return bufs.get(name, (full_rows, w), plane.dtype)[:k]

    rows = buf("rows")
    cv2.max(cv2.max(plane[0::4], plane[1::4], dst=buf("rows1")), cv2.max(plane[2::4], plane[3::4], dst=buf("rows2")),
            dst=rows)
    return rows


def lit_cells(plane: np.ndarray, thr: float, bufs: Buffers | None = None) -> np.ndarray:
    """(H, W) plane, H and W multiples of 4 -> (Hc*Wc,) flat indices of cells holding a pixel > thr.

    First the maximum of every row (one vectorised read at near memory speed); only the 4-row
    bands holding a lit row are then max-pooled (markers light a quarter of the rows or less).
    """
    top = _TOP.get(plane.dtype.char, np.inf)
    if thr >= top:
        return np.zeros(0, dtype=np.intp)
    bufs = bufs or Buffers()
    h, w = plane.shape
    # integer pixels: p > thr <=> p > floor(thr); compare in the plane's dtype (a float scalar would
    # promote the whole comparison to float64, 20x slower)
    t = plane.dtype.type(np.floor(thr)) if plane.dtype.kind == "u" else thr
    band_lit = plane.reshape(h // CELL, CELL * w).max(axis=1) > t  # a band of 4 rows is contiguous
    bands = _nz(band_lit)
    if bands.size == 0:
        return bands
    if bands.size > 0.6 * band_lit.size:  # dense: pool the whole frame
        bands, sub = np.arange(band_lit.size), plane
    else:
        sub = plane.reshape(h // CELL, CELL * w).take(bands, axis=0).reshape(bands.size * CELL, w)
    rows = _pool_rows(sub, bufs, band_lit.size)
    lit = bufs.get("lit", (band_lit.size, w), np.bool_)[:rows.shape[0]]
    np.greater(rows, t, out=lit)
    # four adjacent booleans are one uint32: non-zero iff any of the four pixels is lit
    # (nonzero() on bool is ~15x faster than on uint32)
    local = _nz(lit.view(np.uint32) != 0)
    wc = w // CELL
    return bands[local // wc] * wc + local % wc


@dataclass(frozen=True)
class Regions:
    """Candidate regions of the pre-scan: (K,) px boxes (cell-aligned) of groups of lit cells.

    ``cells`` (L,) are the flat indices of the lit cells in the (hc, wc) cell grid and ``group``
    (L,) the region of each (0..K-1).
    """

    y0: np.ndarray
    x0: np.ndarray
    h: np.ndarray
    w: np.ndarray
    cells: np.ndarray
    group: np.ndarray
    grid_shape: tuple[int, int]

    def cell_labels(self) -> np.ndarray:
        """(hc, wc) int32: region index + 1 of each lit cell, 0 elsewhere."""
        lab = np.zeros(self.grid_shape[0] * self.grid_shape[1], dtype=np.int32)
        lab[self.cells] = self.group + 1
        return lab.reshape(self.grid_shape)


def prescan(plane: np.ndarray, thr: float, keep_cells: np.ndarray | None = None,
            bufs: Buffers | None = None) -> Regions | None:
    """(H, W) plane, threshold in its DN -> candidate regions (None when nothing is lit).

    Lit cells are grouped by 8-connectivity of 2x2-cell super-cells (8 px), which costs a
    labelling of a 64x smaller grid than the frame; a group may hold several markers close together,
    which are measured apart later.
    """
    plane = pad_to_cells(plane)
    hc, wc = plane.shape[0] // CELL, plane.shape[1] // CELL
    nz = lit_cells(plane, thr, bufs)
    if keep_cells is not None and nz.size:
        nz = nz[keep_cells.ravel()[nz]]
    if nz.size == 0:
        return None
    cy, cx = nz // wc, nz % wc
    hs, ws = -(-hc // SUPER), -(-wc // SUPER)
    sidx = (cy // SUPER) * ws + cx // SUPER
    grid = np.zeros(hs * ws, dtype=np.uint8)
    grid[sidx] = 1
    count, slab = cv2.connectedComponentsWithAlgorithm(grid.reshape(hs, ws), 8, cv2.CV_32S, cv2.CCL_BBDT)
    group = slab.ravel()[sidx] - 1
    g = count - 1
    cy0, cy1 = np.full(g, hc, dtype=cy.dtype), np.zeros(g, dtype=cy.dtype)
    cx0, cx1 = np.full(g, wc, dtype=cx.dtype), np.zeros(g, dtype=cx.dtype)
    np.minimum.at(cy0, group, cy)
    np.maximum.at(cy1, group, cy)
    np.minimum.at(cx0, group, cx)
    np.maximum.at(cx1, group, cx)
    return Regions(y0=cy0 * CELL, x0=cx0 * CELL, h=(cy1 - cy0 + 1) * CELL, w=(cx1 - cx0 + 1) * CELL,
                   cells=nz, group=group, grid_shape=(hc, wc))


@dataclass(frozen=True)
class Windows:
    """N equal windows of (sh, sw) px: top-left (N,) px, flat pixel indices, optional member mask."""

    y0: np.ndarray
    x0: np.ndarray
    idx: np.ndarray             # (N, sh, sw) flat indices into the (H, W) frame, inside the frame
    member: np.ndarray | None   # (N, sh, sw) bool: pixel of this region and not masked; None = all

    @property
    def shape(self) -> tuple[int, int, int]:
        return self.idx.shape  # type: ignore[return-value]

    @property
    def origin(self) -> np.ndarray:
        """(2, N) px: x0, y0 of each window."""
        return np.stack([self.x0, self.y0])

    def gather(self, image: np.ndarray) -> np.ndarray:
        """(H, W[, C]) contiguous -> (N, sh, sw[, C]) pixels of the windows (np.take on flat indices:
        several times faster than 2-D fancy indexing)."""
        flat = image.reshape(image.shape[0] * image.shape[1], *image.shape[2:])
        return flat.take(self.idx, axis=0)


def windows(regions: Regions, frame_hw: tuple[int, int], keep: np.ndarray | None = None) -> list[Windows]:
    """Candidate regions -> batches of equal-size windows; big regions get a batch each."""
    side = np.maximum(regions.h, regions.w)
    small, big = side <= SMALL_PX, side > BATCH_CAP_PX
    if small.all():  # the usual case: one batch
        return [_batch(regions, np.arange(side.size), frame_hw, keep, [])]
    groups = [_nz(small), _nz(~small & ~big)] + [np.array([i]) for i in _nz(big)]
    labels: list[np.ndarray] = []  # computed once, only if some batch needs it
    return [_batch(regions, g, frame_hw, keep, labels) for g in groups if g.size]


def _batch(r: Regions, idx: np.ndarray, frame_hw: tuple[int, int], keep: np.ndarray | None,
           labels: list[np.ndarray]) -> Windows:
    h, w = frame_hw
    sh, sw = int(r.h[idx].max()), int(r.w[idx].max())
    # shift windows inward so they never leave the frame (no clipped, repeated pixels)
    y0 = np.minimum(r.y0[idx], max(h - sh, 0))
    x0 = np.minimum(r.x0[idx], max(w - sw, 0))
    ys, xs = y0[:, None] + np.arange(sh), x0[:, None] + np.arange(sw)
    clipped = sh > h or sw > w
    # a window larger than its region's box may reach into another region's lit cells
    over = ((y0[:, None] < r.y0 + r.h) & (r.y0 < (y0 + sh)[:, None])
            & (x0[:, None] < r.x0 + r.w) & (r.x0 < (x0 + sw)[:, None]))
    over[np.arange(idx.size), idx] = False
    member = None
    if clipped or keep is not None or over.any():
        if not labels:
            labels.append(r.cell_labels())
        ysc, xsc = np.clip(ys, 0, h - 1), np.clip(xs, 0, w - 1)
        cells = labels[0][(ysc // CELL)[:, :, None], (xsc // CELL)[:, None, :]]
        member = cells == (idx + 1)[:, None, None]
        if clipped:
            member &= ((ys >= 0) & (ys < h))[:, :, None] & ((xs >= 0) & (xs < w))[:, None, :]
        if keep is not None:
            member &= keep[ysc[:, :, None], xsc[:, None, :]]
        ys, xs = ysc, xsc
    flat = (ys * w)[:, :, None] + xs[:, None, :]
    return Windows(y0=y0, x0=x0, idx=flat, member=member)


_SLOTS = np.arange(6)
_I0, _I1 = np.array([0, 1, 0]), np.array([0, 1, 1])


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
    mean) and fit_x/fit_y/fit_r (circle fit, NaN where degenerate).
    """
    n, sh, sw = win.shape
    # one zero row under each window so that stacked windows never touch
    binary = np.zeros((n, sh + 1, sw), dtype=bool)
    if strength.dtype.kind == "u":  # integer pixels: p > t <=> p > floor(t), compared in their dtype
        if offset >= _TOP.get(strength.dtype.char, np.inf):
            return np.zeros(0, dtype=BLOB_DTYPE), np.zeros(0), {}
        np.greater(strength, strength.dtype.type(max(np.floor(offset), 0)), out=binary[:, :sh])
    else:
        np.greater(strength, offset, out=binary[:, :sh])
    if win.member is not None:
        binary[:, :sh] &= win.member
    sh += 1
    mosaic: np.ndarray = binary.reshape(n * sh, sw).view(np.uint8)
    if morph is not None and morph.op != "none" and morph.kernel is not None:
        cvop = cv2.MORPH_ERODE if morph.op == "erode" else cv2.MORPH_OPEN
        mosaic = cv2.morphologyEx(mosaic, cvop, morph.kernel, iterations=morph.iterations,
                                  borderType=cv2.BORDER_CONSTANT, borderValue=0)
    # without stats: 3x cheaper; area and window come from the pixels, the box only if filtered on
    count, labels = cv2.connectedComponentsWithAlgorithm(mosaic, 8, cv2.CV_32S, cv2.CCL_BBDT)
    m = count - 1
    if m <= 0:
        return np.zeros(0, dtype=BLOB_DTYPE), np.zeros(0), {}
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
    # The labels usually come sorted (raster order, one blob per window): then contiguous runs are
    # reduced with reduceat, 3-5x cheaper than bincount/ufunc.at; otherwise the general path.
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
    mom = sums[1:6] / sums[0]  # weighted mean x, mean y, E[x^2], E[y^2], E[xy]
    centre = origin + mom[0:2]
    cov = mom[2:5] - mom[_I0] * mom[_I1]  # var x, var y, cov xy
    cov[0:2] += 1.0 / 12.0  # a pixel's own extent
    half_tr = (cov[0] + cov[1]) * 0.5
    diff = np.hypot((cov[0] - cov[1]) * 0.5, cov[2])
    roundness = np.sqrt(np.maximum(half_tr - diff, 0.0) / (half_tr + diff))
    if vsum is None:  # the value is the strength itself, on the 8-bit scale
        peak = (peak + offset) / value_scale
        mean = (sums[0] / area + offset) / value_scale
    else:
        mean = vsum / area
    aspect = _aspect(lab, xy[0], xy[1], m) if want_aspect else np.ones(m)

    out = np.zeros(m, dtype=BLOB_DTYPE)
    out["x"], out["y"], out["area"] = centre[0], centre[1], area
    out["peak"], out["mean"] = peak, mean
    out["roundness"], out["radius"] = roundness, np.sqrt(area / np.pi)
    extra: dict[str, np.ndarray] = {}
    if mean_centre:  # the unweighted pixel mean, only when asked for
        extra["mean_x"] = origin[0] + np.bincount(lab, xy[0], m) / area
        extra["mean_y"] = origin[1] + np.bincount(lab, xy[1], m) / area
    if circle_fit:
        extra.update(_circle_fit(mosaic, labels, win, m))
    return out, aspect.astype(np.float64), extra


def _aspect(lab: np.ndarray, x: np.ndarray, y: np.ndarray, m: int) -> np.ndarray:
    """Per label: bounding box long side / short side (px, inclusive)."""
    box = np.full((4, m), np.inf)
    box[2:] = -np.inf
    np.minimum.at(box[0], lab, x)
    np.minimum.at(box[1], lab, y)
    np.maximum.at(box[2], lab, x)
    np.maximum.at(box[3], lab, y)
    bw, bh = box[2] - box[0] + 1, box[3] - box[1] + 1
    return np.maximum(bw, bh) / np.minimum(bw, bh)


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
