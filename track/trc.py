"""markers.trc: the markers in OpenSim's TRC format (tab-separated text), written from markers.csv's rows.

Layout (every line tab-separated)::

    PathFileType  4  (X/Y/Z)  markers.trc
    DataRate  CameraRate  NumFrames  NumMarkers  Units  OrigDataRate  OrigDataStartFrame  OrigNumFrames
    100  100  F  M  mm  100  <first C3D frame>  F
    Frame#  Time  <label 1>  ""  ""  <label 2>  ""  ""  ...
    ""  ""  X1  Y1  Z1  X2  Y2  Z2 ...
    (empty line)
    <frame>  <time s>  x y z of every marker, mm, 5 decimals; empty fields where it is missing

Every cell, the last one too, is followed by a tab (as OpenSim writes TRC).

Frame numbers are those of markers.c3d (session frame + 1, as C3D counts from 1); Time is seconds
from the first frame.  Every frame from the first to the last is a row, also when no marker was
seen.  Marker columns are in order of first appearance in markers.csv.

Not here: the C3D (track.c3d); the CSV (track.outputs).
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
from cagecap.core.errors import SessionError
from cagecap.track import kernels

TRC_DECIMALS = 5


def read_markers_csv(path: str | Path) -> tuple[np.ndarray, list[str], np.ndarray]:
    """markers.csv -> (R,) frame, R labels, (R, 3) mm; SessionError naming the bad line."""
    path = Path(path)
    frames: list[int] = []
    labels: list[str] = []
    xyz: list[tuple[float, float, float]] = []
    try:
        with open(path, newline="") as fh:
            reader = csv.reader(fh)
            head = next(reader, None)
            if head is None or head[:5] != ["frame", "label", "x", "y", "z"]:
                raise SessionError(f"{path}: not a markers.csv (header {','.join(head or [])!r})")
            for n, row in enumerate(reader, start=2):
                if not row:
                    continue
                try:
                    frames.append(int(row[0]))
                    labels.append(row[1])
                    xyz.append((float(row[2]), float(row[3]), float(row[4])))
                except (ValueError, IndexError) as exc:
                    raise SessionError(f"{path}:{n}: bad row {','.join(row)!r}") from exc
    except OSError as exc:
        raise SessionError(f"{path}: cannot read: {exc.strerror}") from exc
    return np.asarray(frames, np.int64), labels, np.asarray(xyz, np.float64).reshape(-1, 3)


def write_trc(path: str | Path, fps: float, first_frame: int, last_frame: int, frames: np.ndarray,
              labels: list[str], xyz: np.ndarray) -> None:
    """Rows (R,) session frame, R labels, (R, 3) mm -> markers.trc for frames first..last."""
    path = Path(path)
    names = list(dict.fromkeys(labels))
    col = {lab: i for i, lab in enumerate(names)}
    F = max(0, int(last_frame) - int(first_frame) + 1)
    M = len(names)
    table = np.full((F, M, 3), np.nan)
    if len(labels):
        fi = np.asarray(frames, np.int64) - int(first_frame)
        if np.any((fi < 0) | (fi >= F)):
            raise SessionError(f"{path}: a row's frame lies outside {first_frame}..{last_frame}")
        table[fi, [col[lab] for lab in labels]] = xyz
    for bad in ("\t", "\n"):
        if any(bad in lab for lab in names):
            raise SessionError(f"{path}: a marker label contains a tab or newline")
    rate = f"{float(fps):g}"
    first_c3d = int(first_frame) + 1
    lines = [f"PathFileType\t4\t(X/Y/Z)\t{path.name}",
             "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
             f"{rate}\t{rate}\t{F}\t{M}\tmm\t{rate}\t{first_c3d}\t{F}",
             # every cell is followed by a tab, as OpenSim writes it: a reader that drops the empty
             # token after the last tab still sees the empty fields of a missing last marker
             "Frame#\tTime\t" + "".join(f"{n}\t\t\t" for n in names),
             "\t\t" + "".join(f"{a}{i + 1}\t" for i in range(M) for a in "XYZ"),
             ""]
    # each row by one formatting call: its template has "%.5f\t" for a present value and "\t" for a
    # missing one, made once per pattern of missing values (consecutive frames mostly share theirs)
    cell = f"%.{TRC_DECIMALS}f\t"
    times = np.arange(F) / float(fps)
    flat = table.reshape(F, 3 * M)
    ok = np.isfinite(flat)
    cells = _compiled_cells(flat, ok)
    body = []
    if cells is not None:
        text, ends = cells
        for k, (a, b) in enumerate(zip([0, *ends[:-1]], ends)):
            body.append(f"{first_c3d + k}\t{times[k]:.6f}\t{text[a:b]}")
    templates: dict[bytes, str] = {}
    for k in range(F if cells is None else 0):
        key = ok[k].tobytes()
        tpl = templates.get(key)
        if tpl is None:
            tpl = templates[key] = "".join([cell if v else "\t" for v in ok[k].tolist()])
        body.append(f"{first_c3d + k}\t{times[k]:.6f}\t" + tpl % tuple(flat[k][ok[k]].tolist()))
    try:
        path.write_text("\n".join(lines + body) + "\n")
    except OSError as exc:
        raise SessionError(f"{path}: cannot write: {exc.strerror}") from exc


def _compiled_cells(flat: np.ndarray, ok: np.ndarray) -> tuple[str, list[int]] | None:
    """The rows' marker cells by the compiled formatter (track.jit_rows.trc_cells) -> (text, each row's
    end in it), when the tracker's kernels are loaded and every value is its own rounding to 5 decimals
    (markers.csv's 3-decimal values are): then its digits are those "%.5f" prints.  None: Python formats."""
    if not kernels.ready() or not flat.size:
        return None
    vals = flat[ok]
    if not np.array_equal(np.round(vals, TRC_DECIMALS), vals):
        return None
    out = np.empty(flat.size * 21, np.uint8)
    ends = np.empty(flat.shape[0], np.int64)
    n = kernels.rows().trc_cells(np.ascontiguousarray(flat, np.float64), out, ends)
    return None if n < 0 else (out[:n].tobytes().decode("ascii"), ends.tolist())


def trc_from_csv(csv_path: str | Path, trc_path: str | Path, fps: float, first_frame: int | None = None,
                 last_frame: int | None = None) -> int:
    """markers.csv -> markers.trc (frames first..last; default: those of the rows); returns the frames."""
    frames, labels, xyz = read_markers_csv(csv_path)
    first = int(frames.min()) if first_frame is None and frames.size else int(first_frame or 0)
    last = int(frames.max()) if last_frame is None and frames.size else (
        int(last_frame) if last_frame is not None else first - 1)
    write_trc(trc_path, fps, first, last, frames, labels, xyz)
    return max(0, last - first + 1)


def export_trc(result: str | Path, out: str | Path | None = None, fps: float | None = None) -> Path:
    """A replay result folder (markers.csv + report.json) -> RESULT/markers.trc (or ``out``)."""
    result = Path(result)
    csv_path = result / "markers.csv"
    if not csv_path.is_file():
        raise SessionError(f"{result}: no markers.csv (is this the output folder of cagecap replay?)")
    first = last = None
    rep_path = result / "report.json"
    if rep_path.is_file():
        try:
            rep = json.loads(rep_path.read_text())
        except (OSError, ValueError) as exc:
            raise SessionError(f"{rep_path}: not readable JSON: {exc}") from exc
        fps = fps or rep.get("fps")
        frames = rep.get("frames") or {}
        first, last = frames.get("first"), frames.get("last")
    if not fps or not float(fps) > 0:
        raise SessionError(f"{result}: the frame rate is unknown (no report.json); give --fps")
    target = Path(out) if out else result / "markers.trc"
    trc_from_csv(csv_path, target, float(fps), first, last)
    return target
