"""Candidate windows with few passes over the frame: row-band maxima, then a 4x4 max-pool of the lit bands.

Whole-frame labelling costs about 9 ms at 1280x1024; reading the frame once costs about 0.07-0.1 ms.
So the frame is read once for the maximum of every band of 4 rows (one contiguous reduction at
near memory speed); only the bands holding a pixel above the threshold (a quarter of them with
40 markers) are max-pooled over their 4 rows, and 4 adjacent booleans are viewed as one uint32
to pool 4 columns at once.  The lit 4x4 cells are grouped on the 8-px super-cell grid (a
labelling of a 64x smaller image), and each group becomes a window of the frame from which the
measurement (measure.py) gathers its pixels.  The max-pool keeps every lit pixel: a marker of
one pixel is never missed (a pre-scan that subsamples rows would miss small markers).

Pixel coordinates follow docs/architecture.md: origin at the centre of the top-left pixel.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

CELL = 4          # pre-scan cell side, px; the max-pool keeps every lit pixel (no subsampling)
SUPER = 2         # cells per super-cell side for grouping lit cells
SUPER_SHIFT = 3   # log2 of the super-cell side in px (CELL * SUPER = 8)
SMALL_PX = 16     # windows up to this side form the small batch (most single markers)
BATCH_CAP_PX = 48  # windows up to this side share the medium batch; larger regions get their own
DENSE_BANDS = 0.6  # above this fraction of lit bands, pool the whole frame instead of gathering bands

_TOP = {np.dtype(np.uint8).char: 255, np.dtype(np.uint16).char: 65535}


def top_value(dtype: np.dtype) -> float:
    """Largest value of an unsigned pixel dtype (inf for float planes)."""
    return _TOP.get(dtype.char, np.inf)


def pixel_threshold(plane: np.ndarray, thr: float) -> np.generic | float:
    """The threshold in the plane's dtype: for integer pixels p > thr <=> p > floor(thr), and comparing
    against a float scalar would promote the whole comparison to float64 (20x slower)."""
    return plane.dtype.type(max(np.floor(thr), 0)) if plane.dtype.kind == "u" else thr


def pad_to_cells(plane: np.ndarray) -> np.ndarray:
    """Pad (H, W) to multiples of CELL with zeros (copies; only for odd sizes)."""
    h, w = plane.shape
    ph, pw = (-h) % CELL, (-w) % CELL
    if ph or pw:
        plane = np.pad(plane, ((0, ph), (0, pw)))
    return plane


def nonzero_flat(a: np.ndarray) -> np.ndarray:
    """Flat indices of the non-zero elements (np.flatnonzero without its Python wrappers)."""
    return a.ravel().nonzero()[0]


class Buffers:
    """Reusable per-frame arrays by name.  Frame-sized temporaries allocated per call cost page faults
    (glibc returns big blocks to the OS), which at 1280x1024 cost more than the arithmetic."""

    def __init__(self) -> None:
        self._arrays: dict[str, np.ndarray] = {}
        self._fresh: set[str] = set()

    def get(self, name: str, shape: tuple[int, ...], dtype: np.dtype | type) -> np.ndarray:
        """The array of this name, shape and dtype; a new one (uninitialised) if it changed."""
        a = self._arrays.get(name)
        if a is None or a.shape != shape or a.dtype != np.dtype(dtype):
            a = self._arrays[name] = np.empty(shape, dtype=dtype)
            self._fresh.add(name)
        return a

    def fresh(self, name: str) -> bool:
        """Whether ``get(name, ...)`` made a new array since the last call of this (then it is uninitialised)."""
        if name in self._fresh:
            self._fresh.discard(name)
            return True
        return False


def lit_cells(plane: np.ndarray, thr: float, bufs: Buffers | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) plane, H and W multiples of 4 -> (L,) rows and (L,) columns in the (H/4, W/4) cell grid of the
    cells holding a pixel > thr, in raster order.

    First the maximum of every band of 4 rows (one contiguous reduction: a band is 4W adjacent
    pixels); only the lit bands are then gathered and pooled over their 4 rows.
    """
    if thr >= top_value(plane.dtype):
        return _NONE, _NONE
    bufs = bufs or Buffers()
    h, w = plane.shape
    hb = h // CELL
    t = pixel_threshold(plane, thr)
    band_max = np.maximum.reduce(plane.reshape(hb, CELL * w), axis=1, out=bufs.get("bandmax", (hb,), plane.dtype))
    bands = np.greater(band_max, t).nonzero()[0]
    nb = bands.size
    if nb == 0:
        return _NONE, _NONE
    rows = bufs.get("rows", (hb, w), plane.dtype)
    by_band = plane.reshape(hb, CELL, w)
    if nb > DENSE_BANDS * hb:  # dense: pool the whole frame
        bands, nb = np.arange(hb), hb
        np.maximum.reduce(by_band, axis=1, out=rows)
    else:
        gathered = by_band.take(bands, axis=0, out=bufs.get("bands", (hb, CELL, w), plane.dtype)[:nb])
        rows = np.maximum.reduce(gathered, axis=1, out=rows[:nb])
    lit = np.greater(rows, t, out=bufs.get("lit", (hb, w), np.bool_)[:nb])
    # four adjacent booleans are one uint32: non-zero iff any of the four pixels is lit
    # (nonzero() on bool is ~15x faster than on uint32)
    band, cx = (lit.view(np.uint32) != 0).nonzero()
    return bands[band], cx


