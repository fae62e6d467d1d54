"""The body's topology learned from the data: which rigid groups are joined, and where.

A joint exists between two rigid groups A and B where a rotation centre is consistent: every
marker of B, expressed in A's moving frame over the take, lies on a sphere (a circle
for a hinge) around the joint, and every marker of A does so in B's frame.  Each trajectory is
fitted with ``fit_sphere`` (grid-cell weights ``w_k = 1/n_cell``).  The pair's cost is the worse of

- the fits' geometric residual (weighted median over the markers), and
- when both groups have frames, the disagreement of the two sides: per frame the world distance
  between the centre found in A's frame and the one found in B's frame (median over frames; for
  a hinge the part along the axis is ignored, the centre is only known up to a slide there).

A pair is a candidate joint when its cost is below ``joint_tol_mm``, its centres lie within
``max_radius_mm`` of the markers and it moved enough (``_MIN_TRAVEL_MM`` in local.py) to define a
centre.  The tree is the minimum spanning tree over the candidates
(Kruskal, cost as the weight: the best-supported joints; two-sided joints before one-sided ones);
a pair of framed groups whose sides disagree is still a joint when one side's centre is a fixed
point of the other frame (``_fixed_candidate``; such joints come last in the tree's order);
its largest connected component with two or more groups is the body, rooted at its most
central group (least eccentricity in hops, then a group with a frame, then the most markers).  A
group of one or two markers has no frame of its own: it attaches where its markers keep a constant
distance to a joint of a framed neighbour (one-sided fits).  A group of three or more markers
with no candidate joint is a rigid body.  Everything else is reported as not placed, with why.

Not here: the segmentation (segmentation.py), naming by a template (naming.py), building the
skeleton and marker model from the tree (build.py).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from cagecap.core.errors import TrackingError
from cagecap.track.fitting.local import (
    _HINGE_MIN_SD_MM,
    _HINGE_RATIO,
    _MIN_SAMPLES,
    _MIN_TRAVEL_MM,
    SphereFit,
    circle_2d,
    fit_common_centre,
    fit_sphere,
    grid_weights,
    plane_basis,
    relative_rotation,
    segment_frames,
)


class ModelRefused(TrackingError):
    """The take cannot support a model; the message (one line) names what is missing."""


# Named, typed gates (duplicates pairs these configs by shape: fields with defaults, each its own setting)
@dataclass(frozen=True)
class TopologyConfig:
    """``joint_tol_mm``: largest cost of a joint (fit residual / two-sided disagreement);
    ``max_radius_mm``: a rotation centre farther than this from the markers is not a joint;
    ``min_group_frames``: a group frame needs this many frames with >= 3 markers seen, and
    ``frame_fraction`` of the frames where >= 2 of its markers are seen;
    ``fit_samples``: samples per sphere fit at most (evenly strided over the take);
    ``hinge_ratio``: two framed groups are joined by a hinge when the rotation vectors of one in the
    other's frame spread less than this fraction along their second direction than their first
    (measured 0.04-0.19 on generated hinges, 0.45-1 on 2- and 3-rotation joints), judged only when
    that first spread is ``min_turn_rad`` or more (else the markers' own fits decide); ``min_cover``:
    a one-sided joint whose frame is seen in fewer than this fraction of the frames where the other
    group's markers are seen is taken only after those that cover more; ``weak_side``: of two sides
    whose centres' standard errors differ by more than this factor, the weaker one is dropped;
    ``link_tol_mm``: largest sphere rms of the two fits that put a marker of a body group as a
    one-marker segment between it and a free group (``_chain_sides``), and of a side whose centre
    is a fixed point of the other frame, and that point's rms there (``_fixed_candidate``)."""

    joint_tol_mm: float = 15.0
    max_radius_mm: float = 900.0
    min_group_frames: int = 30
    fit_samples: int = 300
    frame_fraction: float = 0.5
    hinge_ratio: float = 0.3
    min_turn_rad: float = 0.05
    min_turn_noise: float = 1.5
    min_cover: float = 0.8
    weak_side: float = 5.0
    link_tol_mm: float = 5.0


@dataclass(frozen=True)
class Side:
    """Rotation centres of one group's markers in another group's frame: ``centre`` (3,) in the
    frame group's local coordinates (weighted mean of the markers' fits), ``axis`` (3,) local
    unit hinge axis or None, ``rms`` mm, ``fits`` the per-marker fits."""

    centre: np.ndarray
    axis: np.ndarray | None
    rms: float
    fits: tuple[SphereFit, ...]
    sigma: float = float("nan")   # mm, standard error of the combined centre


@dataclass(frozen=True)
class Candidate:
    """A possible joint between groups ``a`` and ``b``: ``cost`` mm, ``rms`` mm fit residual,
    ``disagreement`` mm between the two sides (NaN when one side has no frame), the sides
    (``in_a``: b's markers in a's frame; ``in_b``: a's markers in b's frame); ``cover``: for a
    one-sided candidate, the fraction of the frames where the frameless group's markers are seen
    in which the other group's frame is seen too (1 for two sides)."""

    a: int
    b: int
    cost: float
    rms: float
    disagreement: float
    in_a: Side | None
    in_b: Side | None
    cover: float = 1.0
    fixed: bool = False   # one side's centre, verified as a fixed point of the other frame (``_fixed_candidate``)

    @property
    def hinge(self) -> bool:
        sides = [s for s in (self.in_a, self.in_b) if s is not None]
        return bool(sides) and all(s.axis is not None for s in sides)


@dataclass
class Topology:
    """``groups`` marker index arrays; ``frames[g]`` (R (F, 3, 3), o (F, 3), ref (k, 3)) for groups
    with a frame; ``parent[g]`` the parent group in the body tree (-1: root, -2: not in the body);
    ``root``; ``order`` body groups parents first; ``edges[(parent, child)]`` the chosen
    candidates; ``rigid`` groups that are rigid bodies; ``unplaced`` marker index -> reason."""

    groups: list[np.ndarray]
    frames: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]
    parent: np.ndarray
    root: int
    order: list[int]
    edges: dict[tuple[int, int], Candidate]
    candidates: list[Candidate]
    rigid: list[int]
    unplaced: dict[int, str] = field(default_factory=dict)

    def edge(self, a: int, b: int) -> Candidate:
        """The joint between groups a and b (either orientation)."""
        return self.edges[(a, b)] if (a, b) in self.edges else self.edges[(b, a)]


