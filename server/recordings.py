"""The recordings under the sessions folder, summarised for GET /api/sessions.

Every sub-folder with a session.json is opened with :class:`core.session.SessionReader`;
one that does not open is still listed, with the reader's error, so the operator sees it.

Not here: writing recordings (the workers do, through core.session) or replaying them (jobs.py).
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from cagecap.core.errors import CagecapError, SessionError
from cagecap.core.rig import Rig, dump_rig
from cagecap.core.session import SESSION_FORMAT, SESSION_VERSION, SessionReader
from cagecap.server.schemas import check_session_name
from cagecap.server.takes import read_capture_report, reserve_capture_report


def session_path(root: Path, name: str) -> Path:
    """The folder of session ``name`` under ``root``; refuses names that would leave it."""
    try:
        check_session_name(name)
    except ValueError as exc:
        raise SessionError(f"session name {name!r} {exc}") from exc
    path = (root / name).resolve()
    if path.parent != root.resolve():
        raise SessionError(f"session name {name!r} leaves the sessions folder")
    return path


def _folder_bytes(path: Path) -> int:
    total = 0
    for dirpath, _, files in os.walk(path):
        for f in files:
            try:
                total += os.stat(os.path.join(dirpath, f)).st_size
            except OSError:
                continue
    return total


def summarise(path: Path) -> dict:
    """One recording: cameras, fps, frame range, frames and missing (dropped) frames per camera."""
    out: dict = {"name": path.name, "path": str(path), "modified_ns": int(path.stat().st_mtime_ns)}
    try:
        reader = SessionReader(path)
        cams = {}
        lo, hi = None, None
        for take in reader.cameras():
            n = int(take.frames.size)
            first = int(take.frames.min()) if n else None
            last = int(take.frames.max()) if n else None
            missing = (last - first + 1 - n) if n and first is not None and last is not None else 0
            cams[take.id] = {"frames": n, "first": first, "last": last, "missing": missing,
                             "images": take.has_images, "blobs": take.has_blobs()}
            if n:
                lo = first if lo is None else min(lo, first)  # type: ignore[type-var]
                hi = last if hi is None else max(hi, last)  # type: ignore[type-var]
        out.update({"ok": True, "rig": reader.rig.name, "fps": reader.fps, "cameras": cams,
                    "first_frame": lo, "last_frame": hi,
                    "duration_s": ((hi - lo + 1) / reader.fps) if lo is not None and hi is not None else 0.0})
    except CagecapError as exc:
        out.update({"ok": False, "error": str(exc)})
    cap = read_capture_report(path)
    if cap is not None and "complete" in cap:  # capture.json v2: the take's own account (server/takes.py)
        out["complete"] = bool(cap["complete"])
        out["reason"] = cap.get("reason")
        out["balanced"] = cap.get("balanced")
    else:
        out["complete"] = None  # no account of the take (older or foreign session)
    out["bytes"] = _folder_bytes(path)
    return out


def list_sessions(root: Path) -> list[dict]:
    """Every recording under ``root`` (sub-folders with a session.json), newest first, summarised."""
    if not root.is_dir():
        return []
    found = [p for p in root.iterdir() if p.is_dir() and (p / "session.json").is_file()]
    found.sort(key=lambda p: p.stat().st_mtime_ns, reverse=True)
    return [summarise(p) for p in found]


def prepare_session(path: Path, rig: Rig, cameras: Sequence[str],
                    detector_overrides: Mapping[str, Mapping[str, Any]] | None = None) -> None:
    """Create a session folder's session.json and rig.yaml (the rig as used, with live detector
    changes applied); each worker then writes its own ``<camera>/`` folder into it."""
    if path.exists() and any(path.iterdir()):
        raise SessionError(f"{path}: exists and is not empty; choose another session name")
    overrides = detector_overrides or {}
    used = rig.with_cameras([replace(c, detector={**dict(c.detector), **dict(overrides.get(c.id, {}))})
                             for c in rig.cameras])
    path.mkdir(parents=True, exist_ok=True)
    (path / "rig.yaml").write_text(dump_rig(used))
    meta = {"format": SESSION_FORMAT, "version": SESSION_VERSION, "fps": float(rig.fps), "cameras": list(cameras),
            "rig": "rig.yaml"}
    (path / "session.json").write_text(json.dumps(meta, indent=2) + "\n")
    reserve_capture_report(path, rig.sync.mode, cameras, "cagecap serve")
