"""Identity scoring of tracked frames against an :class:`~cagecap.synth.trajectories.IdentityTake`.

``track_take(take, cfg)`` runs the real tracker (track.tracking.Tracker) over the take's blobs and
returns the *final* frames (after the decision lag); ``score(take, frames)`` counts

- **mislinks**: a label that moves from one true marker to another (each move counts);
- **fragments**: a true marker that gets a new label (labels per marker - 1, summed), also per
  marker-minute; ``long_gap_fragments`` of them came right after a gap in every camera longer than the
  re-link window (``window_s``), where a new label is what the tracker promises;
- **recall**: of the (frame, marker) samples present, not glitched and seen by >= 2 cameras, the
  share a reported marker matched (within ``match_mm``);
- **RMS** (mm) of the matched measured markers against the truth, and the **floor**: the RMS of
  triangulating each marker from its own (true-correspondence) blobs with the same method.

Reported markers flagged predicted but not bridged take no part (a prediction is no claim about a
marker that is not there); bridged ones (interpolated across a glitch or short gap) count for
identity.  At a glitch a marker matches on its path or at the spike.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from cagecap.core.cameras import CameraSet
from cagecap.core.wire import MARKER_BRIDGED, MARKER_PREDICTED
from cagecap.synth.trajectories import IdentityTake
from cagecap.track.config import TrackerConfig
from cagecap.track.frame_blobs import FrameBlobs
from cagecap.track.reconstruct import triangulate_obs
from cagecap.track.tracking import Tracker, TrackFrame
from scipy.optimize import linear_sum_assignment


@dataclass(frozen=True)
class IdentityScore:
    mislinks: int
    fragments: int
    marker_minutes: float
    recall: float
    rms_mm: float
    floor_mm: float
    ghosts_per_frame: float
    n_ids: int
    long_gap_fragments: int = 0

    @property
    def fragments_per_marker_minute(self) -> float:
        return self.fragments / max(self.marker_minutes, 1e-9)

    @property
    def rms_ratio(self) -> float:
        return self.rms_mm / self.floor_mm if self.floor_mm > 0 else float("inf")


def track_take(take: IdentityTake, cfg: TrackerConfig | None = None) -> list[TrackFrame]:
    """The take's blobs through the tracker -> one final :class:`TrackFrame` per frame."""
    cfg = cfg or TrackerConfig()
    cams = CameraSet.from_models(take.cams, take.volume, cfg.volume_margin_mm)
    tr = Tracker(cams, cfg, fps=take.fps)
    out: list[TrackFrame] = []
    for f in range(take.n_frames):
        tr.step(FrameBlobs.from_px(cams, take.blobs[f]))
        out.extend(tr.pop_final())
    out.extend(tr.flush())
    return out


def noise_floor(take: IdentityTake, cfg: TrackerConfig | None = None) -> float:
    """RMS mm of each present, unglitched marker triangulated from its own blobs (>= 2 views)."""
    cfg = cfg or TrackerConfig()
    cams = CameraSet.from_models(take.cams, take.volume, cfg.volume_margin_mm)
    M, C = take.n_markers, cams.n
    errs = []
    for f in range(take.n_frames):
        x = np.full((C, M, 2), np.nan)
        mask = np.zeros((C, M), bool)
        for c in range(C):
            tid = take.blob_id[f][c]
            ok = tid >= 0
            x[c, tid[ok]] = cams.normalise(c, take.blobs[f][c][ok])
            mask[c, tid[ok]] = True
        use = (mask.sum(axis=0) >= 2) & take.present[f] & ~take.glitch[f]
        if use.any():
            X = triangulate_obs(cams, cfg, x[:, use], mask[:, use])
            errs.append(np.linalg.norm(X - take.seen[f, use], axis=1))
    e = np.concatenate(errs) if errs else np.zeros(0)
    return float(np.sqrt(np.mean(e * e))) if e.size else float("nan")


def _after_long_gap(present: np.ndarray, f: int, window: int) -> bool:
    """(F,) bool a marker present -> whether it was absent for more than ``window`` frames in a row just
    before frame ``f`` (within a few frames: a new label may take hold a frame or two after the return)."""
    run = longest = 0
    for p in present[max(0, f - window - 8):f]:
        run = 0 if p else run + 1
        longest = max(longest, run)
    return longest > window


def score(take: IdentityTake, frames: list[TrackFrame], match_mm: float = 12.0,
          floor_mm: float | None = None, window_s: float = 0.5) -> IdentityScore:
    """Final frames (one per take frame) -> :class:`IdentityScore`."""
    if len(frames) != take.n_frames:
        raise ValueError(f"{len(frames)} frames for a take of {take.n_frames}")
    seen2 = (take.vis.sum(axis=1) >= 2) & take.present & ~take.glitch  # (F, M)
    owner: dict[int, int] = {}
    labels: list[set[int]] = [set() for _ in range(take.n_markers)]
    mislinks = found = ghosts = long_gap = 0
    window = int(round(window_s * take.fps))
    errs: list[np.ndarray] = []
    for f, fr in enumerate(frames):
        use = ((fr.flags & MARKER_PREDICTED) == 0) | ((fr.flags & MARKER_BRIDGED) != 0)
        ids, xyz, measured = fr.ids[use], fr.X[use], (fr.flags[use] & MARKER_PREDICTED) == 0
        live = np.flatnonzero(take.present[f])
        if ids.size == 0 or live.size == 0:
            ghosts += ids.size
            continue
        d = np.minimum(np.linalg.norm(xyz[:, None] - take.X[f, live][None], axis=2),
                       np.linalg.norm(xyz[:, None] - take.seen[f, live][None], axis=2))
        r, c = linear_sum_assignment(np.minimum(d, 1e6))
        ok = d[r, c] <= match_mm
        r, c = r[ok], c[ok]
        m = live[c]
        ghosts += ids.size - r.size
        found += int(np.count_nonzero(seen2[f, m]))
        keep = measured[r] & ~take.glitch[f, m]
        errs.append(np.linalg.norm(xyz[r[keep]] - take.seen[f, m[keep]], axis=1))
        for i, mk in zip(ids[r].tolist(), m.tolist()):
            prev = owner.get(i)
            if prev is not None and prev != mk:
                mislinks += 1
            owner[i] = mk
            if labels[mk] and i not in labels[mk]:
                long_gap += _after_long_gap(take.present[:, mk], f, window)
            labels[mk].add(i)
    e = np.concatenate(errs) if errs else np.zeros(0)
    fragments = sum(max(0, len(s) - 1) for s in labels)
    minutes = take.n_markers * take.n_frames / take.fps / 60.0
    return IdentityScore(
        mislinks=mislinks, fragments=fragments, marker_minutes=minutes,
        recall=found / max(1, int(seen2.sum())), rms_mm=float(np.sqrt(np.mean(e * e))) if e.size else float("inf"),
        floor_mm=noise_floor(take) if floor_mm is None else floor_mm,
        ghosts_per_frame=ghosts / max(1, len(frames)), n_ids=len(owner), long_gap_fragments=long_gap)
