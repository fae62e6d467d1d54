"""The recorded session folder (a fixed contract, see docs/architecture.md and docs/formats.md).

``SessionWriter`` writes it so that a killed process leaves every frame up to the last flush
readable: images are written to a temporary name and renamed, and a frame's row in frames.csv
is appended only after its image (and blobs) exist.  ``SessionReader`` opens any folder in the
format, also one written by another program, and tolerates a truncated last line.
"""

from __future__ import annotations

import errno
import io
import json
import os
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from cagecap.core.blobs import BLOB_CSV_HEADER, BLOB_DTYPE, BLOB_FIELDS, empty_blobs
from cagecap.core.errors import SessionError
from cagecap.core.lifecycle import Closing
from cagecap.core.recovery import (
    DROPS_CSV,
    DROPS_HEADER,
    RECORDING_CAUSES,
    Reconciled,
    first_column_ints,
    read_drops,
    reconcile_camera,
)
from cagecap.core.rig import Rig, dump_rig, load_rig
from cagecap.core.validation import read_text
from cagecap.core.video_store import DEFAULT_FPS, VIDEO_NAME, VideoFrames, VideoStore

SESSION_FORMAT = "cagecap.session"
SESSION_VERSION = 1
# Frame stores of a camera folder (docs/formats.md): raw frames in <cam>/video.mkv (core.video_store),
# or one PNG per frame in <cam>/frames/ (small files for sparse frames, ~100x the CPU per frame)
STORES: tuple[str, ...] = ("video", "png")
DEFAULT_STORE = "video"


def frame_name(frame: int) -> str:
    return f"{frame:06d}.png"


