"""Detector speed on one core, beside the time of one read pass (np.max) over the same frames.

    PYTHONPATH=. python bench/detect.py [--repeat 300]

Cases: Mono8 640x480, 1280x1024, 2048x1536 with 40 Gaussian markers (sigma 0.8-2 px, noise 2 DN),
and RGB colour detection (per-channel tolerance) of 40 orange discs at 1280x1024 on clutter.
Each case cycles through enough distinct frames to exceed the L3 cache, for the detector and the
read pass alike, so neither is measured on cache-hot data.  Bars (issue 3, section 6):
1280x1024 Mono8 <= 1.0 ms and <= 8x the read pass; RGB colour at 1280x1024 <= 2.5 ms.
Also prints recall and centre RMS against the drawn truth.  Timings on a loaded machine are noisy:
the median is the figure to compare, p99 sizes real-time budgets.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np
from scipy.special import erf

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cagecap.detect import Detector  # noqa: E402

CACHE_BYTES = 48 << 20


def _points(rng: np.random.Generator, n: int, w: int, h: int, sep: float) -> np.ndarray:
    pts: list[np.ndarray] = []
    while len(pts) < n:
        p = rng.uniform([12, 12], [w - 13, h - 13])
        if all(np.hypot(*(p - q)) >= sep for q in pts):
            pts.append(p)
    return np.array(pts)


def mono_frame(rng: np.random.Generator, w: int, h: int, n: int = 40) -> tuple[np.ndarray, np.ndarray]:
    img = rng.normal(20.0, 2.0, (h, w)).astype(np.float32)
    pts = _points(rng, n, w, h, 20.0)
    for (cx, cy), s, a in zip(pts, rng.uniform(0.8, 2.0, n), rng.uniform(120, 220, n)):
        x0, y0 = int(cx) - 8, int(cy) - 8
        ex = erf((np.arange(x0, x0 + 18) - 0.5 - cx) / (np.sqrt(2) * s))
        ey = erf((np.arange(y0, y0 + 18) - 0.5 - cy) / (np.sqrt(2) * s))
        img[y0:y0 + 17, x0:x0 + 17] += a * 2 * np.pi * s * s * np.outer(np.diff(ey), np.diff(ex)) / 4
    return np.clip(np.round(img), 0, 255).astype(np.uint8), pts


def colour_frame(rng: np.random.Generator, w: int, h: int, n: int = 40) -> tuple[np.ndarray, np.ndarray]:
    img = np.full((h, w, 3), 110, np.uint8)
    for _ in range(60):  # clutter (BGR, no orange)
        col = [(30, 30, 200), (40, 220, 230), (200, 60, 40), (60, 160, 40), (170, 170, 170)][rng.integers(5)]
        x, y = rng.integers(0, w - 80), rng.integers(0, h - 80)
        cv2.rectangle(img, (int(x), int(y)), (int(x + rng.integers(10, 80)), int(y + rng.integers(10, 80))), col, -1)
    pts = _points(rng, n, w, h, 30.0)
    for (cx, cy), r in zip(pts, rng.uniform(4, 8, n)):
        cv2.circle(img, (int(round(cx * 16)), int(round(cy * 16))), int(round(r * 16)), (20, 115, 245), -1,
                   cv2.LINE_AA, shift=4)
    noise = rng.normal(0, 2.0, img.shape)
    return np.clip(img + noise, 0, 255).astype(np.uint8), pts


def _time(det: Detector, frames: list[np.ndarray], repeat: int) -> tuple[np.ndarray, np.ndarray]:
    """-> (repeat,) ms of detect and of np.max, interleaved frame by frame so both see the same load."""
    for f in frames[:3]:
        det.detect(f)
    t_det, t_read = np.empty(repeat), np.empty(repeat)
    for i in range(repeat):
        f = frames[i % len(frames)]
        g = frames[(i + len(frames) // 2) % len(frames)]  # a frame not touched for a while: cold too
        t0 = time.perf_counter()
        np.max(g)
        t1 = time.perf_counter()
        det.detect(f)
        t2 = time.perf_counter()
        t_read[i], t_det[i] = t1 - t0, t2 - t1
    return t_det * 1e3, t_read * 1e3


def _accuracy(det: Detector, frames: list[np.ndarray], truth: list[np.ndarray]) -> tuple[float, float, int]:
    found, errs, extra = 0, [], 0
    for f, t in zip(frames[:5], truth[:5]):
        b = det.detect(f)
        xy = np.c_[b["x"], b["y"]]
        d = np.hypot(t[:, None, 0] - xy[None, :, 0], t[:, None, 1] - xy[None, :, 1]) if xy.size else None
        if d is None:
            continue
        near = d.min(axis=1)
        found += int((near < 1.0).sum())
        errs.append(near[near < 1.0])
        extra += b.size - int((near < 1.0).sum())
    total = sum(t.shape[0] for t in truth[:5])
    return found / total, float(np.sqrt(np.mean(np.concatenate(errs) ** 2))), extra


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=400)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    rng = np.random.default_rng(7)
    cases = [("Mono8 640x480", 640, 480, "Mono8", None), ("Mono8 1280x1024", 1280, 1024, "Mono8", 1.0),
             ("Mono8 2048x1536", 2048, 1536, "Mono8", None), ("RGB colour 1280x1024", 1280, 1024, "BGR8", 2.5)]
    print(f"one core (cv2.setNumThreads(1)), {args.repeat} frames per case, frames cycled beyond the L3 cache")
    print(f"{'case':<22}{'detect med':>11}{'p99':>8}{'min':>7}{'read med':>10}{'ratio':>7}{'bar':>16}  "
          f"{'recall':>6} {'RMS px':>7} {'extra':>5}")
    for name, w, h, fmt, bar in cases:
        colour = fmt != "Mono8"
        nbytes = w * h * (3 if colour else 1)
        k = int(np.clip(CACHE_BYTES // nbytes + 1, 6, 200))
        made = [(colour_frame if colour else mono_frame)(rng, w, h) for _ in range(min(k, 12))]
        frames = [made[i % len(made)][0].copy() for i in range(k)]  # distinct buffers beyond the cache
        truth = [made[i % len(made)][1] for i in range(k)]
        cfg = ({"segmentation": "colour", "colour": {"target": [245, 115, 20], "tolerance": 50},
                "min_area_px": 10} if colour else {"threshold": 50})
        det = Detector(cfg, resolution=(w, h), pixel_format=fmt)
        t_det, t_read = _time(det, frames, args.repeat)
        med, p99, rd = np.median(t_det), np.percentile(t_det, 99), np.median(t_read)
        best = np.min(t_det)
        recall, rms, extra = _accuracy(det, frames, truth)
        verdict = ""
        if bar is not None:
            ok = med <= bar and (colour or med <= 8 * rd)
            verdict = f"<={bar:g} ms{'' if colour else ', 8x'} {'PASS' if ok else 'FAIL'}"
        print(f"{name:<22}{med:>9.3f}ms{p99:>8.3f}{best:>7.3f}{rd:>8.3f}ms{med / rd:>6.1f}x{verdict:>18}  "
              f"{recall:>6.1%} {rms:>7.3f} {extra:>5d}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
