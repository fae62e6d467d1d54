"""markers.c3d written byte by byte to the C3D specification (Intel processor type, float storage).

Layout (512-byte blocks, 16-bit words, little endian):

- block 1, the header: word 1 = parameter block (2) and the key 0x50; word 2 = points per frame;
  word 3 = analog values per frame (0); words 4/5 = first/last frame (C3D counts from 1: the
  session's frame ``n`` is C3D frame ``n + 1``); word 6 = largest interpolation gap; words 7-8 =
  the scale factor, a float equal to POINT:SCALE (negative: the data are floats); word 9 = first
  data block; word 10 = analog samples per frame (0); words 11-12 = the frame rate, a float equal
  to POINT:RATE.
- blocks 2.., the parameters: groups POINT (USED, SCALE, RATE, DATA_START, FRAMES, UNITS, LABELS,
  DESCRIPTIONS, X_SCREEN, Y_SCREEN; past 255 points LABELS2, DESCRIPTIONS2, ...), ANALOG
  (USED = 0, RATE = 0), TRIAL (ACTUAL_START_FIELD / ACTUAL_END_FIELD, only when a frame number
  does not fit 16 bits) and MANUFACTURER.
- then the data: per frame, per point four float32 ``x, y, z, w``.  ``w`` holds a 16-bit integer
  as a float: its high byte is the camera mask (bit ``i`` set = rig camera ``i`` supported the
  point, cameras 0-6; the mask has room for seven), its low byte the residual in steps of
  ``|POINT:SCALE|`` (1..255 for a measured point; 0 = not measured in this frame but bridged or
  predicted).  ``w = -1`` (and x, y, z = 0) marks an invalid point: the marker is missing.

``|POINT:SCALE|`` is the larger of (largest |coordinate| / 32000), so that the data would also
fit the integer form, and (largest residual / 254), so that every residual is representable; a
residual then reads back within one step.

Not here: which markers exist (track.outputs.MarkerRecording collects them).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from cagecap.core.errors import SessionError

BLOCK = 512
PROCESSOR_INTEL = 84
MAX_MASK_CAMERAS = 7
MAX_DIM = 255  # a parameter's dimensions are bytes


@dataclass(frozen=True)
class C3DLimits:
    """The fixed numbers of the format that the writer chooses its scale from."""

    int_range: float = 32000.0      # |coordinate| / |scale| must fit an int16 for the integer form
    residual_steps: int = 254       # the largest residual is at most this many steps (of 255)
    min_scale_mm: float = 1.0 / 32000.0
    max_gap_frames: int = 0         # header word 6: cagecap bridges no gap in markers.c3d itself


LIMITS = C3DLimits()


def camera_mask_bits(cameras: np.ndarray) -> np.ndarray:
    """(K, C) bool contributing cameras (rig order) -> (K,) uint8 C3D camera mask (cameras 0-6)."""
    cams = np.asarray(cameras, bool)
    if cams.ndim != 2:
        raise ValueError(f"cameras must be (K, C) bool, got shape {cams.shape}")
    if cams.shape[1] == 0:
        return np.zeros(cams.shape[0], np.uint8)
    # bit i = camera i: the first byte of the little-endian packing of cameras 0-6 (one call a frame)
    return np.packbits(cams[:, :MAX_MASK_CAMERAS], axis=1, bitorder="little")[:, 0]


def choose_scale(xyz: np.ndarray, residual_mm: np.ndarray, limits: C3DLimits = LIMITS) -> float:
    """(R, 3) mm, (R,) mm -> the negative POINT:SCALE (float32-exact) for float storage."""
    big = float(np.max(np.abs(xyz))) if xyz.size else 0.0
    worst = float(np.max(residual_mm)) if residual_mm.size else 0.0
    mag = max(big / limits.int_range, worst / limits.residual_steps, limits.min_scale_mm)
    return float(np.float32(-mag))


def residual_word(residual_mm: np.ndarray, scale: float, interpolated: np.ndarray | None = None) -> np.ndarray:
    """(K,) mm -> (K,) residual byte: 1..255 steps of |scale| (measured), 0 where ``interpolated``."""
    steps = np.clip(np.rint(np.asarray(residual_mm, np.float64) / abs(scale)), 1, 255).astype(np.int64)
    if interpolated is not None:
        steps[np.asarray(interpolated, bool)] = 0
    return steps


# ------------------------------------------------------------------------------------------ parameters
def _param(name: str, group_id: int, kind: int, dims: tuple[int, ...], data: bytes, desc: str = "") -> bytes:
    """One parameter record (without the offset to the next record filled in: see _records)."""
    nb = name.encode("ascii")
    db = desc.encode("ascii")
    body = struct.pack("<bB", kind, len(dims)) + bytes(dims) + data + struct.pack("<B", len(db)) + db
    return struct.pack("<bb", len(nb), group_id) + nb + b"\0\0" + body


def _group(name: str, group_id: int, desc: str = "") -> bytes:
    nb = name.encode("ascii")
    db = desc.encode("ascii")
    return struct.pack("<bb", len(nb), -group_id) + nb + b"\0\0" + struct.pack("<B", len(db)) + db


def _records(records: list[bytes]) -> bytes:
    """Records -> the parameter section body: each record's offset word points to the next one; after
    the last comes a zero byte (a name of length 0), which ends the section for every reader."""
    out = bytearray()
    for rec in records:
        name_len = abs(struct.unpack_from("<b", rec, 0)[0])
        off_at = 2 + name_len
        nxt = len(rec) - off_at  # from the offset word itself to the first byte after the record
        rec = rec[:off_at] + struct.pack("<h", nxt) + rec[off_at + 2:]
        out += rec
    out += b"\0\0"
    return bytes(out)


def _i16(*vals: int) -> bytes:
    return struct.pack(f"<{len(vals)}h", *vals)


def _u16(*vals: int) -> bytes:
    return struct.pack(f"<{len(vals)}H", *vals)


def _f32(*vals: float) -> bytes:
    return struct.pack(f"<{len(vals)}f", *vals)


def _chars(name: str, gid: int, text: str, desc: str = "") -> bytes:
    b = text.encode("ascii", "replace")
    return _param(name, gid, -1, (len(b),), b, desc)


def _strings(name: str, gid: int, items: list[str], desc: str = "") -> bytes:
    """A (width, count) char array; every C3D reader pads with spaces."""
    enc = [s.encode("ascii", "replace") for s in items]
    width = max([len(b) for b in enc] + [1])
    if width > MAX_DIM or len(enc) > MAX_DIM:
        raise SessionError(f"C3D {name}: {len(enc)} names of up to {width} characters do not fit "
                           "the format's 255 x 255 parameter dimensions")
    data = b"".join(b.ljust(width) for b in enc)
    return _param(name, gid, -1, (width, len(enc)), data, desc)


def _chunked(name: str, gid: int, items: list[str], desc: str) -> list[bytes]:
    """LABELS, LABELS2, LABELS3 ...: a parameter dimension holds at most 255 names, so more points
    continue in numbered parameters (the first one then holds exactly 255)."""
    if not items:
        return [_param(name, gid, -1, (0, 0), b"", desc)]
    return [_strings(name if k == 0 else f"{name}{k + 1}", gid, items[i:i + MAX_DIM], desc)
            for k, i in enumerate(range(0, len(items), MAX_DIM))]


def _parameter_section(labels: list[str], scale: float, fps: float, data_start: int, n_frames: int,
                       first_c3d: int, last_c3d: int, software: str) -> bytes:
    P = len(labels)
    point, analog, trial, manu = 1, 2, 3, 4
    recs = [
        _group("POINT", point, "3D point data"),
        _param("USED", point, 2, (), _u16(P), "points per frame"),
        _param("SCALE", point, 4, (), _f32(scale), "negative: float data; |scale| = residual step (mm)"),
        _param("RATE", point, 4, (), _f32(fps), "frames per second"),
        _param("DATA_START", point, 2, (), _u16(data_start), "first block of the point data"),
        # FRAMES is an unsigned 16-bit count; longer takes say it again in TRIAL:ACTUAL_END_FIELD
        _param("FRAMES", point, 2, (), _u16(min(n_frames, 0xFFFF)), "frames in the file"),
        _chars("UNITS", point, "mm", "units of the coordinates and residuals"),
        *_chunked("LABELS", point, labels, "marker labels"),
        *_chunked("DESCRIPTIONS", point, ["cagecap marker"] * P, "marker descriptions"),
        _chars("X_SCREEN", point, "+X", "screen axes: Z up"),
        _chars("Y_SCREEN", point, "+Z", "screen axes: Z up"),
        _group("ANALOG", analog, "no analog channels"),
        _param("USED", analog, 2, (), _u16(0), "analog channels"),
        _param("RATE", analog, 4, (), _f32(0.0), "analog samples per second"),
        _group("MANUFACTURER", manu, "the writing program"),
        _chars("COMPANY", manu, "cagecap"),
        _chars("SOFTWARE", manu, software),
    ]
    if last_c3d > 0xFFFF:
        # frame numbers past 65535: two 16-bit words, low word first (the TRIAL convention)
        recs += [_group("TRIAL", trial, "frame numbers of the trial"),
                 _param("ACTUAL_START_FIELD", trial, 2, (2,), _u16(first_c3d & 0xFFFF, first_c3d >> 16)),
                 _param("ACTUAL_END_FIELD", trial, 2, (2,), _u16(last_c3d & 0xFFFF, last_c3d >> 16))]
    body = _records(recs)
    n_blocks = -(-(4 + len(body)) // BLOCK)
    head = struct.pack("<BBBB", 1, 0x50, n_blocks, PROCESSOR_INTEL)
    return (head + body).ljust(n_blocks * BLOCK, b"\0")


def _header(n_points: int, first_c3d: int, last_c3d: int, scale: float, data_start: int, fps: float) -> bytes:
    words = struct.pack("<BBHHHHH", 2, 0x50, n_points, 0, min(first_c3d, 0xFFFF), min(last_c3d, 0xFFFF),
                        LIMITS.max_gap_frames)
    words += _f32(scale) + _u16(data_start, 0) + _f32(fps)
    return words.ljust(BLOCK, b"\0")


# ------------------------------------------------------------------------------------------ file
def write_c3d(path: str | Path, fps: float, first_frame: int, last_frame: int, frames: np.ndarray,
              ids: np.ndarray, xyz: np.ndarray, residual_mm: np.ndarray, prefix: str = "M",
              names: dict[int, str] | None = None, masks: np.ndarray | None = None,
              interpolated: np.ndarray | None = None, software: str = "cagecap") -> float:
    """Rows -> a C3D file with one point per id (sorted); returns the POINT:SCALE written.

    Rows: (R,) session frame, (R,) marker id, (R, 3) mm, (R,) residual mm, (R,) uint8 camera mask
    (:func:`camera_mask_bits`; None = no camera known), (R,) bool interpolated (residual 0).
    Frames ``first_frame..last_frame`` (session numbers) are all written; a marker without a row in
    a frame is invalid there (residual -1).
    """
    names = names or {}
    ids = np.asarray(ids, np.int64)
    uid = np.unique(ids)
    F = max(0, int(last_frame) - int(first_frame) + 1)
    P = int(uid.size)
    if P > 0xFFFF:
        raise SessionError(f"{path}: {P} markers do not fit a C3D file")
    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    residual_mm = np.asarray(residual_mm, np.float64).reshape(-1)
    finite = np.all(np.isfinite(xyz), axis=1) & np.isfinite(residual_mm)
    scale = choose_scale(xyz[finite], residual_mm[finite])
    data = np.zeros((F, P, 4), "<f4")
    data[:, :, 3] = -1.0
    if ids.size:
        col = np.searchsorted(uid, ids)
        fi = np.asarray(frames, np.int64) - int(first_frame)
        if np.any((fi < 0) | (fi >= F)):
            raise SessionError(f"{path}: a row's frame lies outside {first_frame}..{last_frame}")
        res = residual_word(residual_mm, scale, interpolated)
        mask = np.zeros(ids.size, np.int64) if masks is None else np.asarray(masks, np.int64) & 0x7F
        word = (mask << 8) | res
        ok = finite
        data[fi[ok], col[ok], :3] = xyz[ok]
        data[fi[ok], col[ok], 3] = word[ok]
    first_c3d = int(first_frame) + 1
    last_c3d = first_c3d + F - 1
    labels = [names.get(int(i), f"{prefix}{int(i):04d}") for i in uid]
    # the parameter section's size depends on DATA_START only through its value: build it twice
    params = _parameter_section(labels, scale, float(fps), 0, F, first_c3d, last_c3d, software)
    data_start = 2 + len(params) // BLOCK
    params = _parameter_section(labels, scale, float(fps), data_start, F, first_c3d, last_c3d, software)
    payload = data.tobytes()
    pad = (-len(payload)) % BLOCK
    try:
        with open(path, "wb") as fh:
            fh.write(_header(P, first_c3d, last_c3d, scale, data_start, float(fps)))
            fh.write(params)
            fh.write(payload)
            fh.write(b"\0" * pad)
    except OSError as exc:
        raise SessionError(f"{path}: cannot write the C3D file: {exc.strerror}") from exc
    return scale
