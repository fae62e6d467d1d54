"""The fast path: a 4x4 max-pool pre-scan for candidate regions, then blob measurement in windows.

Whole-frame labelling costs about 9 ms at 1280x1024; reading the frame once costs about 0.1 ms.
So the frame is read once by a max-pool (4 rows with cv2.max, then 4 columns at once by viewing
4 adjacent booleans as one uint32), the few lit cells are labelled on the 80x smaller cell grid,
and only the pixels of those cells are gathered (one fancy-index per batch) into a mosaic of
windows stacked vertically with a zero margin, where labelling, morphology and the moment sums
(np.bincount) run on a few thousand pixels.  No Python loop runs per blob.

Pixel coordinates follow architecture.md: origin at the centre of the top-left pixel.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .blobs import BLOB_DTYPE

CELL = 4          # pre-scan cell side, px; the max-pool keeps every lit pixel (no subsampling)
MARGIN = 1        # zero border around each window so stacked windows never touch
BATCH_CAP_PX = 48  # windows up to this side share one batch; larger regions get their own


@dataclass(frozen=True)
class Regions:
    """Candidate regions of the pre-scan: (K,) px boxes of lit cells and the (Hc, Wc) cell labels."""

    labels: np.ndarray
    ids: np.ndarray
    y0: np.ndarray
    x0: np.ndarray
    h: np.ndarray
    w: np.ndarray


def pad_to_cells(plane: np.ndarray) -> np.ndarray:
    """Pad (H, W) to multiples of CELL with zeros (copies; only for odd sizes)."""
    h, w = plane.shape
    ph, pw = (-h) % CELL, (-w) % CELL
    if ph or pw:
        plane = np.pad(plane, ((0, ph), (0, pw)))
    return plane


def lit_cells(plane: np.ndarray, thr: float) -> np.ndarray:
    """(H, W) plane, H and W multiples of 4 -> (Hc*Wc,) flat indices of cells holding a pixel > thr."""
    rows = cv2.max(cv2.max(plane[0::4], plane[1::4]), cv2.max(plane[2::4], plane[3::4]))
    lit = np.greater(rows, thr)
    # four adjacent booleans are one uint32: non-zero iff any of the four pixels is lit
    # (nonzero() on bool is ~15x faster than on uint32)
    return np.flatnonzero(lit.view(np.uint32) != 0)


def prescan(plane: np.ndarray, thr: float, keep_cells: np.ndarray | None = None) -> Regions | None:
    """(H, W) plane, threshold in its DN -> candidate regions (None when nothing is lit)."""
    plane = pad_to_cells(plane)
    hc, wc = plane.shape[0] // CELL, plane.shape[1] // CELL
    nz = lit_cells(plane, thr)
    if keep_cells is not None and nz.size:
        nz = nz[keep_cells.ravel()[nz]]
    if nz.size == 0:
        return None
    grid = np.zeros(hc * wc, dtype=np.uint8)
    grid[nz] = 1
    grid = grid.reshape(hc, wc)
    _, labels = cv2.connectedComponentsWithAlgorithm(grid, 8, cv2.CV_32S, cv2.CCL_BBDT)
    lab = labels.ravel()[nz]
    order = np.argsort(lab, kind="stable")
    lab, cells = lab[order], nz[order]
    starts = np.flatnonzero(np.r_[True, lab[1:] != lab[:-1]])
    cy, cx = cells // wc, cells % wc
    cy0, cy1 = np.minimum.reduceat(cy, starts), np.maximum.reduceat(cy, starts)
    cx0, cx1 = np.minimum.reduceat(cx, starts), np.maximum.reduceat(cx, starts)
    return Regions(labels=labels, ids=lab[starts], y0=cy0 * CELL, x0=cx0 * CELL,
                   h=(cy1 - cy0 + 1) * CELL, w=(cx1 - cx0 + 1) * CELL)


@dataclass(frozen=True)
class Windows:
    """N equal windows of (sh, sw) px: top-left (N,) px, clipped index grids, member mask (N, sh, sw)."""

    y0: np.ndarray
    x0: np.ndarray
    ys: np.ndarray      # (N, sh) row indices, clipped into the frame
    xs: np.ndarray      # (N, sw)
    member: np.ndarray  # (N, sh, sw) bool: pixel in the frame, in the region's cells, not masked

    @property
    def shape(self) -> tuple[int, int, int]:
        return self.member.shape  # type: ignore[return-value]

    def gather(self, image: np.ndarray) -> np.ndarray:
        """(H, W[, C]) -> (N, sh, sw[, C]) pixels of the windows (clipped pixels repeat; see member)."""
        return image[self.ys[:, :, None], self.xs[:, None, :]]


def windows(regions: Regions, frame_hw: tuple[int, int], keep: np.ndarray | None = None) -> list[Windows]:
    """Candidate regions -> batches of equal-size windows (a zero margin of MARGIN px all round)."""
    big = (regions.h > BATCH_CAP_PX) | (regions.w > BATCH_CAP_PX)
    groups = [np.flatnonzero(~big)] + [np.array([i]) for i in np.flatnonzero(big)]
    return [_batch(regions, g, frame_hw, keep) for g in groups if g.size]


def _batch(r: Regions, idx: np.ndarray, frame_hw: tuple[int, int], keep: np.ndarray | None) -> Windows:
    h, w = frame_hw
    sh, sw = int(r.h[idx].max()) + 2 * MARGIN, int(r.w[idx].max()) + 2 * MARGIN
    y0, x0 = r.y0[idx] - MARGIN, r.x0[idx] - MARGIN
    ys, xs = y0[:, None] + np.arange(sh), x0[:, None] + np.arange(sw)
    vy, vx = (ys >= 0) & (ys < h), (xs >= 0) & (xs < w)
    ysc, xsc = np.clip(ys, 0, h - 1), np.clip(xs, 0, w - 1)
    cells = r.labels[(ysc // CELL)[:, :, None], (xsc // CELL)[:, None, :]]
    member = (cells == r.ids[idx][:, None, None]) & vy[:, :, None] & vx[:, None, :]
    if keep is not None:
        member &= keep[ysc[:, :, None], xsc[:, None, :]]
    return Windows(y0=y0, x0=x0, ys=ysc, xs=xsc, member=member)


@dataclass(frozen=True)
class Morphology:
    op: str             # none | erode | open
    kernel: np.ndarray | None
    iterations: int


def measure(win: Windows, strength: np.ndarray, value: np.ndarray, offset: float = 0.0,
                 morph: Morphology | None = None, circle_fit: bool = False
                 ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """Windows + (N, sh, sw) strength (> offset = blob pixel) and value (8-bit DN) -> (M,) blobs, (M,) aspect, extra.

    Blobs are BLOB_DTYPE with the intensity-weighted centroid (weights strength - offset) in x, y;
    ``aspect`` is the bounding box's long/short side; ``extra`` holds mean_x/mean_y (unweighted
    pixel mean) and, when asked, fit_x/fit_y/fit_r (circle fit, NaN where degenerate).
    """
    n, sh, sw = win.shape
    binary = (strength > offset) & win.member
    mosaic = binary.reshape(n * sh, sw).view(np.uint8)
    if morph is not None and morph.op != "none" and morph.kernel is not None:
        cvop = cv2.MORPH_ERODE if morph.op == "erode" else cv2.MORPH_OPEN
        mosaic = cv2.morphologyEx(mosaic, cvop, morph.kernel, iterations=morph.iterations,
                                  borderType=cv2.BORDER_CONSTANT, borderValue=0)
    count, labels, stats, _ = cv2.connectedComponentsWithStatsWithAlgorithm(mosaic, 8, cv2.CV_32S,
                                                                            cv2.CCL_BBDT)
    m = count - 1
    if m <= 0:
        return np.zeros(0, dtype=BLOB_DTYPE), np.zeros(0), {}
    flat = labels.ravel()
    sel = np.flatnonzero(flat)
    lab = flat[sel] - 1
    row, col = sel // sw, sel % sw
    k = row // sh
    gy = (win.y0[k] + row % sh).astype(np.float64)
    gx = (win.x0[k] + col).astype(np.float64)
    wgt = strength.reshape(-1)[sel].astype(np.float64) - offset
    wgt = np.maximum(wgt, 1e-6)  # eroded-in pixels keep a tiny weight
    val = value.reshape(-1)[sel].astype(np.float64)

    area = stats[1:, cv2.CC_STAT_AREA].astype(np.float64)
    sw_ = np.bincount(lab, wgt, m)
    cx = np.bincount(lab, wgt * gx, m) / sw_
    cy = np.bincount(lab, wgt * gy, m) / sw_
    mx = np.bincount(lab, gx, m) / area
    my = np.bincount(lab, gy, m) / area
    dx, dy = gx - mx[lab], gy - my[lab]
    sxx = np.bincount(lab, dx * dx, m) / area + 1.0 / 12.0
    syy = np.bincount(lab, dy * dy, m) / area + 1.0 / 12.0
    sxy = np.bincount(lab, dx * dy, m) / area
    half_tr, diff = (sxx + syy) / 2.0, np.sqrt(((sxx - syy) / 2.0) ** 2 + sxy ** 2)
    roundness = np.sqrt(np.maximum(half_tr - diff, 0.0) / (half_tr + diff))
    peak = np.zeros(m)
    np.maximum.at(peak, lab, val)
    bw, bh = stats[1:, cv2.CC_STAT_WIDTH], stats[1:, cv2.CC_STAT_HEIGHT]
    aspect = np.maximum(bw, bh) / np.maximum(np.minimum(bw, bh), 1)

    out = np.zeros(m, dtype=BLOB_DTYPE)
    out["x"], out["y"], out["area"] = cx, cy, area
    out["peak"], out["mean"] = peak, np.bincount(lab, val, m) / area
    out["roundness"], out["radius"] = roundness, np.sqrt(area / np.pi)
    extra = {"mean_x": mx, "mean_y": my}
    if circle_fit:
        extra.update(_circle_fit(mosaic, labels, win, m))
    return out, aspect.astype(np.float64), extra


def _circle_fit(mosaic: np.ndarray, labels: np.ndarray, win: Windows, m: int) -> dict[str, np.ndarray]:
    """Kåsa algebraic circle fit to each blob's boundary pixels (batched 3x3 solves); NaN if degenerate."""
    n, sh, sw = win.shape
    inner = cv2.erode(mosaic, cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3)),
                      borderType=cv2.BORDER_CONSTANT, borderValue=0)
    edge = (mosaic > 0) & (inner == 0)
    sel = np.flatnonzero(edge.ravel())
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