def _paths(X: np.ndarray, frame: tuple[np.ndarray, np.ndarray, np.ndarray], markers: np.ndarray,
           samples: int) -> list[tuple[int, np.ndarray]]:
    """``markers``' trajectories in a moving frame -> (marker, (N, 3) mm local path) for those seen in
    ``_MIN_SAMPLES`` frames that travel ``_MIN_TRAVEL_MM`` there (at most ``samples`` samples, strided)."""
    R, o, _ = frame
    out = []
    for m in markers:
        local = np.einsum("fji,fj->fi", R, X[:, m] - o)   # R^T (x - o)
        ok = np.all(np.isfinite(local), axis=1)
        if ok.sum() < _MIN_SAMPLES:
            continue
        P = local[ok]
        P = P[np.linspace(0, len(P) - 1, min(len(P), samples)).round().astype(int)]
        lo, hi = np.percentile(P, [1.0, 99.0], axis=0)
        if np.max(hi - lo) >= _MIN_TRAVEL_MM:   # else it hardly moves in this frame
            out.append((int(m), P))
    return out


def _side(X: np.ndarray, frame: tuple[np.ndarray, np.ndarray, np.ndarray], markers: np.ndarray,
          weights: np.ndarray, max_radius: float, samples: int = 300, ball: bool = False) -> Side | None:
    """Sphere/circle fits of ``markers`` in a moving frame -> their combined rotation centre.
    ``ball``: the joint is known to turn about more than one axis (no hinge from these fits)."""
    ref = frame[2]
    fits, w, paths, pw, mw = [], [], [], [], []
    for m, P in _paths(X, frame, markers, samples):
        gw = grid_weights(P)
        fit = fit_sphere(P, gw)
        if not np.isfinite(fit.radius) or not np.isfinite(fit.sigma) or fit.radius > max_radius:
            continue
        fits.append(fit)
        w.append(float(weights[m]) / max(fit.sigma, 1e-3))
        paths.append(P)
        pw.append(gw)
        mw.append(float(weights[m]))
    if not fits:
        return None
    wa = np.array(w) / np.sum(w)
    centre = np.einsum("k,ki->i", wa, np.stack([f.centre for f in fits]))
    rms = float(np.median([f.rms for f in fits]))
    axes = [f.axis for f in fits if f.axis is not None]
    axis = None
    sigma = float("nan")
    if len(axes) * 2 > len(fits) and not ball:
        # circles about one axis: the normal shared by every marker's plane (their spreads pooled, so
        # the longest arcs weigh most), then one centre in the plane across it
        S = sum(k * np.cov(q.T, aweights=g) for k, q, g in zip(mw, paths, pw))
        axis = np.linalg.eigh(S)[1][:, 0]
        return _hinge_side(X, frame, markers, weights, axis, max_radius, samples)
    if len(fits) >= 2:
        # a ball joint: one centre for all the markers (each its own radius), from every marker's own
        # centre and their weighted mean; its residuals judge the pair
        best_own = fits[int(np.argmin([f.sigma for f in fits]))].centre  # the best determined marker's own centre
        c, rms_m, sigma, cov = fit_common_centre(paths, pw, np.array(mw), [centre, best_own])
        if np.all(np.isfinite(c)):
            centre, rms = c, float(np.median(rms_m))
            # every marker on a circle about one axis (each too short an arc to look planar on its own):
            # the common centre slides along the axis; it is a hinge
            ev, V = np.linalg.eigh(cov) if np.all(np.isfinite(cov)) else (np.zeros(3), np.eye(3))
            sd = np.sqrt(np.maximum(ev, 0.0))
            if sd[2] > _HINGE_RATIO * max(sd[1], 1e-6) and sd[2] > _HINGE_MIN_SD_MM and not ball:
                axis = V[:, 2]
    # the centre must lie near the frame's own markers (a joint is where segments meet)
    if float(np.min(np.linalg.norm(ref - centre, axis=1))) > max_radius:
        return None
    if not np.isfinite(sigma):
        sig = np.array([f.sigma for f in fits])
        sigma = float(1.0 / np.sqrt(np.sum(1.0 / np.maximum(sig, 1e-3) ** 2)))
    return Side(centre, axis, rms, tuple(fits), sigma)


