"""CAM.yaml: one camera's intrinsic calibration as cagecap writes it, and provenance headers.

Format (``format: cagecap.camera``, ``version: 1``)::

    # cagecap camera calibration            <- comment header: how it was made
    format: cagecap.camera
    version: 1
    image_size: [640, 480]                  # width, height px
    K: [[fx, s, cx], [0, fy, cy], [0, 0, 1]]
    dist: [k1, k2, p1, p2, k3]              # OpenCV order
    rms_px: 0.19
    model: standard
    board: chessboard:9x6:25
    views_used: [{name: left01.jpg, error_px: 0.19, corners: 54}, ...]
    views_rejected: [{name: ..., error_px: ..., reason: ...}]
    coverage: {cells_fraction: 0.61, corners_missing: [top-left]}
    provenance: {software: cagecap 0.1.0, command: ..., date: ..., inputs: [...]}

:func:`read_camera_file` also reads OpenCV FileStorage calibrations (``%YAML:1.0`` files such as
OpenCV's samples write).
"""

from __future__ import annotations

import datetime as _dt
import shlex
import sys
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from cagecap.core.errors import CagecapError, CalibrationError
from cagecap.core.geometry import CameraModel
from cagecap.core.validation import plain

CAMERA_FORMAT = "cagecap.camera"


def software_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return f"cagecap {version('cagecap')}"
    except PackageNotFoundError:
        return "cagecap dev"


def provenance(inputs: list[str], command: list[str] | None = None) -> dict[str, Any]:
    """How a calibration was made: software version, command line, UTC date, inputs."""
    cmd = command if command is not None else ["cagecap", *sys.argv[1:]]
    return {"software": software_version(), "command": shlex.join(cmd),
            "date": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"), "inputs": list(inputs)}


def provenance_header(title: str, prov: dict[str, Any]) -> str:
    """A comment block (lines without '#') for the top of a calibration or rig file."""
    inputs = prov.get("inputs", [])
    shown = ", ".join(inputs[:3]) + (f", ... ({len(inputs)} in all)" if len(inputs) > 3 else "")
    return (f"{title}\nmade by {prov['software']} on {prov['date']}\ncommand: {prov['command']}\n"
            f"inputs: {shown}")


def write_camera_file(path: str | Path, data: dict[str, Any], header: str) -> None:
    """Write a CAM.yaml mapping (see the module docstring) with a ``#`` comment header."""
    body = {"format": CAMERA_FORMAT, "version": 1, **data}
    text = yaml.safe_dump(plain(body, float_digits=10), sort_keys=False, default_flow_style=None, width=120)
    head = "".join(f"# {line}\n" for line in header.splitlines())
    try:
        Path(path).write_text(head + text)
    except OSError as exc:
        raise CalibrationError(f"{path}: cannot write: {exc.strerror}") from exc


def read_camera_file(path: str | Path) -> CameraModel:
    """CAM.yaml (cagecap) or an OpenCV FileStorage calibration -> intrinsics-only CameraModel."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise CalibrationError(f"{p}: cannot read: {exc.strerror}") from exc
    if text.lstrip().startswith("%YAML") or p.suffix.lower() == ".xml":
        from cagecap.core.calib_io import read_opencv

        try:
            cam, size = read_opencv(p)
        except CagecapError as exc:
            raise CalibrationError(str(exc)) from exc
        return CameraModel(K=cam.K, dist=cam.dist, image_size=size)
    try:
        raw = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise CalibrationError(f"{p}: not valid YAML: {exc}") from exc
    if not isinstance(raw, dict) or raw.get("format") != CAMERA_FORMAT:
        raise CalibrationError(f"{p}: not a cagecap camera file (expected 'format: {CAMERA_FORMAT}')")
    try:
        K = np.asarray(raw["K"], dtype=np.float64).reshape(3, 3)
        dist = np.asarray(raw.get("dist", [0, 0, 0, 0, 0]), dtype=np.float64).reshape(-1)
        size = raw.get("image_size")
        image_size = (int(size[0]), int(size[1])) if size is not None else None
    except (KeyError, ValueError, TypeError, IndexError) as exc:
        raise CalibrationError(f"{p}: K must be 3x3, dist a list, image_size [width, height] ({exc})") from exc
    return CameraModel(K=K, dist=dist, image_size=image_size)
