"""Marker trajectories with the faults of real captures, and their truth, seen by a rig's cameras.

``identity_take(rig, fps=100, seconds=4, seed=0)`` builds a take of rigid marker clusters on a
walking body (torso, head, upper arms and thighs, and 4-marker clusters on hands and feet whose
markers are 20-40 mm apart and move at 2-4 m/s), with the faults other systems' data has:

- **gaps**: a marker vanishes from every camera for 1-60 frames (at most ``max_gap_s``);
- **hand-overs**: a marker reappears while a neighbour of its cluster (20-40 mm away) has just
  vanished, i.e. where the other one was lost;
- **glitches**: single-frame measurement spikes of 10-50 mm (the point every camera sees is off
  its path for one frame, then back on it);
- per-camera occlusion spells, merged blobs (two markers closer than ``merge_px`` in one image
  are one blob at their centroid), static reflections, 0.1 px blob noise.

Every rate is per second, so the same take can be built at 60, 100 or 240 Hz.  The truth:
``X`` (F, M, 3) mm on the smooth path, ``seen`` (F, M, 3) mm where the cameras see the marker
(``X`` but at glitches), ``present`` (F, M) (not in a gap), ``glitch`` (F, M), ``vis`` (F, C, M)
(an unmerged blob of the marker in that camera), per frame and camera the raw px blobs and each
blob's marker index (-1 reflection, -2 merged).

Scoring against it is cagecap.synth.idscore.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from cagecap.core.geometry import CameraModel
from cagecap.core.rig import Rig

WALK_SPEED_MM_S = 1200.0
WALK_RADIUS_MM = 900.0


@dataclass(frozen=True)
class Faults:
    """Fault rates and sizes of a generated take (rates per marker and second)."""

    gap_rate_hz: float = 0.15          # gaps (a marker missing in every camera)
    gap_frames: tuple[int, int] = (1, 60)  # gap length range, frames ...
    max_gap_s: float = 0.45            # ... and at most this long (the tracker's re-link window is 0.5 s)
    handover_rate_hz: float = 0.25     # per cluster: a marker reappears where a neighbour just vanished
    glitch_rate_hz: float = 0.3        # single-frame spikes ...
    glitch_mm: tuple[float, float] = (10.0, 50.0)  # ... of this size
    occlusion_rate_hz: float = 0.2     # per camera and marker: occlusion spells ...
    occlusion_s: tuple[float, float] = (0.05, 0.4)  # ... this long
    noise_px: float = 0.1
    merge_px: float = 1.5
    reflections: int = 1               # static reflections per camera


@dataclass(frozen=True)
class Segment:
    """A rigid marker cluster: ``n`` markers within ``spread_mm``, pairwise >= ``min_sep_mm``."""

    name: str
    pivot: tuple[float, float, float]  # body frame mm (x forward, y left, z up)
    length_mm: float                   # cluster centre this far below the pivot (pendulum)
    n: int
    spread_mm: float
    min_sep_mm: float
    speed_mm_s: float                  # peak swing speed of the cluster centre (0: no swing)
    phase: float


BODY = (
    Segment("torso", (0, 0, 1250), 0, 4, 110, 60, 0, 0),
    Segment("head", (0, 0, 1700), 0, 3, 70, 45, 0, 0),
    Segment("l_uarm", (0, 300, 1450), 250, 3, 60, 40, 1200, 0),
    Segment("r_uarm", (0, -300, 1450), 250, 3, 60, 40, 1200, np.pi),
    Segment("l_hand", (0, 300, 1450), 650, 4, 20, 20, 2400, 0),
    Segment("r_hand", (0, -300, 1450), 650, 4, 20, 20, 2500, np.pi),
    Segment("l_thigh", (0, 120, 900), 350, 3, 60, 40, 1300, np.pi),
    Segment("r_thigh", (0, -120, 900), 350, 3, 60, 40, 1300, 0),
    Segment("l_foot", (0, 120, 900), 830, 4, 20, 20, 2000, np.pi),
    Segment("r_foot", (0, -120, 900), 830, 4, 20, 20, 2400, 0),
)
SWING_HZ = 1.0


@dataclass
class IdentityTake:
    """A generated take and its truth (see the module docstring for the arrays)."""

    cams: list[CameraModel]
    volume: tuple | None
    fps: float
    X: np.ndarray           # (F, M, 3) mm smooth path
    seen: np.ndarray        # (F, M, 3) mm what the cameras see (X but at glitches)
    present: np.ndarray     # (F, M) bool
    glitch: np.ndarray      # (F, M) bool
    vis: np.ndarray         # (F, C, M) bool
    blobs: list[list[np.ndarray]]     # [F][C] (N, 2) raw px
    blob_id: list[list[np.ndarray]]   # [F][C] (N,) marker index, -1 reflection, -2 merged
    segment: np.ndarray     # (M,) segment index into BODY
    handovers: int = 0

    @property
    def n_frames(self) -> int:
        return int(self.X.shape[0])

    @property
    def n_markers(self) -> int:
        return int(self.X.shape[1])


def _cluster(rng: np.random.Generator, seg: Segment) -> np.ndarray:
    """(n, 3) mm offsets around the cluster centre, pairwise >= min_sep and <= 2 * spread."""
    for _ in range(20000):
        p = rng.normal(0, 1, (seg.n, 3))
        p *= seg.spread_mm / np.linalg.norm(p, axis=1, keepdims=True) * rng.uniform(0.6, 1.0, (seg.n, 1))
        d = np.linalg.norm(p[:, None] - p[None], axis=2)[np.triu_indices(seg.n, 1)]
        if d.min() >= seg.min_sep_mm:
            return p
    raise RuntimeError(f"cannot place {seg.n} markers for {seg.name}")


def _rot(axis: int, a: np.ndarray) -> np.ndarray:
    """(F,) rad -> (F, 3, 3) rotation about axis 0/1/2."""
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    i, j = [k for k in range(3) if k != axis]
    R[..., axis, axis] = 1
    R[..., i, i], R[..., i, j], R[..., j, i], R[..., j, j] = c, -s, s, c
    return R


def body_paths(t: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(F,) s -> (F, M, 3) mm marker paths of the walking body, (M,) segment index."""
    w = WALK_SPEED_MM_S / WALK_RADIUS_MM
    phi = w * t + rng.uniform(0, 2 * np.pi)
    root = np.stack([WALK_RADIUS_MM * np.cos(phi), WALK_RADIUS_MM * np.sin(phi), 15 * np.sin(4 * np.pi * t)], 1)
    heading = _rot(2, phi + np.pi / 2)  # (F, 3, 3) body -> world
    paths, segs = [], []
    for k, seg in enumerate(BODY):
        off = _cluster(rng, seg)
        om = 2 * np.pi * SWING_HZ
        amp = seg.speed_mm_s / (seg.length_mm * om) if seg.length_mm else 0.0
        swing = amp * np.sin(om * t + seg.phase + rng.uniform(-0.2, 0.2))  # about the body y axis
        roll = 0.4 * np.sin(0.7 * om * t + rng.uniform(0, 2 * np.pi))     # about the segment's long axis
        R = _rot(1, swing) @ _rot(2, roll)
        centre = np.array([0.0, 0.0, -seg.length_mm])
        local = np.einsum("fij,mj->fmi", R, off + centre) + np.array(seg.pivot, float)
        paths.append(np.einsum("fij,fmj->fmi", heading, local) + root[:, None, :])
        segs.append(np.full(seg.n, k))
    return np.concatenate(paths, axis=1), np.concatenate(segs)