def _hinge_side(X: np.ndarray, frame: tuple[np.ndarray, np.ndarray, np.ndarray], markers: np.ndarray,
                weights: np.ndarray, axis: np.ndarray, max_radius: float, samples: int = 300) -> Side | None:
    """``markers`` turning about a known hinge ``axis`` (3,) of the frame -> the axis' point: one centre
    in the plane perpendicular to the axis shared by every marker's circle (each its own radius);
    along the axis the centre is put at the markers' mean height (undetermined by the motion: the
    build slides it to its neighbours).  The residual counts the markers' height changes too."""
    ref = frame[2]
    U = plane_basis(axis)
    fits, paths, pw, mw, heights = [], [], [], [], []
    for m, P in _paths(X, frame, markers, samples):
        q, h = P @ U, P @ axis
        gw = grid_weights(P)
        c2, r = circle_2d(q, gw)
        if not np.isfinite(r) or r > max_radius:
            continue
        paths.append(q)
        pw.append(gw)
        mw.append(float(weights[m]))
        heights.append(h)
        fits.append(SphereFit(U @ c2 + axis * float(np.average(h, weights=gw)), r, float("nan"), axis, len(P)))
    if not fits:
        return None
    starts = [np.mean([U.T @ f.centre for f in fits], axis=0)] + [U.T @ f.centre for f in fits]
    c2, rms_m, sigma, _ = fit_common_centre(paths, pw, np.array(mw), starts)
    if not np.all(np.isfinite(c2)):
        return None
    hw = np.array(mw) / np.sum(mw)
    h_mean = float(sum(k * float(np.average(h, weights=g)) for k, h, g in zip(hw, heights, pw)))
    centre = U @ c2 + axis * h_mean
    tilt = np.array([np.sqrt(np.average((h - np.average(h, weights=g)) ** 2, weights=g)) for h, g in zip(heights, pw)])
    rms = float(np.median(np.sqrt(rms_m ** 2 + tilt ** 2)))
    if float(np.min(np.linalg.norm(ref - centre, axis=1))) > max_radius:
        return None
    return Side(centre, axis, rms, tuple(fits), sigma)


