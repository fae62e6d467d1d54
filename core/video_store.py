"""The session's video frame store: raw frames in Matroska, ``<cam>/video.mkv`` (docs/formats.md).

Why this container: uncompressed frames cost one ``writev`` each (no encoding), Matroska has
64-bit sizes (no 1/4 GB limit as in AVI), and it is a streaming format: the Segment has an
*unknown* size and every frame is a self-contained Cluster, so a file cut anywhere is still a valid
video up to its last complete Cluster (FFmpeg, and so OpenCV, read it), and a restarted writer
continues the same file by appending Clusters.

Layout (element ids in hex; every size is an 8-byte EBML vint so a header can be built once)::

    EBML 1A45DFA3 {DocType "matroska"}
    Segment 18538067 (unknown size) {
      Info 1549A966 {TimestampScale 2AD7B1 = 1000 (us), MuxingApp, WritingApp "cagecap"}
      Tracks 1654AE6B {TrackEntry AE {TrackNumber 1, TrackType 1 (video), CodecID "V_UNCOMPRESSED",
                       Video E0 {PixelWidth, PixelHeight, ColourSpace: "Y800" | "Y1\\0\\x10" | "BGR\\x18"}}}
      Cluster 1F43B675 {Timestamp E7 (us since the first frame),
                        Void EC {"cgcp", frame int64 LE, timestamp_ns int64 LE},
                        SimpleBlock A3 {track 0x81, 0 (int16), flags 0x80 (key), the pixels}}
      Cluster ... one per frame, in frames.csv order
    }

The Void element (which readers skip) carries the frame number and host timestamp, so a frame
whose frames.csv row was lost with a killed process is recovered with its exact number and time.
Pixel layouts: 8-bit mono (``Y800``), 16-bit mono little-endian (``Y1\\0\\x10``, FFmpeg's GRAY16LE)
or 8-bit BGR (``BGR\\x18``, BGR24), rows top-down, no padding.

Crash safety: each frame is handed to the kernel with one ``os.writev`` (no user-space buffer), before
its frames.csv row; after ``kill -9`` the page cache holds every frame whose row exists.  A write
that fails (a full disk) is cut back with ``ftruncate``, so no torn Cluster is left behind.
:func:`scan_video` finds the complete Clusters; :class:`VideoStore` resumed on an existing file cuts
a torn last Cluster first.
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
_EBML, _SEGMENT, _INFO, _TRACKS, _CLUSTER = 0x1A45DFA3, 0x18538067, 0x1549A966, 0x1654AE6B, 0x1F43B675
_TRACK_ENTRY, _VIDEO, _CODEC_ID = 0xAE, 0xE0, 0x86
_WIDTH, _HEIGHT, _COLOUR_SPACE = 0xB0, 0xBA, 0x2EB524
_TIMESTAMP, _VOID, _SIMPLE_BLOCK = 0xE7, 0xEC, 0xA3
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


def file_header(layout: PixelLayout) -> bytes:
    """EBML header, the open Segment, Info and Tracks of a video of ``layout``."""
    ebml = _el(_EBML, _uint(0x4286, 1, 1) + _uint(0x42F7, 1, 1) + _uint(0x42F2, 4, 1) + _uint(0x42F3, 8, 1)
               + _el(0x4282, b"matroska") + _uint(0x4287, 4, 1) + _uint(0x4285, 2, 1))
    info = _el(_INFO, _uint(0x2AD7B1, 1000, 4) + _el(0x4D80, b"cagecap") + _el(0x5741, b"cagecap"))
    video = _el(_VIDEO, _uint(_WIDTH, layout.width, 4) + _uint(_HEIGHT, layout.height, 4)
                + _el(_COLOUR_SPACE, layout.colour_space))
    entry = _el(_TRACK_ENTRY, _uint(0xD7, 1, 1) + _uint(0x73C5, 1, 8) + _uint(0x83, 1, 1) + _uint(0x9C, 0, 1)
                + _el(_CODEC_ID, b"V_UNCOMPRESSED") + video)
    return ebml + _SEGMENT.to_bytes(4, "big") + _UNKNOWN_SIZE + info + _el(_TRACKS, entry)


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
    (byte offset of each frame's pixels), ``end`` (bytes up to the last complete Cluster),
    ``size`` (the file's size: ``size > end`` when a torn Cluster or other bytes follow)."""

    layout: PixelLayout
    frames: np.ndarray
    timestamps_ns: np.ndarray
    offsets: np.ndarray
    end: int
    size: int
    first_time_ns: int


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
        layout, pos = parsed
        frames, stamps, offsets = [], [], []
        while pos < size:
            f.seek(pos)
            cl = _parse_cluster(f.read(_MAX_HEAD), layout)
            if cl is None or pos + cl[0] > size:
                break  # a torn Cluster: the end of the complete frames
            total, frame, ts, data = cl
            frames.append(frame)
            stamps.append(ts)
            offsets.append(pos + data)
            pos += total
    ts_arr = np.asarray(stamps, np.int64)
    return VideoIndex(layout, np.asarray(frames, np.int64), ts_arr, np.asarray(offsets, np.int64), pos, size,
                      int(ts_arr[0]) if ts_arr.size else 0)


def _parse_header(head: bytes) -> tuple[PixelLayout, int] | None:
    """(layout, position of the first Cluster) of a video this module wrote; None for any other file."""
    try:
        eid, p = _read_vint(head, 0, True)
        size, p = _read_vint(head, p, False)
        if eid != _EBML or size < 0:
            return None
        eid, p = _read_vint(head, p + size, True)
        size, pos = _read_vint(head, p, False)
        if eid != _SEGMENT:
            return None
        tracks = None
        while tracks is None:
            eid, p = _read_vint(head, pos, True)
            size, p = _read_vint(head, p, False)
            if eid == _CLUSTER or size < 0 or p + size > len(head):
                return None
            if eid == _TRACKS:
                tracks = (p, p + size)
            pos = p + size
        track = _children(head, *_children(head, *tracks)[_TRACK_ENTRY])
        video = _children(head, *track[_VIDEO])
        w = int.from_bytes(head[slice(*video[_WIDTH])], "big")
        h = int.from_bytes(head[slice(*video[_HEIGHT])], "big")
        layout = PixelLayout.from_colour_space(w, h, head[slice(*video[_COLOUR_SPACE])])
        codec = head[slice(*track[_CODEC_ID])]
    except (KeyError, ValueError):
        return None
    if codec != b"V_UNCOMPRESSED" or layout is None:
        return None
    return layout, pos


def _parse_cluster(chunk: bytes, layout: PixelLayout) -> tuple[int, int, int, int] | None:
    """The start of one frame's Cluster -> (its total bytes, frame, timestamp_ns, offset of the pixels
    from the Cluster's start); None when it is not a complete Cluster head of this layout."""
    try:
        eid, p = _read_vint(chunk, 0, True)
        size, body = _read_vint(chunk, p, False)
        if eid != _CLUSTER or size < 0:
            return None
        meta = None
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
            pos = p + esize
    except ValueError:
        return None
    data = p + len(_BLOCK_HEAD)
    if meta is None or meta[0] != _META_TAG or esize != len(_BLOCK_HEAD) + layout.frame_bytes \
            or body + size != data + layout.frame_bytes:
        return None
    return body + size, int(meta[1]), int(meta[2]), data


class VideoStore(Closing):
    """Appends frames to one camera's video.mkv (creates it, or continues a resumed one).

    ``write(frame, timestamp_ns, image)`` returns once the frame is in the kernel (survives kill -9).
    A resumed file is first cut to its last complete Cluster; every later frame must have the same
    layout as the file's.  The file is opened on the first frame (its layout comes from the image).
    """

    def __init__(self, path: Path):
        self.path = path
        self.layout: PixelLayout | None = None
        self._fd = -1
        self._first_ns: int | None = None
        self._last_us = -1
        self.frames_written = 0
        self.resumed_frames = 0
        index = None
        if path.is_file() and path.stat().st_size:
            index = scan_video(path)
            if index is None and path.stat().st_size < len(file_header(PixelLayout(1, 1, 1, 8))):
                os.truncate(path, 0)  # killed while writing the header: no frame was in it
            elif index is None:
                raise SessionError(f"{path}: not a video this recorder wrote; cannot append to it")
        if index is not None:
            if index.size > index.end:
                os.truncate(path, index.end)  # a torn last Cluster: its frame has no row (a crash drop)
            self.layout = index.layout
            self.resumed_frames = int(index.frames.size)
            if index.frames.size:
                self._first_ns = index.first_time_ns
                self._last_us = max(0, int(index.timestamps_ns[-1] - index.first_time_ns) // 1000)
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
            self._write_all([file_header(layout)], 0)
        if self._first_ns is None:
            self._first_ns = int(timestamp_ns)
        # Matroska time: microseconds since the first frame, kept increasing (players need order; the
        # session's own clock is frames.csv)
        t_us = max(self._last_us + 1, (int(timestamp_ns) - self._first_ns) // 1000)
        pixels = np.ascontiguousarray(image, dtype=layout.dtype)
        start = os.lseek(self._fd, 0, os.SEEK_END)
        self._write_all([cluster_head(t_us, int(frame), int(timestamp_ns), layout.frame_bytes),
                         pixels.data.cast("B")], start)
        self._last_us = t_us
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
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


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
