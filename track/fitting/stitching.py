"""Turning a real tracker's trajectories into one trajectory per physical marker (model build input).

A tracker's output on a fast range-of-motion take is not one id per marker: markers are lost and
found again under new ids (fragments, many only a frame or two long while a limb swings fast), and
now and then an id jumps from one marker to another (an identity switch).  Both break the rigid
groups of the segmentation.  Here:

1. **Cut** every trajectory where it jumps: the position departs from the constant-velocity
   prediction by more than ``max_accel_mm`` (an identity switch shows as a step; a real marker at
   5 m/s on a 2.5 Hz swing changes its velocity by < 8 mm per frame at 100 Hz), or after a gap it
   reappears farther than ``max_gap_jump_mm`` per missing frame from where it was.
2. **Drop** pieces seen in fewer than ``min_piece_frames`` frames: too short to place.
3. **Stitch** pieces into markers by rigid-body consistency: piece ``b`` continues piece ``a``
   when ``b`` starts after ``a`` ends and ``b``'s distances to the other trajectories at its start
   match ``a``'s distances to the same trajectories at its end (medians over ``window`` frames,
   only neighbours that are rigid with the piece in both windows, the ``near`` nearest ones),
   within ``tol_mm``.  A different marker, even a close one, has different distances to its
   segment mates; neighbours on other segments that moved during the gap simply do not match, so
   the test counts matches among the nearest rigid neighbours (at least ``min_support`` and at
   least half of them).  Best matches first; a piece has one predecessor and one successor.
   Repeated ``passes`` times (stitched trajectories are better neighbours).

Not here: rigid groups (segmentation.py).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np


# Named, typed gates (duplicates pairs these configs by shape: fields with defaults, each its own setting)
@dataclass(frozen=True)
class StitchConfig:
    """Settings of :func:`clean_trajectories` (see the module docstring)."""

    max_accel_mm: float = 80.0
    max_gap_jump_mm: float = 0.0
    min_piece_frames: int = 20
    window: int = 10
    tol_mm: float = 3.0
    rigid_std_mm: float = 1.5
    near: int = 8
    min_support: int = 2
    max_speed_mm: float = 160.0  # per frame: position gate between the end of a and the start of b
    passes: int = 3
    switch_step_mm: float = 0.0  # > 0: also cut at switches without a jump (cut_at_switches; see docs)
    gap_cost_mm: float = 5.0     # per missing frame, in the ranking of equally good matches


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


def cut_at_jumps(X: np.ndarray, max_accel_mm: float = 25.0, max_gap_jump_mm: float = 40.0
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(F, M, 3) mm trajectories -> (F, K, 3) pieces and (K,) source trajectory index: every
    trajectory cut where it departs from its constant-velocity prediction by > ``max_accel_mm``
    (consecutive frames) or reappears after a gap of g frames > ``g * max_gap_jump_mm`` away."""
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


