"""Segmentation of markers into rigid groups by the stability of their pairwise distances.

Method (docs/algorithms.md §7.1): for every marker pair, the distance over all frames in which both
are seen; a pair is rigid when its distance spread (robust max - min) stays within a tolerance.
Groups are formed so that *every* pair inside a group is rigid (complete-linkage clustering with
the spread as the dissimilarity, cut at the tolerance), and each marker gets a weight from how
stable its distances to the rest of its group are.

Not here: which groups are joined, and how (track.fitting.topology).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from cagecap.core.errors import TrackingError
from scipy.cluster.hierarchy import fcluster, linkage
from scipy.spatial.distance import squareform

_UNLINKABLE = 1e9  # dissimilarity of pairs that are never seen together


# Named, typed gates (duplicates pairs these configs by shape: fields with defaults, each its own setting)
@dataclass(frozen=True)
class SegmentationConfig:
    """Settings of the rigid-group segmentation.

    ``tolerance_mm``: largest allowed spread (robust max - min) of a pair's distance inside a group.
    ``trim_percent``: the spread uses the [p, 100 - p] percentiles instead of the raw extremes, so
    a few noisy or mis-reconstructed frames do not break a rigid pair.
    ``min_common_frames``: pairs seen together in fewer frames are not linked.
    ``min_frames``: markers seen in fewer frames are left ungrouped (short track fragments).
    ``max_frames``: frames are subsampled evenly to at most this many (speed, memory).
    ``weight_floor_mm``: noise floor added to the spreads in the weights, so a perfectly rigid pair
    does not get an infinite weight.
    ``core_fraction``: markers seen in at least this fraction of the frames form the groups; the
    others (seen in part of the take) join the one group they are rigid with.  A part seen only
    while two groups kept still relative to each other is rigid with both: it joins the one whose
    markers are nearer (median distance at most ``nearer_ratio`` times the other's), else it is
    not placed.
    ``singleton_slack``: a marker left alone by complete linkage joins a group whose members it is
    rigid with by the median spread when no spread is above this times the tolerance.
    """

    tolerance_mm: float = 10.0
    trim_percent: float = 1.0
    min_common_frames: int = 30
    min_frames: int = 30
    max_frames: int = 3000
    weight_floor_mm: float = 0.5
    core_fraction: float = 0.5
    nearer_ratio: float = 0.6
    singleton_slack: float = 1.5


@dataclass(frozen=True)
class Segmentation:
    """Result: ``groups`` (marker index arrays, largest first), ``group_of`` (M,) int (-1 = none),
    ``weights`` (M,) in (0, 1] (0 for ungrouped markers), ``mean_mm`` (M, M) mean pair distances,
    ``spread_mm`` (M, M) robust distance spreads (inf where never seen together), ``unplaced``
    markers seen in part of the take that cannot be told to one group (why)."""

    groups: tuple[np.ndarray, ...]
    group_of: np.ndarray
    weights: np.ndarray
    mean_mm: np.ndarray
    spread_mm: np.ndarray
    unplaced: dict[int, str] = field(default_factory=dict)   # marker -> why it is in no group
    dropped: dict[int, np.ndarray] = field(default_factory=dict)   # marker -> frames it carried another marker


def pair_statistics(X: np.ndarray, trim_percent: float = 1.0, min_common_frames: int = 30,
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(F, M, 3) mm (NaN = missing) -> mean (M, M) mm, spread (M, M) mm, std (M, M) mm.

    The spread of a pair is ``percentile(d, 100 - p) - percentile(d, p)`` of its distance over the
    frames where both markers are seen; pairs with fewer than ``min_common_frames`` such frames
    get spread and std = inf and mean = NaN.
    """
    F, M, _ = X.shape
    d = np.linalg.norm(X[:, :, None, :] - X[:, None, :, :], axis=-1)  # (F, M, M), NaN if missing
    n = np.sum(np.isfinite(d), axis=0)
    ok = n >= max(min_common_frames, 2)
    mean = np.full((M, M), np.nan)
    spread = np.full((M, M), np.inf)
    std = np.full((M, M), np.inf)
    iu, ju = np.triu_indices(M, 1)
    sel = ok[iu, ju]
    iu, ju = iu[sel], ju[sel]
    if iu.size:
        dp = d[:, iu, ju]  # (F, P)
        with np.errstate(invalid="ignore"):
            lo, hi = np.nanpercentile(dp, [trim_percent, 100.0 - trim_percent], axis=0)
            mu = np.nanmean(dp, axis=0)
            sd = np.nanstd(dp, axis=0)
        for a, b in ((iu, ju), (ju, iu)):
            mean[a, b] = mu
            spread[a, b] = hi - lo
            std[a, b] = sd
    np.fill_diagonal(mean, 0.0)
    np.fill_diagonal(spread, 0.0)
    np.fill_diagonal(std, 0.0)
    return mean, spread, std


def _reassign(groups: list[np.ndarray], spread: np.ndarray, tol: float, movable: np.ndarray, X: np.ndarray,
              nearer_ratio: float) -> list[np.ndarray]:
    """Move each ``movable`` marker to the group it is rigid with (worst-pair spread within the
    tolerance, at least 2 mates seen with it) when its own group is not.

    A marker on a joint axis (an ankle marker on the malleolus) is nearly rigid with both adjacent
    segments; complete linkage may put it in either.  A marker rigid with several groups (one lost
    whenever its own segment moved relative to the other: a lower leg's marker hidden while the
    knee bends) goes to the one whose markers are nearer by ``nearer_ratio``, if one is: its
    spreads tell nothing there.  (Markers seen in part of the take are not moved: small spreads are
    no evidence for them.)
    """
    S = np.where(np.isfinite(spread), spread, np.inf)
    member = {int(m): k for k, g in enumerate(groups) for m in g}
    for m in [int(i) for i in movable if int(i) in member]:
        worst, near = np.full(len(groups), np.inf), np.full(len(groups), np.inf)
        for k, g in enumerate(groups):
            mates = [int(i) for i in g if int(i) != m and member.get(int(i)) == k and np.isfinite(S[m, int(i)])]
            if len(mates) < 2:
                continue
            worst[k] = max(S[m, mates])
            if worst[k] <= tol:
                d = np.linalg.norm(X[:, mates] - X[:, m][:, None], axis=2)
                near[k] = float(np.nanmin(np.nanmedian(d, axis=0)))
        rigid = np.flatnonzero(worst <= tol)
        if rigid.size >= 2:
            order = rigid[np.argsort(near[rigid])]
            if near[order[0]] <= nearer_ratio * near[order[1]]:
                member[m] = int(order[0])   # rigid with several: the decisively nearer
        elif rigid.size == 1 and worst[member[m]] > tol:
            member[m] = int(rigid[0])
    out = [np.array(sorted(m for m, k in member.items() if k == kk), dtype=np.int64) for kk in range(len(groups))]
    return [g for g in out if g.size]


def segment_markers(X: np.ndarray, config: SegmentationConfig = SegmentationConfig(),
                    repair: bool = True) -> Segmentation:
    """(F, M, 3) mm marker trajectories (NaN = missing) -> rigid groups and marker weights.

    A marker left alone that keeps its levels to a group's members but in a few frames, where it sits
    at another marker's levels to that one's group (an identity switch left in: the tracker followed
    the other marker there), has those frames dropped (``Segmentation.dropped``, frames of X) and the
    groups are formed again (``repair``)."""
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 3 or X.shape[2] != 3:
        raise TrackingError(f"segment_markers: expected (F, M, 3) trajectories, got shape {X.shape}")
    F, M, _ = X.shape
    sub = np.arange(F)
    if F > config.max_frames:
        sub = np.linspace(0, F - 1, config.max_frames).round().astype(int)
        X = X[sub]
    seen = np.sum(np.all(np.isfinite(X), axis=2), axis=0)
    usable = np.flatnonzero(seen >= config.min_frames)
    mean, spread, std = pair_statistics(X, config.trim_percent, config.min_common_frames)
    group_of = np.full(M, -1, dtype=np.int64)
    weights = np.zeros(M)
    # the groups from the markers seen most of the take; a part of a take is rigid with everything
    # that did not move then, and would join whatever group complete linkage meets first
    core = usable[seen[usable] >= config.core_fraction * X.shape[0]]
    if core.size < 2:
        core = usable
    groups = _complete_linkage(core, spread, config.tolerance_mm)
    # a marker rigid with several groups (lost whenever its own segment moved relative to them)
    # binds them wherever linkage put it: the groups are formed without it, then it joins one
    amb = np.array([m for m in core.tolist() if len(_rigid_with(m, groups, spread, config.tolerance_mm)) >= 2],
                   dtype=np.int64)
    rest = np.setdiff1d(usable, core)
    if amb.size:
        groups, told = _place_ambiguous(_complete_linkage(np.setdiff1d(core, amb), spread, config.tolerance_mm), amb,
                                        X, spread, config, rest, mean)
        rest = np.setdiff1d(rest, told)
        core = np.setdiff1d(core, told)     # placed by their pieces: not moved to the nearer group again
    unplaced: dict[int, str] = {}
    if rest.size:
        groups, left, unplaced = _attach(groups, rest, X, spread, config)
        groups += _complete_linkage(left, spread, config.tolerance_mm)
    groups = _absorb_singletons(_reassign(groups, spread, config.tolerance_mm, core, X, config.nearer_ratio), X,
                                spread, config)
    if repair:
        drop = {int(g[0]): f for g in groups if g.size == 1
                for f in [_carried(int(g[0]), groups, X, spread, mean, config)] if f is not None}
        if drop:
            X = X.copy()
            for m, f in drop.items():
                X[f, m] = np.nan
            res = segment_markers(X, config, repair=False)
            return Segmentation(res.groups, res.group_of, res.weights, res.mean_mm, res.spread_mm, res.unplaced,
                                {m: sub[f] for m, f in drop.items()})
    groups.sort(key=lambda g: (-g.size, int(g[0])))
    for k, g in enumerate(groups):
        group_of[g] = k
        if g.size == 1:
            weights[g] = 1.0
            continue
        sub = std[np.ix_(g, g)]
        fin = np.isfinite(sub)
        np.fill_diagonal(fin, False)
        # each marker's mean distance std to the group mates it was seen with (a marker seen in part of
        # the take may never be seen with some); one seen with none gets the group's worst
        s = np.where(fin, sub, 0.0).sum(axis=1) / np.maximum(fin.sum(axis=1), 1)
        s = np.where(fin.any(axis=1), s, np.max(s[fin.any(axis=1)]) if fin.any() else 0.0)
        w = (s.min() + config.weight_floor_mm) / (s + config.weight_floor_mm)
        weights[g] = w
    return Segmentation(tuple(groups), group_of, weights, mean, spread, unplaced)


def _carried(m: int, groups: list[np.ndarray], X: np.ndarray, spread: np.ndarray, mean: np.ndarray,
             config: SegmentationConfig, share: float = 0.1, match_mm: float = 3.0) -> np.ndarray | None:
    """A lone marker m -> the frames where it carried another marker, else None: its distances to >= 2
    members of a group keep their levels (within half the tolerance, every spread within the
    tolerance without those frames) but in at most ``share`` of the frames, in at least half of
    which m sits at the levels of a marker k of another group to k's mates (median within
    ``match_mm``).  random:6102 upper: LWRB's id carried LHNB for 68 of 1861 frames (the hand marker
    passing the wrist's), its spreads to the forearm's markers 9.6 and 13.7 mm; it stayed a group of
    its own and its joint hung off the upper arm 61 mm from the elbow.  A one-marker segment moving in
    its own exercise is at no other marker's levels then."""
    tol = config.tolerance_mm
    seen = np.isfinite(X[:, m, 0])
    for h in groups:
        mates = h[(h != m) & np.isfinite(spread[m, h])]
        if mates.size < 2:
            continue
        d = np.linalg.norm(X[:, mates] - X[:, m][:, None], axis=2)
        dev = np.abs(d - np.nanmedian(d, axis=0))
        with_mates = seen & np.isfinite(d).any(axis=1)
        off = with_mates & (np.nanmax(np.where(np.isfinite(dev), dev, 0.0), axis=1) > 0.5 * tol)
        n_off = int(off.sum())
        if n_off == 0 or n_off > share * int(with_mates.sum()):
            continue
        keep = d[~off]
        lo, hi = np.nanpercentile(keep, [config.trim_percent, 100.0 - config.trim_percent], axis=0)
        if np.any(hi - lo > tol):
            continue
        fo, fn = np.flatnonzero(off), np.flatnonzero(with_mates & ~off)
        for g2 in groups:
            if g2.size < 3 or np.array_equal(g2, h):
                continue
            for k in g2.tolist():
                others = g2[g2 != k]
                lv = mean[k, others]
                if not np.all(np.isfinite(lv)):
                    continue
                # at k's levels in the off frames, and not in the others (there m is a marker of its own;
                # at k's levels throughout it is k's marker under a second id, h moving in those frames)
                if _at_levels(X, m, fo, others, lv, match_mm) >= 0.5 and \
                        _at_levels(X, m, fn, others, lv, match_mm) <= 0.2:
                    return fo
    return None


def _at_levels(X: np.ndarray, m: int, frames: np.ndarray, others: np.ndarray, levels: np.ndarray,
               match_mm: float) -> float:
    """The share of ``frames`` (where any of ``others`` is seen) in which marker m's distances to
    ``others`` are at ``levels`` (median deviation within ``match_mm``)."""
    e = np.abs(np.linalg.norm(X[frames][:, others] - X[frames, m][:, None], axis=2) - levels)
    ok = np.isfinite(e).any(axis=1)
    if not ok.any():
        return 0.0
    err = np.nanmedian(e[ok], axis=1)
    return float(np.mean(err <= match_mm))


def _complete_linkage(idx: np.ndarray, spread: np.ndarray, tol: float) -> list[np.ndarray]:
    """Marker indices -> groups in which every pair's spread is <= tol (complete linkage)."""
    if idx.size <= 1:
        return [idx] if idx.size else []
    S = spread[np.ix_(idx, idx)].copy()
    S[~np.isfinite(S)] = _UNLINKABLE
    S = np.maximum(S, S.T)
    np.fill_diagonal(S, 0.0)
    cluster = fcluster(linkage(squareform(S, checks=False), method="complete"), t=tol, criterion="distance")
    return [idx[cluster == c] for c in np.unique(cluster)]


def _attach(groups: list[np.ndarray], rest: np.ndarray, X: np.ndarray, spread: np.ndarray,
            config: SegmentationConfig) -> tuple[list[np.ndarray], np.ndarray, dict[int, str]]:
    """Markers seen in part of the take -> the groups with each joined to the one group it is rigid
    with (every member seen with it within the tolerance, at least two members, or the only one),
    the markers rigid with none (grouped among themselves by the caller), and those rigid with
    several groups and nearer to none of them by ``nearer_ratio`` (not placed, with why)."""
    tol = config.tolerance_mm
    add: list[list[int]] = [[] for _ in groups]
    left: list[int] = []
    unplaced: dict[int, str] = {}
    for m in rest.tolist():
        cands = []
        for k, g in enumerate(groups):
            sp = spread[m, g]
            with_m = np.isfinite(sp)
            if with_m.sum() < min(2, g.size) or np.any(sp[with_m] > tol):
                continue
            d = np.linalg.norm(X[:, g[with_m]] - X[:, m][:, None], axis=2)
            cands.append((float(np.nanmin(np.nanmedian(d, axis=0))), k))
        if not cands:
            left.append(m)
            continue
        cands.sort()
        if len(cands) == 1 or cands[0][0] <= config.nearer_ratio * cands[1][0]:
            add[cands[0][1]].append(m)
            continue
        unplaced[m] = (f"seen only in part of the take, while the {len(cands)} groups it is rigid with kept still "
                       "relative to each other: it cannot be told to one")
    out = [np.sort(np.r_[g, np.array(a, dtype=np.int64)]) for g, a in zip(groups, add)]
    return out, np.array(left, dtype=np.int64), unplaced


def fragment_chains(X: np.ndarray, max_gap_frames: int = 20, max_jump_mm: float = 30.0) -> list[list[int]]:
    """(F, M, 3) mm trajectories whose markers may have been lost and found again under new labels
    -> chains of trajectory indices, each one marker in time order (every index in one chain): a
    trajectory that starts within ``max_gap_frames`` after another one ended, within
    ``max_jump_mm`` of where that one was heading (constant velocity), continues it (greedy,
    nearest first).  Never chains trajectories that overlap in time."""
    F, M, _ = X.shape
    seen = np.all(np.isfinite(X), axis=2)
    has = seen.any(axis=0)
    first = np.where(has, np.argmax(seen, axis=0), F)
    last = np.where(has, F - 1 - np.argmax(seen[::-1], axis=0), -1)
    cand = []
    for a in np.flatnonzero(has).tolist():
        fa = int(last[a])
        pa = X[fa, a]
        va = pa - X[fa - 1, a] if fa >= 1 and seen[fa - 1, a] else np.zeros(3)
        for b in np.flatnonzero(has & (first > fa) & (first <= fa + max_gap_frames)).tolist():
            fb = int(first[b])
            d = float(np.linalg.norm(X[fb, b] - (pa + va * (fb - fa))))
            if d <= max_jump_mm:
                cand.append((d, a, b))
    cand.sort()
    nxt: dict[int, int] = {}
    prv: dict[int, int] = {}
    for _, a, b in cand:
        if a not in nxt and b not in prv:
            nxt[a], prv[b] = b, a
    chains = []
    for a in range(M):
        if a in prv:
            continue
        chain = [a]
        while chain[-1] in nxt:
            chain.append(nxt[chain[-1]])
        chains.append(chain)
    return chains


def _rigid_with(m: int, groups: list[np.ndarray], spread: np.ndarray, tol: float) -> list[int]:
    """The groups (indices) marker m is rigid with: every other member seen with it within ``tol``,
    at least two of them (or the group's only one)."""
    out = []
    for k, g in enumerate(groups):
        sp = spread[m, g[g != m]]
        fin = np.isfinite(sp)
        if sp.size and fin.sum() >= min(2, sp.size) and np.all(sp[fin] <= tol):
            out.append(k)
    return out


def _place_ambiguous(groups: list[np.ndarray], amb: np.ndarray, X: np.ndarray, spread: np.ndarray,
                     config: SegmentationConfig, rest: np.ndarray | None = None, mean: np.ndarray | None = None,
                     ) -> tuple[list[np.ndarray], np.ndarray]:
    """Markers seen most of the take but rigid with several groups -> each into the group a piece of
    its own tells (:func:`_told_by_piece`, the piece joining it too), else the group whose markers are
    nearer by ``nearer_ratio`` among those it is rigid with, else the one of them that has fewer than
    3 markers without it (its frame needs it: random:7022 pig, RKNE on the knee's axis, 137 and 140 mm
    from the shank's and thigh's nearest, spreads 1.8 and 2.0 mm, went to the shank and left the thigh
    two markers and no frame), else the one with the smallest worst spread, else (rigid with none now)
    a group of its own.  Also returned: the markers and pieces placed by pieces."""
    add: list[list[int]] = [[] for _ in groups]
    own = []
    told: list[int] = []
    for m in amb.tolist():
        ks = _rigid_with(m, groups, spread, config.tolerance_mm)
        if not ks:
            own.append(np.array([m], dtype=np.int64))
            continue
        if rest is not None and mean is not None and len(ks) >= 2:
            hit = _told_by_piece(m, ks, groups, np.setdiff1d(rest, told), X, mean, config)
            if hit is not None:
                add[hit[0]] += [m, *hit[1]]
                told += [m, *hit[1]]
                continue
        near = sorted((float(np.nanmin(np.nanmedian(np.linalg.norm(X[:, groups[k]] - X[:, m][:, None], axis=2),
                                                    axis=0))), k) for k in ks)
        small = [k for k in ks if groups[k].size + len(add[k]) < 3]
        if len(near) == 1 or near[0][0] <= config.nearer_ratio * near[1][0]:
            add[near[0][1]].append(m)
        elif len(small) == 1:
            # neither nearer: on the joint's axis (a knee marker), rigid with both sides; with it the
            # group of two gets a frame, while the other has one without it
            add[small[0]].append(m)
        else:
            worst = [float(np.max(np.where(np.isfinite(spread[m, groups[k]]), spread[m, groups[k]], 0.0))) for k in ks]
            add[ks[int(np.argmin(worst))]].append(m)
    return ([np.sort(np.r_[g, np.array(a, dtype=np.int64)]) for g, a in zip(groups, add)] + own,
            np.array(told, dtype=np.int64))


def _told_by_piece(m: int, ks: list[int], groups: list[np.ndarray], rest: np.ndarray, X: np.ndarray,
                   mean: np.ndarray, config: SegmentationConfig, match_mm: float = 3.0, min_frames: int = 10,
                   ) -> tuple[int, list[int]] | None:
    """Marker m, rigid with the groups ``ks`` (seen only while they kept still relative to each other)
    -> (the group, the pieces) when pieces seen in part of the take and never with m (<= 2 frames) keep
    m's mean distances (median within ``match_mm``, spread within the tolerance) to >= 2 members of
    exactly one of them and move (spread above the tolerance) relative to a member of every other:
    m's marker found again under another id while its segment moved, the only evidence of which
    segment it is on.  random:7022 upper through the tracker: LHNB (a hand marker 33 mm from the
    forearm's LWRB, 68 mm from the hand's two others) lost whenever the wrist turned, rigid with both,
    went to the nearer forearm; its 146 frames seen while the wrist turned stayed a group of its own
    and hung off the upper arm."""
    tol = config.tolerance_mm
    seen = np.all(np.isfinite(X), axis=2)
    votes: dict[int, list[int]] = {}
    for s in rest.tolist():
        if int(np.sum(seen[:, s] & seen[:, m])) > 2:
            continue
        agree, moves = {}, {}
        for k in ks:
            n_agree, n_move = 0, 0
            for a in groups[k].tolist():
                f = seen[:, s] & seen[:, a]
                if a == m or int(f.sum()) < min_frames or not np.isfinite(mean[m, a]):
                    continue
                d = np.linalg.norm(X[f, s] - X[f, a], axis=1)
                lo, hi = np.percentile(d, [config.trim_percent, 100.0 - config.trim_percent])
                if hi - lo > tol:
                    n_move += 1
                elif abs(float(np.median(d)) - float(mean[m, a])) <= match_mm:
                    n_agree += 1
            agree[k], moves[k] = n_agree, n_move
        good = [k for k in ks if agree[k] >= 2 and moves[k] == 0]
        if len(good) == 1 and all(moves[k] > 0 for k in ks if k != good[0]):
            votes.setdefault(good[0], []).append(s)
    if len(votes) != 1:
        return None
    k, pieces = next(iter(votes.items()))
    return k, pieces


def _absorb_singletons(groups: list[np.ndarray], X: np.ndarray, spread: np.ndarray, config: SegmentationConfig
                       ) -> list[np.ndarray]:
    """A group of one marker that is rigid with a group by the median of its spreads to the members
    (<= the tolerance, >= 2 members seen with it, none above ``singleton_slack`` x the tolerance)
    joins it, the nearer by ``nearer_ratio`` if several: complete linkage leaves a marker alone when
    one pair's spread is just above the tolerance (4 markers 33 mm apart on a plate, reconstructed
    +-5 mm where their blobs touch).  A segment of its own moves relative to every other group in
    some exercise: to some member its spread is far above the tolerance (a C7 marker near the neck's
    rotation centre, 4-6 mm to two chest markers, 18 mm to the third)."""
    single = [g for g in groups if g.size == 1]
    if not single or len(single) == len(groups):
        return groups
    multi = [g for g in groups if g.size > 1]
    add: list[list[int]] = [[] for _ in multi]
    keep = []
    for g in single:
        m = int(g[0])
        cands = []
        for k, h in enumerate(multi):
            sp = spread[m, h]
            fin = np.isfinite(sp)
            if (fin.sum() < 2 or np.median(sp[fin]) > config.tolerance_mm
                    or np.max(sp[fin]) > config.singleton_slack * config.tolerance_mm):
                continue
            d = np.linalg.norm(X[:, h[fin]] - X[:, m][:, None], axis=2)
            cands.append((float(np.nanmin(np.nanmedian(d, axis=0))), k))
        cands.sort()
        if cands and (len(cands) == 1 or cands[0][0] <= config.nearer_ratio * cands[1][0]):
            add[cands[0][1]].append(m)
        else:
            keep.append(g)
    return [np.sort(np.r_[h, np.array(a, dtype=np.int64)]) for h, a in zip(multi, add)] + keep


def stitch_fragments(X: np.ndarray, labels: list[str], max_gap_frames: int = 20, max_jump_mm: float = 30.0,
                     ) -> tuple[np.ndarray, list[str]]:
    """(F, M, 3) mm trajectories, M labels -> (F, M', 3), M' labels: the :func:`fragment_chains`
    joined, each with the label of its first fragment."""
    F = X.shape[0]
    seen = np.all(np.isfinite(X), axis=2)
    keep, out = [], []
    for chain in fragment_chains(X, max_gap_frames, max_jump_mm):
        traj = X[:, chain[0]].copy()
        for k in chain[1:]:
            traj = np.where(seen[:, k, None], X[:, k], traj)
        keep.append(labels[chain[0]])
        out.append(traj)
    return (np.stack(out, axis=1) if out else np.zeros((F, 0, 3))), keep
