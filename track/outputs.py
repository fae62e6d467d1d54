"""The replay/recording outputs (docs/architecture.md, fixed): markers.csv, markers.c3d, report.json.

- ``markers.csv``: header ``frame,label,x,y,z,residual,cameras``; one row per *reconstructed*
  marker per frame (predicted positions are not rows), ordered by frame then marker id; x, y, z in
  mm (3 decimals), residual in mm (RMS distance of the point to its observing rays, 4 decimals),
  cameras = how many cameras supported it.  Streamed while tracking.
- ``markers.c3d`` (ezc3d): one point per marker identity (labels), POINT:RATE = fps,
  POINT:UNITS = mm, float storage with POINT:SCALE = -(largest |coordinate| / 32000) so residuals
  keep sub-0.1 mm resolution (docs/dependencies.md), residual -1 where the marker is missing, header
  first frame = the session's first frame number.
- ``report.json``: per camera frames received and dropped by cause, frame counts and pipeline timings.

Not here: what is tracked (track.tracking), when to write (track.service).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from cagecap.core.errors import SessionError

CSV_HEADER = "frame,label,x,y,z,residual,cameras"
_C3D_INT_RANGE = 32000.0


class MarkerRecording:
    """Streams markers.csv and keeps what markers.c3d needs; ``close()`` writes the C3D."""

    def __init__(self, out_dir: str | Path, fps: float, label_prefix: str = "M",
                 first_frame: int | None = None, flush_every: int = 100):
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.fps = float(fps)
        self.prefix = label_prefix
        self.first_frame = first_frame
        self.last_frame: int | None = None
        self.flush_every = max(1, flush_every)
        self._n = 0
        try:
            self._csv = open(self.out / "markers.csv", "w", buffering=1 << 16)  # noqa: SIM115
        except OSError as exc:
            raise SessionError(f"{self.out}: cannot write markers.csv: {exc.strerror}") from exc
        self._csv.write(CSV_HEADER + "\n")
        self._frames: list[np.ndarray] = []
        self._ids: list[np.ndarray] = []
        self._xyz: list[np.ndarray] = []
        self._res: list[np.ndarray] = []
        self.closed = False
        self.names: dict[int, str] = {}  # id -> label overrides (model labels, track.fitting.hook)

    def label(self, ids: np.ndarray) -> list[str]:
        names, prefix = self.names, self.prefix
        return [names[i] if i in names else f"{prefix}{i:04d}" for i in ids.tolist()]

    def add(self, frame: int, ids: np.ndarray, xyz: np.ndarray, residual_mm: np.ndarray,
            n_cameras: np.ndarray) -> None:
        """One frame's reconstructed markers: (K,) ids, (K, 3) mm, (K,) mm, (K,) counts."""
        if self.first_frame is None:
            self.first_frame = int(frame)
        self.last_frame = int(frame) if self.last_frame is None else max(self.last_frame, int(frame))
        order = np.argsort(ids, kind="stable")
        ids, xyz, residual_mm, n_cameras = ids[order], xyz[order], residual_mm[order], n_cameras[order]
        if ids.size:
            # rows formatted from Python floats (several times faster than from numpy scalars; the
            # same text: both format the same rounded doubles)
            p = np.round(xyz, 3)
            rows = zip(self.label(ids), p[:, 0].tolist(), p[:, 1].tolist(), p[:, 2].tolist(),
                       np.round(residual_mm, 4).tolist(), np.asarray(n_cameras).astype(np.int64).tolist())
            fr = int(frame)
            self._csv.write("".join([f"{fr},{lab},{x:.3f},{y:.3f},{z:.3f},{r:.4f},{n}\n"
                                     for lab, x, y, z, r, n in rows]))
        self._frames.append(np.full(ids.size, int(frame), np.int64))
        self._ids.append(ids.astype(np.int64))
        self._xyz.append(np.asarray(xyz, np.float64))
        self._res.append(np.asarray(residual_mm, np.float64))
        self._n += 1
        if self._n % self.flush_every == 0:
            self._csv.flush()

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self._csv.close()
        write_c3d(self.out / "markers.c3d", self.fps, self.first_frame or 0,
                  self.last_frame if self.last_frame is not None else (self.first_frame or 0) - 1,
                  np.concatenate(self._frames) if self._frames else np.zeros(0, np.int64),
                  np.concatenate(self._ids) if self._ids else np.zeros(0, np.int64),
                  np.concatenate(self._xyz) if self._xyz else np.zeros((0, 3)),
                  np.concatenate(self._res) if self._res else np.zeros(0), self.prefix, self.names)

    def __enter__(self) -> MarkerRecording:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def write_c3d(path: str | Path, fps: float, first_frame: int, last_frame: int, frames: np.ndarray,
              ids: np.ndarray, xyz: np.ndarray, residual_mm: np.ndarray, prefix: str = "M",
              names: dict[int, str] | None = None) -> None:
    """Rows (R,) frame, (R,) id, (R, 3) mm, (R,) mm -> a C3D file, one point per id (sorted)."""
    import ezc3d

    uid = np.unique(ids)
    F = max(0, last_frame - first_frame + 1)
    P = uid.size
    pts = np.full((4, P, F), np.nan)
    pts[3] = 1.0
    res = np.full((1, P, F), -1.0)
    if ids.size:
        col = np.searchsorted(uid, ids)
        fi = frames - first_frame
        pts[:3, col, fi] = xyz.T
        res[0, col, fi] = residual_mm
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [float(fps)]
    c["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    names = names or {}
    c["parameters"]["POINT"]["LABELS"]["value"] = [names.get(int(i), f"{prefix}{int(i):04d}") for i in uid]
    c["parameters"]["POINT"]["DESCRIPTIONS"]["value"] = ["cagecap marker" for _ in uid]
    big = float(np.nanmax(np.abs(xyz))) if xyz.size else 1.0
    c["parameters"]["POINT"]["SCALE"]["value"] = [-max(big, 1.0) / _C3D_INT_RANGE]
    c["data"]["points"] = pts
    c["data"]["meta_points"] = {"residuals": res, "camera_masks": np.zeros((7, P, F), bool)}
    c["header"]["points"]["first_frame"] = int(first_frame)
    if F == 0:
        del c["data"]["rotations"]  # ezc3d divides by the frame count when checking rotations
    try:
        c.write(str(path))
    except (RuntimeError, OSError) as exc:
        raise SessionError(f"{path}: cannot write the C3D file: {exc}") from exc


def write_report(path: str | Path, report: dict[str, Any]) -> None:
    Path(path).write_text(json.dumps(_plain(report), indent=2, sort_keys=False) + "\n")


def timing_summary(samples_ms: np.ndarray) -> dict[str, float]:
    """(N,) ms -> {n, mean, p50, p99, max} (zeros when empty)."""
    a = np.asarray(samples_ms, dtype=np.float64)
    if a.size == 0:
        return {"n": 0, "mean": 0.0, "p50": 0.0, "p99": 0.0, "max": 0.0}
    return {"n": int(a.size), "mean": round(float(a.mean()), 4), "p50": round(float(np.percentile(a, 50)), 4),
            "p99": round(float(np.percentile(a, 99)), 4), "max": round(float(a.max()), 4)}


def _plain(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj
