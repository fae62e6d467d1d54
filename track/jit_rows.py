"""Compiled markers.csv rows (numba): a frame's rows written as ASCII into a byte buffer in one call.

Formatting floats from Python costs about a microsecond per value (a frame of 59 markers, 8 fields
each, is a few hundred microseconds of a replay's per-frame budget); here a fixed-point value is
written digit by digit.  The text is exactly Python's ``f"{round(x, d):.{d}f}"`` of the numpy-rounded
value: ``v = rint(x * 10^d)`` is what ``np.round`` computes before dividing by 10^d, a double that
close to ``v / 10^d`` prints as ``v``'s digits, and the sign is the rounded value's (so ``-0.000``
stays ``-0.000``).  Loaded with the tracker's other kernels (track.kernels).

markers.trc's cells (:func:`trc_cells`) are written the same way, 5 decimals.

Not here: which rows (track.outputs.MarkerRecording), the TRC's layout (track.trc).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_COMMA, _NL, _MINUS, _DOT, _ZERO, _TAB = 44, 10, 45, 46, 48, 9


@njit(cache=True, nogil=True)
def _uint(out: np.ndarray, pos: int, v: int, width: int) -> int:
    """Decimal digits of ``v`` >= 0, zero-padded to ``width``; returns the next position."""
    n = 1
    t = v
    while t >= 10:
        t //= 10
        n += 1
    if n < width:
        for _ in range(width - n):
            out[pos] = _ZERO
            pos += 1
    end = pos + n
    for k in range(n):
        out[end - 1 - k] = _ZERO + v % 10
        v //= 10
    return end


@njit(cache=True, nogil=True)
def _fixed(out: np.ndarray, pos: int, v: int, neg: bool, decimals: int, scale: int) -> int:
    """``v / scale`` (v >= 0, scale = 10^decimals) with ``decimals`` digits, '-' first when ``neg``."""
    if neg:
        out[pos] = _MINUS
        pos += 1
    pos = _uint(out, pos, v // scale, 1)
    out[pos] = _DOT
    pos += 1
    return _uint(out, pos, v % scale, decimals)


@njit(cache=True, nogil=True)
def _rounded(x: float, scale: float, limit: float) -> tuple[int, bool, bool]:
    """x -> (|rint(x * scale)|, sign bit of the rounded value, representable) as np.round does it."""
    v = np.rint(x * scale)
    if not (abs(v) < limit):  # NaN, inf or beyond the digits budgeted for a row
        return 0, False, False
    return int(abs(v)), math.copysign(1.0, v) < 0, True


@njit(cache=True, nogil=True)
def csv_rows(frame: int, lab: np.ndarray, lab_off: np.ndarray, xyz: np.ndarray, res: np.ndarray,
             ncam: np.ndarray, flags: np.ndarray, out: np.ndarray) -> int:
    """K rows ``frame,label,x,y,z,residual,cameras,flags\n`` into ``out`` (uint8, at least 140 bytes a
    row plus the labels); returns the bytes written, or -1 when a value cannot be written here (not
    finite, 10^12 mm or more, a negative count: the caller formats those rows in Python).

    ``lab`` the K labels' ASCII bytes back to back, row k's at ``lab[lab_off[k]:lab_off[k + 1]]``;
    ``xyz`` (K, 3) mm (3 decimals), ``res`` (K,) mm (4 decimals); ``ncam``, ``flags`` (K,) int64.
    """
    if frame < 0:
        return -1
    pos = 0
    for r in range(xyz.shape[0]):
        if ncam[r] < 0 or flags[r] < 0:
            return -1
        pos = _uint(out, pos, frame, 1)
        out[pos] = _COMMA
        pos += 1
        for b in range(lab_off[r], lab_off[r + 1]):
            out[pos] = lab[b]
            pos += 1
        for j in range(3):
            v, neg, ok = _rounded(xyz[r, j], 1000.0, 1e15)
            if not ok:
                return -1
            out[pos] = _COMMA
            pos = _fixed(out, pos + 1, v, neg, 3, 1000)
        v, neg, ok = _rounded(res[r], 10000.0, 1e16)
        if not ok:
            return -1
        out[pos] = _COMMA
        pos = _fixed(out, pos + 1, v, neg, 4, 10000)
        out[pos] = _COMMA
        pos = _uint(out, pos + 1, ncam[r], 1)
        out[pos] = _COMMA
        pos = _uint(out, pos + 1, flags[r], 1)
        out[pos] = _NL
        pos += 1
    return pos


@njit(cache=True, nogil=True)
def select_rows(ids: np.ndarray, xyz: np.ndarray, res: np.ndarray, cameras: np.ndarray, flags: np.ndarray,
                predicted: int, bridged: int, mask_cameras: int) -> tuple:
    """A tracker frame's rows: the K markers that are measured or bridged (flag ``predicted`` unset, or
    ``bridged`` set), ordered by id -> (ids int64, xyz (R, 3), residual (R,), camera counts int64, C3D
    camera mask uint8 (bit c = camera c < ``mask_cameras``), interpolated = bridged (bool), flags int64).

    ``ids`` (K,) int64, ``xyz`` (K, 3) mm, ``res`` (K,) mm, ``cameras`` (C, K) bool, ``flags`` (K,) uint8:
    what track.outputs.MarkerRecording.add is given from a frame, in one call instead of about 30."""
    K = ids.shape[0]
    keep = np.empty(K, np.int64)
    n = 0
    for k in range(K):
        if (flags[k] & predicted) == 0 or (flags[k] & bridged) != 0:
            keep[n] = k
            n += 1
    keep = keep[:n]
    for j in range(1, n):  # the tracker's ids come in order: sorted only when they do not
        if ids[keep[j]] < ids[keep[j - 1]]:
            keep = keep[np.argsort(ids[keep], kind="mergesort")]
            break
    C = cameras.shape[0]
    o_ids, o_xyz, o_res = np.empty(n, np.int64), np.empty((n, 3)), np.empty(n)
    o_ncam, o_mask = np.empty(n, np.int64), np.empty(n, np.uint8)
    o_interp, o_flags = np.empty(n, np.bool_), np.empty(n, np.int64)
    for j in range(n):
        k = keep[j]
        o_ids[j] = ids[k]
        o_xyz[j, 0], o_xyz[j, 1], o_xyz[j, 2] = xyz[k, 0], xyz[k, 1], xyz[k, 2]
        o_res[j] = res[k]
        cnt, bits = 0, 0
        for c in range(C):
            if cameras[c, k]:
                cnt += 1
                if c < mask_cameras:
                    bits |= 1 << c
        o_ncam[j], o_mask[j] = cnt, bits
        o_interp[j] = (flags[k] & bridged) != 0
        o_flags[j] = flags[k]
    return o_ids, o_xyz, o_res, o_ncam, o_mask, o_interp, o_flags


@njit(cache=True, nogil=True)
def trc_cells(table: np.ndarray, out: np.ndarray, ends: np.ndarray) -> int:
    """The marker cells of markers.trc's rows: (F, N) mm -> per row, for each value ``x`` the text of
    ``np.round(x, 5)`` with 5 decimals and a tab, a lone tab where ``x`` is NaN or infinite; into ``out``
    (uint8, 21 bytes a value), row k ending at ``ends[k]``; returns the bytes written, or -1 when a value
    is 10^12 mm or more (the caller formats in Python)."""
    pos = 0
    for k in range(table.shape[0]):
        for j in range(table.shape[1]):
            x = table[k, j]
            if math.isfinite(x):
                v, neg, ok = _rounded(x, 100000.0, 1e17)
                if not ok:
                    return -1
                pos = _fixed(out, pos, v, neg, 5, 100000)
            out[pos] = _TAB
            pos += 1
        ends[k] = pos
    return pos
