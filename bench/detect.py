"""Detector speed on one core, as a ratio to one read pass (np.max) over the same frames, beside the old detector.

    PYTHONPATH=. python bench/detect.py [--repeat 400] [--baseline REV | --no-baseline]

Cases: Mono8 640x480, 1280x1024, 2048x1536 with 40 Gaussian markers (sigma 0.8-2 px, noise 2 DN),
Mono8 1280x1024 with 40 small markers (lit radius 1.2-2 px), Mono12 1280x1024, and RGB colour
detection (per-channel tolerance) of 40 orange discs at 1280x1024 on clutter.
Each case cycles through enough distinct frames to exceed the L3 cache, so neither the detector nor
the read pass runs on cache-hot data.  Per frame the read pass, the detector and the baseline run
back to back on different cold frames, so all three see the same machine load; the figures are
medians and minima over the repeats, and the ratios are what to compare on a shared machine.

Bars: Mono8 1280x1024 (40 markers) and RGB colour 1280x1024 <= 4x their read pass, 100 % recall
(small markers too), centre RMS <= 0.03 px on the Gaussian spots.
The baseline is the detector of git revision REV (default: the last one before the row-band
pre-scan and the one-blob-per-window moments), extracted with ``git archive`` into a temporary
folder and imported beside the current one under another package name; its blobs are compared with the current ones too.
"""

from __future__ import annotations

import argparse
import importlib.util
import io
import os
import subprocess
import sys
import tarfile
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.special import erf

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cagecap.detect import Detector, kernels  # noqa: E402

CACHE_BYTES = 48 << 20
BASELINE_REV = "b1f62ee"  # detector before the row-band pre-scan (4x4 max-pool + per-label bincount moments)
BAR_RATIO = 4.0
BAR_RMS_PX = 0.03


@dataclass(frozen=True)
class Case:
    name: str
    w: int
    h: int
    fmt: str
    kind: str            # gauss | small | colour
    bar: bool            # the ratio bar applies to this case


CASES = (Case("Mono8 640x480", 640, 480, "Mono8", "gauss", False),
         Case("Mono8 1280x1024", 1280, 1024, "Mono8", "gauss", True),
         Case("Mono8 1280x1024 small", 1280, 1024, "Mono8", "small", False),
         Case("Mono8 2048x1536", 2048, 1536, "Mono8", "gauss", False),
         Case("Mono12 1280x1024", 1280, 1024, "Mono12", "gauss", False),
         Case("RGB colour 1280x1024", 1280, 1024, "BGR8", "colour", True))


def _points(rng: np.random.Generator, n: int, w: int, h: int, sep: float) -> np.ndarray:
    pts: list[np.ndarray] = []
    while len(pts) < n:
        p = rng.uniform([12, 12], [w - 13, h - 13])
        if all(np.hypot(*(p - q)) >= sep for q in pts):
            pts.append(p)
    return np.array(pts)


