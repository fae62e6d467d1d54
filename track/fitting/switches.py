"""Cutting a tracker's trajectories where they switch from one marker to another without a jump.

Two markers that pass within a few mm of each other (a chest and a clavicle marker while the
clavicle moves, a wrist and a hand marker at a flexed wrist) can swap ids in the tracker with no
step in either path: nothing in the trajectory itself shows the switch.  Its rigid partners do.
Per trajectory, over windows of ``window`` frames before and after every frame, its distance to
each of its nearest partners is *rigid* (standard deviation < ``rigid_std_mm``) or *loose* (>
``loose_std_mm``).  These signatures mark a switch:

- **a step**: partners rigid on both sides change their mean distance by > ``step_mm`` (the two
  markers are on one segment, or on segments that kept still relative to each other then);
- **a partner change**: partners of one segment stop being rigid at the frame (rigid before,
  straying from that level after) while partners of another start being rigid, and fewer
  partners stay rigid at the same distance than either (a marker on the joint's axis is rigid
  with both).  The windows leave ``guard_frames`` out on each side of the frame (a tracker
  ping-pongs between the two markers for a few frames while they pass).  Over 10 frames a
  partner on another, moving segment is now and then still at a turning point, so the change
  must hold again over up to ``verify_frames`` on each side.  A marker that merely starts or
  stops moving relative to some partners keeps its own segment's partners rigid and makes
  nothing start being rigid; where one joint stops as the next one starts (an exercise
  changing), the marker's own segment mates see the same change at the same frame: a partner
  that stays rigid across the change and changes too vetoes it.
- **a partner change over the whole piece**: the same test between everything before a frame and
  everything after it (each side ``verify_frames`` frames or more; again on both sides of each one
  found).  A switch while the two markers' segments kept still relative to each other (a wrist
  and a hand marker, the wrist not flexing then) changes nothing over 50 frames; over the whole
  piece the marker before is rigid with its own segment's mates and loose with the other's, and
  the marker after the other way round.  The frame: the middle of those with the best score, among
  the frames within ``window`` of another trajectory passing within ``close_mm`` (a tracker
  confuses two markers only there; a lone marker's partners can swap roles as one exercise ends
  and the next begins).

The trajectory is cut there; the frames around it are split again where the piece turns from one
marker's partner distances to the other's (a ping-pong's frames go to their own side, frames too
close to tell are dropped), so both halves are clean.  Each trajectory is compared with its
``3 * near`` nearest partners over its own span (array code per trajectory).

Not here: cutting at jumps, joining pieces (stitching.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


# Named, typed gates (duplicates pairs these configs by shape: fields with defaults, each its own setting)
@dataclass(frozen=True)
class SwitchConfig:
    """Settings of :func:`cut_at_switches` (see the module docstring).  ``min_support``: partners
    that must show a step (and half of the ``near`` nearest rigid ones); a partner change needs
    ``min_change`` partners that stop or start being rigid, at least one of each, and at least
    half of the partners rigid on each side taking part.  Partners nearer than ``close_mm`` are
    left out of it: the marker the trajectory swaps with keeps the same distance to it across a
    swap (and no marker set puts two markers of one segment that close).  ``whole_span``: also
    test each piece's partner change between everything before a frame and everything after it."""

    window: int = 10
    step_mm: float = 4.0
    rigid_std_mm: float = 1.0
    loose_std_mm: float = 2.0
    near: int = 8
    min_support: int = 2
    guard_frames: int = 3
    min_change: int = 3
    close_mm: float = 20.0
    verify_frames: int = 50
    partner_change: bool = True
    whole_span: bool = True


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


def _shift(a: np.ndarray, by: int, fill: float) -> np.ndarray:
    """(S, P) -> (S, P) with row f holding row f - by (by > 0: later; < 0: earlier), ``fill`` outside."""
    if by == 0:
        return a
    out = np.full_like(a, fill, dtype=np.float64)
    if by > 0:
        out[by:] = a[:-by]
    else:
        out[:by] = a[-by:]
    return out


@dataclass(frozen=True)
class _Windows:
    """Per frame f and partner: the windows [f - g - w, f - g) (before) and [f + g, f + g + w) (after)."""

    mb: np.ndarray
    sb: np.ndarray
    nb: np.ndarray
    ma: np.ndarray
    sa: np.ndarray
    na: np.ndarray


def _windows(D: np.ndarray, ok: np.ndarray, w: int, g: int) -> _Windows:
    """(S, P) distances mm, (S, P) seen -> the before / after window statistics with guard g."""
    mb, sb, nb = _rolling(D, ok, w)                   # [f - w, f)
    ma, sa, na = (x[::-1] for x in _rolling(D[::-1], ok[::-1], w))  # [f + 1, f + w + 1)
    # the after window of f starts at f + g: the reversed window of f + g - 1
    return _Windows(_shift(mb, g, np.nan), _shift(sb, g, np.nan), _shift(nb, g, 0.0),
                    _shift(ma, -(g - 1), np.nan), _shift(sa, -(g - 1), np.nan), _shift(na, -(g - 1), 0.0))


def _step_hits(W: _Windows, w: int, cfg: SwitchConfig) -> np.ndarray:
    """(S,) score of the step signature (0 = none): partners rigid on both sides, among the ``near``
    nearest of them, whose mean distance changes by > ``step_mm``."""
    rigid = (W.nb >= w) & (W.na >= w) & (W.sb < cfg.rigid_std_mm) & (W.sa < cfg.rigid_std_mm)
    step = np.where(rigid, np.abs(W.ma - W.mb), np.nan)
    order = np.argsort(np.where(rigid, W.mb, np.inf), axis=1)[:, :cfg.near]
    st = np.take_along_axis(step, order, axis=1)
    valid = np.isfinite(st)
    big = np.sum(valid & (st > cfg.step_mm), axis=1)
    hit = (big >= cfg.min_support) & (2 * big >= valid.sum(axis=1))
    return np.where(hit, big, 0)


def _change_score(mb: np.ndarray, sb: np.ndarray, fb: np.ndarray, ma: np.ndarray, sa: np.ndarray, fa: np.ndarray,
                  cfg: SwitchConfig) -> tuple[np.ndarray, np.ndarray]:
    """(..., P) partner means / stds mm and full-window masks before and after -> (...,) score of
    the partner-change signature (0 = none): partners that stop plus those that start being rigid,
    when fewer stay rigid at the same distance than either (a marker on the joint's axis is rigid
    with both segments).  A partner is loose on one side when its distances there stray from its
    rigid level of the other side by > ``loose_std_mm`` RMS (the spread there and the step at the
    switch together: a partner near the joint's axis moves slowly).  Also (..., P): the partners
    that stay rigid at the same distance."""
    far = (mb >= cfg.close_mm) & (ma >= cfg.close_mm)
    fb, fa = fb & far, fa & far
    rig_b, rig_a = fb & (sb < cfg.rigid_std_mm), fa & (sa < cfg.rigid_std_mm)
    dmean = ma - mb
    stray_a = np.sqrt(sa ** 2 + dmean ** 2) > cfg.loose_std_mm      # after, about the level before
    stray_b = np.sqrt(sb ** 2 + dmean ** 2) > cfg.loose_std_mm
    stop = (rig_b & fa & ~rig_a & stray_a).sum(axis=-1)
    start = (rig_a & fb & ~rig_b & stray_b).sum(axis=-1)
    kept = rig_b & rig_a & (np.abs(dmean) <= cfg.loose_std_mm)
    keep = kept.sum(axis=-1)
    hit = ((stop >= 1) & (start >= 1) & (stop + start >= cfg.min_change) & (keep < np.minimum(stop, start))
           & (2 * stop >= rig_b.sum(axis=-1)) & (2 * start >= rig_a.sum(axis=-1)))
    return np.where(hit, stop + start, 0), kept


