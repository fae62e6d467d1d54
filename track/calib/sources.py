"""Where calibration images come from: image files (paths or globs), videos, or one camera of a
recorded session (the folder ``SESSION/<cam>``).

:func:`iter_images` yields ``(name, image)`` pairs; ``name`` is what reports and error messages show
(a file path, ``video.mp4#120`` or ``SESSION/cam0#000042``).  Unreadable inputs raise
:class:`CalibrationError` naming the file.
"""

from __future__ import annotations

import glob
from collections.abc import Iterator, Sequence
from pathlib import Path

import cv2
import numpy as np
from cagecap.core.errors import CagecapError, CalibrationError

VIDEO_SUFFIXES = (".avi", ".mp4", ".mkv", ".mov", ".mjpg", ".mjpeg", ".webm", ".m4v")


def expand_inputs(inputs: Sequence[str]) -> list[str]:
    """Paths and globs -> a sorted list of existing paths (globs expanded in order, then sorted)."""
    out: list[str] = []
    for item in inputs:
        if any(ch in item for ch in "*?["):
            hits = sorted(glob.glob(item))
            if not hits:
                raise CalibrationError(f"{item}: the pattern matches no file")
            out.extend(hits)
        else:
            if not Path(item).exists():
                raise CalibrationError(f"{item}: no such file or folder")
            out.append(item)
    return out


def _is_session_camera(path: Path) -> bool:
    return path.is_dir() and (path.parent / "session.json").is_file()


def iter_images(inputs: Sequence[str], step: int = 1) -> Iterator[tuple[str, np.ndarray]]:
    """Inputs -> ``(name, image)`` in order; videos and sessions are read every ``step`` frames."""
    step = max(1, int(step))
    for item in expand_inputs(inputs):
        p = Path(item)
        if _is_session_camera(p):
            yield from _session_images(p, step)
        elif p.suffix.lower() in VIDEO_SUFFIXES:
            yield from _video_images(p, step)
        elif p.is_dir():
            raise CalibrationError(f"{p}: a folder is not an image (give images, a video, or SESSION/<camera>)")
        else:
            img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise CalibrationError(f"{p}: unreadable image (not an image file OpenCV can decode)")
            yield str(p), img


def _video_images(path: Path, step: int) -> Iterator[tuple[str, np.ndarray]]:
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise CalibrationError(f"{path}: unreadable video (OpenCV cannot open it)")
        i = 0
        while True:
            ok, img = cap.read()
            if not ok:
                break
            if i % step == 0:
                yield f"{path}#{i}", img
            i += 1
        if i == 0:
            raise CalibrationError(f"{path}: the video holds no readable frame")
    finally:
        cap.release()


def _session_images(folder: Path, step: int) -> Iterator[tuple[str, np.ndarray]]:
    from cagecap.core.session import SessionReader

    try:
        take = SessionReader(folder.parent).camera(folder.name)
    except CagecapError as exc:
        raise CalibrationError(f"{folder}: {exc}") from exc
    if not take.has_images:
        raise CalibrationError(f"{folder}: camera {folder.name} recorded no images (frames/ or video.*)")
    try:
        for f in take.frames[::step]:
            try:
                img = take.image(int(f))
            except CagecapError as exc:
                raise CalibrationError(str(exc)) from exc
            yield f"{folder}#{int(f):06d}", img
    finally:
        take.close()


def image_size(img: np.ndarray) -> tuple[int, int]:
    """HxW[xC] image -> (width, height)."""
    return int(img.shape[1]), int(img.shape[0])
