"""PNG reports of a calibration, drawn with OpenCV (no plotting library needed).

Each report is one image: a text header, then per camera a tile with a coverage map (where in
the image the board corners or wand markers were seen, on an 8x8 grid shaded by count) and a
histogram of the reprojection error magnitudes (px).  Intrinsic reports add a bar chart of the
per-view errors with rejected views in red.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from cagecap.core.errors import CalibrationError

WHITE = (255, 255, 255)
BLACK = (0, 0, 0)
GREY = (170, 170, 170)
BLUE = (200, 110, 30)
RED = (40, 40, 220)
ORANGE = (0, 140, 255)
FONT = cv2.FONT_HERSHEY_SIMPLEX


@dataclass(frozen=True)
class CameraPanel:
    """What one camera's tile shows: (N, 2) px points seen, (N, 2) px residuals, its image size, captions."""

    title: str
    points_px: np.ndarray
    residuals_px: np.ndarray
    image_size: tuple[int, int]
    lines: tuple[str, ...] = ()
    flagged: bool = False


def _text(img: np.ndarray, s: str, org: tuple[int, int], scale: float = 0.45, colour=BLACK, thick: int = 1) -> None:
    cv2.putText(img, s, org, FONT, scale, colour, thick, cv2.LINE_AA)


def coverage_map(points: np.ndarray, size: tuple[int, int], width: int = 360) -> np.ndarray:
    """(N, 2) px points in a (w, h) image -> a BGR map: grid cells shaded by count, points drawn."""
    w, h = size
    s = width / w
    height = max(1, int(round(h * s)))
    img = np.full((height, width, 3), 255, np.uint8)
    pts = points[~np.isnan(points).any(axis=1)] if points.size else np.zeros((0, 2))
    if pts.size:
        gx = np.clip((pts[:, 0] / w * 8).astype(int), 0, 7)
        gy = np.clip((pts[:, 1] / h * 8).astype(int), 0, 7)
        counts = np.zeros((8, 8))
        np.add.at(counts, (gy, gx), 1)
        shade = np.log1p(counts) / np.log1p(counts.max())
        for (j, i), v in np.ndenumerate(shade):
            if v > 0:
                c = (255, int(255 - 60 * v), int(255 - 90 * v))  # light blue, darker = more
                cv2.rectangle(img, (int(i * width / 8), int(j * height / 8)),
                              (int((i + 1) * width / 8), int((j + 1) * height / 8)), c, -1)
        step = max(1, pts.shape[0] // 4000)  # thin very dense clouds so the map stays readable
        for x, y in (pts[::step] * s).astype(int):
            cv2.circle(img, (int(x), int(y)), 1, BLUE, -1)
    for k in range(1, 8):
        cv2.line(img, (int(k * width / 8), 0), (int(k * width / 8), height), GREY, 1)
        cv2.line(img, (0, int(k * height / 8)), (width, int(k * height / 8)), GREY, 1)
    cv2.rectangle(img, (0, 0), (width - 1, height - 1), BLACK, 1)
    return img


def histogram(values: np.ndarray, width: int = 360, height: int = 150, label: str = "reprojection error px",
              bins: int = 30) -> np.ndarray:
    """(N,) values -> a BGR histogram with axis ticks; the x range covers the 99.5th percentile."""
    img = np.full((height, width, 3), 255, np.uint8)
    v = values[np.isfinite(values)]
    left, bottom, top = 34, height - 30, 8
    cv2.line(img, (left, bottom), (width - 8, bottom), BLACK, 1)
    cv2.line(img, (left, top), (left, bottom), BLACK, 1)
    _text(img, label, (left + 4, height - 6), 0.4)
    if v.size == 0:
        _text(img, "no data", (left + 20, height // 2), 0.5, RED)
        return img
    hi = float(np.percentile(v, 99.5)) or 1.0
    counts, edges = np.histogram(np.clip(v, 0, hi), bins=bins, range=(0, hi))
    bw = (width - 8 - left) / bins
    cmax = counts.max() or 1
    for i, c in enumerate(counts):
        x0 = int(left + i * bw)
        y0 = int(bottom - (bottom - top) * c / cmax)
        cv2.rectangle(img, (x0 + 1, y0), (int(x0 + bw) - 1, bottom - 1), BLUE, -1)
    for frac in (0, 0.5, 1):
        x = int(left + frac * (width - 8 - left))
        cv2.line(img, (x, bottom), (x, bottom + 4), BLACK, 1)
        _text(img, f"{frac * hi:.2g}", (x - (22 if frac == 1 else 8), bottom + 15), 0.35)
    _text(img, str(int(cmax)), (2, top + 10), 0.35)
    return img


def bars(labels: list[str], values: list[float], bad: list[bool], width: int = 720, height: int = 170,
         title: str = "per-view RMS error px (red: rejected)") -> np.ndarray:
    img = np.full((height, width, 3), 255, np.uint8)
    left, bottom, top = 40, height - 40, 22
    _text(img, title, (left, 15), 0.45)
    cv2.line(img, (left, bottom), (width - 5, bottom), BLACK, 1)
    if not values:
        return img
    vmax = max(values) or 1.0
    bw = (width - 5 - left) / len(values)
    for i, (lab, v, b) in enumerate(zip(labels, values, bad)):
        x0 = int(left + i * bw)
        y0 = int(bottom - (bottom - top) * v / vmax)
        cv2.rectangle(img, (x0 + 1, y0), (int(x0 + bw) - 2, bottom), RED if b else BLUE, -1)
        if bw > 14:
            short = Path(lab.split("#")[-1]).stem[-8:]
            cv2.putText(img, short, (x0 + 2, bottom + 12 + 10 * (i % 2)), FONT, 0.3, BLACK, 1, cv2.LINE_AA)
    _text(img, f"{vmax:.2f}", (2, top + 5), 0.35)
    return img


def camera_tile(p: CameraPanel, width: int = 360) -> np.ndarray:
    err = np.linalg.norm(p.residuals_px, axis=1) if p.residuals_px.size else np.zeros(0)
    head = np.full((22 + 16 * len(p.lines), width, 3), 255, np.uint8)
    _text(head, p.title, (4, 16), 0.5, RED if p.flagged else BLACK, 1)
    for i, line in enumerate(p.lines):
        _text(head, line, (4, 34 + 16 * i), 0.4, RED if p.flagged and i == len(p.lines) - 1 else BLACK)
    tile = np.vstack([head, coverage_map(p.points_px, p.image_size, width), histogram(err, width)])
    return cv2.copyMakeBorder(tile, 6, 6, 6, 6, cv2.BORDER_CONSTANT, value=WHITE)


def compose(header: list[str], tiles: list[np.ndarray], cols: int = 3, extra: list[np.ndarray] | None = None
            ) -> np.ndarray:
    """Header text lines + camera tiles in a grid (+ full-width extra panels) -> one BGR image."""
    tiles = tiles or [np.full((50, 372, 3), 255, np.uint8)]
    th = max(t.shape[0] for t in tiles)
    tw = max(t.shape[1] for t in tiles)
    cols = max(1, min(cols, len(tiles)))
    rows = []
    for r in range(0, len(tiles), cols):
        row = [cv2.copyMakeBorder(t, 0, th - t.shape[0], 0, tw - t.shape[1], cv2.BORDER_CONSTANT, value=WHITE)
               for t in tiles[r:r + cols]]
        row += [np.full((th, tw, 3), 255, np.uint8)] * (cols - len(row))
        rows.append(np.hstack(row))
    grid = np.vstack(rows)
    W = grid.shape[1]
    panels = []
    for e in extra or []:
        e = cv2.resize(e, (W, int(e.shape[0] * W / e.shape[1]))) if e.shape[1] != W else e
        panels.append(e)
    header = [part for line in header for part in _wrap(line, max(20, (W - 16) // (10 if line is header[0] else 8)))]
    head = np.full((14 + 20 * len(header), W, 3), 255, np.uint8)
    for i, line in enumerate(header):
        _text(head, line, (8, 22 + 20 * i), 0.55 if i == 0 else 0.45, BLACK, 2 if i == 0 else 1)
    return np.vstack([head, *panels, grid])


def _wrap(line: str, width: int) -> list[str]:
    out, cur = [], ""
    for word in line.split(" "):
        if cur and len(cur) + 1 + len(word) > width:
            out.append(cur)
            cur = "  " + word
        else:
            cur = f"{cur} {word}" if cur else word
    return out + [cur]


def layout_top_view(centres: np.ndarray, axes: np.ndarray, labels: list[str], points: np.ndarray | None = None,
                    width: int = 720, height: int = 420, title: str = "top view (X right, Y up), mm") -> np.ndarray:
    """(C, 3) mm camera centres, (C, 3) viewing directions, (N, 3) mm points -> a BGR plan of the cage."""
    img = np.full((height, width, 3), 255, np.uint8)
    _text(img, title, (8, 16), 0.45)
    xy = [centres[:, :2]]
    if points is not None and points.size:
        pts = points[~np.isnan(points[:, 0])]
        xy.append(pts[:, :2])
    else:
        pts = np.zeros((0, 3))
    allxy = np.vstack(xy + [np.zeros((1, 2))])
    lo, hi = allxy.min(0), allxy.max(0)
    span = float(max(hi[0] - lo[0], hi[1] - lo[1], 1.0)) * 1.15
    mid = (lo + hi) / 2
    s = min(width - 20, height - 40) / span

    def px(p: np.ndarray) -> np.ndarray:
        return np.stack([width / 2 + (p[..., 0] - mid[0]) * s, 24 + (height - 24) / 2 - (p[..., 1] - mid[1]) * s],
                        axis=-1).astype(int)

    step = max(1, len(pts) // 3000)
    for x, y in px(pts[::step]):
        cv2.circle(img, (int(x), int(y)), 1, GREY, -1)
    o = px(np.zeros(2))
    for d, col, name in (((1, 0), RED, "X"), ((0, 1), (40, 160, 40), "Y")):
        e = px(np.asarray(d, float) * 0.08 * span)
        cv2.arrowedLine(img, tuple(int(v) for v in o), tuple(int(v) for v in e), col, 2, tipLength=0.2)
        _text(img, name, (int(e[0]) + 3, int(e[1]) - 3), 0.4, col)
    for c, a, lab in zip(centres, axes, labels):
        p0 = px(c[:2])
        h = a[:2] / (np.linalg.norm(a[:2]) or 1.0)
        p1 = px(c[:2] + h * 0.07 * span)
        cv2.line(img, (int(p0[0]), int(p0[1])), (int(p1[0]), int(p1[1])), BLUE, 2)
        cv2.circle(img, (int(p0[0]), int(p0[1])), 5, BLACK, -1)
        _text(img, f"{lab} z={c[2]:.0f}", (int(p0[0]) + 7, int(p0[1]) + 4), 0.38)
    return img


def write_png(path: str | Path, img: np.ndarray) -> None:
    path = Path(path)
    if not cv2.imwrite(str(path), img):
        raise CalibrationError(f"{path}: cannot write the PNG report")


def report_path(out: str | Path) -> Path:
    """``RIG.yaml`` -> ``RIG.report.png`` beside it."""
    out = Path(out)
    return out.with_name(out.stem + ".report.png")