def _rolling(v: np.ndarray, ok: np.ndarray, w: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(F, M) values, (F, M) seen -> mean, std, count over the window [f - w, f) of every frame f."""
    F = v.shape[0]
    z = np.where(ok, v, 0.0)
    c1 = np.vstack([np.zeros((1,) + v.shape[1:]), np.cumsum(z, axis=0)])
    c2 = np.vstack([np.zeros((1,) + v.shape[1:]), np.cumsum(z * z, axis=0)])
    cn = np.vstack([np.zeros((1,) + v.shape[1:]), np.cumsum(ok, axis=0)])
    hi = np.arange(F)
    lo = np.maximum(hi - w, 0)
    n = cn[hi] - cn[lo]
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = (c1[hi] - c1[lo]) / n
        var = (c2[hi] - c2[lo]) / n - mean ** 2
    return mean, np.sqrt(np.maximum(var, 0.0)), n


def cut_at_switches(X: np.ndarray, window: int = 5, step_mm: float = 4.0, rigid_std_mm: float = 1.0,
                    near: int = 8, min_support: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """(F, M, 3) mm -> (F, K, 3) pieces, (K,) source index: every trajectory cut where it switches to
    another marker without a jump (two markers passing close): its mean distances to neighbours
    that are rigid with it over the ``window`` frames before and the ``window`` frames after
    change by > ``step_mm`` (at least ``min_support`` and half of the ``near`` nearest of them)."""
    F, M, _ = X.shape
    seen = np.all(np.isfinite(X), axis=2)
    w = window
    cols: list[np.ndarray] = []
    src: list[int] = []
    for k in range(M):
        f_k = np.flatnonzero(seen[:, k])
        cut_frames: list[int] = []
        if f_k.size >= 2 * w:
            D = np.linalg.norm(X - X[:, k][:, None], axis=2)          # (F, M)
            ok = seen & seen[:, k][:, None]
            ok[:, k] = False
            mb, sb, nb = _rolling(D, ok, w)                            # window before f
            ma, sa, na = _rolling(D[::-1], ok[::-1], w)                # reversed: window after (incl. f)
            ma, sa, na = ma[::-1], sa[::-1], na[::-1]
            # after-window of f is [f, f + w): the reversed rolling window ends at f exclusive -> shift
            ma = np.vstack([ma[1:], np.full((1, M), np.nan)])
            sa = np.vstack([sa[1:], np.full((1, M), np.nan)])
            na = np.vstack([na[1:], np.zeros((1, M))])
            rigid = (nb >= w) & (na >= w) & (sb < rigid_std_mm) & (sa < rigid_std_mm)
            step = np.where(rigid, np.abs(ma - mb), np.nan)
            dist = np.where(rigid, mb, np.inf)
            order = np.argsort(dist, axis=1)[:, :near]
            st = np.take_along_axis(step, order, axis=1)
            valid = np.isfinite(st)
            big = np.sum(valid & (st > step_mm), axis=1)
            nv = valid.sum(axis=1)
            hit = (big >= min_support) & (2 * big >= nv) & seen[:, k]
            score = np.where(hit, big, 0)
            for f in np.flatnonzero(hit):  # one cut per run of detections: the strongest frame
                if score[f] >= score[max(f - w, 0):f + w].max() and not (cut_frames and f - cut_frames[-1] < w):
                    cut_frames.append(int(f))
        bounds = [f_k[0] if f_k.size else 0, *cut_frames, F]
        for a, b in zip(bounds[:-1], bounds[1:]):
            col = np.full((F, 3), np.nan)
            col[a:b] = X[a:b, k]
            if np.isfinite(col[:, 0]).any():
                cols.append(col)
                src.append(k)
    if not cols:
        return np.zeros((F, 0, 3)), np.zeros(0, np.int64)
    return np.stack(cols, axis=1), np.array(src, np.int64)


def _window_stats(X: np.ndarray, seen: np.ndarray, frames: np.ndarray, k: int, window: int
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Distances of trajectory k to all trajectories over ``frames`` -> median (M,), std (M,) mm;
    NaN where a neighbour is seen in fewer than half the window."""
    d = np.linalg.norm(X[frames] - X[frames, k][:, None], axis=2)   # (W, M)
    n = np.sum(seen[frames], axis=0)
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # neighbours never seen in the window
        med = np.nanmedian(np.where(seen[frames], d, np.nan), axis=0) if frames.size else np.full(X.shape[1], np.nan)
        sd = np.nanstd(np.where(seen[frames], d, np.nan), axis=0) if frames.size else np.full(X.shape[1], np.nan)
    bad = n < max(2, window // 2)
    med[bad] = np.nan
    sd[bad] = np.nan
    med[k] = np.nan
    return med, sd


def stitch_rigid(X: np.ndarray, config: StitchConfig = StitchConfig()) -> tuple[np.ndarray, list[list[int]]]:
    """(F, K, 3) mm pieces (no two of one marker overlap in time) -> (F, K', 3) trajectories and,
    per output trajectory, the input pieces it joins (in time order).  One pass."""
    F, K, _ = X.shape
    seen = np.all(np.isfinite(X), axis=2)
    cnt = seen.sum(axis=0)
    first = np.where(cnt > 0, np.argmax(seen, axis=0), F)
    last = np.where(cnt > 0, F - 1 - np.argmax(seen[::-1], axis=0), -1)
    W = config.window
    d_end = np.full((K, K), np.nan)
    s_end = np.full((K, K), np.nan)
    d_start = np.full((K, K), np.nan)
    s_start = np.full((K, K), np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns: neighbours not seen
        for k in range(K):
            f = np.flatnonzero(seen[:, k])
            if f.size == 0:
                continue
            d_end[k], s_end[k] = _window_stats(X, seen, f[-W:], k, W)
            d_start[k], s_start[k] = _window_stats(X, seen, f[:W], k, W)
    cand: list[tuple[float, float, float, int, int]] = []
    rigid_end = s_end < config.rigid_std_mm
    rigid_start = s_start < config.rigid_std_mm
    for a in range(K):
        if cnt[a] == 0:
            continue
        later = np.flatnonzero((first > last[a]) & (cnt > 0))
        if later.size == 0:
            continue
        pa = X[last[a], a]
        for b in later.tolist():
            gap = first[b] - last[a]
            if np.linalg.norm(X[first[b], b] - pa) > config.max_speed_mm * gap + 20.0:
                continue
            ok = rigid_end[a] & rigid_start[b]
            ok[[a, b]] = False
            c = np.flatnonzero(ok)
            c = c[np.argsort(d_end[a, c])[:config.near]]
            diff = np.abs(d_end[a, c] - d_start[b, c])
            match = int(np.sum(diff < config.tol_mm))
            # partners: a whole segment lost and found again at once; a's mates that ended before
            # b started must reappear as b's mates at the same distances
            pa_ = np.flatnonzero(rigid_end[a] & (last < first[b]))
            pa_ = pa_[pa_ != a]
            qb = np.flatnonzero(rigid_start[b] & (first > last[a]))
            qb = qb[qb != b]
            n_p = 0
            if pa_.size and qb.size:
                pa_ = pa_[np.argsort(d_end[a, pa_])[:config.near]]
                dp = np.abs(d_end[a, pa_][:, None] - d_start[b, qb][None, :]).min(axis=1)
                match += int(np.sum(dp < config.tol_mm))
                n_p = pa_.size
                diff = np.r_[diff, dp]
            n = c.size + n_p
            if match >= config.min_support and match * 2 >= n:
                # ties (left and right segments moving as mirror images keep equal shapes): the
                # nearer restart, a short gap first
                jump = float(np.linalg.norm(X[first[b], b] - pa))
                cand.append((-round(match / n, 2), jump + config.gap_cost_mm * gap, float(np.median(diff)), a, b))
    cand.sort()
    nxt: dict[int, int] = {}
    prv: dict[int, int] = {}
    for _, _, _, a, b in cand:
        if a in nxt or b in prv:
            continue
        # no cycles are possible (b starts after a ends); the chain a..b must not overlap b
        nxt[a], prv[b] = b, a
    out, chains = [], []
    for a in range(K):
        if a in prv:
            continue
        chain = [a]
        while chain[-1] in nxt:
            chain.append(nxt[chain[-1]])
        traj = X[:, a].copy()
        for k in chain[1:]:
            traj = np.where(seen[:, k, None], X[:, k], traj)
        out.append(traj)
        chains.append(chain)
    return (np.stack(out, axis=1) if out else np.zeros((F, 0, 3))), chains


def clean_trajectories(X: np.ndarray, labels: list[str], config: StitchConfig = StitchConfig()
                       ) -> tuple[np.ndarray, list[str], StitchReport]:
    """(F, M, 3) mm tracker trajectories (NaN = missing) -> (F, M', 3) one per physical marker as far
    as rigid-body consistency tells, their labels (the label of the trajectory that contributes
    most frames), and the counts of what was done."""
    X = np.asarray(X, dtype=np.float64)
    F, M, _ = X.shape
    P, src = cut_at_jumps(X, config.max_accel_mm, config.max_gap_jump_mm)
    if config.switch_step_mm > 0:
        P, src2 = cut_at_switches(P, config.window // 2, config.switch_step_mm, near=config.near)
        src = src[src2]
    n_pieces = P.shape[1]
    n = np.sum(np.all(np.isfinite(P), axis=2), axis=0)
    keep = n >= config.min_piece_frames
    P, src = P[:, keep], src[keep]
    members: list[list[int]] = [[k] for k in range(P.shape[1])]
    joins = 0
    for _ in range(config.passes):
        P2, chains = stitch_rigid(P, config)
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