class CameraRecorder(Closing):
    """Appends one camera's frames, frames.csv rows, blobs.csv rows and drops.csv rows.

    Append-only: when the camera's folder already holds frames (a restarted worker), it is first
    reconciled (core.recovery) and then appended to; no file is ever truncated.  ``resume=False``
    starts the files afresh (SessionWriter with ``overwrite``).  A frame numbered at or below the
    last recorded one is refused (``skipped``), so a worker whose numbering restarted never
    overwrites a recorded image.  ``drop_totals`` given with each frame (the worker's counters by
    cause) name the frames missing before it in ``drops.csv`` (docs/formats.md).

    ``store``: where images go (``STORES``); a resumed folder keeps the store it already has.
    """

    def __init__(self, folder: Path, extra_columns: Sequence[str] = (), write_images: bool = True,
                 write_blobs: bool = True, flush_every: int = 1, resume: bool = True,
                 store: str = DEFAULT_STORE, fps: float | None = None):
        if store not in STORES:
            raise SessionError(f"unknown frame store {store!r} (choose one of {', '.join(STORES)})")
        self.folder = folder
        self.write_images = write_images
        self.write_blobs = write_blobs
        self.extra_columns = tuple(extra_columns)
        self.flush_every = max(1, int(flush_every))
        folder.mkdir(parents=True, exist_ok=True)
        if resume and (folder / "frames").is_dir():
            store = "png"  # a restarted worker continues the folder's own store
        elif resume and (folder / VIDEO_NAME).is_file():
            store = "video"
        self.store = store
        if write_images and store == "png":
            (folder / "frames").mkdir(exist_ok=True)
        header = ",".join(("frame", "timestamp_ns") + self.extra_columns)
        frames_path = folder / "frames.csv"
        self.recovered = Reconciled()
        self.last_frame: int | None = None
        self._known_drops: set[int] = set()
        self.resumed = resume and _has_rows(frames_path)
        if self.resumed:
            with open(frames_path, "rb") as f:
                existing = f.readline().decode("ascii", "replace").strip()
            if existing != header:
                raise SessionError(f"{frames_path}: header {existing!r} is not this recorder's {header!r}; "
                                   "cannot append to it")
            self.recovered = reconcile_camera(folder, len(self.extra_columns), index_video=False)
            listed = first_column_ints(frames_path)
            self.last_frame = int(listed.max()) if listed.size else None
            self._known_drops = set(read_drops(folder))
        self._frames = _open_csv(frames_path, header, append=self.resumed)
        self._blobs = None
        if write_blobs:
            self._blobs = _open_csv(folder / "blobs.csv", BLOB_CSV_HEADER,
                                    append=resume and _has_rows(folder / "blobs.csv"))
        self._drops = _open_csv(folder / DROPS_CSV, DROPS_HEADER, append=resume and _has_rows(folder / DROPS_CSV))
        self._video: VideoStore | None = None
        if write_images and store == "video":
            if not resume:
                (folder / VIDEO_NAME).unlink(missing_ok=True)
            # after reconcile_camera: appends to its frames; fps sets the video's nominal frame period
            self._video = VideoStore(folder / VIDEO_NAME, fps or DEFAULT_FPS)
        self._after_resume = self.resumed
        self._seen: dict[str, int] | None = None
        self._carry: dict[str, int] = {}
        self._pending = 0
        self.frames_written = 0
        self.skipped = 0
        self._flush()

    def write(self, frame: int, timestamp_ns: int, image: np.ndarray | None = None,
              blobs: np.ndarray | None = None, extra: Sequence[Any] = (),
              drop_totals: Mapping[str, int] | None = None) -> None:
        frame = int(frame)
        if self.last_frame is not None and frame <= self.last_frame:
            self.skipped += 1  # never overwrite a recorded frame (the numbering restarted)
            return
        gap = self._gap_causes(frame, drop_totals)
        try:
            if self._video is not None and image is not None and image.size:
                self._video.write(frame, timestamp_ns, image)
            elif self.write_images and image is not None and image.size:
                _write_png(self.folder / "frames" / frame_name(frame), image)
            if self._blobs is not None and blobs is not None and blobs.size:
                self._blobs.write(_blob_rows(frame, blobs))
            if gap:  # named before the row of the frame after them: a crash never leaves them unnamed
                self._drops.write("".join(f"{f},{c}\n" for f, c in gap))
                self._drops.flush()
            row = [str(frame), str(int(timestamp_ns))] + [_fmt(x) for x in extra]
            self._frames.write(",".join(row) + "\n")
            self._pending += 1
            if self._pending >= self.flush_every:
                self._flush()
        except OSError as exc:
            if exc.errno == errno.ENOSPC:
                raise SessionError(f"disk full on {self.folder} at frame {frame}; recording stopped, "
                                   f"{self.frames_written} frames before it are kept") from exc
            raise SessionError(f"{self.folder}: cannot write frame {frame}: {exc}") from exc
        self.last_frame = frame
        self.frames_written += 1

    def _gap_causes(self, frame: int, totals: Mapping[str, int] | None) -> list[tuple[int, str]]:
        """(frame, cause) for the frame numbers between the last recorded frame and ``frame``."""
        if totals is not None:
            if self._seen is None:
                self._seen = dict(totals)  # drops before the first recorded frame are start-up skew
            else:
                for k, v in totals.items():
                    self._carry[k] = self._carry.get(k, 0) + v - self._seen.get(k, 0)
                self._seen = dict(totals)
        last = self.last_frame
        if last is None or frame <= last + 1:
            self._after_resume = False
            return []
        missing = [f for f in range(last + 1, frame) if f not in self._known_drops]
        if self._after_resume:  # the worker was down (killed and restarted) for these
            self._after_resume = False
            return [(f, "restart") for f in missing]
        out = []
        for f in missing:  # the counters say why, in cause order; counted early ones wait for their gap
            cause = next((c for c in RECORDING_CAUSES if self._carry.get(c, 0) > 0), "unaccounted")
            if cause != "unaccounted":
                self._carry[cause] -= 1
            out.append((f, cause))
        return out

    def _flush(self) -> None:
        if self._blobs is not None:
            self._blobs.flush()
        self._drops.flush()
        self._frames.flush()
        self._pending = 0

    def close(self) -> None:
        if self._video is not None:
            self._video.close()
        for f in (self._blobs, self._drops, self._frames):
            if f is not None and not f.closed:
                try:
                    f.flush()
                    f.close()
                except OSError:  # disk full: what reached the disk is kept (a torn row is cut on reading)
                    try:
                        f.close()
                    except OSError:
                        pass