def _moves(X: np.ndarray, frame: tuple[np.ndarray, np.ndarray, np.ndarray], markers: np.ndarray) -> bool:
    """Some of ``markers`` move by at least twice ``_MIN_TRAVEL_MM`` in the moving frame over the take:
    clearly more than a fit needs (a side near the limit, whose fits were skipped, is no evidence)."""
    R, o, _ = frame
    for m in markers:
        local = np.einsum("fji,fj->fi", R, X[:, m] - o)
        P = local[np.all(np.isfinite(local), axis=1)]
        if len(P) >= _MIN_SAMPLES and np.max(np.subtract(*np.percentile(P, [99.0, 1.0], axis=0))) >= 2 * _MIN_TRAVEL_MM:
            return True
    return False


def to_world(frame: tuple[np.ndarray, np.ndarray, np.ndarray], p_local: np.ndarray) -> np.ndarray:
    """(3,) local point of a group frame -> (F, 3) mm world per frame (NaN where the frame is not seen)."""
    R, o, _ = frame
    return np.einsum("fij,j->fi", R, p_local) + o


def _disagreement(fa: tuple, fb: tuple, sa: Side, sb: Side) -> float:
    """Median world distance between the two sides' centres (perpendicular to a hinge axis)."""
    d = to_world(fa, sa.centre) - to_world(fb, sb.centre)
    if sa.axis is not None and sb.axis is not None:
        u = np.einsum("fij,j->fi", fa[0], sa.axis)
        d = d - np.einsum("fi,fi->f", d, u)[:, None] * u
    n = np.linalg.norm(d, axis=1)
    n = n[np.isfinite(n)]
    return float(np.median(n)) if n.size >= _MIN_SAMPLES else float("nan")