def _span(D: np.ndarray, ok: np.ndarray, lo: int, hi: int, w: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(S, P) distances mm over frames [lo, hi) -> mean, std (P,) and full: seen in >= 80 % of them
    (and >= w)."""
    d, o = D[lo:hi], ok[lo:hi]
    n = o.sum(axis=0)
    mean = np.where(o, d, 0.0).sum(axis=0) / np.maximum(n, 1)
    var = np.where(o, (d - mean) ** 2, 0.0).sum(axis=0) / np.maximum(n, 1)
    return mean, np.sqrt(var), (n >= w) & (n >= 0.8 * (hi - lo))


def _verified(D: np.ndarray, ok: np.ndarray, runs: list[tuple[int, int]], cfg: SwitchConfig
              ) -> list[tuple[tuple[int, int], np.ndarray]]:
    """Partner-change candidates (runs of hits, cut at their middle) -> those that hold over the longer spans of up to
    ``verify_frames`` on each side (bounded by the neighbouring candidates), with the partners
    (indices) that stay rigid across: over 10 frames a partner on another, moving segment is now
    and then still at a turning point; over 50 it is not, while the partners of the marker's own
    segment stay rigid."""
    w, g, L = cfg.window, cfg.guard_frames, cfg.verify_frames
    out = []
    cands = [(r0 + r1 + 1) // 2 for r0, r1 in runs]
    for i, c in enumerate(cands):
        lo = max(c - g - L, cands[i - 1] + g if i else 0, 0)
        hi = min(c + g + L, cands[i + 1] - g if i + 1 < len(cands) else D.shape[0], D.shape[0])
        if c - g - lo < w or hi - (c + g) < w:
            continue
        mb, sb, fb = _span(D, ok, lo, c - g, w)
        ma, sa, fa = _span(D, ok, c + g, hi, w)
        score, kept = _change_score(mb, sb, fb, ma, sa, fa, cfg)
        if score > 0:
            out.append((runs[i], np.flatnonzero(kept)))
    return out


def _whole_span(D: np.ndarray, ok: np.ndarray, on: np.ndarray, lo: int, hi: int, cfg: SwitchConfig,
                out: list[tuple[int, np.ndarray]]) -> None:
    """The partner change between everything before a frame and everything after it, over the
    piece's frames [lo, hi) (recursively on both sides of each one found): (frame, partners that
    stay rigid) into ``out``.  A switch while the two markers' segments kept still relative to each
    other (a wrist and a hand marker, the wrist not flexing then) shows no change over windows of
    50 frames: over the whole piece the marker before is rigid with its own segment's mates and the
    marker after with its own's.  Each side needs ``verify_frames`` frames of the piece."""
    L = cfg.verify_frames
    d, o = np.where(ok[lo:hi], D[lo:hi], 0.0), ok[lo:hi]
    if on[lo:hi].sum() < 2 * L:
        return
    c1, c2, cn = (np.vstack([np.zeros((1, d.shape[1])), np.cumsum(a, axis=0)]) for a in (d, d * d, o.astype(float)))
    non = np.r_[0, np.cumsum(on[lo:hi])]

    def stats(s1: np.ndarray, s2: np.ndarray, n: np.ndarray, span: np.ndarray) -> tuple[np.ndarray, ...]:
        with np.errstate(invalid="ignore", divide="ignore"):
            m = s1 / n
            sd = np.sqrt(np.maximum(s2 / n - m * m, 0.0))
        return m, sd, (n >= cfg.window) & (n >= 0.8 * span[:, None])

    c = np.arange(d.shape[0] + 1)
    mb, sb, fb = stats(c1, c2, cn, non[c])
    ma, sa, fa = stats(c1[-1] - c1, c2[-1] - c2, cn[-1] - cn, non[-1] - non[c])
    score, kept = _change_score(mb, sb, fb, ma, sa, fa, cfg)
    # only where another trajectory passes within close_mm (within a window): a tracker confuses
    # two markers only where they are that close (a lone marker's partners can swap roles as one
    # exercise ends and the next begins: C7 rigid with the head, then with the chest)
    close = np.nanmin(np.where(o, D[lo:hi], np.inf), axis=1, initial=np.inf) <= cfg.close_mm
    w = cfg.window
    near = np.convolve(np.r_[close, False].astype(float), np.ones(2 * w + 1), mode="same") > 0
    score = np.where((non[c] >= L) & (non[-1] - non[c] >= L) & near, score, 0)
    if not np.any(score > 0):
        return
    best = np.flatnonzero(score == score.max())
    f = int(best[len(best) // 2])           # the middle of the best (a split inside a still stretch)
    out.append((lo + f, np.flatnonzero(kept[f])))
    _whole_span(D, ok, on, lo, lo + f, cfg, out)
    _whole_span(D, ok, on, lo + f, hi, cfg, out)


def _runs(score: np.ndarray, w: int) -> list[tuple[int, int]]:
    """(S,) scores -> the runs of hits (hits closer than ``w`` are one run): (first, last) frames."""
    hits = np.flatnonzero(score > 0)
    if hits.size == 0:
        return []
    return [(int(r[0]), int(r[-1])) for r in np.split(hits, np.flatnonzero(np.diff(hits) > w) + 1)]


def _peaks(score: np.ndarray, w: int) -> list[int]:
    """(S,) scores -> one frame per run of hits: its middle (a switch is seen from about as many
    frames before it as after it)."""
    return [(r0 + r1 + 1) // 2 for r0, r1 in _runs(score, w)]


def _median_abs(a: np.ndarray) -> np.ndarray:
    """(B, P) with NaN -> (B,) median of the finite |values| (NaN where none)."""
    fin = np.isfinite(a)
    v = np.sort(np.where(fin, np.abs(a), np.inf), axis=1)
    n = fin.sum(axis=1)
    i = np.maximum(n - 1, 0)
    lo, hi = np.take_along_axis(v, (i // 2)[:, None], 1)[:, 0], np.take_along_axis(v, ((i + 1) // 2)[:, None], 1)[:, 0]
    return np.where(n > 0, 0.5 * (lo + hi), np.nan)


def _assign_band(D: np.ndarray, ok: np.ndarray, run: tuple[int, int], cfg: SwitchConfig, label: np.ndarray,
                 before: int) -> None:
    """Frames around a switch's run of hits, [first - window, last + window] (label ``before`` |
    ``before + 1``) -> split where the piece turns from the marker before to the one after.  The
    hits can lag or lead the switch by up to a window (their windows straddle it), so the split
    is found again: each frame's cost of being either marker is the median absolute difference of
    its distances to the partners rigid over the ``window`` frames before the band (after it) from
    their means there (medians: a partner still only for a moment, or rigid with both, is
    outvoted); the split minimises the summed costs.  Within ``guard_frames`` of it a frame goes
    to the side it matches by 1 mm, else it is dropped (a tracker ping-pongs between the two
    markers for a few frames while they pass)."""
    w, g = cfg.window, cfg.guard_frames
    lo, hi = max(run[0] - w, 0), min(run[1] + w + 1, D.shape[0])
    mb, sb, fb = _span(D, ok, max(lo - w, 0), lo, w)
    ma, sa, fa = _span(D, ok, hi, min(hi + w, D.shape[0]), w)
    rig_b, rig_a = fb & (sb < cfg.rigid_std_mm), fa & (sa < cfg.rigid_std_mm)
    if not rig_b.any() or not rig_a.any():
        return
    cb = _median_abs(D[lo:hi, rig_b] - mb[rig_b])
    ca = _median_abs(D[lo:hi, rig_a] - ma[rig_a])
    both = np.isfinite(cb) & np.isfinite(ca)
    cs_b = np.r_[0.0, np.cumsum(np.where(both, cb, 0.0))]
    cs_a = np.r_[0.0, np.cumsum(np.where(both, ca, 0.0))]
    split = int(np.argmin(cs_b + (cs_a[-1] - cs_a)))      # frames [lo, lo + split) are the marker before
    t = np.arange(hi - lo)
    side = np.where(t < split, before, before + 1)
    near = np.abs(t - split) <= g
    clear = np.where(both & (cb + 1.0 < ca), before, np.where(both & (ca + 1.0 < cb), before + 1, -1))
    side = np.where(near, clear, side)
    band = label[lo:hi]
    label[lo:hi] = np.where(band >= 0, side, band)


def _partners(X: np.ndarray, seen: np.ndarray, k: int, w: int, near: int
              ) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """Trajectory k -> the first frame of its span, its ``3 * near`` nearest partners seen with it
    there in >= 2w frames (indices), their distances (span, P) mm (NaN where either is unseen) and
    where both are seen.  Only the piece's own span (speed: K^2 F otherwise)."""
    f_k = np.flatnonzero(seen[:, k])
    a0, a1 = int(f_k[0]), int(f_k[-1]) + 1
    both = seen[a0:a1] & seen[a0:a1, k][:, None]
    both[:, k] = False
    part = np.flatnonzero(both.sum(axis=0) >= 2 * w)
    if part.size > 3 * near:  # the nearest (mean over every 5th frame): the rigid neighbours
        Ds = np.linalg.norm(X[a0:a1:5, part] - X[a0:a1:5, k][:, None], axis=2)
        bp = both[::5, part] & np.isfinite(Ds)
        mean_d = np.where(bp, Ds, 0.0).sum(axis=0) / np.maximum(bp.sum(axis=0), 1)
        part = part[np.argsort(np.where(bp.any(axis=0), mean_d, np.inf))[:3 * near]]
    D = np.linalg.norm(X[a0:a1, part] - X[a0:a1, k][:, None], axis=2)     # (span, P)
    ok = both[:, part]
    return a0, part, np.where(ok, D, np.nan), ok


def cut_at_switches(X: np.ndarray, config: SwitchConfig = SwitchConfig()) -> tuple[np.ndarray, np.ndarray]:
    """(F, M, 3) mm trajectories -> (F, K, 3) pieces, (K,) source index: every trajectory cut where it
    switches to another marker without a jump (the step or the partner-change signature, see the
    module docstring).  A partner change is not a switch when a partner that stays rigid across
    it changes partners at the same frame (within ``window``): the joint next to the marker's
    segment stopped as another one started, and the whole segment saw it."""
    F, M, _ = X.shape
    seen = np.all(np.isfinite(X), axis=2)
    w, g = config.window, config.guard_frames
    steps: dict[int, list[int]] = {}
    changes: dict[int, list[tuple[tuple[int, int], np.ndarray]]] = {}
    for k in range(M):
        if seen[:, k].sum() < 2 * w:
            continue
        a0, part, D, ok = _partners(X, seen, k, w, config.near)
        on = seen[a0:, k][:D.shape[0]]
        steps[k] = [c + a0 for c in _peaks(np.where(on, _step_hits(_windows(D, ok, w, 0), w, config), 0), w)]
        if config.partner_change:
            Wg = _windows(D, ok, w, g)
            score, _ = _change_score(Wg.mb, Wg.sb, Wg.nb >= w, Wg.ma, Wg.sa, Wg.na >= w, config)
            found = _verified(D, ok, _runs(np.where(on, score, 0), w), config)
            changes[k] = [((r0 + a0, r1 + a0), part[kp]) for (r0, r1), kp in found
                          if all(abs((r0 + r1 + 1) // 2 + a0 - s) >= w for s in steps[k])]
            if config.whole_span:
                spans: list[tuple[int, np.ndarray]] = []
                _whole_span(D, ok, on, 0, D.shape[0], config, spans)
                near_cut = steps[k] + [(r0 + r1 + 1) // 2 for (r0, r1), _ in changes[k]]
                changes[k] += [((f + a0, f + a0), part[kp]) for f, kp in spans
                               if all(abs(f + a0 - s) >= w for s in near_cut)]
                changes[k].sort(key=lambda v: v[0][0])
    # a partner that stays rigid across a change and changes too: a segment's joint stopped as another started
    frames_of = {k: np.array([(r0 + r1 + 1) // 2 for (r0, r1), _ in v]) for k, v in changes.items()}
    cols: list[np.ndarray] = []
    src: list[int] = []
    for k in range(M):
        f_k = np.flatnonzero(seen[:, k])
        if f_k.size == 0:
            continue
        a0, a1 = int(f_k[0]), int(f_k[-1]) + 1
        label = np.where(seen[a0:a1, k], 0, -1)
        cuts: dict[int, tuple[int, int] | None] = {c - a0: None for c in steps.get(k, [])}
        for (r0, r1), keep in changes.get(k, []):
            c = (r0 + r1 + 1) // 2
            if not any(r in frames_of and np.any(np.abs(frames_of[r] - c) < w) for r in keep.tolist()):
                cuts[c - a0] = (r0 - a0, r1 - a0)
        if any(v is not None for v in cuts.values()):
            _, part, D, ok = _partners(X, seen, k, w, config.near)
        for i, c in enumerate(sorted(cuts)):
            label[c:] = np.where(label[c:] >= 0, i + 1, -1)
            run = cuts[c]
            if run is not None:
                _assign_band(D, ok, run, config, label, i)
        for piece in range(int(label.max()) + 1):
            sel = np.flatnonzero(label == piece) + a0
            if sel.size:
                col = np.full((F, 3), np.nan)
                col[sel] = X[sel, k]
                cols.append(col)
                src.append(k)
    if not cols:
        return np.zeros((F, 0, 3)), np.zeros(0, np.int64)
    return np.stack(cols, axis=1), np.array(src, np.int64)
