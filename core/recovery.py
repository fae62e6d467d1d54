"""Crash recovery and frame accounting of a recorded camera folder (``SESSION/<cam>/``).

A camera's recording is append-only.  A writer that was killed can leave, at the end of its files:

- a torn last line in ``frames.csv`` / ``blobs.csv`` / ``drops.csv`` (no newline): cut off, since the
  row was never complete (its frame is then recovered from its image, below, or counted);
- ``frames/NNNNNN.png.tmp``: an image that was being written; removed, its frame counted as a drop;
- ``frames/NNNNNN.png`` without its ``frames.csv`` row (killed between the image and the row):
  the image is decoded; a readable one is listed (``timestamp_ns`` from the file's mtime, extra
  columns -1/nan) and a row goes to ``recovered.csv`` saying so; an unreadable one is moved to
  ``recovered/`` with a row saying why;
- with the video store (``video.mkv``, core.video_store): a torn last frame (the file cut inside its
  Cluster) is cut off, and frames in the video without a row are listed with the frame number and
  ``timestamp_ns`` the video holds for them (extra columns -1), each with a ``recovered.csv`` row;
  then the index (Cues, Duration, SeekHead) that a clean close writes is added, so OpenCV and players
  count its frames and seek in it (not when a resumed recorder is about to append: it closes it later).

:func:`reconcile_camera` does that; a resumed :class:`core.session.CameraRecorder` runs it before
it appends, and the server runs it on sessions that were interrupted.

Accounting (:func:`account_camera`): every frame number of the take ``[first, last]`` is either in
``frames.csv`` (recorded) or dropped with a cause: ``drops.csv`` (``frame,cause``, written by the
worker before the row of the next recorded frame) names it, otherwise it lies before the camera's
first recorded frame (``startup_skew``: that camera's worker was not up yet) or after its last
(``stop_skew``), and anything else is ``unaccounted`` (a bug; the tests require 0).  So
``recorded + sum(drops) == triggered`` holds by construction, and ``unaccounted`` says whether it is honest.

``SESSION/capture.json``: :func:`reserve_capture_report` writes it at the start of a take as a
placeholder (``"complete": false, "reason": "interrupted ..."``) padded to ``RESERVED_BYTES``, so
that :func:`write_capture_report` fits the final report into space already allocated when the
disk filled up, and a take whose recorder died stays marked interrupted.  The final report
reconciles every camera and accounts it: triggered, recorded, drops by cause.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from cagecap.core.errors import SessionError
from cagecap.core.video_store import VIDEO_NAME, finish_index, scan_video

DROPS_CSV = "drops.csv"
DROPS_HEADER = "frame,cause"
RECOVERED_CSV = "recovered.csv"
RECOVERED_HEADER = "frame,action,reason"
CAPTURE_JSON = "capture.json"
RESERVED_BYTES = 64 * 1024  # capture.json's placeholder: the final report fits even on a full disk
# Recording drop causes in accounting order: the worker's own (acquire.drops), then the recording's.
RECORDING_CAUSES: tuple[str, ...] = ("device", "host", "detect", "network", "restart", "unreadable",
                                     "disk_full", "startup_skew", "stop_skew", "unaccounted")


def cut_torn_tail(path: Path) -> int:
    """Cut a last line without its newline (the writer died mid-row); returns the bytes cut."""
    if not path.is_file():
        return 0
    with open(path, "rb+") as f:
        f.seek(0, os.SEEK_END)
        size = f.tell()
        if size == 0:
            return 0
        back = min(size, 1 << 16)
        f.seek(size - back)
        tail = f.read(back)
        if tail.endswith(b"\n"):
            return 0
        nl = tail.rfind(b"\n")
        keep = size - back + nl + 1 if nl >= 0 else 0
        f.truncate(keep)
        return size - keep


def first_column_ints(path: Path) -> np.ndarray:
    """(N,) int64 of the first column of a csv with a header (rows that do not parse are an error)."""
    if not path.is_file():
        return np.zeros(0, np.int64)
    out: list[int] = []
    with open(path, "rb") as f:
        next(f, None)
        for lineno, line in enumerate(f, start=2):
            head = line.split(b",", 1)[0].strip()
            if not head:
                continue
            try:
                out.append(int(head))
            except ValueError as exc:
                raise SessionError(f"{path}: line {lineno}: frame {head[:20]!r} is not an integer") from exc
    return np.asarray(out, dtype=np.int64)


def read_drops(folder: Path) -> dict[int, str]:
    """``<cam>/drops.csv`` -> frame -> cause (the first cause named for a frame wins)."""
    path = folder / DROPS_CSV
    out: dict[int, str] = {}
    if not path.is_file():
        return out
    with open(path, "rb") as f:
        next(f, None)
        for line in f:
            parts = line.decode("ascii", "replace").strip().split(",")
            if len(parts) >= 2 and parts[0].lstrip("-").isdigit():
                out.setdefault(int(parts[0]), parts[1])
    return out


def stored_frames(folder: Path) -> set[int]:
    """Frame numbers whose image is stored in a camera folder: the PNG names in ``frames/``, or the
    complete frames of the store's ``video.mkv`` (empty for another program's video)."""
    if (folder / "frames").is_dir():
        return {int(p.stem) for p in (folder / "frames").glob("*.png") if p.stem.isdigit()}
    index = scan_video(folder / VIDEO_NAME) if (folder / VIDEO_NAME).is_file() else None
    return set(index.frames.tolist()) if index is not None else set()


def append_rows(path: Path, header: str, rows: Sequence[str]) -> None:
    """Append rows to a csv (header first when the file is new); flushed and fsynced."""
    if not rows:
        return
    new = not path.is_file() or path.stat().st_size == 0
    with open(path, "a") as f:
        if new:
            f.write(header + "\n")
        f.write("".join(r + "\n" for r in rows))
        f.flush()
        os.fsync(f.fileno())


@dataclass
class Reconciled:
    """What :func:`reconcile_camera` found: frames listed from their images, frames removed, bytes cut."""

    listed: list[int] = field(default_factory=list)
    damaged: list[int] = field(default_factory=list)
    torn_images: list[int] = field(default_factory=list)
    bytes_cut: int = 0

    @property
    def changed(self) -> bool:
        return bool(self.listed or self.damaged or self.torn_images or self.bytes_cut)


def reconcile_camera(folder: Path, n_extra_columns: int | None = None, *, index_video: bool = True) -> Reconciled:
    """Make ``folder`` (one camera of a session) consistent after a crash; see the module docstring.

    ``n_extra_columns``: columns after ``frame,timestamp_ns`` (read from the header when None).
    ``index_video``: give a video a killed writer left its Cues (False for a recorder about to append).
    """
    import cv2

    rec = Reconciled()
    frames_csv = folder / "frames.csv"
    if not frames_csv.is_file():
        return rec
    for name in ("frames.csv", "blobs.csv", DROPS_CSV, RECOVERED_CSV):
        rec.bytes_cut += cut_torn_tail(folder / name)
    if n_extra_columns is None:
        with open(frames_csv, "rb") as f:
            header = f.readline().decode("ascii", "replace").strip()
        n_extra_columns = max(0, len(header.split(",")) - 2) if header else 0
    img_dir = folder / "frames"
    if (folder / VIDEO_NAME).is_file() and not img_dir.is_dir():
        return _reconcile_video(folder, rec, n_extra_columns, index_video)
    if not img_dir.is_dir():
        return rec
    listed = set(first_column_ints(frames_csv).tolist())
    for tmp in sorted(img_dir.glob("*.png.tmp")):
        stem = tmp.name.split(".", 1)[0]
        tmp.unlink()
        if stem.isdigit():
            rec.torn_images.append(int(stem))
    rows, notes = [], []
    for png in sorted(img_dir.glob("*.png")):
        stem = png.stem
        if not stem.isdigit() or int(stem) in listed:
            continue
        frame = int(stem)
        img = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
        if img is None:
            dest = folder / "recovered"
            dest.mkdir(exist_ok=True)
            os.replace(png, dest / png.name)
            rec.damaged.append(frame)
            notes.append(f"{frame},moved to recovered/,image unreadable (writer killed while writing it)")
            continue
        ts = png.stat().st_mtime_ns
        rows.append((frame, ",".join([str(frame), str(ts)] + ["-1"] * n_extra_columns)))
        rec.listed.append(frame)
        notes.append(f"{frame},listed,image on disk without its frames.csv row (writer killed); "
                     "timestamp_ns is the file's mtime and its blobs may be incomplete")
    # the worker lists drops before the next frame's row: a torn image's frame is a drop of the crash
    known = read_drops(folder)
    drops = [f"{f},restart" for f in rec.torn_images if f not in listed and f not in known]
    append_rows(folder / DROPS_CSV, DROPS_HEADER, drops)
    append_rows(frames_csv, "", [r for _, r in sorted(rows)])
    append_rows(folder / RECOVERED_CSV, RECOVERED_HEADER, notes + [f"{f},removed,torn image (.png.tmp)"
                                                                   for f in rec.torn_images])
    return rec


def _reconcile_video(folder: Path, rec: Reconciled, n_extra_columns: int, index_video: bool) -> Reconciled:
    """reconcile_camera's part for ``<cam>/video.mkv``: cut a torn last frame, list frames without rows,
    then write the index (Cues) a clean close would have written."""
    path = folder / VIDEO_NAME
    index = scan_video(path)
    if index is None:
        return rec  # another program's video: nothing of ours to repair
    notes = []
    if index.size > index.end and not index.trailer:  # (a trailer is the index a clean close wrote: kept)
        with open(path, "r+b") as f:
            f.truncate(index.end)
        rec.bytes_cut += index.size - index.end
        notes.append(f"-1,cut,{index.size - index.end} bytes after the last complete frame of {VIDEO_NAME} "
                     "(writer killed while writing a frame)")
    listed = set(first_column_ints(folder / "frames.csv").tolist())
    rows = []
    for frame, ts in zip(index.frames.tolist(), index.timestamps_ns.tolist()):
        if frame not in listed:
            rows.append(",".join([str(frame), str(ts)] + ["-1"] * n_extra_columns))
            rec.listed.append(frame)
            notes.append(f"{frame},listed,frame in {VIDEO_NAME} without its frames.csv row (writer killed); "
                         "timestamp_ns from the video and its blobs may be incomplete")
    append_rows(folder / "frames.csv", "", rows)
    if index_video and not index.trailer and finish_index(path):  # no Cues (a killed writer): add them
        notes.append(f"-1,indexed,Cues written for the {index.frames.size} complete frames of {VIDEO_NAME}")
    append_rows(folder / RECOVERED_CSV, RECOVERED_HEADER, notes)
    return rec


def reconcile_session(path: Path, cameras: Sequence[str]) -> dict[str, Reconciled]:
    return {c: reconcile_camera(Path(path) / c) for c in cameras if (Path(path) / c / "frames.csv").is_file()}


@dataclass(frozen=True)
class CameraAccount:
    """One camera over the take ``[first, last]``: ``recorded + sum(drops.values()) == triggered``."""

    camera: str
    first: int
    last: int
    recorded: int
    drops: Mapping[str, int]

    @property
    def triggered(self) -> int:
        return max(0, self.last - self.first + 1)

    @property
    def balanced(self) -> bool:
        return self.recorded + sum(self.drops.values()) == self.triggered

    def as_dict(self) -> dict:
        return {"triggered": self.triggered, "recorded": self.recorded,
                "drops": {k: int(v) for k, v in self.drops.items() if v}, "first": self.first, "last": self.last,
                "balanced": self.balanced}


def account_camera(folder: Path, first: int, last: int, ended_by: str = "stop_skew") -> CameraAccount:
    """Classify every frame number in ``[first, last]`` of one camera (see the module docstring).

    ``ended_by``: the cause of the frames after the camera's last recorded one (``disk_full`` when
    its recording stopped there)."""
    rec = np.unique(first_column_ints(folder / "frames.csv"))
    in_take = rec[(rec >= first) & (rec <= last)]
    counts = dict.fromkeys(RECORDING_CAUSES, 0)
    own_first = int(in_take[0]) if in_take.size else last + 1
    own_last = int(in_take[-1]) if in_take.size else last
    counts["startup_skew"] = own_first - first
    counts[ended_by if ended_by in counts else "stop_skew"] += last - own_last if in_take.size else 0
    inner = own_last - own_first + 1 - in_take.size if in_take.size else 0
    named = read_drops(folder)
    recorded = set(in_take.tolist())
    for f, cause in named.items():
        if own_first < f < own_last and f not in recorded:
            key = cause if cause in counts else "unaccounted"
            counts[key] += 1
            inner -= 1
    counts["unaccounted"] += inner
    return CameraAccount(folder.name, first, last, int(in_take.size), counts)


def account_session(path: Path, cameras: Sequence[str], first: int | None = None, last: int | None = None,
                    ended_by: Mapping[str, str] | None = None) -> dict[str, CameraAccount]:
    """Per camera; the take defaults to the first..last frame any camera recorded."""
    sets = {c: first_column_ints(Path(path) / c / "frames.csv") for c in cameras}
    nonempty = [s for s in sets.values() if s.size]
    lo = first if first is not None else (int(min(s.min() for s in nonempty)) if nonempty else 0)
    hi = int(max(s.max() for s in nonempty)) if nonempty else -1
    if last is not None and (first is not None or last > hi):  # a given end; never cut a recorded frame off
        hi = last
    ends = ended_by or {}
    return {c: account_camera(Path(path) / c, lo, hi, ends.get(c, "stop_skew")) for c in cameras}


def _write_in_place(path: Path, text: str) -> None:
    """Overwrite ``path`` in its already allocated bytes (space-padded JSON) -- works on a full disk."""
    data = text.encode()
    with open(path, "r+b") as f:
        size = f.seek(0, os.SEEK_END)
        if len(data) > size:
            raise OSError(f"{path}: report of {len(data)} bytes does not fit the {size} reserved")
        f.seek(0)
        f.write(data + b" " * (size - len(data)))
        f.flush()
        os.fsync(f.fileno())


def reserve_capture_report(path: Path, sync: str, cameras: Sequence[str], written_by: str) -> None:
    """The placeholder capture.json of a take that has started (see the module docstring)."""
    report = {"format": "cagecap.capture", "version": 1, "sync": sync, "complete": False,
              "reason": "interrupted: the take was never stopped (recorder or server killed)",
              "cameras": {c: None for c in cameras}, "written_by": written_by}
    text = json.dumps(report, indent=2) + "\n"
    (path / CAPTURE_JSON).write_bytes(text.encode() + b" " * max(0, RESERVED_BYTES - len(text)))


def write_capture_report(path: Path, sync: str, cameras: Sequence[str], workers: Mapping[str, Mapping[str, Any]],
                         problems: Mapping[str, str], written_by: str, first: int | None = None,
                         last: int | None = None) -> dict[str, Any]:
    """Reconcile ``path``, account every camera and write capture.json; returns the report.

    ``workers``: per camera what its recording worker(s) said (frames, stream-side drops, exit
    code, error); ``problems``: per camera why its recording stopped early.  ``first``/``last``:
    the take's frame range when known (a trigger master's count), else what any camera recorded.
    """
    reconciled = reconcile_session(path, cameras)
    ended = {c: "disk_full" if "disk full" in msg else "stop_skew" for c, msg in problems.items()}
    accounts = account_session(path, cameras, first, last, ended_by=ended)
    cams: dict[str, Any] = {}
    for c in cameras:
        acc = accounts[c].as_dict()
        rec = reconciled.get(c)
        cams[c] = {**acc, "recording_error": problems.get(c, ""),
                   "recovered": {"listed": rec.listed, "damaged": rec.damaged, "torn": rec.torn_images} if rec else {},
                   "worker": dict(workers.get(c, {}))}
    reason = "; ".join(f"camera {c}: {m}" for c, m in problems.items()) or None
    report = {"format": "cagecap.capture", "version": 2, "sync": sync, "complete": reason is None,
              "reason": reason, "triggers": (accounts[cameras[0]].triggered if cameras else 0),
              "balanced": all(a.balanced for a in accounts.values()),
              "unaccounted": sum(a.drops.get("unaccounted", 0) for a in accounts.values()),
              "cameras": cams, "written_by": written_by}
    text = json.dumps(report, indent=2) + "\n"
    target = path / CAPTURE_JSON
    try:
        tmp = path / (CAPTURE_JSON + ".tmp")
        tmp.write_text(text)
        os.replace(tmp, target)
    except OSError:
        (path / (CAPTURE_JSON + ".tmp")).unlink(missing_ok=True)
        if target.is_file():
            _write_in_place(target, text)  # the disk is full: into the space reserved at the start
        else:
            raise
    return report


def read_capture_report(path: Path) -> dict[str, Any] | None:
    """capture.json of a session folder, or None (absent or unreadable)."""
    try:
        return dict(json.loads((path / CAPTURE_JSON).read_text()))
    except (OSError, ValueError, UnicodeDecodeError):
        return None