def _pair_candidate(X: np.ndarray, groups: list[np.ndarray], frames: dict[int, tuple], weights: np.ndarray,
                    config: TopologyConfig, a: int, b: int, by_rotation: bool = True,
                    tried: list[tuple[Side | None, Side | None]] | None = None) -> Candidate | None:
    """The joint candidate of groups a < b (at least one with a frame), or None.  ``by_rotation``: a
    pair whose relative rotation lies along one axis is fitted as a hinge about it.  ``tried``: the
    sides fitted (in a's frame, in b's frame) are appended to it, a candidate made or not."""
    # two frames: how b turns in a's frame tells a hinge (one axis, fixed in both) from a ball
    rel = relative_rotation(frames[a][0], frames[b][0]) if a in frames and b in frames else None
    turns = rel is not None and rel.excess[2] >= config.min_turn_rad and \
        rel.excess[2] >= config.min_turn_noise * float(np.nanmax(np.append(rel.noise, 0.0)))
    if rel is not None and turns and rel.ratio < config.hinge_ratio and by_rotation:
        sa = _hinge_side(X, frames[a], groups[b], weights, rel.axis_a, config.max_radius_mm, config.fit_samples)
        sb = _hinge_side(X, frames[b], groups[a], weights, rel.axis_b, config.max_radius_mm, config.fit_samples)
    else:
        # a joint that hardly turns while both frames are seen (one lost while it bent): the
        # markers' own fits decide
        sa = _side(X, frames[a], groups[b], weights, config.max_radius_mm, config.fit_samples, turns) \
            if a in frames else None
        sb = _side(X, frames[b], groups[a], weights, config.max_radius_mm, config.fit_samples, turns) \
            if b in frames else None
        if tried is not None:
            tried.append((sa, sb))
        if rel is not None and not turns and sa is not None and sb is not None and \
                sa.axis is None and sb.axis is None:
            # a pair that hardly turns (a clavicle's shrug on the chest, 0.04 rad): a side that saw a
            # cap far too small for a centre (its sphere's standard error > 5x the other's) is no
            # evidence against the other side (random:6001 clusters: lclavicle's frame put the chest
            # joint 100 mm off at sigma 13 mm, the chest's frame saw it at 0.6 mm rms, sigma 1.2: the
            # clavicle then hung off the neck)
            if sa.sigma > config.weak_side * max(sb.sigma, 0.1):
                sa = None
            elif sb.sigma > config.weak_side * max(sa.sigma, 0.1):
                sb = None
        if rel is not None and sa is not None and sb is not None and \
                (sa.axis is not None) != (sb.axis is not None):
            # one side's circles against the other's sphere: an axis from a side whose centre is far
            # less certain (a marker or two barely moving there) is no evidence, that side goes
            weak_a = sa.sigma > config.weak_side * max(sb.sigma, 0.1)
            weak_b = sb.sigma > config.weak_side * max(sa.sigma, 0.1)
            if weak_a and sa.axis is not None:
                sa = None
            elif weak_b and sb.axis is not None:
                sb = None
        if rel is not None and sa is not None and sb is not None and \
                (sa.axis is not None or sb.axis is not None):
            # a hinge by its circles: one axis for both sides, the better determined side's,
            # turned into the other frame by the mean relative rotation
            if sb.axis is None or (sa.axis is not None and sa.sigma <= sb.sigma):
                assert sa.axis is not None
                u_a, u_b = sa.axis, rel.mean.T @ sa.axis
            else:
                u_a, u_b = rel.mean @ sb.axis, sb.axis
            sa = _hinge_side(X, frames[a], groups[b], weights, u_a, config.max_radius_mm, config.fit_samples)
            sb = _hinge_side(X, frames[b], groups[a], weights, u_b, config.max_radius_mm, config.fit_samples)
    if tried is not None:
        tried.append((sa, sb))
    # a side whose fits fail sees no rotation centre: no joint; a side that saw no motion (its
    # frame missing while the joint moved: a marker of the group lost in the fast part) is no
    # evidence either way, the other side decides (one-sided, after the two-sided joints)
    if (a in frames and sa is None and _moves(X, frames[a], groups[b])) or \
            (b in frames and sb is None and _moves(X, frames[b], groups[a])):
        return None
    if sa is None and sb is None:
        return None
    if sa is not None and sb is not None and sa.axis is not None and sb.axis is not None and \
            max(sa.sigma, sb.sigma) > config.weak_side * max(min(sa.sigma, sb.sigma), 0.1):
        # a hinge's side that saw a short arc because its frame was lost while the joint bent
        # is no evidence against the other, nor a better centre: the well determined side
        # stands alone, if its frame is seen at least as often (a frame seen in part of the
        # take fits a sphere about a joint farther up: random:6101 sparse, a shank on the spine)
        strong_a = sa.sigma < sb.sigma
        seen_a, seen_b = (int(np.isfinite(frames[g][1][:, 0]).sum()) for g in (a, b))
        if (seen_a >= seen_b) if strong_a else (seen_b >= seen_a):
            sa, sb = (sa, None) if strong_a else (None, sb)
    sides = [s for s in (sa, sb) if s is not None]
    rms = max(s.rms for s in sides)
    dis = _disagreement(frames[a], frames[b], sa, sb) if sa is not None and sb is not None else float("nan")
    # the disagreement beyond what the two centres' standard errors allow (a side that saw a short
    # arc knows its centre to 10 mm, and is no evidence against the other side's 1 mm)
    excess = float(np.sqrt(max(dis ** 2 - 4.0 * (sa.sigma ** 2 + sb.sigma ** 2), 0.0))) \
        if sa is not None and sb is not None and np.isfinite(dis) else float("nan")
    cost = max(rms, excess) if np.isfinite(excess) else rms
    if sa is not None and sb is not None and not np.isfinite(dis):
        cost = float("inf")  # never seen together
    cover = 1.0
    if (a in frames) != (b in frames):
        f, g = (a, b) if a in frames else (b, a)
        seen = np.isfinite(X[:, groups[g], 0]).any(axis=1)
        cover = float(np.sum(seen & np.isfinite(frames[f][1][:, 0])) / max(int(seen.sum()), 1))
    return Candidate(a, b, cost, rms, dis, sa, sb, cover)

