"""The tracker against synthetic truth: a :class:`SyntheticTake` as per-frame arrays, and the score.

``take_arrays(take)`` turns a take into what a tracker consumes and what it is judged against:
the true markers (F, M, 3) mm, which camera sees which marker (F, C, M), and per frame and camera
the blobs (N, 2) px, the marker each blob belongs to and the merged-looking (doubtful) blobs.
``score_tracking(arrays, frames)`` matches the tracked points of every frame to the truth
(optimal assignment within ``match_mm``) and counts recall, RMS error, ghosts and id switches.
The tracker tests and bench/track.py both use these, so that the bars and the benchmark speak of
the same data.

Not here: generating the take (take.py) or tracking (cagecap.track).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from cagecap.core.blobs import blobs_xy
from cagecap.core.geometry import CameraModel
from cagecap.synth.take import SyntheticTake
from cagecap.track.config import TrackerConfig


@dataclass
class TakeArrays:
    """A synthetic take as arrays (mutable on purpose: tests black out frames or cameras in place)."""

    cams: list[CameraModel]
    X: np.ndarray                      # (F, M, 3) mm true marker centres
    vis: np.ndarray                    # (F, C, M) bool: marker m is seen by camera c
    blobs: list[list[np.ndarray]]      # [F][C] (N, 2) raw px
    truth_id: list[list[np.ndarray]]   # [F][C] (N,) marker of each blob, -1 = a static reflection
    volume: tuple                      # ((x, y, z) min, (x, y, z) max) mm
    fps: float = 100.0
    doubtful: list[list[np.ndarray]] | None = None  # [F][C] (N,) bool: merged-looking blobs


@dataclass(frozen=True)
class Score:
    """Tracked markers against the truth: recall of the markers seen by >= 2 cameras, RMS error (mm) of
    the matched ones, unmatched points per frame, id switches, distinct ids used."""

    recall: float
    rms_mm: float
    ghosts_per_frame: float
    switches: int
    n_ids: int


def take_arrays(take: SyntheticTake, noise_px: float = 0.1) -> TakeArrays:
    """Every frame of ``take``: truth, visibility and blobs (``noise_px`` px per axis) of all its cameras.

    A blob belongs to the visible marker whose projection is nearest, or to a reflection (-1) when
    one is nearer; a merged blob goes to the nearer of its spots.  Doubtful blobs are those with a
    roundness below the tracker's ``min_roundness`` (merged spots)."""
    C = len(take.camera_ids)
    frames = take.frames
    X = np.stack([take.markers(f) for f in frames])
    vis = np.stack([np.stack([take.visible(c, f) for c in range(C)]) for f in frames])
    raw = [[take.blobs(c, f, noise_px=noise_px) for c in range(C)] for f in frames]
    blobs = [[blobs_xy(b) for b in row] for row in raw]
    lim = TrackerConfig().min_roundness
    doubt = [[(b["roundness"] > 0) & (b["roundness"] < lim) for b in row] for row in raw]
    refl = [take.static_reflections(c)[:, :2] for c in range(C)]
    truth_id = [[blob_owner(blobs[i][c], take.projections(c, f), vis[i, c], refl[c]) for c in range(C)]
                for i, f in enumerate(frames)]
    cams = [take.camera(c).model for c in range(C)]
    return TakeArrays(cams, X, vis, blobs, truth_id, take.rig.volume_mm or ((-2000.0, -2000.0, 0.0),
                      (2000.0, 2000.0, 2500.0)), fps=take.fps, doubtful=doubt)


def merge_takes(a: TakeArrays, b: TakeArrays) -> TakeArrays:
    """Two takes of the same cameras and frames as one scene: b's markers follow a's (ids M_a.. of the
    truth), each camera's blobs are a's then b's.  Each actor occludes only itself (the takes were
    rendered apart): a scene of more markers than one actor wears, for speed and crowd tests."""
    if len(a.cams) != len(b.cams) or a.X.shape[0] != b.X.shape[0]:
        raise ValueError(f"merge_takes: {len(a.cams)} vs {len(b.cams)} cameras, {a.X.shape[0]} vs "
                         f"{b.X.shape[0]} frames")
    m = a.X.shape[1]
    blobs = [[np.concatenate([p, q]) for p, q in zip(ra, rb)] for ra, rb in zip(a.blobs, b.blobs)]
    truth = [[np.concatenate([p, np.where(q >= 0, q + m, q)]) for p, q in zip(ra, rb)]
             for ra, rb in zip(a.truth_id, b.truth_id)]
    doubt = None
    if a.doubtful is not None and b.doubtful is not None:
        doubt = [[np.concatenate([p, q]) for p, q in zip(ra, rb)] for ra, rb in zip(a.doubtful, b.doubtful)]
    return TakeArrays(a.cams, np.concatenate([a.X, b.X], axis=1), np.concatenate([a.vis, b.vis], axis=2), blobs,
                      truth, a.volume, fps=a.fps, doubtful=doubt)


def blob_owner(xy: np.ndarray, uv: np.ndarray, visible: np.ndarray, reflections: np.ndarray) -> np.ndarray:
    """(N, 2) blob px, (M, 2) marker projections px, (M,) visible, (R, 2) reflections px -> (N,) the
    visible marker nearest each blob, or -1 when a reflection is nearer."""
    ids = np.flatnonzero(visible)
    pts = np.vstack([uv[ids], reflections])
    if xy.shape[0] == 0 or pts.shape[0] == 0:
        return np.full(xy.shape[0], -1, np.int64)
    owner = np.concatenate([ids, np.full(reflections.shape[0], -1)])
    d = np.linalg.norm(xy[:, None, :] - pts[None, :, :], axis=2)
    return owner[d.argmin(axis=1)]


def score_tracking(arrays: TakeArrays, frames: list[tuple[np.ndarray, np.ndarray]],
                   match_mm: float = 15.0) -> Score:
    """Per frame (ids (K,), xyz (K, 3) mm) of a tracker -> :class:`Score` against ``arrays``' truth.

    Each frame's points are matched one to one to the true markers (least total distance); a
    match further than ``match_mm`` is a ghost.  An id switch is an id matched to another marker
    than before."""
    from scipy.optimize import linear_sum_assignment

    seen2 = arrays.vis.sum(axis=1) >= 2  # (F, M)
    found = 0
    errs: list[np.ndarray] = []
    ghosts = 0
    owner: dict[int, int] = {}
    switches = 0
    for f, (ids, xyz) in enumerate(frames):
        T = arrays.X[f]
        if xyz.shape[0] == 0:
            continue
        d = np.linalg.norm(xyz[:, None, :] - T[None, :, :], axis=2)
        r, c = linear_sum_assignment(d)
        ok = d[r, c] <= match_mm
        r, c = r[ok], c[ok]
        ghosts += xyz.shape[0] - r.size
        found += int(np.sum(seen2[f, c]))
        errs.append(d[r, c])
        for i, m in zip(ids[r], c):
            prev = owner.get(int(i))
            if prev is not None and prev != m:
                switches += 1
            owner[int(i)] = int(m)
    e = np.concatenate(errs) if errs else np.zeros(0)
    return Score(recall=found / max(1, int(seen2.sum())), rms_mm=float(np.sqrt(np.mean(e * e))) if e.size else np.inf,
                 ghosts_per_frame=ghosts / max(1, len(frames)), switches=switches, n_ids=len(owner))
