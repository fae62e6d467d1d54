"""Turning a real tracker's trajectories into one trajectory per physical marker (model build input).

A tracker's output on a fast range-of-motion take is not one id per marker: markers are lost and
found again under new ids (fragments, many only a frame or two long while a limb swings fast), and
now and then an id jumps from one marker to another (an identity switch).  Both break the rigid
groups of the segmentation.  Here:

1. **Cut** every trajectory where it jumps: the position departs from the constant-velocity
   prediction by more than ``max_accel_mm`` (an identity switch shows as a step; a real marker at
   5 m/s on a 2.5 Hz swing changes its velocity by < 8 mm per frame at 100 Hz), or after a gap it
   reappears farther than ``max_gap_jump_mm`` per missing frame from where it was; and where it
   switches to another marker without a jump (switches.py: its rigid partners tell).
2. **Drop** pieces seen in fewer than ``min_piece_frames`` frames: too short to place.
3. **Stitch** pieces into markers by rigid-group consistency (:func:`stitch_by_levels`): over
   windows of ``window`` frames, the distances at which two trajectories keep still (the *levels*
   of the pair) are collected.  Two pieces never seen together are one marker when they kept still
   at the same levels to their nearest common partners (``min_support`` of the ``near`` nearest
   agree within ``tol_mm``, at most half as many disagree: a joint held at another angle), however
   far apart in time (a marker seen only in parts of the take); or, when a whole segment is lost
   and found again at once under new ids while it moves (nothing else keeps still relative to it
   then), when one starts where the other was lost and their partners map onto each other at the
   same levels, the mapped partners being such candidates themselves (the segment keeps its
   shape).  Best supported first; a join never makes a marker seen twice in one frame.  Repeated
   ``passes`` times (stitched trajectories share more windows).

Not here: rigid groups (segmentation.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from cagecap.track.fitting.segmentation import fragment_chains
from cagecap.track.fitting.switches import SwitchConfig, cut_at_switches

__all__ = ["StitchConfig", "StitchReport", "clean_trajectories", "cut_at_jumps", "cut_at_switches", "still_levels",
           "stitch_by_levels"]


# Named, typed gates (duplicates pairs these configs by shape: fields with defaults, each its own setting)
@dataclass(frozen=True)
class StitchConfig:
    """Settings of :func:`clean_trajectories` (see the module docstring)."""

    max_accel_mm: float = 80.0
    max_gap_jump_mm: float = 0.0
    gap_keep_frames: int = 5     # a gap this short is not cut when the marker reappears where predicted ...
    gap_tol_mm: float = 15.0     # ... within this (+ 4 mm * gap^2)
    min_piece_frames: int = 20
    window: int = 20             # frames of a still window (stitch_by_levels)
    tol_mm: float = 3.0          # the same distance level
    rigid_std_mm: float = 1.0    # still: distance standard deviation over the window
    near: int = 8                # nearest common partners compared
    min_support: int = 3         # common trajectories at the same distance to join two pieces
    passes: int = 4
    max_gap_frames: int = 30     # a segment lost at once: its new pieces start this close in time ...
    max_speed_mm: float = 40.0   # ... and in space (mm per frame of the gap, + 20 mm)
    max_overlap_frames: int = 2  # pieces seen together in at most this many frames can still be joined
    switches: SwitchConfig | None = SwitchConfig()  # also cut at switches without a jump (None: not)


@dataclass(frozen=True)
class StitchReport:
    tracks_in: int
    pieces: int          # after cutting at jumps
    pieces_kept: int     # after dropping short pieces
    tracks_out: int      # after stitching
    cuts: int
    joins: int

    def as_dict(self) -> dict[str, int]:
        return {"tracks_in": self.tracks_in, "pieces": self.pieces, "pieces_kept": self.pieces_kept,
                "tracks_out": self.tracks_out, "cuts": self.cuts, "joins": self.joins}


def cut_at_jumps(X: np.ndarray, max_accel_mm: float = 25.0, max_gap_jump_mm: float = 40.0,
                 gap_keep_frames: int = 0, gap_tol_mm: float = 15.0) -> tuple[np.ndarray, np.ndarray]:
    """(F, M, 3) mm trajectories -> (F, K, 3) pieces and (K,) source trajectory index: every
    trajectory cut where it departs from its constant-velocity prediction by > ``max_accel_mm``
    (consecutive frames) or reappears after a gap of g frames > ``g * max_gap_jump_mm`` away.
    A gap of at most ``gap_keep_frames`` frames is kept (not cut) when the marker reappears within
    ``gap_tol_mm`` + 4 mm * g^2 (a 8 mm/frame^2 acceleration) of its constant-velocity
    prediction: the tracker's own re-link across a short occlusion, which cutting would turn into
    pieces too short to keep."""
    F, M, _ = X.shape
    seen = np.all(np.isfinite(X), axis=2)
    cols: list[np.ndarray] = []
    src: list[int] = []
    for m in range(M):
        f = np.flatnonzero(seen[:, m])
        if f.size == 0:
            continue
        p = X[f, m]
        cut = np.zeros(f.size, bool)
        if f.size > 1:
            gap = np.diff(f)
            step = np.linalg.norm(np.diff(p, axis=0), axis=1)
            cut[1:] = (gap > 1) & (step > gap * max_gap_jump_mm)
            if gap_keep_frames > 0 and f.size > 2:
                v = np.zeros((f.size - 1, 3))  # velocity before each step, where the two frames before are seen
                v[1:] = np.where((gap[:-1] == 1)[:, None], p[1:-1] - p[:-2], 0.0)
                err = np.linalg.norm(p[1:] - (p[:-1] + v * gap[:, None]), axis=1)
                short = (gap > 1) & (gap <= gap_keep_frames) & (err <= gap_tol_mm + 4.0 * gap.astype(float) ** 2)
                cut[1:] &= ~short
            if f.size > 2:  # second difference where three consecutive frames are seen
                consec = (gap[1:] == 1) & (gap[:-1] == 1)
                acc = np.linalg.norm(p[2:] - 2 * p[1:-1] + p[:-2], axis=1)
                cut[2:] |= consec & (acc > max_accel_mm)
                # a lone step after a gap: the second difference is not defined, the step is
                cut[2:] |= ~consec & (gap[1:] == 1) & (step[1:] > 2 * max_accel_mm)
        starts = np.flatnonzero(cut)
        bounds = np.r_[0, starts, f.size]
        for a, b in zip(bounds[:-1], bounds[1:]):
            col = np.full((F, 3), np.nan)
            col[f[a:b]] = p[a:b]
            cols.append(col)
            src.append(m)
    if not cols:
        return np.zeros((F, 0, 3)), np.zeros(0, np.int64)
    return np.stack(cols, axis=1), np.array(src, np.int64)


def still_levels(X: np.ndarray, window: int = 30, rigid_std_mm: float = 1.0, merge_mm: float = 1.5
                 ) -> dict[int, dict[int, np.ndarray]]:
    """(F, K, 3) mm trajectories -> ``levels[k][r]``: the distances (mm, sorted, one per cluster of
    values within ``merge_mm``) at which trajectory k kept still relative to r, over windows of
    ``window`` frames (every half window) where both are seen throughout and their distance
    varies by at most ``rigid_std_mm`` (standard deviation).  A piece that no such window covers
    (20-30 frames, not aligned with them: a marker found again for a moment while its segment
    moves) gets windows of its own, at its start and its end."""
    F, K, _ = X.shape
    seen = np.all(np.isfinite(X), axis=2)
    rows = []
    covered = np.zeros(K, bool)

    def add(w0: int, only: np.ndarray | None = None) -> None:
        s = np.flatnonzero(seen[w0:w0 + window].all(axis=0))
        if s.size < 2:
            return
        P = X[w0:w0 + window, s]
        if only is None:
            D = np.linalg.norm(P[:, :, None] - P[:, None], axis=3)        # (W, S, S)
            mu, sd = D.mean(axis=0), D.std(axis=0)
            i, j = np.nonzero((sd <= rigid_std_mm) & ~np.eye(s.size, dtype=bool))
            rows.append(np.stack([s[i], s[j], mu[i, j]], axis=1))
            covered[s] = True
            return
        q = np.flatnonzero(np.isin(s, only))
        D = np.linalg.norm(P[:, q, None] - P[:, None], axis=3)            # (W, Q, S)
        mu, sd = D.mean(axis=0), D.std(axis=0)
        i, j = np.nonzero((sd <= rigid_std_mm) & (s[q][:, None] != s[None, :]))
        rows.append(np.stack([s[q][i], s[j], mu[i, j]], axis=1))
        rows.append(np.stack([s[j], s[q][i], mu[i, j]], axis=1))

    for w0 in range(0, F - window + 1, max(1, window // 2)):
        add(w0)
    for k in np.flatnonzero(~covered & (seen.sum(axis=0) >= window)).tolist():
        f = np.flatnonzero(seen[:, k])
        for w0 in {int(f[0]), int(f[-1]) - window + 1}:
            if 0 <= w0 <= F - window and seen[w0:w0 + window, k].all():
                add(w0, np.array([k]))
    out: dict[int, dict[int, np.ndarray]] = {}
    if not rows:
        return out
    L = np.concatenate(rows)
    L = L[np.lexsort((L[:, 2], L[:, 1], L[:, 0]))]
    key = L[:, 0].astype(np.int64) * K + L[:, 1].astype(np.int64)
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    for a, b in zip(starts, np.r_[starts[1:], key.size]):
        v = L[a:b, 2]
        lv = np.array([c.mean() for c in np.split(v, np.flatnonzero(np.diff(v) > merge_mm) + 1)])
        out.setdefault(int(L[a, 0]), {})[int(L[a, 1])] = lv
    return out


def _adjacent(X: np.ndarray, seen: np.ndarray, p: int, q: int, max_gap: int, speed_mm: float) -> bool:
    """Piece q starts (or ends) within ``max_gap`` frames of where p was seen last before it (or first
    after it), no farther than ``speed_mm`` per frame of the gap + 20 mm."""
    fq = np.flatnonzero(seen[:, q])
    fp = np.flatnonzero(seen[:, p])
    for f_q, side in ((fq[0], -1), (fq[-1], 1)):
        i = np.searchsorted(fp, f_q)
        j = i - 1 if side < 0 else i
        if 0 <= j < fp.size:
            gap = abs(int(fp[j]) - int(f_q))
            if gap <= max_gap and np.linalg.norm(X[fp[j], p] - X[f_q, q]) <= speed_mm * gap + 20.0:
                return True
    return False


def _mapped(lv: dict[int, dict[int, np.ndarray]], over: np.ndarray, p: int, q: int, tol: float
            ) -> tuple[dict[int, int], int]:
    """q's still partners -> p's partners at the same distance level (the same trajectory, or one
    never seen with it: the same marker lost at the same time), and the number of common partners
    at another level."""
    rp, rq = lv[p], lv[q]
    used: set[int] = set()
    out: dict[int, int] = {}
    dis = 0
    for r, lq in rq.items():
        if r in rp:
            if np.min(np.abs(rp[r][:, None] - lq[None, :])) <= tol:
                out[r] = r
                used.add(r)
            else:
                dis += 1
            continue
        best, bd = -1, tol
        for r2, lp in rp.items():
            if r2 in used or r2 in rq or over[r, r2]:
                continue
            d = float(np.min(np.abs(lp[:, None] - lq[None, :])))
            if d <= bd:
                best, bd = r2, d
        if best >= 0:
            out[r] = best
            used.add(best)
    return out, dis


def stitch_by_levels(X: np.ndarray, config: StitchConfig = StitchConfig()) -> tuple[np.ndarray, list[list[int]]]:
    """(F, K, 3) mm pieces -> (F, K', 3) trajectories and, per output trajectory, the input pieces it
    joins.  Two pieces that are never seen at the same time are one marker when

    - they kept still at the same distance (within ``tol_mm``) to at least ``min_support`` common
      trajectories, and at another distance to at most a quarter as many (:func:`still_levels`; a
      different marker keeps other distances to its neighbours; a joint held at another angle gives
      a few disagreements), or
    - one starts where the other was lost (``_adjacent``) and their still partners map onto each
      other at the same levels, at least two of them, each mapped pair itself such a candidate: a
      whole segment lost and found again at once under new ids, moving (so that nothing else keeps
      still relative to it), keeps the shape of its markers.

    Best supported first; a join must not make a marker seen twice in one frame.  One pass."""
    F, K, _ = X.shape
    seen = np.all(np.isfinite(X), axis=2)
    lv = still_levels(X, config.window, config.rigid_std_mm)
    # pieces seen together in a few frames may still be one marker: a switch's last frames can go
    # to both halves (the frames seen twice are dropped when they are joined)
    over = (seen.T.astype(np.int32) @ seen.astype(np.int32)) > config.max_overlap_frames
    direct: list[tuple[int, int, int]] = []
    shape: dict[tuple[int, int], tuple[int, dict[int, int]]] = {}
    ks = sorted(lv)
    for i, p in enumerate(ks):
        rp = lv[p]
        for q in ks[i + 1:]:
            if over[p, q]:
                continue
            rq = lv[q]
            # the nearest common partners: most likely on the same segment, whatever the posture
            common = sorted(rp.keys() & rq.keys(), key=lambda r: float(rp[r][0]))[:config.near]
            agree = sum(1 for r in common if np.min(np.abs(rp[r][:, None] - rq[r][None, :])) <= config.tol_mm)
            dis = len(common) - agree
            if agree >= config.min_support and 2 * dis <= agree:
                direct.append((dis - agree, p, q))
            elif _adjacent(X, seen, p, q, config.max_gap_frames, config.max_speed_mm):
                m, dis = _mapped(lv, over, p, q, config.tol_mm)
                if len(m) >= 2 and 2 * dis <= len(m):
                    shape[(p, q)] = (len(m), m)
    # a shape match stands when the partners it maps are shape (or direct) matches themselves
    pairs = {(p, q) for _, p, q in direct} | set(shape)
    mapped: list[tuple[int, int, int]] = []
    for (p, q), (_, m) in shape.items():
        ok = sum(1 for rq, rp in m.items() if rq == rp or (min(rp, rq), max(rp, rq)) in pairs)
        if ok >= 2:
            mapped.append((-ok, p, q))
    cand = sorted(direct) + sorted(mapped)
    comp = list(range(K))
    cover = seen.copy()

    def find(i: int) -> int:
        while comp[i] != i:
            comp[i] = comp[comp[i]]
            i = comp[i]
        return i

    for _, p, q in cand:
        a, b = find(p), find(q)
        if a != b and np.sum(cover[:, a] & cover[:, b]) <= config.max_overlap_frames:
            comp[b] = a
            cover[:, a] |= cover[:, b]
    roots = sorted({find(k) for k in range(K)})
    chains = [[k for k in range(K) if find(k) == r] for r in roots]
    return _merged(X, chains), chains


def _merged(X: np.ndarray, chains: list[list[int]]) -> np.ndarray:
    """(F, K, 3) mm pieces, chains of pieces -> (F, len(chains), 3) one trajectory each (a frame seen
    in two pieces of a chain is dropped: which one is the marker there is not known)."""
    seen = np.all(np.isfinite(X), axis=2)
    out = np.full((X.shape[0], len(chains), 3), np.nan)
    for i, ch in enumerate(chains):
        for k in ch:
            out[seen[:, k], i] = X[seen[:, k], k]
        if len(ch) > 1:
            out[seen[:, ch].sum(axis=1) > 1, i] = np.nan
    return out


def clean_trajectories(X: np.ndarray, labels: list[str], config: StitchConfig = StitchConfig()
                       ) -> tuple[np.ndarray, list[str], StitchReport]:
    """(F, M, 3) mm tracker trajectories (NaN = missing) -> (F, M', 3) one per physical marker as far
    as rigid-body consistency tells, their labels (the label of the trajectory that contributes
    most frames), and the counts of what was done."""
    X = np.asarray(X, dtype=np.float64)
    F, M, _ = X.shape
    P, src = cut_at_jumps(X, config.max_accel_mm, config.max_gap_jump_mm, config.gap_keep_frames, config.gap_tol_mm)
    if config.switches is not None:
        P, src2 = cut_at_switches(P, config.switches)
        src = src[src2]
    n_pieces = P.shape[1]
    n = np.sum(np.all(np.isfinite(P), axis=2), axis=0)
    keep = n >= config.min_piece_frames
    P, src = P[:, keep], src[keep]
    members: list[list[int]] = [[k] for k in range(P.shape[1])]
    joins = 0
    for _ in range(config.passes):
        P2, chains = stitch_by_levels(P, config)
        # fragments that continue each other in time and space (a marker lost for a few frames): their
        # union keeps still with more partners, which the next pass's levels need
        more = fragment_chains(P2)
        chains = [[k for c in ch for k in chains[c]] for ch in more]
        P2 = _merged(P2, more)
        if len(chains) == P.shape[1]:
            break
        joins += P.shape[1] - len(chains)
        members = [[m for k in ch for m in members[k]] for ch in chains]
        P = P2
    seen_src = np.all(np.isfinite(X), axis=2)
    out_labels: list[str] = []
    used: set[str] = set()
    for group in members:
        srcs = sorted({int(src[k]) for k in group}, key=lambda s: -int(seen_src[:, s].sum()))
        lab = next((labels[s] for s in srcs if labels[s] not in used), f"{labels[srcs[0]]}+{len(out_labels)}")
        used.add(lab)
        out_labels.append(lab)
    report = StitchReport(M, n_pieces, int(keep.sum()), P.shape[1], n_pieces - M, joins)
    return P, out_labels, report