_NONE = np.zeros(0, dtype=np.intp)


@dataclass(frozen=True)
class Regions:
    """Candidate regions of the pre-scan: (K,) px boxes (cell-aligned) of groups of lit cells, and the
    (H/8, W/8) int32 super-cell labels (region index + 1 of each super-cell holding a lit cell, else 0)."""

    y0: np.ndarray
    x0: np.ndarray
    h: np.ndarray
    w: np.ndarray
    labels: np.ndarray


def prescan(plane: np.ndarray, thr: float, keep_cells: np.ndarray | None = None,
            bufs: Buffers | None = None) -> Regions | None:
    """(H, W) plane, threshold in its DN -> candidate regions (None when nothing is lit).

    Lit cells are grouped by 8-connectivity of 2x2-cell super-cells (8 px), which costs a
    labelling of a 64x smaller grid than the frame; a group may hold several markers close together,
    which are measured apart later.
    """
    plane = pad_to_cells(plane)
    hc, wc = plane.shape[0] // CELL, plane.shape[1] // CELL
    cy, cx = lit_cells(plane, thr, bufs)
    if keep_cells is not None and cy.size:
        ok = keep_cells[cy, cx]
        cy, cx = cy[ok], cx[ok]
    if cy.size == 0:
        return None
    hs, ws = -(-hc // SUPER), -(-wc // SUPER)
    sidx = (cy // SUPER) * ws + cx // SUPER
    grid = np.zeros(hs * ws, dtype=np.uint8)
    grid[sidx] = 1
    count, slab = cv2.connectedComponentsWithAlgorithm(grid.reshape(hs, ws), 8, cv2.CV_32S, cv2.CCL_BBDT)
    # one ufunc.at for the four box sides: minima of (y, x, -y, -x) per label (label 0 unused)
    box = np.full((4, count), hc + wc, dtype=np.intp)
    np.minimum.at(box, (_ROWS4, slab.ravel()[sidx][None, :]), np.stack([cy, cx, -cy, -cx]))
    box = box[:, 1:] * CELL
    return Regions(y0=box[0], x0=box[1], h=CELL - box[2] - box[0], w=CELL - box[3] - box[1], labels=slab)


_ROWS4 = np.arange(4)[:, None]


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

    def subset(self, sel: np.ndarray) -> Windows:
        """The windows ``sel`` (indices or (N,) bool) only."""
        return Windows(self.y0[sel], self.x0[sel], self.idx[sel], None if self.member is None else self.member[sel])


def windows(regions: Regions, frame_hw: tuple[int, int], keep: np.ndarray | None = None) -> list[Windows]:
    """Candidate regions -> batches of equal-size windows; big regions get a batch each."""
    side = np.maximum(regions.h, regions.w)
    if side.max() <= SMALL_PX:  # the usual case: one batch
        return [_batch(regions, None, frame_hw, keep)]
    small, big = side <= SMALL_PX, side > BATCH_CAP_PX
    groups = [nonzero_flat(small), nonzero_flat(~small & ~big)] + [np.array([i]) for i in nonzero_flat(big)]
    return [_batch(regions, g, frame_hw, keep) for g in groups if g.size]


def _batch(r: Regions, sel: np.ndarray | None, frame_hw: tuple[int, int], keep: np.ndarray | None) -> Windows:
    """Windows of the regions ``sel`` (None = all), each as large as the largest of them.

    A window larger than its region's box may reach into another region's pixels: the member mask
    keeps the pixels of the window's own region only (its super-cell label), and unmasked ones.
    """
    h, w = frame_hw
    if sel is None:
        sel = _arange(r.y0.size)
        ry0, rx0, sh, sw = r.y0, r.x0, int(r.h.max()), int(r.w.max())
    else:
        ry0, rx0, sh, sw = r.y0[sel], r.x0[sel], int(r.h[sel].max()), int(r.w[sel].max())
    # shift windows inward so they never leave the frame (no clipped, repeated pixels)
    y0 = np.minimum(ry0, max(h - sh, 0))
    x0 = np.minimum(rx0, max(w - sw, 0))
    ys, xs = y0[:, None] + _arange(sh), x0[:, None] + _arange(sw)
    clipped = sh > h or sw > w
    if clipped:
        inside = ((ys < h)[:, :, None] & (xs < w)[:, None, :])
        ys, xs = np.minimum(ys, h - 1), np.minimum(xs, w - 1)
    flat = (ys * w)[:, :, None] + xs[:, None, :]
    ws = r.labels.shape[1]
    cells = ((ys >> SUPER_SHIFT) * ws)[:, :, None] + (xs >> SUPER_SHIFT)[:, None, :]
    member = r.labels.ravel().take(cells) == (sel + 1)[:, None, None]
    if clipped:
        member &= inside
    if keep is not None:
        member &= keep.ravel().take(flat)
    return Windows(y0=y0, x0=x0, idx=flat, member=member)


_ARANGE = np.arange(4096)


def _arange(n: int) -> np.ndarray:
    return _ARANGE[:n] if n <= _ARANGE.size else np.arange(n)
