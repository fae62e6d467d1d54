"""`cagecap detect SESSION --camera CAM`: run a camera's detector over its recorded frames.

Writes the blobs in the session's blobs.csv format and, with --overlay, PNGs with the blobs
drawn and numbered, so the settings can be tuned on real footage (--set KEY=VALUE overrides a
rig setting for this run).  Also the helpers that produce rig settings from footage:
--pick-colour (a marker's colour from an image region), --learn-background (the empty-scene
image for background subtraction) and --learn-automask (a mask of fixed reflections).
"""

from __future__ import annotations

import argparse
import io
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml
from cagecap.core.blobs import BLOB_CSV_HEADER, BLOB_FIELDS
from cagecap.core.errors import ConfigError, DetectionError, SessionError
from cagecap.core.session import CameraTake, SessionReader
from cagecap.detect.colour import pick_colour
from cagecap.detect.config import DetectorConfig
from cagecap.detect.detector import Detector
from cagecap.detect.formats import PIXEL_FORMATS, format_for_image, to_bgr


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("detect", help="run a camera's marker detector over a recorded session (tune settings)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("session", help="recorded session folder")
    p.add_argument("--camera", required=True, help="camera id")
    p.add_argument("--frames", default=":", metavar="A:B", help="frame numbers A <= f < B (default: all)")
    p.add_argument("--csv", help="blobs csv to write (default: SESSION/CAM/blobs.csv, if none is there yet)")
    p.add_argument("--force", action="store_true", help="overwrite an existing csv")
    p.add_argument("--overlay", metavar="DIR", help="write NNNNNN.png with the blobs drawn and numbered")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a detector setting for this run, e.g. threshold=80 or colour.tolerance=50")
    p.add_argument("--pick-colour", metavar="X,Y,W,H", help="print the colour: mapping of an image region and exit")
    p.add_argument("--frame", type=int, help="with --pick-colour: the frame to pick from (default: first)")
    p.add_argument("--learn-background", metavar="OUT.png", help="write the median of the frames (empty scene)")
    p.add_argument("--learn-automask", metavar="OUT.png", help="learn a mask of fixed reflections from the "
                   "frames (empty volume) and write it (use as detector.automask.image)")
    p.set_defaults(func=run)


def parse_range(text: str) -> tuple[int | None, int | None]:
    """'A:B', 'A:', ':B', ':' or 'N' -> (first, stop) frame numbers (None = open)."""
    try:
        if ":" not in text:
            n = int(text)
            return n, n + 1
        a, b = text.split(":", 1)
        return (int(a) if a.strip() else None), (int(b) if b.strip() else None)
    except ValueError:
        raise ConfigError(f"--frames: expected A:B frame numbers, got {text!r}") from None


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """['threshold=80', 'colour.tolerance=50'] -> {'threshold': 80, 'colour': {'tolerance': 50}}."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, val = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set: expected KEY=VALUE, got {item!r}")
        parts = key.strip().split(".")
        node = out
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = yaml.safe_load(val)
    return out


def _frames(take: CameraTake, rng: tuple[int | None, int | None]) -> np.ndarray:
    a, b = rng
    f = take.frames
    sel = np.ones(f.size, bool)
    if a is not None:
        sel &= f >= a
    if b is not None:
        sel &= f < b
    return f[sel]


def _detector(reader: SessionReader, take: CameraTake, first_image: np.ndarray, overrides: dict) -> Detector:
    cam = reader.rig.camera(take.id)
    img_fmt = format_for_image(first_image)
    fmt = cam.pixel_format
    spec, ifmt = PIXEL_FORMATS.get(fmt), PIXEL_FORMATS[img_fmt]
    if spec is None or spec.dtype != ifmt.dtype or spec.channels != ifmt.channels:
        fmt = img_fmt  # e.g. an RGBa8 camera recorded as BGR PNGs
    cfg = DetectorConfig.from_mapping(cam.detector, f"cameras[{cam.id}].detector")
    if overrides:
        cfg = cfg.merged(overrides, "--set")
    h, w = first_image.shape[:2]
    return Detector(cfg, resolution=(w, h), pixel_format=fmt, base_dir=reader.path)


def draw_overlay(image: np.ndarray, fmt: str, blobs: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    """A frame -> BGR uint8 with masked pixels tinted and each blob circled and numbered."""
    out = to_bgr(image, PIXEL_FORMATS[fmt])
    if mask is not None:
        out[mask] = (out[mask] * 0.5 + np.array([0, 0, 127])).astype(np.uint8)
    for i, b in enumerate(blobs):
        centre = (int(round(b["x"] * 16)), int(round(b["y"] * 16)))
        r = int(round((max(float(b["radius"]), 2.0) + 3.0) * 16))
        cv2.circle(out, centre, r, (0, 255, 0), 1, cv2.LINE_AA, shift=4)
        cv2.putText(out, str(i), (int(b["x"] + b["radius"] + 4), int(b["y"] - b["radius"] - 2)),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 255, 255), 1, cv2.LINE_AA)
    return out


def blob_rows(frame: int, blobs: np.ndarray) -> str:
    """(N,) BLOB_DTYPE -> csv rows 'frame,x,y,area,...' (the session's blobs.csv format)."""
    if blobs.size == 0:
        return ""
    buf = io.StringIO()
    cols = np.column_stack([np.full(blobs.size, frame, dtype=np.float64)]
                           + [blobs[f].astype(np.float64) for f in BLOB_FIELDS])
    np.savetxt(buf, cols, fmt=["%d", "%.6f", "%.6f"] + ["%.6g"] * (len(BLOB_FIELDS) - 2), delimiter=",")
    return buf.getvalue()


def _images(take: CameraTake, frames: np.ndarray) -> Iterator[tuple[int, np.ndarray]]:
    for f in frames:
        yield int(f), take.image(int(f))


def run(args: argparse.Namespace) -> int:
    reader = SessionReader(args.session)
    take = reader.camera(args.camera)
    if not take.has_images:
        raise SessionError(f"{take.folder}: no recorded images (frames/ or video.*) to detect in")
    frames = _frames(take, parse_range(args.frames))
    if frames.size == 0:
        raise SessionError(f"{take.folder}: no recorded frame in --frames {args.frames}")
    overrides = parse_overrides(args.set)

    if args.pick_colour:
        return _pick(take, frames, args)
    first = take.image(int(frames[0]))
    det = _detector(reader, take, first, overrides)
    if args.learn_background:
        med = det.learn_background(img for _, img in _images(take, frames))
        if not cv2.imwrite(args.learn_background, med):
            raise SessionError(f"cannot write {args.learn_background}")
        print(f"wrote {args.learn_background}: median of {frames.size} frames; use it as "
              f"detector.background: {{mode: subtract, image: {args.learn_background}}}")
        return 0
    if args.learn_automask:
        mask = det.learn_automask(img for _, img in _images(take, frames))
        det.save_automask(args.learn_automask)
        print(f"wrote {args.learn_automask}: {int(mask.sum())} px masked, learnt from {frames.size} frames; "
              f"use it as detector.automask: {{image: {args.learn_automask}}}")
        return 0
    return _detect(det, take, frames, args)


def _pick(take: CameraTake, frames: np.ndarray, args: argparse.Namespace) -> int:
    try:
        roi = tuple(int(v) for v in args.pick_colour.split(","))
    except ValueError:
        roi = ()
    if len(roi) != 4:
        raise ConfigError(f"--pick-colour: expected X,Y,W,H in px, got {args.pick_colour!r}")
    frame = args.frame if args.frame is not None else int(frames[0])
    image = take.image(frame)
    try:
        picked = pick_colour(image, roi)  # type: ignore[arg-type]
    except DetectionError as exc:
        raise ConfigError(f"--pick-colour: {exc}") from exc
    print(f"# frame {frame}, region {args.pick_colour}: median RGB {list(picked.target)}, "
          f"saturation {picked.saturation:.0f}, value {picked.value:.0f}")
    print(yaml.safe_dump({"segmentation": "colour", "colour": picked.to_dict()}, sort_keys=False,
                         default_flow_style=None).rstrip())
    return 0


def _detect(det: Detector, take: CameraTake, frames: np.ndarray, args: argparse.Namespace) -> int:
    csv_path = Path(args.csv) if args.csv else take.folder / "blobs.csv"
    if csv_path.exists() and not args.force:
        raise SessionError(f"{csv_path} exists (recorded blobs?): choose --csv OUT.csv or add --force")
    overlay = Path(args.overlay) if args.overlay else None
    if overlay is not None:
        overlay.mkdir(parents=True, exist_ok=True)
    n_blobs, errors, elapsed = 0, 0, 0.0
    counts = []
    tmp = csv_path.with_suffix(csv_path.suffix + ".tmp")
    with open(tmp, "w") as out:
        out.write(BLOB_CSV_HEADER + "\n")
        for f, img in _images(take, frames):
            t0 = time.perf_counter()
            try:
                blobs = det.detect(img)
            except DetectionError as exc:
                errors += 1
                print(f"frame {f}: {exc}")
                continue
            elapsed += time.perf_counter() - t0
            out.write(blob_rows(f, blobs))
            n_blobs += blobs.size
            counts.append(blobs.size)
            if overlay is not None:
                cv2.imwrite(str(overlay / f"{f:06d}.png"), draw_overlay(img, det.format.name, blobs, det.mask))
    tmp.replace(csv_path)
    done = len(counts)
    per = f"{n_blobs / done:.1f} blobs/frame (min {min(counts)}, max {max(counts)}), " if done else ""
    print(f"{take.id}: {done} frames, {n_blobs} blobs, {per}{1e3 * elapsed / max(done, 1):.2f} ms/frame detect; "
          f"wrote {csv_path}" + (f" and overlays in {overlay}" if overlay else "")
          + (f"; {errors} frames rejected" if errors else ""))
    return 0 if errors == 0 else 1
