"""The session's video frame store: raw frames in Matroska, ``<cam>/video.mkv`` (docs/formats.md).

Why this container: uncompressed frames cost one ``writev`` each (no encoding), Matroska has
64-bit sizes (no 1/4 GB limit as in AVI), and it is a streaming format: the Segment has an
*unknown* size and every frame is a self-contained Cluster, so a file cut anywhere is still a valid
video up to its last complete Cluster (FFmpeg, and so OpenCV, read it), and a restarted writer
continues the same file by appending Clusters.

Layout (element ids in hex; every size is an 8-byte EBML vint so a header can be built once)::

    EBML 1A45DFA3 {DocType "matroska"}
    Segment 18538067 (unknown size) {
      Info 1549A966 {TimestampScale 2AD7B1 = 1000 (us), Duration 4489 (0 until closed), MuxingApp, WritingApp}
      Tracks 1654AE6B {TrackEntry AE {TrackNumber 1, TrackType 1 (video), DefaultDuration (the frame period),
                       CodecID "V_UNCOMPRESSED",
                       Video E0 {PixelWidth, PixelHeight, ColourSpace: "Y800" | "Y1\\0\\x10" | "BGR\\x18"}}}
      Void EC (64 bytes reserved: the SeekHead 114D9B74 to the Cues once closed)
      Cluster 1F43B675 {Timestamp E7 (us: the frame's index in the file x 1e6 / fps),
                        Void EC {"cgcp", frame int64 LE, timestamp_ns int64 LE},
                        SimpleBlock A3 {track 0x81, 0 (int16), flags 0x80 (key), the pixels}}
      Cluster ... one per frame, in frames.csv order
      Cues 1C53BB6B (written at close, or by recovery after a crash: one CuePoint per Cluster; Info's
                     Duration and a SeekHead in the Void reserved after Tracks are patched then, so
                     OpenCV counts frames and seeks)
    }

The Void element (which readers skip) carries the frame number and host timestamp, so a frame
whose frames.csv row was lost with a killed process is recovered with its exact number and time.
Pixel layouts: 8-bit mono (``Y800``), 16-bit mono little-endian (``Y1\\0\\x10``, FFmpeg's GRAY16LE)
or 8-bit BGR (``BGR\\x18``, BGR24), rows top-down, no padding.

Crash safety: each frame is handed to the kernel with one ``os.writev`` (no user-space buffer), before
its frames.csv row; after ``kill -9`` the page cache holds every frame whose row exists.  A write
that fails (a full disk) is cut back with ``ftruncate``, so no torn Cluster is left behind.
:func:`scan_video` finds the complete Clusters; :class:`VideoStore` resumed on an existing file cuts
a torn last Cluster (or the Cues of a clean close) first.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from cagecap.core.errors import SessionError
from cagecap.core.lifecycle import Closing

VIDEO_NAME = "video.mkv"
DEFAULT_FPS = 100.0  # the Matroska frame period when the camera's rate is not given
_EBML, _SEGMENT, _INFO, _TRACKS, _CLUSTER = 0x1A45DFA3, 0x18538067, 0x1549A966, 0x1654AE6B, 0x1F43B675
_TRACK_ENTRY, _VIDEO, _CODEC_ID = 0xAE, 0xE0, 0x86
_WIDTH, _HEIGHT, _COLOUR_SPACE = 0xB0, 0xBA, 0x2EB524
_TIMESTAMP, _VOID, _SIMPLE_BLOCK = 0xE7, 0xEC, 0xA3
_SEEK_HEAD, _CUES, _DURATION = 0x114D9B74, 0x1C53BB6B, 0x4489
_RESERVED = 64  # bytes after Tracks: a Void, overwritten with a SeekHead to the Cues when a file is closed
_META_TAG = b"cgcp"
_META = struct.Struct("<4sqq")  # tag, frame, timestamp_ns
_BLOCK_HEAD = b"\x81\x00\x00\x80"  # track 1, relative timestamp 0, keyframe
_UNKNOWN_SIZE = b"\x01\xff\xff\xff\xff\xff\xff\xff"
_MAX_HEAD = 256  # bytes read per Cluster when scanning: its id, size, Timestamp, Void and block header


@dataclass(frozen=True)
class PixelLayout:
    """What one stored frame is: ``(height, width)`` or ``(height, width, 3)`` of ``dtype``."""

    width: int
    height: int
    channels: int  # 1 (mono) or 3 (BGR)
    bits: int      # 8 or 16 (16 only for mono)

    @property
    def colour_space(self) -> bytes:
        if self.channels == 3:
            return b"BGR\x18"
        return b"Y800" if self.bits == 8 else b"Y1\x00\x10"

    @property
    def dtype(self) -> np.dtype:
        return np.dtype(np.uint8 if self.bits == 8 else "<u2")

    @property
    def shape(self) -> tuple[int, ...]:
        return (self.height, self.width) if self.channels == 1 else (self.height, self.width, 3)

    @property
    def frame_bytes(self) -> int:
        return self.width * self.height * self.channels * self.bits // 8

    @staticmethod
    def of(image: np.ndarray) -> PixelLayout:
        """The layout of an 8/16-bit mono (H, W) or 8-bit BGR (H, W, 3) image; SessionError otherwise."""
        ok_mono = image.ndim == 2 and image.dtype in (np.uint8, np.uint16)
        ok_bgr = image.ndim == 3 and image.shape[2] == 3 and image.dtype == np.uint8
        if not (ok_mono or ok_bgr):
            raise SessionError(f"the video store holds 8/16-bit mono or 8-bit BGR frames, not {image.dtype} "
                               f"of shape {image.shape}")
        return PixelLayout(int(image.shape[1]), int(image.shape[0]), 1 if image.ndim == 2 else 3,
                           8 * image.dtype.itemsize)

    @staticmethod
    def from_colour_space(width: int, height: int, cs: bytes) -> PixelLayout | None:
        table = {b"Y800": (1, 8), b"Y1\x00\x10": (1, 16), b"BGR\x18": (3, 8)}
        return PixelLayout(width, height, *table[cs]) if cs in table else None


def _size(n: int) -> bytes:
    """An EBML data size as an 8-byte vint."""
    return ((1 << 56) | n).to_bytes(8, "big")


def _el(eid: int, payload: bytes) -> bytes:
    return eid.to_bytes((eid.bit_length() + 7) // 8, "big") + _size(len(payload)) + payload


def _uint(eid: int, value: int, width: int = 8) -> bytes:
    return _el(eid, value.to_bytes(width, "big"))


def file_header(layout: PixelLayout, period_us: int = 10_000) -> bytes:
    """EBML header, the open Segment, Info and Tracks of a video of ``layout`` at one frame per ``period_us``."""
    ebml = _el(_EBML, _uint(0x4286, 1, 1) + _uint(0x42F7, 1, 1) + _uint(0x42F2, 4, 1) + _uint(0x42F3, 8, 1)
               + _el(0x4282, b"matroska") + _uint(0x4287, 4, 1) + _uint(0x4285, 2, 1))
    # Duration 0 = unknown until close writes it (OpenCV counts frames and seeks from it)
    info = _el(_INFO, _uint(0x2AD7B1, 1000, 4) + _el(_DURATION, struct.pack(">d", 0.0)) + _el(0x4D80, b"cagecap")
               + _el(0x5741, b"cagecap"))
    video = _el(_VIDEO, _uint(_WIDTH, layout.width, 4) + _uint(_HEIGHT, layout.height, 4)
                + _el(_COLOUR_SPACE, layout.colour_space))
    entry = _el(_TRACK_ENTRY, _uint(0xD7, 1, 1) + _uint(0x73C5, 1, 8) + _uint(0x83, 1, 1) + _uint(0x9C, 0, 1)
                + _uint(0x23E383, 1000 * period_us) + _el(_CODEC_ID, b"V_UNCOMPRESSED") + video)  # DefaultDuration ns
    return ebml + _SEGMENT.to_bytes(4, "big") + _UNKNOWN_SIZE + info + _el(_TRACKS, entry) + _void(_RESERVED)


def _void(total: int) -> bytes:
    """A Void element of ``total`` bytes (at least 9)."""
    return _el(_VOID, bytes(total - 9))


def _seek_head(cues_at: int) -> bytes:
    """The reserved bytes pointing at the Cues ``cues_at`` bytes into the Segment's data."""
    seek = _el(0x4DBB, _el(0x53AB, _CUES.to_bytes(4, "big")) + _uint(0x53AC, cues_at))
    head = _el(_SEEK_HEAD, seek)
    return head + _void(_RESERVED - len(head))


