"""What the dashboard sees: the JPEG preview with its blobs drawn, the scene and rig as JSON.

Pure functions from wire messages and rig objects to bytes and JSON-ready dicts, so that the
drawing and the JSON shapes are testable without a server. This module holds no state and talks
to no process; the control logic that fetches these messages lives in :mod:`cagecap.server.controller`.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
from cagecap.core import wire
from cagecap.core.errors import AcquisitionError
from cagecap.core.rig import Rig
from cagecap.server.state import SessionInfo


def rig_summary(rig: Rig) -> dict:
    """Rig facts the dashboard draws: camera centres and viewing directions (world mm), the volume."""
    cams = []
    for c in rig.cameras:
        d: dict[str, Any] = {"id": c.id, "backend": c.backend, "resolution": list(c.resolution)}
        if c.calibrated and c.calibration is not None:
            d["center_mm"] = np.round(c.calibration.center, 1).tolist()
            d["axis"] = np.round(c.calibration.R[2], 4).tolist()  # optical axis in world (row 3 of R)
        cams.append(d)
    vol = [list(rig.volume_mm[0]), list(rig.volume_mm[1])] if rig.volume_mm else None
    return {"name": rig.name, "path": rig.source_path, "fps": rig.fps, "sync": rig.sync.mode,
            "cameras": rig.camera_ids, "camera_info": cams, "volume_mm": vol}


def session_dict(s: SessionInfo | None) -> dict | None:
    """A session (or None) -> the JSON dict of ``/api/status``: name, record flag, start/stop ns, path."""
    if s is None:
        return None
    return {"name": s.name, "record": s.record, "started_ns": s.started_ns, "stopped_ns": s.stopped_ns,
            "path": s.path, "problems": list(s.problems)}


def draw_blobs(jpeg: bytes, blobs: np.ndarray, scale: float, quality: int = 80) -> bytes:
    """JPEG + (N,) BLOB_DTYPE in sensor px -> JPEG with a green circle per blob (scale: jpeg px / sensor px)."""
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise AcquisitionError("the worker's preview is not a decodable JPEG")
    if blobs.size:
        # sensor px (origin at the centre of the top-left pixel) -> preview px
        pts = np.stack([(blobs["x"] + 0.5) * scale - 0.5, (blobs["y"] + 0.5) * scale - 0.5], axis=1)
        radii = np.maximum(4.0, blobs["radius"].astype(np.float64) * scale * 2.0)
        for (x, y), r in zip(np.round(pts * 16).astype(np.int64), np.round(radii * 16).astype(np.int64)):
            cv2.circle(img, (int(x), int(y)), int(r), (40, 255, 40), 2, cv2.LINE_AA, shift=4)
    ok, out = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise AcquisitionError("cannot encode the preview JPEG")
    return out.tobytes()


def scene_to_json(msg: Any, desc: Any, age_s: float, pose: Any = None, rigid: Any = ()) -> dict:
    """A tracker :class:`wire.Frame3D` -> the dashboard's JSON: markers (K, 3) mm as lists, ids, labels,
    predicted flags; joints (J, 3) mm and bones [parent, child] when a skeleton pose comes with the
    frame (``joints``/``parents`` on the frame, or a separate pose message; joints without a fit are
    null); rigid bodies (wire.RigidBody of the same frame) as their origin and axis ends (100 mm)."""
    pts = np.asarray(getattr(msg, "xyz", getattr(msg, "points", np.zeros((0, 3)))), dtype=np.float64).reshape(-1, 3)
    ok = np.all(np.isfinite(pts), axis=1)
    ids = np.asarray(getattr(msg, "ids", np.arange(pts.shape[0]))).reshape(-1)
    if ids.size != pts.shape[0]:
        ids = np.arange(pts.shape[0])
    labels = list(getattr(msg, "labels", ()) or ())
    if len(labels) != pts.shape[0]:
        names = dict(getattr(desc, "markers", {}) or {})
        labels = [names.get(str(int(i)), "") for i in ids]
    flags = np.asarray(getattr(msg, "flags", np.zeros(pts.shape[0], np.uint8))).reshape(-1)
    predicted = (flags & wire.MARKER_PREDICTED) != 0 if flags.size == pts.shape[0] else np.zeros(pts.shape[0], bool)
    keep = np.flatnonzero(ok)
    out: dict[str, Any] = {
        "frame": int(getattr(msg, "frame", -1)), "age_s": round(age_s, 3),
        "markers": np.round(pts[keep], 1).tolist(), "ids": [int(ids[i]) for i in keep],
        "labels": [labels[i] for i in keep], "predicted": [bool(predicted[i]) for i in keep],
        "cameras_reported": int(getattr(msg, "cameras_reported", 0)),
    }
    src = msg if getattr(msg, "joints", None) is not None else pose
    joints = getattr(src, "joints", None) if src is not None else None
    if joints is not None:
        j = np.asarray(joints, dtype=np.float64).reshape(-1, 3)
        out["joints"] = [None if not np.all(np.isfinite(p)) else [round(float(v), 1) for v in p] for p in j]
        parents = getattr(src, "parents", None)
        if parents is None and desc is not None:
            parents = next((m.get("parents") for m in getattr(desc, "models", ()) if m.get("parents")), None)
        if parents is not None:
            out["bones"] = [[int(p), i] for i, p in enumerate(parents) if int(p) >= 0]
    bodies = []
    for rb in rigid or ():
        if not getattr(rb, "tracked", False) or getattr(rb, "frame", None) != out["frame"]:
            continue
        R = _quaternion_matrix(np.asarray(rb.quaternion, dtype=np.float64))
        o = np.asarray(rb.position, dtype=np.float64)
        bodies.append({"name": rb.name, "origin": np.round(o, 1).tolist(),
                       "axes": np.round(o + 100.0 * R.T, 1).tolist()})
    if bodies:
        out["rigid_bodies"] = bodies
    return out


def _quaternion_matrix(q: np.ndarray) -> np.ndarray:
    """(4,) unit quaternion (w, x, y, z) -> (3, 3) rotation."""
    w, x, y, z = q / max(float(np.linalg.norm(q)), 1e-12)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