def candidate_joints(X: np.ndarray, groups: list[np.ndarray], frames: dict[int, tuple], weights: np.ndarray,
                     config: TopologyConfig) -> list[Candidate]:
    """Every pair of groups with at least one frame -> its joint candidate (cost inf if none)."""
    out = []
    G = len(groups)
    for a in range(G):
        for b in range(a + 1, G):
            if a not in frames and b not in frames:
                continue
            tried: list[tuple[Side | None, Side | None]] = []
            c = _pair_candidate(X, groups, frames, weights, config, a, b, tried=tried)
            if c is not None and c.cost > config.joint_tol_mm and c.hinge:
                # a hinge by the relative rotation that fits no hinge (a clavicle's small shrug, mostly
                # about one axis): the markers' spheres decide
                c2 = _pair_candidate(X, groups, frames, weights, config, a, b, by_rotation=False, tried=tried)
                c = c2 if c2 is not None and c2.cost < c.cost else c
            if (c is None or c.cost > config.joint_tol_mm) and a in frames and b in frames:
                c = _fixed_candidate(X, groups, frames, config, a, b, tried) or c
            if c is not None:
                out.append(c)
    return out


def _fixed_candidate(X: np.ndarray, groups: list[np.ndarray], frames: dict[int, tuple], config: TopologyConfig,
                     a: int, b: int, tried: list[tuple[Side | None, Side | None]]) -> Candidate | None:
    """Framed groups a < b whose two sides disagree (or one fits nothing): one side's centre alone,
    when it is a fixed point of the other group's frame -> a one-sided candidate (``fixed``), or None.

    A joint is a point fixed in both frames.  The other side's own fits need its markers to cover a
    cap (random:7021 upper: the forearm's markers in the hand's frame, a short arc about one axis,
    fitted a circle whose centre is 124 mm from the wrist along that axis; random:7034 clusters: the
    ankle cluster's markers in the shank's frame, a 60-120 mm arc, their common centre 16 mm off);
    the well-fitted side's centre, carried into the other frame per frame, is tested directly: its
    rms about its mean there <= ``link_tol_mm``, the side's own rms too, and the pair turning beyond
    the frames' noise (else any point stays put).  A prop moving on its own fits no sphere in a body
    group's frame, nor a body group's markers one in the prop's."""
    rel = relative_rotation(frames[a][0], frames[b][0])
    if rel is None or rel.excess[2] < config.min_turn_rad or \
            rel.excess[2] < config.min_turn_noise * float(np.nanmax(np.append(rel.noise, 0.0))):
        return None
    best: tuple[float, Side, int] | None = None
    for pair in tried:
        for s, f, g in ((pair[0], a, b), (pair[1], b, a)):
            if s is None or s.rms > config.link_tol_mm or (best is not None and s.rms >= best[0]):
                continue
            R, o, _ = frames[g]
            q = np.einsum("fji,fj->fi", R, to_world(frames[f], s.centre) - o)   # in g's frame
            q = q[np.all(np.isfinite(q), axis=1)]
            if len(q) < _MIN_SAMPLES:
                continue
            spread = float(np.sqrt(np.mean(np.sum((q - np.median(q, axis=0)) ** 2, axis=1))))
            cost = max(s.rms, spread)
            if cost <= config.link_tol_mm and (best is None or cost < best[0]):
                best = (cost, s, f)
    if best is None:
        return None
    cost, s, f = best
    return Candidate(a, b, cost, s.rms, float("nan"), s if f == a else None, s if f == b else None, 1.0, True)


def _chain_sides(X: np.ndarray, frames: dict[int, tuple], weights: np.ndarray, g: int, h: int, m: int,
                 config: TopologyConfig) -> tuple[Side, Side] | None:
    """Marker ``m`` as a one-marker segment between framed groups ``g`` and ``h`` -> (its side in h's
    frame: m on a sphere about the joint with h; the side in g's frame: that joint, carried by m's
    segment, on a sphere about the joint with g, m at a constant distance from it too), or None.
    A marker near the joint with g (the sparse set's C7 near the neck's rotation centre) hardly moves
    in g's frame, too little for a centre of its own; the joint it carries moves a bone's length."""
    s_h = _side(X, frames[h], np.array([m]), weights, config.max_radius_mm, config.fit_samples, True)
    if s_h is None or s_h.rms > config.link_tol_mm:
        return None
    c = to_world(frames[h], s_h.centre)
    X2 = np.concatenate([X, c[:, None]], axis=1)
    s_g = _side(X2, frames[g], np.array([X.shape[1]]), np.append(weights, weights[m]), config.max_radius_mm,
                config.fit_samples, True)
    if s_g is None or s_g.rms > config.link_tol_mm:
        return None
    R, o, _ = frames[g]
    d = np.linalg.norm(np.einsum("fji,fj->fi", R, X[:, m] - o) - s_g.centre, axis=1)
    d = d[np.isfinite(d)]
    if d.size < _MIN_SAMPLES or float(np.subtract(*np.percentile(d, [99.0, 1.0]))) > 2.0 * config.link_tol_mm:
        return None
    return s_h, s_g