def _cues(index: VideoIndex) -> bytes:
    """Cues: one CuePoint per frame (its Cluster's time and position), so players and OpenCV can seek."""
    points = [_el(0xBB, _uint(0xB3, int(t)) + _el(0xB7, _uint(0xF7, 1, 1) + _uint(0xF1, int(c) - index.segment)))
              for t, c in zip(index.times_us.tolist(), index.clusters.tolist())]
    return _el(_CUES, b"".join(points))


def cluster_head(time_us: int, frame: int, timestamp_ns: int, nbytes: int) -> bytes:
    """Everything of one frame's Cluster before its pixels (``nbytes`` of them)."""
    body = (_uint(_TIMESTAMP, time_us) + _el(_VOID, _META.pack(_META_TAG, frame, timestamp_ns))
            + bytes([_SIMPLE_BLOCK]) + _size(nbytes + len(_BLOCK_HEAD)) + _BLOCK_HEAD)
    return _CLUSTER.to_bytes(4, "big") + _size(len(body) + nbytes) + body


def _read_vint(buf: bytes, pos: int, keep_marker: bool) -> tuple[int, int]:
    """(value, next position) of the EBML vint at ``buf[pos]``; ValueError when cut or invalid."""
    if pos >= len(buf):
        raise ValueError("cut")
    first = buf[pos]
    length = 9 - first.bit_length() if first else 9
    if length > 8 or pos + length > len(buf):
        raise ValueError("invalid or cut vint")
    value = int.from_bytes(buf[pos:pos + length], "big")
    if not keep_marker:
        value &= (1 << (7 * length)) - 1
        if value == (1 << (7 * length)) - 1:
            value = -1  # unknown size
    return value, pos + length


