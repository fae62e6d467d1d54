"""The replay/recording outputs (fixed contract, docs/formats.md): markers.csv, markers.c3d,
markers.trc, report.json.

- ``markers.csv``: header ``frame,label,x,y,z,residual,cameras,flags``; one row per *reconstructed*
  (or bridged) marker per frame (predicted positions are not rows), ordered by frame then marker id;
  x, y, z in mm (3 decimals), residual in mm (RMS distance of the point to its observing rays, 4
  decimals; 0 on a bridged row), cameras = how many cameras supported it, flags = the marker's
  MARKER_* bits (core.wire; 65 = predicted + bridged: interpolated).  Streamed while tracking.
- ``markers.c3d`` (track.c3d, written to the C3D specification): one point per marker identity,
  POINT:RATE = fps, POINT:UNITS = mm, float storage; the 4th word of every point holds the camera
  mask (cameras 0-6 of the rig) and the residual in steps of |POINT:SCALE|; residual -1 where the
  marker is missing and 0 where a row is marked ``interpolated`` (bridged or predicted, not
  measured); C3D frame = session frame + 1.
- ``markers.trc`` (track.trc): the same markers in OpenSim's TRC format, written from markers.csv.
- ``report.json``: per camera frames received and dropped by cause, frame counts and pipeline timings.

Not here: what is tracked (track.tracking), when to write (track.service).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from cagecap.core.errors import SessionError
from cagecap.core.validation import plain
from cagecap.core.wire import MARKER_BRIDGED, MARKER_PREDICTED
from cagecap.track import kernels
from cagecap.track.c3d import MAX_MASK_CAMERAS, camera_mask_bits, write_c3d

CSV_HEADER = "frame,label,x,y,z,residual,cameras,flags"


class MarkerRecording:
    """Streams markers.csv and keeps what markers.c3d needs; ``close()`` writes the C3D and the TRC."""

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
        self._frames: list[tuple[int, int]] = []  # (frame, rows) per add
        self._ids: list[np.ndarray] = []
        self._xyz: list[np.ndarray] = []
        self._res: list[np.ndarray] = []
        self._mask: list[np.ndarray] = []
        self._interp: list[np.ndarray] = []
        self.write_trc = True
        self.closed = False
        self.names: dict[int, str] = {}  # id -> label overrides (model labels, track.fitting.hook)
        self._labels: dict[int, str] = {}  # id -> its label, made once (ids are never reused)
        self._labels_of = (id(self.names), 0)

    def label(self, ids: np.ndarray) -> list[str]:
        """(K,) ids -> their labels (``names`` first, else the prefix and the id), each made once."""
        names, cache = self.names, self._labels
        if self._labels_of != (id(names), len(names)):  # names replaced (a model's labels): made again
            cache.clear()
            self._labels_of = (id(names), len(names))
        keys = ids.tolist()
        try:
            return [cache[i] for i in keys]
        except KeyError:
            for i in keys:
                if i not in cache:
                    cache[i] = names[i] if i in names else f"{self.prefix}{i:04d}"
            return [cache[i] for i in keys]

    def add_frame(self, frame: int, ids: np.ndarray, xyz: np.ndarray, residual_mm: np.ndarray,
                  cameras: np.ndarray, flags: np.ndarray) -> None:
        """A tracker frame of K markers: its measured and bridged ones are rows (predicted ones are not;
        bridged ones are marked interpolated).  (K,) ids, (K, 3) mm, (K,) residual mm, (C, K) bool
        contributing cameras, (K,) MARKER_* flags.  Once the tracker's kernels are loaded the selection,
        the order by id, the camera counts and masks are one compiled call (track.jit_rows)."""
        if kernels.ready():
            rows = kernels.rows().select_rows(
                np.ascontiguousarray(ids, np.int64), np.ascontiguousarray(xyz, np.float64),
                np.ascontiguousarray(residual_mm, np.float64), np.ascontiguousarray(cameras, np.bool_),
                np.ascontiguousarray(flags, np.uint8), MARKER_PREDICTED, MARKER_BRIDGED, MAX_MASK_CAMERAS)
            self._append(int(frame), *rows)
            return
        bridged = (flags & MARKER_BRIDGED) != 0
        m = ((flags & MARKER_PREDICTED) == 0) | bridged
        self.add(frame, ids[m], xyz[m], residual_mm[m], cameras.sum(axis=0)[m], cameras=cameras[:, m].T,
                 interpolated=bridged[m], flags=flags[m])

    def add(self, frame: int, ids: np.ndarray, xyz: np.ndarray, residual_mm: np.ndarray,
            n_cameras: np.ndarray, cameras: np.ndarray | None = None,
            interpolated: np.ndarray | None = None, flags: np.ndarray | None = None) -> None:
        """One frame's markers: (K,) ids, (K, 3) mm, (K,) residual mm, (K,) camera counts.

        ``cameras`` (K, C) bool: which rig cameras supported each marker (the C3D camera mask;
        None = not known).  ``interpolated`` (K,) bool: rows whose position was not measured in this
        frame (bridged across a gap, predicted); C3D writes them with residual 0, as the format
        marks processed points.  ``flags`` (K,) the MARKER_* bits for the csv (0 when None).
        """
        order = np.argsort(ids, kind="stable")
        ids, xyz, residual_mm, n_cameras = ids[order], xyz[order], residual_mm[order], n_cameras[order]
        mask = (np.zeros(ids.size, np.uint8) if cameras is None
                else camera_mask_bits(np.asarray(cameras, bool)[order]))
        interp = (np.zeros(ids.size, bool) if interpolated is None
                  else np.asarray(interpolated, bool).reshape(ids.size)[order])
        fl = np.zeros(ids.size, np.int64) if flags is None else np.asarray(flags).astype(np.int64)[order]
        self._append(int(frame), ids.astype(np.int64), np.asarray(xyz, np.float64),
                     np.asarray(residual_mm, np.float64), np.asarray(n_cameras).astype(np.int64), mask, interp, fl)

    def _append(self, frame: int, ids: np.ndarray, xyz: np.ndarray, residual_mm: np.ndarray, n_cameras: np.ndarray,
                mask: np.ndarray, interp: np.ndarray, flags: np.ndarray) -> None:
        """One frame's rows in id order: (R,) int64 ids, (R, 3) float64 mm, (R,) float64 mm, (R,) int64 counts,
        (R,) uint8 C3D camera masks, (R,) bool interpolated, (R,) int64 flags."""
        if self.first_frame is None:
            self.first_frame = frame
        self.last_frame = frame if self.last_frame is None else max(self.last_frame, frame)
        if ids.size:
            self._csv.write(csv_rows(frame, self.label(ids), xyz, residual_mm, n_cameras, flags))
        self._frames.append((frame, ids.size))  # repeated into rows at close
        self._ids.append(ids)
        self._xyz.append(xyz)
        self._res.append(residual_mm)
        self._mask.append(mask)
        self._interp.append(interp)
        self._n += 1
        if self._n % self.flush_every == 0:
            self._csv.flush()

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self._csv.close()
        first = self.first_frame or 0
        last = self.last_frame if self.last_frame is not None else first - 1

        def cat(parts: list[np.ndarray], empty: np.ndarray) -> np.ndarray:
            return np.concatenate(parts) if parts else empty

        fr = np.array(self._frames, np.int64).reshape(-1, 2)
        write_c3d(self.out / "markers.c3d", self.fps, first, last,
                  np.repeat(fr[:, 0], fr[:, 1]), cat(self._ids, np.zeros(0, np.int64)),
                  cat(self._xyz, np.zeros((0, 3))), cat(self._res, np.zeros(0)), self.prefix, self.names,
                  masks=cat(self._mask, np.zeros(0, np.uint8)), interpolated=cat(self._interp, np.zeros(0, bool)))
        if self.write_trc:  # markers.csv's rows, from memory: the rounded doubles its text reads back as
            from cagecap.track.trc import write_trc

            ids = cat(self._ids, np.zeros(0, np.int64))
            write_trc(self.out / "markers.trc", self.fps, first, last, np.repeat(fr[:, 0], fr[:, 1]), self.label(ids),
                      np.round(cat(self._xyz, np.zeros((0, 3))), 3))

    def __enter__(self) -> MarkerRecording:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def csv_rows(frame: int, labels: list[str], xyz: np.ndarray, residual_mm: np.ndarray, n_cameras: np.ndarray,
             flags: np.ndarray) -> str:
    """One frame's markers.csv rows: K labels, (K, 3) mm, (K,) mm, (K,) int64 counts and flags -> text.

    x, y, z to 3 decimals and the residual to 4, as Python formats the numpy-rounded doubles; written
    by the compiled kernel (track.jit_rows: one call instead of a microsecond per value) once the
    tracker's kernels are loaded, the same text either way."""
    if kernels.ready():
        text = "".join(labels)
        lab = np.frombuffer(text.encode("ascii", "replace"), np.uint8)
        if lab.size == len(text):  # ASCII labels (any other: the Python path)
            off = np.zeros(len(labels) + 1, np.int64)
            np.cumsum(np.fromiter(map(len, labels), np.int64, len(labels)), out=off[1:])
            out = np.empty(len(labels) * 140 + lab.size, np.uint8)
            n = kernels.rows().csv_rows(frame, lab, off, xyz, residual_mm, n_cameras, flags, out)
            if n >= 0:
                return out[:n].tobytes().decode("ascii")
    # from Python floats (several times faster than from numpy scalars; the same text)
    p = np.round(xyz, 3)
    rows = zip(labels, p[:, 0].tolist(), p[:, 1].tolist(), p[:, 2].tolist(), np.round(residual_mm, 4).tolist(),
               n_cameras.tolist(), flags.tolist())
    return "".join([f"{frame},{lab},{x:.3f},{y:.3f},{z:.3f},{r:.4f},{n},{g}\n" for lab, x, y, z, r, n, g in rows])


def write_report(path: str | Path, report: dict[str, Any]) -> None:
    Path(path).write_text(json.dumps(plain(report, nonfinite_as_none=True), indent=2, sort_keys=False) + "\n")


def timing_summary(samples_ms: np.ndarray) -> dict[str, float]:
    """(N,) ms -> {n, mean, p50, p99, max} (zeros when empty)."""
    a = np.asarray(samples_ms, dtype=np.float64)
    if a.size == 0:
        return {"n": 0, "mean": 0.0, "p50": 0.0, "p99": 0.0, "max": 0.0}
    return {"n": int(a.size), "mean": round(float(a.mean()), 4), "p50": round(float(np.percentile(a, 50)), 4),
            "p99": round(float(np.percentile(a, 99)), 4), "max": round(float(a.max()), 4)}