def _chain_candidate(X: np.ndarray, groups: list[np.ndarray], frames: dict[int, tuple], g: int, lone: int,
                     side: Side) -> Candidate:
    """The one-sided joint between framed group g and the one-marker group ``lone`` from a chain side."""
    seen = np.isfinite(X[:, groups[lone], 0]).any(axis=1)
    cover = float(np.sum(seen & np.isfinite(frames[g][1][:, 0])) / max(int(seen.sum()), 1))
    a, b = min(g, lone), max(g, lone)
    return Candidate(a, b, side.rms, side.rms, float("nan"), side if a == g else None, side if b == g else None, cover)


def learn_topology(X: np.ndarray, groups: list[np.ndarray], weights: np.ndarray,
                   config: TopologyConfig = TopologyConfig()) -> Topology:
    """(F, M, 3) mm trajectories, rigid groups (marker index arrays), (M,) weights -> the body tree.

    A framed group left out of the body (a rigid body) may hang off it through a one-marker segment
    whose marker is so near its joint with the body that the segmentation put it in the body's group
    (the sparse set's neck: C7 rigid with the chest by its spreads, the head then with a rotation
    centre in no frame).  Such a marker (of a framed group that keeps >= 3) keeps a constant distance
    to a point of the free group's frame, and that point turns about one of the body group's
    (``_chain_sides``): it is taken out as its own segment, kept so when the free group then joins
    the body.  A prop has no such marker."""
    topo = _learn(X, groups, weights, config)
    for _ in range(4):
        free = [h for h in topo.frames if topo.parent[h] == -2]
        if not free:
            break
        best: tuple[float, int, int, int, Side] | None = None
        for h in free:
            body = [g for g in topo.frames if g != h]
            for g in body:
                for m in groups[g].tolist() if groups[g].size >= 4 else []:
                    sides = _chain_sides(X, topo.frames, weights, g, h, m, config)
                    if sides is not None and (best is None or max(sides[0].rms, sides[1].rms) < best[0]):
                        best = (max(sides[0].rms, sides[1].rms), h, g, m, sides[1])
        if best is None:
            break
        _, h, g, m, _ = best
        new = [k[k != m] if i == g else k for i, k in enumerate(groups)] + [np.array([m], dtype=np.int64)]
        trial = _learn(X, new, weights, config)
        if trial.parent[h] == -2 or len(trial.order) <= len(topo.order):
            break
        topo, groups = trial, new
    return topo