def _children(buf: bytes, start: int, end: int) -> dict[int, tuple[int, int]]:
    """id -> (data start, data end) of the elements in ``buf[start:end]`` (first of each id)."""
    out: dict[int, tuple[int, int]] = {}
    pos = start
    while pos < end:
        eid, pos = _read_vint(buf, pos, True)
        size, pos = _read_vint(buf, pos, False)
        if size < 0 or pos + size > end:
            raise ValueError("element runs past its parent")
        out.setdefault(eid, (pos, pos + size))
        pos += size
    return out


@dataclass(frozen=True)
class VideoIndex:
    """The complete frames of a video.mkv: ``frames``, ``timestamps_ns``, ``offsets`` (N,) int64
    (byte offset of each frame's pixels), ``clusters`` and ``times_us`` (N,) int64 (each Cluster's
    offset and Matroska time), ``end`` (bytes up to the last complete Cluster), ``size`` (the file's
    size: ``size > end`` when a torn Cluster or the Cues of a closed file follow: ``trailer``),
    ``segment`` (where the Segment's data starts), ``reserved`` (where the SeekHead space is),
    ``duration_at`` (where Info's Duration float is, or -1)."""

    layout: PixelLayout
    frames: np.ndarray
    timestamps_ns: np.ndarray
    offsets: np.ndarray
    clusters: np.ndarray
    times_us: np.ndarray
    end: int
    size: int
    first_time_ns: int
    segment: int
    reserved: int
    trailer: bool
    duration_at: int