def mono_frame(rng: np.random.Generator, w: int, h: int, n: int = 40, small: bool = False,
               scale: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian spots integrated per pixel on 20 DN + noise 2 DN (8-bit scale, times ``scale``).

    ``small``: sigma chosen so that the part above the bench threshold (50) has radius 1.2-2 px.
    """
    img = rng.normal(20.0, 2.0, (h, w)).astype(np.float32)
    pts = _points(rng, n, w, h, 20.0)
    amp = rng.uniform(120, 220, n)
    if small:
        sig = rng.uniform(1.2, 2.0, n) / np.sqrt(2 * np.log(amp / 30.0))
    else:
        sig = rng.uniform(0.8, 2.0, n)
    for (cx, cy), s, a in zip(pts, sig, amp):
        x0, y0 = int(cx) - 8, int(cy) - 8
        ex = erf((np.arange(x0, x0 + 18) - 0.5 - cx) / (np.sqrt(2) * s))
        ey = erf((np.arange(y0, y0 + 18) - 0.5 - cy) / (np.sqrt(2) * s))
        img[y0:y0 + 17, x0:x0 + 17] += a * 2 * np.pi * s * s * np.outer(np.diff(ey), np.diff(ex)) / 4
    if scale == 1:
        return np.clip(np.round(img), 0, 255).astype(np.uint8), pts
    return np.clip(np.round(img * scale), 0, 255 * scale).astype(np.uint16), pts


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


def _config(case: Case) -> dict:
    if case.kind == "colour":
        return {"segmentation": "colour", "colour": {"target": [245, 115, 20], "tolerance": 50}, "min_area_px": 10}
    return {"threshold": 50}


def load_baseline(rev: str) -> type | None:
    """The Detector class of ``detect/`` at git revision ``rev``, loaded beside the current one as the
    package ``cagecap_detect_baseline`` (None, with a note, if git or the revision is not available)."""
    try:
        tar = subprocess.run(["git", "-C", str(ROOT), "archive", rev, "detect"], capture_output=True,
                             check=True).stdout
    except (OSError, subprocess.CalledProcessError) as exc:
        print(f"(no baseline: git archive {rev} failed: {exc})")
        return None
    folder = Path(tempfile.mkdtemp(prefix="detect-old-"))
    with tarfile.open(fileobj=io.BytesIO(tar)) as t:
        t.extractall(folder, filter="data")
    name = "cagecap_detect_baseline"
    # the old modules import each other as cagecap.detect.*, which the editable install maps to the
    # current files: rename those imports (cagecap.core stays shared)
    for src in (folder / "detect").glob("*.py"):
        src.write_text(src.read_text().replace("cagecap.detect", name))
    spec = importlib.util.spec_from_file_location(name, folder / "detect" / "__init__.py",
                                                  submodule_search_locations=[str(folder / "detect")])
    if spec is None or spec.loader is None:
        return None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module.Detector  # type: ignore[no-any-return]


def _time(fns: list[Callable[[np.ndarray], object]], frames: list[np.ndarray], repeat: int) -> np.ndarray:
    """-> (len(fns), repeat) ms; per repeat each function runs once, each on a different cold frame."""
    for fn in fns:
        for f in frames[:3]:
            fn(f)
    k = len(frames)
    out = np.empty((len(fns), repeat))
    for i in range(repeat):
        for j, fn in enumerate(fns):
            f = frames[(i + j * k // len(fns)) % k]
            t0 = time.perf_counter()
            fn(f)
            out[j, i] = time.perf_counter() - t0
    return out * 1e3


def _accuracy(det: Detector, frames: list[np.ndarray], truth: list[np.ndarray]) -> tuple[float, float, int]:
    found, errs, extra, total = 0, [], 0, 0
    for f, t in zip(frames, truth):
        b = det.detect(f)
        total += t.shape[0]
        if b.size == 0:
            continue
        d = np.hypot(t[:, None, 0] - b["x"][None, :], t[:, None, 1] - b["y"][None, :])
        near = d.min(axis=1)
        hit = near < 1.0
        found += int(hit.sum())
        errs.append(near[hit])
        extra += b.size - int(hit.sum())
    rms = float(np.sqrt(np.mean(np.concatenate(errs) ** 2))) if errs else float("nan")
    return found / max(total, 1), rms, extra


def _agreement(new: Detector, old: Detector, frames: list[np.ndarray]) -> str:
    """Largest difference between the blobs of the current and the baseline detector on the same frames."""
    worst = 0.0
    for f in frames:
        a, b = new.detect(f), old.detect(f)
        if a.size != b.size:
            return f"{a.size} vs {b.size} blobs"
        for name in a.dtype.names or ():
            if a.size:
                worst = max(worst, float(np.max(np.abs(a[name].astype(np.float64) - b[name].astype(np.float64)))))
    return f"same (max diff {worst:.1e})"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=400)
    ap.add_argument("--baseline", default=BASELINE_REV, help="git revision of the baseline detector")
    ap.add_argument("--no-baseline", action="store_true")
    ap.add_argument("--case", action="append", help="run only cases whose name contains this (repeatable)")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    t0 = time.perf_counter()
    compiled = kernels.load()  # as a running detector has them after its first frames (loaded in the background)
    took = time.perf_counter() - t0
    print(f"compiled kernels (numba): {f'loaded in {took:.1f} s' if compiled else 'not available (numpy path)'}")
    old_cls = None if args.no_baseline else load_baseline(args.baseline)
    rng = np.random.default_rng(7)
    print(f"one core (cv2.setNumThreads(1)), {args.repeat} frames per case, frames cycled beyond the L3 cache; "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print("ms per frame, median / min over the repeats; ratio = detect / read pass (medians, then minima)")
    head = (f"{'case':<24}{'read':>13}{'detect':>15}{'p99':>7}{'ratio':>12}{'bar':>9}"
            f"{'baseline':>15}{'speed-up':>9}  {'recall':>6} {'RMS px':>7} {'extra':>5}  vs baseline")
    print(head)
    failed = False
    for case in CASES:
        if args.case and not any(c.lower() in case.name.lower() for c in args.case):
            continue
        colour = case.kind == "colour"
        nbytes = case.w * case.h * (3 if colour else 1) * (2 if case.fmt == "Mono12" else 1)
        k = int(np.clip(CACHE_BYTES // nbytes + 1, 6, 200))
        if colour:
            made = [colour_frame(rng, case.w, case.h) for _ in range(min(k, 12))]
        else:
            made = [mono_frame(rng, case.w, case.h, small=case.kind == "small",
                               scale=16 if case.fmt == "Mono12" else 1) for _ in range(min(k, 12))]
        frames = [made[i % len(made)][0].copy() for i in range(k)]  # distinct buffers beyond the cache
        truth = [made[i % len(made)][1] for i in range(len(made))]
        det = Detector(_config(case), resolution=(case.w, case.h), pixel_format=case.fmt)
        fns: list[Callable[[np.ndarray], object]] = [np.max, det.detect]
        old = None
        if old_cls is not None:
            old = old_cls(_config(case), resolution=(case.w, case.h), pixel_format=case.fmt)
            fns.append(old.detect)
        t = _time(fns, frames, args.repeat)
        med, low = np.median(t, axis=1), t.min(axis=1)
        ratio, ratio_min = med[1] / med[0], low[1] / low[0]
        recall, rms, extra = _accuracy(det, frames[:len(made)], truth)
        verdict = ""
        if case.bar:
            ok = ratio <= BAR_RATIO and recall == 1.0 and (colour or rms <= BAR_RMS_PX)
            failed |= not ok
            verdict = "PASS" if ok else "FAIL"
        base = f"{med[2]:>7.3f}/{low[2]:<6.3f}{med[2] / med[1]:>8.1f}x" if old is not None else f"{'-':>14}{'-':>9}"
        same = _agreement(det, old, frames[:len(made)]) if old is not None else "-"
        print(f"{case.name:<24}{med[0]:>6.3f}/{low[0]:<6.3f}{med[1]:>7.3f}/{low[1]:<6.3f}"
              f"{np.percentile(t[1], 99):>7.3f}{ratio:>6.1f}/{ratio_min:<4.1f}x{verdict:>8}  {base}  "
              f"{recall:>6.1%} {rms:>7.3f} {extra:>5d}  {same}")
    print(f"bars: ratio <= {BAR_RATIO:g}x the read pass (medians), 100 % recall, RMS <= {BAR_RMS_PX} px (Mono8); "
          "the machine may be shared: compare ratios, not ms")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