def _learn(X: np.ndarray, groups: list[np.ndarray], weights: np.ndarray, config: TopologyConfig) -> Topology:
    """The body tree of ``learn_topology``.  A one-marker group with a joint to framed group h gets a
    joint to a framed group g not joined to h nor to it by ``_chain_sides`` (one-sided, in g's frame)."""
    frames: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    for g, idx in enumerate(groups):
        if idx.size >= 3:
            R, o, ref = segment_frames(X, idx, weights)
            n_frame = int(np.sum(np.isfinite(o[:, 0])))
            # a frame seen in a small part of the group's frames (its third marker seen only there) would
            # stand for the whole take: such a group is placed as one of 1-2 markers is
            n_seen = int(np.sum(np.isfinite(X[:, idx, 0]).sum(axis=1) >= 2))
            if n_frame >= config.min_group_frames and n_frame >= config.frame_fraction * n_seen:
                frames[g] = (R, o, ref)
    cands = candidate_joints(X, groups, frames, weights, config)
    # a one-marker segment between two framed groups that no joint joins: its joint with the one its
    # marker hardly moves in (too near the joint for a centre of its own) by the chain through the other
    ok = {(c.a, c.b) for c in cands if c.cost <= config.joint_tol_mm}
    for lone in (k for k in range(len(groups)) if groups[k].size == 1):
        for h in (h for h in frames if (min(h, lone), max(h, lone)) in ok):
            for g in (g for g in frames if g != h and (min(g, h), max(g, h)) not in ok
                      and (min(g, lone), max(g, lone)) not in ok):
                sides = _chain_sides(X, frames, weights, g, h, int(groups[lone][0]), config)
                if sides is not None and all(c.cost > sides[1].rms for c in cands if {c.a, c.b} == {g, lone}):
                    cands = [c for c in cands if {c.a, c.b} != {g, lone}] + \
                        [_chain_candidate(X, groups, frames, g, lone, sides[1])]
    # joints between groups that both have frames are the stronger evidence: they go first, so a group
    # of 1-2 markers (a short fragment fits a sphere in many frames) joins as a leaf or links
    # framed groups that no such joint links, never as a shortcut between them
    # A one-sided fit explains the markers only where the frame is seen: a frame lost while the joints
    # between them moved (a marker of it unseen in those exercises) fits a sphere about a joint farther
    # up, as well as the true neighbour's frame does (random:6101 sparse: a foot on the spine, 880 mm
    # radius, 0.3 mm): frames that see the markers in fewer than ``min_cover`` of their frames go last
    good = sorted((c for c in cands if c.cost <= config.joint_tol_mm),
                  key=lambda c: (c.fixed, c.a not in frames or c.b not in frames, c.cover < config.min_cover, c.cost))
    # Kruskal: the minimum spanning forest over the candidate joints
    comp = list(range(len(groups)))

    def find(i: int) -> int:
        while comp[i] != i:
            comp[i] = comp[comp[i]]
            i = comp[i]
        return i

    tree: list[Candidate] = []
    for c in good:
        ra, rb = find(c.a), find(c.b)
        if ra != rb:
            comp[ra] = rb
            tree.append(c)
    roots = [find(g) for g in range(len(groups))]
    sizes: dict[int, int] = {}
    for g, r in enumerate(roots):
        sizes[r] = sizes.get(r, 0) + int(groups[g].size)
    multi = {r for r in set(roots) if sum(1 for x in roots if x == r) >= 2}
    body = max(multi, key=lambda r: sizes[r]) if multi else None
    members = [g for g in range(len(groups)) if body is not None and roots[g] == body]
    adj: dict[int, list[int]] = {g: [] for g in members}
    for c in tree:
        if c.a in adj and c.b in adj:
            adj[c.a].append(c.b)
            adj[c.b].append(c.a)
    parent = np.full(len(groups), -2, dtype=np.int64)
    order: list[int] = []
    root = -1
    if members:
        root = _centre(adj, groups, set(frames))
        parent[root] = -1
        order = [root]
        for g in order:
            for n in sorted(adj[g]):
                if parent[n] == -2:
                    parent[n] = g
                    order.append(n)
    by_pair = {(c.a, c.b): c for c in tree}
    edges = {(int(parent[g]), g): by_pair.get((min(g, int(parent[g])), max(g, int(parent[g]))))
             for g in order if parent[g] >= 0}
    rigid = [g for g in range(len(groups)) if roots[g] not in multi and g in frames]
    unplaced: dict[int, str] = {}
    for g in range(len(groups)):
        if parent[g] != -2 or g in rigid:
            continue
        why = ("attached to another articulated body than the main one" if roots[g] in multi else
               f"a group of {groups[g].size} marker(s) that keeps no constant distance to any joint")
        for m in groups[g]:
            unplaced[int(m)] = why
    return Topology(groups, frames, parent, root, order, {k: v for k, v in edges.items() if v is not None},
                    cands, rigid, unplaced)


def _centre(adj: dict[int, list[int]], groups: list[np.ndarray], framed: set[int]) -> int:
    """The most central node of a tree: least eccentricity (hops), then one with a frame, then most
    markers, then lowest id."""
    best: tuple[int, int, int, int] | None = None
    for s in adj:
        dist = {s: 0}
        queue = [s]
        for g in queue:
            for n in adj[g]:
                if n not in dist:
                    dist[n] = dist[g] + 1
                    queue.append(n)
        key = (max(dist.values()), int(s not in framed), -int(groups[s].size), s)
        if best is None or key < best:
            best = key
    assert best is not None
    return best[3]