def _has_rows(path: Path) -> bool:
    """True when a csv holds more than its header line."""
    if not path.is_file():
        return False
    with open(path, "rb") as f:
        f.readline()
        return bool(f.read(1))


def _open_csv(path: Path, header: str, append: bool) -> Any:
    f = open(path, "a" if append else "w", buffering=1 << 16)  # noqa: SIM115 -- closed by the recorder
    if not append:
        f.write(header + "\n")
    return f


def _fmt(x: Any) -> str:
    if isinstance(x, float | np.floating):
        return repr(float(x))
    return str(x)


def _blob_rows(frame: int, blobs: np.ndarray) -> str:
    buf = io.StringIO()
    cols = np.column_stack([np.full(blobs.size, frame, dtype=np.float64)]
                           + [blobs[f].astype(np.float64) for f in BLOB_FIELDS])
    np.savetxt(buf, cols, fmt=["%d", "%.6f", "%.6f"] + ["%.6g"] * (len(BLOB_FIELDS) - 2), delimiter=",")
    return buf.getvalue()


def _write_png(path: Path, image: np.ndarray) -> None:
    import cv2

    # level 1 + Z_RLE: measured fastest and smallest on noisy and black-level IR frames (docs/cameras.md)
    ok, data = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 1,
                                            cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE])
    if not ok:
        raise SessionError(f"{path}: PNG encoding failed for an image of shape {image.shape}")
    tmp = path.with_suffix(".png.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data.tobytes())
    except OSError:
        tmp.unlink(missing_ok=True)  # a partial image (disk full) is never left behind
        raise
    os.replace(tmp, path)


class SessionWriter:
    """Context manager writing a session folder: session.json, rig.yaml, one folder per camera.

    ``store`` defaults to PNG here (generated sessions: synthetic frames compress, and other tools
    read PNGs); ``cagecap record`` and recording workers pass their own (``video`` by default)."""

    def __init__(self, path: str | Path, rig: Rig, cameras: Sequence[str] | None = None, *,
                 write_images: bool = True, write_blobs: bool = True,
                 extra_columns: Sequence[str] = (), flush_every: int = 1, overwrite: bool = False,
                 store: str = "png"):
        self.path = Path(path)
        self.rig = rig
        self.cameras = list(cameras) if cameras is not None else rig.camera_ids
        if self.path.exists() and any(self.path.iterdir()) and not overwrite:
            raise SessionError(f"{self.path}: folder exists and is not empty (choose another --out)")
        self.path.mkdir(parents=True, exist_ok=True)
        meta = {"format": SESSION_FORMAT, "version": SESSION_VERSION, "fps": float(rig.fps),
                "cameras": self.cameras, "rig": "rig.yaml"}
        (self.path / "rig.yaml").write_text(dump_rig(rig))
        (self.path / "session.json").write_text(json.dumps(meta, indent=2) + "\n")
        self.recorders = {c: CameraRecorder(self.path / c, extra_columns, write_images, write_blobs, flush_every,
                                            resume=False, store=store, fps=rig.fps)
                          for c in self.cameras}

    def write(self, camera: str, frame: int, timestamp_ns: int, image: np.ndarray | None = None,
              blobs: np.ndarray | None = None, extra: Sequence[Any] = ()) -> None:
        self.recorders[camera].write(frame, timestamp_ns, image, blobs, extra)

    def close(self) -> None:
        for r in self.recorders.values():
            r.close()

    def __enter__(self) -> SessionWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class CameraTake(Closing):
    """One camera's recorded frames: ``frames`` (N,) int64 and ``timestamps_ns`` (N,) int64, csv order."""

    id: str
    folder: Path
    frames: np.ndarray
    timestamps_ns: np.ndarray
    columns: dict[str, np.ndarray]

    def __post_init__(self) -> None:
        self._video: Any = None  # VideoFrames (the store's own video.mkv) or a cv2.VideoCapture (another video)
        self._video_pos = -1
        vids = sorted(self.folder.glob("video.*"))
        self.video_path = vids[0] if vids and not (self.folder / "frames").is_dir() else None

    @property
    def has_images(self) -> bool:
        return self.video_path is not None or (self.folder / "frames").is_dir()

    def image(self, frame: int) -> np.ndarray:
        """The frame's image as stored (8/16-bit mono HxW or colour HxWx3 BGR)."""
        import cv2

        if self.video_path is not None:
            if self._video is None and self.video_path.name == VIDEO_NAME:
                frames = VideoFrames(self.video_path)
                self._video = frames if frames.own else None
                if not frames.own:
                    frames.close()
            if isinstance(self._video, VideoFrames):
                return self._video.image(frame)  # by the frame number the video itself holds
            idx = int(np.searchsorted(self.frames, frame))
            if idx >= self.frames.size or self.frames[idx] != frame:
                raise SessionError(f"{self.folder}: frame {frame} is not in frames.csv")
            return self._video_frame(idx)
        path = self.folder / "frames" / frame_name(frame)
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise SessionError(f"{path}: missing or unreadable image")
        return img

    def _video_frame(self, idx: int) -> np.ndarray:
        """Frame ``idx`` (csv order) of another program's video, decoded by OpenCV (sequential reads are cheap)."""
        import cv2

        if self._video is None or idx != self._video_pos + 1:
            if self._video is None:
                self._video = cv2.VideoCapture(str(self.video_path))
            self._video.set(cv2.CAP_PROP_POS_FRAMES, idx)
        ok, img = self._video.read()
        if not ok:
            raise SessionError(f"{self.video_path}: cannot read video frame {idx}")
        self._video_pos = idx
        if img.ndim == 3 and np.array_equal(img[..., 0], img[..., 1]) and np.array_equal(img[..., 1], img[..., 2]):
            img = img[..., 0].copy()
        return img

    def has_blobs(self) -> bool:
        return (self.folder / "blobs.csv").is_file()

    def blobs(self) -> dict[int, np.ndarray]:
        """frame -> BLOB_DTYPE array (every frame of frames.csv has an entry, maybe empty)."""
        out = {int(f): empty_blobs() for f in self.frames}
        fr, arr = self.blob_rows()
        if fr.size == 0:
            return out
        cuts = np.flatnonzero(np.diff(fr)) + 1
        for chunk_f, chunk in zip(np.split(fr, cuts), np.split(arr, cuts)):
            out[int(chunk_f[0])] = chunk
        return out

    def blobs_path(self) -> Path:
        """This camera's blobs.csv; SessionError when it has none."""
        path = self.folder / "blobs.csv"
        if not path.is_file():
            raise SessionError(f"{path}: no blobs.csv for camera {self.id}")
        return path

    def blob_rows(self) -> tuple[np.ndarray, np.ndarray]:
        """blobs.csv as arrays: (R,) int64 frame numbers, ascending, and their (R,) BLOB_DTYPE rows
        (file order within a frame)."""
        path = self.blobs_path()
        header, data = _read_csv(path)
        fr, arr = blob_array(path, header, data)
        order = np.argsort(fr, kind="stable")
        return fr[order], arr[order]

    def close(self) -> None:
        if isinstance(self._video, VideoFrames):
            self._video.close()
        elif self._video is not None:
            self._video.release()
        self._video = None


def _read_csv(path: Path) -> tuple[list[str], np.ndarray]:
    """A numeric csv -> (header, (N, C) float64); drops a truncated last line (killed writer)."""
    header, body = csv_lines(path)
    return header, parse_csv_lines(path, header, body)


def csv_lines(path: Path) -> tuple[list[str], list[str]]:
    """A csv -> (header fields, its non-empty rows as text); a truncated last line (killed writer) dropped."""
    text = read_text(path, SessionError)
    lines = text.split("\n")
    if not lines or not lines[0].strip():
        raise SessionError(f"{path}: empty file (no header)")
    header = [h.strip() for h in lines[0].split(",")]
    body = lines[1:]
    if body and not text.endswith("\n"):
        body = body[:-1]  # the last row was being written when the process died
    return header, [ln for ln in body if ln.strip()]


def parse_csv_lines(path: Path, header: list[str], body: list[str]) -> np.ndarray:
    """Rows of :func:`csv_lines` (all or some) -> (N, C) float64; SessionError naming ``path``."""
    if not body:
        return np.zeros((0, len(header)))
    try:
        data = np.loadtxt(body, delimiter=",", ndmin=2, dtype=np.float64)
    except ValueError as exc:
        raise SessionError(f"{path}: malformed row ({exc})") from exc
    if data.shape[1] != len(header):
        raise SessionError(f"{path}: rows have {data.shape[1]} columns, header has {len(header)}")
    return data


def blob_array(path: Path, header: list[str], data: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """blobs.csv rows (header, (N, C) float64) -> (N,) int64 frames and their (N,) BLOB_DTYPE, in row order."""
    if "frame" not in header or "x" not in header or "y" not in header:
        raise SessionError(f"{path}: header must start with frame,x,y (got {','.join(header)})")
    fr = data[:, header.index("frame")].astype(np.int64)
    arr = np.zeros(data.shape[0], dtype=BLOB_DTYPE)
    for name in BLOB_FIELDS:
        if name in header:
            arr[name] = data[:, header.index(name)]
    if "radius" not in header and "area" in header:
        arr["radius"] = np.sqrt(arr["area"] / np.pi)
    return fr, arr


class SessionReader:
    """Opens a recorded session folder; ``camera(id)`` gives its :class:`CameraTake`."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        meta_path = self.path / "session.json"
        if not meta_path.is_file():
            raise SessionError(f"{self.path}: not a session folder (no session.json)")
        try:
            meta = json.loads(read_text(meta_path, SessionError))
        except json.JSONDecodeError as exc:
            raise SessionError(f"{meta_path}: not valid JSON: {exc}") from exc
        if meta.get("format") != SESSION_FORMAT:
            raise SessionError(f"{meta_path}: format is {meta.get('format')!r}, expected {SESSION_FORMAT!r}")
        if meta.get("version") != SESSION_VERSION:
            raise SessionError(f"{meta_path}: version {meta.get('version')!r} is not supported "
                               f"(this cagecap reads version {SESSION_VERSION})")
        self.meta = meta
        self.fps = float(meta["fps"])
        self.camera_ids: list[str] = list(meta["cameras"])
        self.rig = load_rig(self.path / meta.get("rig", "rig.yaml"), recorded=True)
        self._takes: dict[str, CameraTake] = {}

    def camera(self, cam_id: str) -> CameraTake:
        if cam_id not in self.camera_ids:
            raise SessionError(f"{self.path}: no camera {cam_id!r} (have: {', '.join(self.camera_ids)})")
        if cam_id not in self._takes:
            folder = self.path / cam_id
            header, data = _read_csv(folder / "frames.csv") if (folder / "frames.csv").is_file() else ([], None)
            if data is None:
                raise SessionError(f"{folder}: missing frames.csv")
            if header[:2] != ["frame", "timestamp_ns"]:
                raise SessionError(f"{folder / 'frames.csv'}: header must start with frame,timestamp_ns")
            frames = data[:, 0].astype(np.int64)
            # integers above 2^53 lose precision through float64; re-read the timestamp column exactly
            ts = _int_column(folder / "frames.csv", 1, frames.size)
            cols = {h: data[:, i] for i, h in enumerate(header) if i >= 2}
            self._takes[cam_id] = CameraTake(cam_id, folder, frames, ts, cols)
        return self._takes[cam_id]

    def cameras(self) -> Iterator[CameraTake]:
        for c in self.camera_ids:
            yield self.camera(c)

    def frame_range(self) -> tuple[int, int]:
        """(first, last) frame number over all cameras."""
        lo, hi = None, None
        for take in self.cameras():
            if take.frames.size:
                lo = int(take.frames.min()) if lo is None else min(lo, int(take.frames.min()))
                hi = int(take.frames.max()) if hi is None else max(hi, int(take.frames.max()))
        if lo is None or hi is None:
            raise SessionError(f"{self.path}: no frames recorded")
        return lo, hi


def _int_column(path: Path, col: int, n: int) -> np.ndarray:
    with open(path) as f:
        next(f)
        out = np.zeros(n, dtype=np.int64)
        for i, line in enumerate(f):
            if i >= n:
                break
            out[i] = int(line.split(",")[col])
    return out