def _spells(rng: np.random.Generator, F: int, M: int, rate: float, lengths: tuple[int, int]) -> np.ndarray:
    """(F, M) bool: spells starting with ``rate`` per frame, lengths frames in [lo, hi]."""
    out = np.zeros((F, M), bool)
    lo, hi = lengths
    for f, m in zip(*np.nonzero(rng.random((F, M)) < rate)):
        out[f:f + int(rng.integers(lo, hi + 1)), m] = True
    return out


def identity_take(rig: Rig, fps: float = 100.0, seconds: float = 4.0, seed: int = 0,
                  faults: Faults | None = None) -> IdentityTake:
    """A take of ``seconds`` at ``fps`` in ``rig``'s cameras (see the module docstring)."""
    fz = faults or Faults()
    rng = np.random.default_rng(seed)
    F = int(round(seconds * fps))
    t = np.arange(F) / fps
    X, seg = body_paths(t, rng)
    M = X.shape[1]
    # gaps in every camera, 1-60 frames but within max_gap_s
    hi = max(1, min(fz.gap_frames[1], int(fz.max_gap_s * fps)))
    present = ~_spells(rng, F, M, fz.gap_rate_hz / fps, (fz.gap_frames[0], hi))
    # hand-overs: marker a of a cluster comes back while its neighbour b vanished 0-2 frames before
    handovers = 0
    for k in range(len(BODY)):
        members = np.flatnonzero(seg == k)
        for f0 in np.flatnonzero(rng.random(F) < fz.handover_rate_hz / fps):
            a, b = rng.choice(members, 2, replace=False)
            g = int(rng.integers(2, hi + 1))
            back = f0 + g
            gone = back - int(rng.integers(0, 3))
            if back + 2 >= F:
                continue
            present[f0:back, a] = False
            present[gone:gone + int(rng.integers(2, hi + 1)), b] = False
            present[back:back + 2, a] = True
            handovers += 1
    present[:2] = True  # the tracker starts on every marker
    # glitches: one frame off the path, present on both sides
    glitch = rng.random((F, M)) < fz.glitch_rate_hz / fps
    glitch[[0, -1]] = False
    glitch &= present & np.roll(present, 1, 0) & np.roll(present, -1, 0)
    glitch &= ~np.roll(glitch, 1, 0)
    seen = X.copy()
    n = int(glitch.sum())
    d = rng.normal(0, 1, (n, 3))
    d *= (rng.uniform(*fz.glitch_mm, n) / np.linalg.norm(d, axis=1))[:, None]
    seen[glitch] += d
    cams = rig.models()
    C = len(cams)
    occ_len = (max(1, int(fz.occlusion_s[0] * fps)), max(1, int(fz.occlusion_s[1] * fps)))
    vis = np.zeros((F, C, M), bool)
    uv = np.zeros((F, C, M, 2))
    for c, cam in enumerate(cams):
        uv[:, c] = cam.project(seen.reshape(-1, 3)).reshape(F, M, 2)
        inside = cam.in_image(uv[:, c].reshape(-1, 2), margin_px=3).reshape(F, M)
        vis[:, c] = present & inside & ~_spells(rng, F, M, fz.occlusion_rate_hz / fps, occ_len)
    refl = [rng.uniform([50, 50], [m.image_size[0] - 50, m.image_size[1] - 50], (fz.reflections, 2))
            if m.image_size else np.zeros((0, 2)) for m in cams]
    blobs: list[list[np.ndarray]] = []
    ids: list[list[np.ndarray]] = []
    for f in range(F):
        row, irow = [], []
        for c in range(C):
            m = np.flatnonzero(vis[f, c])
            p = uv[f, c, m] + rng.normal(0, fz.noise_px, (m.size, 2))
            tid = m.copy()
            p, tid, merged = _merge(p, tid, fz.merge_px)
            vis[f, c, merged] = False
            p = np.vstack([p, refl[c] + rng.normal(0, fz.noise_px, refl[c].shape)])
            tid = np.concatenate([tid, np.full(refl[c].shape[0], -1)])
            order = rng.permutation(tid.size)
            row.append(p[order])
            irow.append(tid[order])
        blobs.append(row)
        ids.append(irow)
    return IdentityTake(cams=cams, volume=rig.volume_mm, fps=float(fps), X=X, seen=seen, present=present,
                        glitch=glitch, vis=vis, blobs=blobs, blob_id=ids, segment=seg, handovers=handovers)


def _merge(p: np.ndarray, tid: np.ndarray, merge_px: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 2) px, (N,) ids -> blobs with pairs closer than ``merge_px`` merged at their centroid
    (id -2), and the ids that were merged."""
    if p.shape[0] < 2:
        return p, tid, np.zeros(0, np.int64)
    d = np.linalg.norm(p[:, None] - p[None], axis=2)
    np.fill_diagonal(d, np.inf)
    close = d < merge_px
    if not close.any():
        return p, tid, np.zeros(0, np.int64)
    bad = close.any(axis=1)
    i, j = np.nonzero(np.triu(close))
    first = np.unique(i)
    cent = np.array([p[close[k] | (np.arange(p.shape[0]) == k)].mean(axis=0) for k in first])
    keep = ~bad
    merged_ids = tid[bad]
    # one blob per merged group (its first member), at the group's centroid
    lead = np.setdiff1d(first, j)
    cent = cent[np.searchsorted(first, lead)]
    return (np.vstack([p[keep], cent]), np.concatenate([tid[keep], np.full(lead.size, -2)]), merged_ids)