def scan_video(path: Path) -> VideoIndex | None:
    """Index a video.mkv written by :class:`VideoStore`; None when it is another program's video
    (readers then decode it with OpenCV).  A cut last Cluster (or anything after the last complete
    Cluster) is left out of the index: ``end`` says where the complete frames end."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(4096)
        parsed = _parse_header(head)
        if parsed is None:
            return None
        layout, pos, segment, reserved, duration_at = parsed
        cols: list[list[int]] = [[], [], [], [], []]  # frame, timestamp_ns, pixels at, Cluster at, time us
        while pos < size:
            f.seek(pos)
            cl = _parse_cluster(f.read(_MAX_HEAD), layout)
            if cl is None or pos + cl[0] > size:
                break  # a torn Cluster, or the Cues of a closed file: the end of the complete frames
            total, frame, ts, data, t_us = cl
            for col, v in zip(cols, (frame, ts, pos + data, pos, t_us)):
                col.append(v)
            pos += total
        trailer = False
        if pos < size:
            f.seek(pos)
            tail = f.read(16)
            try:
                eid, p = _read_vint(tail, 0, True)
                esize, p = _read_vint(tail, p, False)
                trailer = eid == _CUES and pos + p + esize == size
            except ValueError:
                pass
    arr = [np.asarray(c, np.int64) for c in cols]
    return VideoIndex(layout, arr[0], arr[1], arr[2], arr[3], arr[4], pos, size,
                      int(arr[1][0]) if arr[1].size else 0, segment, reserved, trailer, duration_at)


def _parse_header(head: bytes) -> tuple[PixelLayout, int, int, int, int] | None:
    """(layout, position of the first Cluster, of the Segment's data, of the reserved SeekHead space or -1,
    of Info's Duration float or -1) of a video this module wrote; None for any other file."""
    try:
        eid, p = _read_vint(head, 0, True)
        size, p = _read_vint(head, p, False)
        if eid != _EBML or size < 0:
            return None
        eid, p = _read_vint(head, p + size, True)
        size, pos = _read_vint(head, p, False)
        if eid != _SEGMENT:
            return None
        segment, tracks, reserved, info = pos, None, -1, None
        while pos < len(head):
            try:
                eid, p = _read_vint(head, pos, True)
                size, p = _read_vint(head, p, False)
            except ValueError:  # the file ends inside this element's id or size: no frame after it
                break
            if eid == _CLUSTER or size < 0 or p + size > len(head) or (tracks is not None and eid not in
                                                                       (_VOID, _SEEK_HEAD)):
                break
            if eid == _TRACKS:
                tracks = (p, p + size)
            elif eid == _INFO:
                info = (p, p + size)
            elif tracks is not None:
                reserved = pos if reserved < 0 else reserved
            pos = p + size
        if tracks is None:
            return None
        track = _children(head, *_children(head, *tracks)[_TRACK_ENTRY])
        video = _children(head, *track[_VIDEO])
        w = int.from_bytes(head[slice(*video[_WIDTH])], "big")
        h = int.from_bytes(head[slice(*video[_HEIGHT])], "big")
        layout = PixelLayout.from_colour_space(w, h, head[slice(*video[_COLOUR_SPACE])])
        codec = head[slice(*track[_CODEC_ID])]
        dur = _children(head, *info).get(_DURATION) if info is not None else None
    except (KeyError, ValueError):
        return None
    if codec != b"V_UNCOMPRESSED" or layout is None:
        return None
    return layout, pos, segment, reserved, dur[0] if dur is not None and dur[1] - dur[0] == 8 else -1


def _parse_cluster(chunk: bytes, layout: PixelLayout) -> tuple[int, int, int, int, int] | None:
    """The start of one frame's Cluster -> (its total bytes, frame, timestamp_ns, offset of the pixels
    from the Cluster's start, its time in us); None when it is not a complete Cluster head of this layout."""
    try:
        eid, p = _read_vint(chunk, 0, True)
        size, body = _read_vint(chunk, p, False)
        if eid != _CLUSTER or size < 0:
            return None
        meta, t_us = None, 0
        pos = body
        while True:
            eid, p = _read_vint(chunk, pos, True)
            esize, p = _read_vint(chunk, p, False)
            if eid == _SIMPLE_BLOCK:
                break
            if esize < 0 or p + esize > len(chunk):
                return None
            if eid == _VOID and esize == _META.size:
                meta = _META.unpack(chunk[p:p + esize])
            elif eid == _TIMESTAMP:
                t_us = int.from_bytes(chunk[p:p + esize], "big")
            pos = p + esize
    except ValueError:
        return None
    data = p + len(_BLOCK_HEAD)
    if meta is None or meta[0] != _META_TAG or esize != len(_BLOCK_HEAD) + layout.frame_bytes \
            or body + size != data + layout.frame_bytes:
        return None
    return body + size, int(meta[1]), int(meta[2]), data, t_us


class VideoStore(Closing):
    """Appends frames to one camera's video.mkv (creates it, or continues a resumed one).

    ``write(frame, timestamp_ns, image)`` returns once the frame is in the kernel (survives kill -9).
    A resumed file is first cut to its last complete Cluster (its SeekHead voided first, so it never
    points past the end); every later frame must have the same layout as the file's.  The file is
    opened on the first frame (its layout comes from the image).  ``close`` appends the Cues (an index
    for players and OpenCV's seeking) and only then points the SeekHead at them; a file without
    them (killed, or a full disk at close) reads the same, frame after frame.
    """

    def __init__(self, path: Path, fps: float = DEFAULT_FPS):
        self.path = path
        self.layout: PixelLayout | None = None
        self._fd = -1
        # Matroska time: the frame's index in the file x one period (uniform, so a player's or OpenCV's
        # frame index is the index in frames.csv; the capture times are frames.csv's and each Void's)
        self._period_us = max(1, int(round(1e6 / fps))) if fps > 0 else int(1e6 / DEFAULT_FPS)
        self._next_us = 0
        self.frames_written = 0
        self.resumed_frames = 0
        index = None
        if path.is_file() and path.stat().st_size:
            index = scan_video(path)
            if index is None and path.stat().st_size < len(file_header(PixelLayout(1, 1, 1, 8))):
                os.truncate(path, 0)  # killed while writing the header: no frame was in it
            elif index is None:
                raise SessionError(f"{path}: not a video this recorder wrote; cannot append to it")
            elif not index.frames.size:  # a header (maybe cut) and no complete frame: start the file afresh
                os.truncate(path, 0)
                index = None
        if index is not None:
            if index.reserved >= 0:
                _patch(path, index.reserved, _void(_RESERVED))  # no SeekHead to Cues about to be cut
            if index.duration_at >= 0:
                _patch(path, index.duration_at, struct.pack(">d", 0.0))  # unknown again while it grows
            if index.size > index.end:
                os.truncate(path, index.end)  # the Cues of a closed file, or a torn last Cluster (a crash drop)
            self.layout = index.layout
            self.resumed_frames = int(index.frames.size)
            if index.frames.size:
                steps = np.diff(index.times_us)
                self._period_us = int(steps[-1]) if steps.size else self._period_us  # the file's own
                self._next_us = int(index.times_us[-1]) + self._period_us
            self._fd = os.open(path, os.O_WRONLY | os.O_APPEND)

    def write(self, frame: int, timestamp_ns: int, image: np.ndarray) -> None:
        """Append one frame (an OSError such as ENOSPC leaves the file as it was before the frame)."""
        layout = PixelLayout.of(image)
        if self.layout is None:
            self.layout = layout
        elif layout != self.layout:
            raise SessionError(f"{self.path}: frame {frame} is {image.dtype} {image.shape}, the video holds "
                               f"{self.layout.dtype} {self.layout.shape}")
        if self._fd < 0:
            self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
            self._write_all([file_header(layout, self._period_us)], 0)
        t_us = self._next_us
        pixels = np.ascontiguousarray(image, dtype=layout.dtype)
        start = os.lseek(self._fd, 0, os.SEEK_END)
        self._write_all([cluster_head(t_us, int(frame), int(timestamp_ns), layout.frame_bytes),
                         pixels.data.cast("B")], start)
        self._next_us = t_us + self._period_us
        self.frames_written += 1

    def _write_all(self, parts: list[bytes | memoryview], start: int) -> None:
        total = sum(len(p) for p in parts)
        done = 0
        try:
            while done < total:
                done += os.writev(self._fd, _skip(parts, done))
        except OSError:
            if done:
                os.ftruncate(self._fd, start)  # never leave a torn Cluster (shrinking needs no space)
            raise

    def close(self) -> None:
        """Append the Cues and point the SeekHead at them (skipped on a full disk), then close."""
        if self._fd < 0:
            return
        try:
            finish_index(self.path, self._period_us)
        finally:
            os.close(self._fd)
            self._fd = -1


def finish_index(path: Path, period_us: int | None = None) -> bool:
    """Append the Cues to a file of complete frames that has none (a clean close, or a file a killed
    writer left, once recovery cut its torn tail), point the reserved SeekHead at them and set Info's
    Duration, so players and OpenCV can seek in it and count its frames -> True when it was written.

    Only for a file nobody is writing to.  ``period_us``: the frame period (default: the file's own
    last step).  A full disk leaves the file as it was (valid, frame after frame, without an index)."""
    index = scan_video(path)
    if index is None or not index.frames.size or index.size != index.end or index.reserved < 0:
        return False
    if period_us is None:
        steps = np.diff(index.times_us)
        period_us = int(steps[-1]) if steps.size else int(1e6 / DEFAULT_FPS)
    fd = os.open(path, os.O_WRONLY | os.O_APPEND)
    try:
        cues = _cues(index)
        try:
            done = 0
            while done < len(cues):
                done += os.write(fd, cues[done:])
        except OSError:
            os.ftruncate(fd, index.end)  # no torn Cues: the file stays as it was
            return False
        _patch(path, index.reserved, _seek_head(index.end - index.segment))
        if index.duration_at >= 0:
            _patch(path, index.duration_at, struct.pack(">d", float(index.times_us[-1] + period_us)))
    except OSError:  # e.g. the disk is full: the video stays valid without an index
        return False
    finally:
        os.close(fd)
    return True


def _patch(path: Path, at: int, data: bytes) -> None:
    """Overwrite ``len(data)`` bytes at ``at`` in place (not through the O_APPEND descriptor)."""
    with open(path, "r+b") as f:
        f.seek(at)
        f.write(data)


def _skip(parts: list[bytes | memoryview], n: int) -> list[bytes | memoryview]:
    """``parts`` without their first ``n`` bytes (the rest of a short writev)."""
    out: list[bytes | memoryview] = []
    for p in parts:
        if n >= len(p):
            n -= len(p)
            continue
        out.append(memoryview(p)[n:] if n else p)
        n = 0
    return out


class VideoFrames(Closing):
    """Reads frames of a video.mkv written by :class:`VideoStore` by frame number: one ``preadv`` per
    frame into a fresh array.  The file is opened per read, so no descriptor outlives a read (a
    deleted session frees its space at once, and a file cut later gives an error, not a crash);
    ``own`` is False for another program's video (read it with OpenCV)."""

    def __init__(self, path: Path):
        self.path = path
        self.index = scan_video(path)
        self._pos = {int(f): i for i, f in enumerate(self.index.frames)} if self.index is not None else {}

    @property
    def own(self) -> bool:
        return self.index is not None

    def has(self, frame: int) -> bool:
        return frame in self._pos

    def image(self, frame: int) -> np.ndarray:
        """The stored pixels of ``frame`` (SessionError if the video does not hold it)."""
        i = self._pos.get(int(frame))
        if i is None or self.index is None:
            raise SessionError(f"{self.path}: frame {frame} is not in the video")
        lay = self.index.layout
        out = np.empty(lay.shape, lay.dtype)
        try:
            fd = os.open(self.path, os.O_RDONLY)
            try:
                got = os.preadv(fd, [out.data.cast("B")], int(self.index.offsets[i]))
            finally:
                os.close(fd)
        except OSError as exc:
            raise SessionError(f"{self.path}: cannot read frame {frame}: {exc}") from exc
        if got != lay.frame_bytes:
            raise SessionError(f"{self.path}: frame {frame} is cut ({got} of {lay.frame_bytes} bytes)")
        return out

    def close(self) -> None:
        """Nothing stays open between reads; here for ``with``."""
