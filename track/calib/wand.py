"""The calibration wand and finding it among a frame's blobs.

A wand carries 2 or 3 markers on a straight line at known positions ``offsets_mm`` (first 0, last
the wand length).  With 3 markers the middle one must sit off-centre: the ratio of its image
distance to the near end over the end-to-end distance tells the two ends apart (perspective moves
that ratio by a few percent only, well below the gap to its mirror value).  With 2 markers the
ends look alike: :func:`find_wand` returns them in arbitrary order and the initialisation resolves
the order across cameras (epipolar consistency, then reprojection).

Detection works per camera on whole arrays: frames are grouped by blob count and every triple of
a group is scored at once (no Python object per blob).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from cagecap.core.errors import CalibrationError
from cagecap.core.geometry import CameraModel


@dataclass(frozen=True)
class WandSpec:
    """Marker positions along the wand, mm from one end, ascending (first 0)."""

    offsets_mm: tuple[float, ...]

    def __post_init__(self) -> None:
        off = self.offsets_mm
        if len(off) not in (2, 3):
            raise CalibrationError(f"a wand has 2 or 3 markers, got {len(off)}")
        if off[0] != 0 or any(b <= a for a, b in zip(off, off[1:])):
            raise CalibrationError(f"wand marker offsets {list(off)} must start at 0 and increase")
        if len(off) == 3 and abs(self.ratio - 0.5) < 0.08:
            raise CalibrationError(f"the middle marker at {off[1]:g} mm of {off[2]:g} mm is too close to the centre "
                                   "to tell the wand's ends apart; it must sit at most 42 % or at least 58 % along")

    @property
    def length_mm(self) -> float:
        return float(self.offsets_mm[-1])

    @property
    def markers(self) -> int:
        return len(self.offsets_mm)

    @property
    def ratio(self) -> float:
        """Middle marker's fractional position (3 markers)."""
        return float(self.offsets_mm[1] / self.offsets_mm[-1]) if len(self.offsets_mm) == 3 else 0.0

    @classmethod
    def from_args(cls, length_mm: float, markers: int = 3, middle_mm: float | None = None) -> WandSpec:
        if length_mm <= 0:
            raise CalibrationError(f"--wand-mm must be positive, got {length_mm:g}")
        if markers == 2:
            return cls((0.0, float(length_mm)))
        if markers != 3:
            raise CalibrationError(f"--markers must be 2 or 3, got {markers}")
        mid = 0.4 * length_mm if middle_mm is None else float(middle_mm)
        return cls((0.0, mid, float(length_mm)))


@dataclass(frozen=True)
class WandFinder:
    """Tolerances for recognising the wand in one image."""

    line_tol_px: float = 2.0        # middle marker's distance from the end-to-end line
    line_tol_rel: float = 0.015     # ... or this fraction of the wand's image length, whichever is larger
    ratio_tol: float = 0.07         # |measured - expected| middle-marker ratio
    min_length_px: float = 15.0     # ignore wands seen shorter than this (too far / end-on)
    max_blobs: int = 12             # frames with more blobs are skipped (ambiguous, and C(n, 3) grows)
    unique_margin: float = 0.5      # the best candidate's cost must be below this x the runner-up's


def find_wand(blobs_xy: list[np.ndarray], cam: CameraModel, spec: WandSpec,
              finder: WandFinder = WandFinder()) -> np.ndarray:
    """F frames of (n_f, 2) px blobs -> (F, M, 2) px raw wand marker positions (NaN: wand not found).

    For a 2-marker wand, a frame counts only when exactly 2 blobs are seen (order arbitrary).
    """
    F, M = len(blobs_xy), spec.markers
    out = np.full((F, M, 2), np.nan)
    counts = np.array([b.shape[0] for b in blobs_xy], dtype=np.int64)
    if M == 2:
        frames = np.flatnonzero(counts == 2)
        if frames.size:
            raw = np.stack([blobs_xy[f] for f in frames])                  # (G, 2, 2)
            und = cam.undistort_points(raw.reshape(-1, 2)).reshape(raw.shape)
            ok = np.linalg.norm(und[:, 1] - und[:, 0], axis=1) >= finder.min_length_px
            out[frames[ok]] = raw[ok]
        return out
    for n in range(3, finder.max_blobs + 1):
        frames = np.flatnonzero(counts == n)
        if frames.size == 0:
            continue
        raw = np.stack([blobs_xy[f] for f in frames])                      # (G, n, 2)
        und = cam.undistort_points(raw.reshape(-1, 2)).reshape(raw.shape)
        combos = np.array(list(itertools.combinations(range(n), 3)))        # (T, 3)
        order, cost = _score_triples(und[:, combos], spec.ratio, finder)    # (G, T, 3), (G, T)
        best = np.argmin(cost, axis=1)
        g = np.arange(frames.size)
        best_cost = cost[g, best]
        ok = np.isfinite(best_cost)
        if combos.shape[0] > 1:
            runner = np.partition(cost, 1, axis=1)[:, 1]
            ok &= ~(best_cost > finder.unique_margin * runner)
        idx = combos[best][g[:, None], order[g, best]]                      # (G, 3) blob index per marker
        for gi in np.flatnonzero(ok):
            out[frames[gi]] = raw[gi, idx[gi]]
    return out


def _score_triples(P: np.ndarray, rho: float, fd: WandFinder) -> tuple[np.ndarray, np.ndarray]:
    """(G, T, 3, 2) undistorted px triples -> marker order (G, T, 3) and cost (G, T), inf = not a wand."""
    # the middle marker is opposite the longest side
    d = np.stack([np.linalg.norm(P[..., 1, :] - P[..., 2, :], axis=-1),
                  np.linalg.norm(P[..., 0, :] - P[..., 2, :], axis=-1),
                  np.linalg.norm(P[..., 0, :] - P[..., 1, :], axis=-1)], axis=-1)   # side opposite vertex k
    mid = np.argmax(d, axis=-1)
    ends = np.array([[1, 2], [0, 2], [0, 1]])[mid]                                   # (G, T, 2)
    a = np.take_along_axis(P, ends[..., 0, None, None], axis=-2)[..., 0, :]
    b = np.take_along_axis(P, ends[..., 1, None, None], axis=-2)[..., 0, :]
    m = np.take_along_axis(P, mid[..., None, None], axis=-2)[..., 0, :]
    ab = b - a
    length = np.linalg.norm(ab, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        off_line = np.abs(ab[..., 0] * (m - a)[..., 1] - ab[..., 1] * (m - a)[..., 0]) / length
        r = np.linalg.norm(m - a, axis=-1) / length
    # r near rho: a is the 0-mm end; r near 1 - rho: b is
    flip = np.abs(r - (1 - rho)) < np.abs(r - rho)
    r_err = np.where(flip, np.abs(r - (1 - rho)), np.abs(r - rho))
    line_tol = np.maximum(fd.line_tol_px, fd.line_tol_rel * length)
    good = (length >= fd.min_length_px) & (off_line <= line_tol) & (r_err <= fd.ratio_tol)
    cost = np.where(good, off_line / line_tol + r_err / fd.ratio_tol, np.inf)
    first = np.where(flip, ends[..., 1], ends[..., 0])
    last = np.where(flip, ends[..., 0], ends[..., 1])
    return np.stack([first, mid, last], axis=-1), cost
