"""Identity switches without a jump (track.fitting.switches) on generated two-segment takes: a marker
of one segment and one of its neighbour pass within 5-10 mm while the joint turns, and the tracker's
two ids swap there.  Neither path steps; the cut must come from the partners (rigid with one
segment before, with the other after), at the true frame, and the build must put every marker
back on its own segment."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

F = 300


def _limb_markers(rng: np.random.Generator, z0: float, z1: float) -> np.ndarray:
    """(4, 3) mm: markers 40-60 mm off a segment's long axis (z), spread along it in [z0, z1] and
    around it (as marker sets place them: none on a joint's axis)."""
    z = np.sort(rng.uniform(z0, z1, 4))
    az = rng.uniform(0, 2 * np.pi) + np.arange(4) * np.pi / 2 + rng.uniform(-0.4, 0.4, 4)
    r = rng.uniform(40.0, 60.0, 4)
    return np.stack([r * np.cos(az), r * np.sin(az), z], axis=1)


def _take(seed: int, pass_mm: float, onset: int = 60, parent: np.ndarray | None = None,
          child: np.ndarray | None = None, still: tuple[int, int] | None = None) -> tuple[np.ndarray, int, int, int]:
    """-> (F, 8, 3) mm truth markers (0-3 on the parent segment, 4-7 on the child), the frame where
    parent marker a and child marker b pass ``pass_mm`` apart, a, b.  The parent moves and turns
    smoothly in the room; the child is still relative to it until ``onset``, then its joint swings
    +-50 deg about a drawn axis (1.5 cycles), and the markers are drawn so that a and b pass close at
    the swing's fastest point after the onset.  ``parent``, ``child``: (4, 3) mm the segments' markers (b is moved).
    ``still`` = (s0, s1): instead, the joint swings from the start but keeps still over frames
    [s0, s1) (ramps of 20 frames), and a and b are ``pass_mm`` apart there (the frame returned is
    its middle)."""
    rng = np.random.default_rng(seed)
    t = np.arange(F) / 100.0
    root_R = Rotation.from_rotvec(np.stack([0.3 * np.sin(1.1 * t + 1), 0.2 * np.sin(0.7 * t), 0.5 * t], axis=1))
    root_p = np.stack([400 * np.sin(0.5 * t), 300 * np.cos(0.4 * t), 1000 + 50 * np.sin(t)], axis=1)
    joint = np.array([0.0, 0.0, -250.0])                       # in the parent's frame
    parent_off = _limb_markers(rng, -220.0, -60.0) if parent is None else parent
    child_off = _limb_markers(rng, -250.0, -60.0) if child is None else child.copy()   # relative to the joint
    a, b = int(rng.integers(4)), 4 + int(rng.integers(4))
    while True:  # a off the joint's axis by >= 60 mm: on the axis it would keep still relative to both segments
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        if np.linalg.norm(np.cross(axis, parent_off[a] - joint)) >= 60.0:
            break
    s = np.clip((np.arange(F) - onset) / 30.0, 0.0, 1.0)       # ramp in over 30 frames
    ang = np.radians(50.0) * (s * s * (3 - 2 * s)) * np.sin(2 * np.pi * 1.5 * np.clip(np.arange(F) - onset, 0, None)
                                                             / (F - onset))
    child_R = Rotation.from_rotvec(ang[:, None] * axis)
    # the fastest frame of the swing after the ramp: a zero crossing of the angle
    zc = onset + 30 + np.flatnonzero(np.diff(np.sign(ang[onset + 30:])) != 0)
    f0 = int(zc[rng.integers(len(zc))]) + 1
    if still is not None:
        fr = np.arange(F)
        gap = np.maximum(still[0] - fr, fr - (still[1] - 1)).clip(0, None) / 20.0
        env = np.clip(gap, 0.0, 1.0)
        ang = np.radians(50.0) * env * env * (3 - 2 * env) * np.sin(2 * np.pi * 1.5 * fr / F + 0.5)
        child_R = Rotation.from_rotvec(ang[:, None] * axis)
        f0 = (still[0] + still[1]) // 2
    # b in the child's frame: where a is at f0, plus pass_mm in a direction across the joint's motion
    a_in_parent = parent_off[a]
    a_in_child = child_R[f0].inv().apply(a_in_parent - joint)
    u = np.cross(axis, a_in_child)
    u = np.cross(u, a_in_child) if np.linalg.norm(u) > 1e-6 else rng.normal(size=3)
    child_off[b - 4] = a_in_child + pass_mm * u / np.linalg.norm(u)
    child = joint + np.einsum("fij,mj->fmi", child_R.as_matrix(), child_off)       # (F, 4, 3) in the parent's frame
    local = np.concatenate([np.repeat(parent_off[None], F, axis=0), child], axis=1)
    X = root_p[:, None] + np.einsum("fij,fmj->fmi", root_R.as_matrix(), local)
    return X, f0, a, b


def _swapped(X: np.ndarray, f0: int, a: int, b: int, pingpong: bool, seed: int) -> np.ndarray:
    """The tracker's view: 0.3 mm noise, ids a and b swapped from f0 on (and, with ``pingpong``,
    back and forth on the 2 frames around f0, as a tracker does while two markers pass)."""
    Y = X + np.random.default_rng(seed + 1000).normal(0.0, 0.3, X.shape)
    sw = np.arange(F) >= f0
    if pingpong:
        sw[f0 - 2] = True
        sw[f0 + 1] = False
    Y[sw, a], Y[sw, b] = Y[sw, b].copy(), Y[sw, a].copy()
    return Y


@pytest.mark.parametrize("seed", [11, 12, 13, 14, 15, 16])
def test_a_switch_without_a_jump_is_cut_at_its_frame(seed):
    from cagecap.track.fitting.switches import cut_at_switches

    X, f0, a, b = _take(seed, pass_mm=5.0 + seed % 6)
    d = np.linalg.norm(X[f0, a] - X[f0, b])
    assert 4.9 <= d <= 10.1, d
    Y = _swapped(X, f0, a, b, pingpong=seed % 2 == 0, seed=seed)
    step = np.linalg.norm(np.diff(Y[:, a], axis=0), axis=1)
    assert step[f0 - 1] < 15.0  # no jump for the jump cut to see (a 100 Hz frame of motion plus the pass)
    P, src = cut_at_switches(Y)
    for k, m0, m1 in ((a, a, b), (b, b, a)):
        pieces = [np.flatnonzero(np.isfinite(P[:, i, 0])) for i in np.flatnonzero(src == k)]
        assert len(pieces) == 2, [(p[0], p[-1]) for p in pieces]
        first, second = sorted(pieces, key=lambda p: p[0])
        # the cut at the switch; the frames right after it, where the two markers are still too close
        # to tell apart by their partners, may be dropped (at most 6), never given to the wrong side
        assert abs(int(first[-1]) + 1 - f0) <= 2 and f0 - 2 <= int(second[0]) <= f0 + 6, (f0, first[-1], second[0])
        assert F - first.size - second.size <= 6
        # each piece follows one marker (a ping-pong's frames went to their own side), but for at most
        # one frame next to the closest pass, where the two are within a few mm
        for piece, m in ((first, m0), (second, m1)):
            carried = np.argmin(np.linalg.norm(Y[piece, k, None] - X[piece], axis=2), axis=1)
            other = piece[carried != m]
            assert other.size <= 1 and np.all(np.abs(other - f0) <= 2), (k, m, other, np.unique(carried))
    # the other markers are not cut
    assert sorted(src.tolist()) == sorted(list(range(8)) + [a, b])


@pytest.mark.parametrize("seed", [21, 22, 23])
def test_no_cut_where_a_joint_only_starts_to_move(seed):
    """The onset of the joint's swing makes the other segment's partners stop being rigid, but the
    marker's own segment stays rigid and nothing starts being rigid: no cut on any marker."""
    from cagecap.track.fitting.switches import cut_at_switches

    X, _, _, _ = _take(seed, pass_mm=30.0, onset=120)
    Y = X + np.random.default_rng(seed).normal(0.0, 0.3, X.shape)
    P, src = cut_at_switches(Y)
    assert sorted(src.tolist()) == list(range(8))


@pytest.mark.parametrize("seed", [31, 32, 33])
def test_the_build_puts_both_swapped_markers_back_on_their_segments(seed):
    from cagecap.track.fitting.build import build_model
    from cagecap.track.fitting.segmentation import stitch_fragments
    from cagecap.track.fitting.stitching import clean_trajectories

    X, f0, a, b = _take(seed, pass_mm=7.0)
    Y = _swapped(X, f0, a, b, pingpong=True, seed=seed)
    labels = [f"id{i}" for i in range(8)]
    res = build_model(Y, labels)
    Xs, ls, _ = clean_trajectories(Y, labels)
    Xs, ls = stitch_fragments(Xs, ls)
    assert ls == res.labels and len(ls) == 8, ls
    # each output trajectory follows one true marker (within 2 mm where seen) ...
    truth = {}
    for k, lab in enumerate(ls):
        d = np.linalg.norm(Xs[:, k, None] - X, axis=2)
        ok = np.isfinite(d[:, 0])
        best = np.argmin(d[ok], axis=1)
        m = int(np.bincount(best).argmax())
        assert np.mean(d[ok, m] < 2.0) >= 0.98, (lab, m)
        truth[lab] = m
    assert sorted(truth.values()) == list(range(8))
    # ... and the model's two segments are the true ones
    seg = {lab: int(j) for lab, j in zip(res.model.labels, res.model.marker_joint)}
    parent_seg = {seg[lab] for lab in ls if truth[lab] < 4}
    child_seg = {seg[lab] for lab in ls if truth[lab] >= 4}
    assert len(parent_seg) == 1 and len(child_seg) == 1 and parent_seg != child_seg, seg


@pytest.mark.parametrize("seed", [71, 72, 73, 74])
def test_a_switch_while_the_joint_keeps_still_is_cut(seed):
    """a and b 4 mm apart while the joint keeps still (frames 120-180), the ids swap at 150: no step
    (no partner's distance changes by more than the 4 mm) and no partner changes within 50 frames.
    Over the whole piece the id is rigid with a's segment before and with b's after: it is cut in
    the still stretch, and each piece carries one marker outside it."""
    from cagecap.track.fitting.switches import cut_at_switches

    X, f0, a, b = _take(seed, pass_mm=4.0, still=(120, 180))
    assert abs(np.linalg.norm(X[f0, a] - X[f0, b]) - 4.0) < 0.1
    Y = _swapped(X, f0, a, b, pingpong=True, seed=seed)
    P, src = cut_at_switches(Y)
    for k, m0, m1 in ((a, a, b), (b, b, a)):
        pieces = sorted((np.flatnonzero(np.isfinite(P[:, i, 0])) for i in np.flatnonzero(src == k)), key=lambda p: p[0])
        assert len(pieces) == 2, [(p[0], p[-1]) for p in pieces]
        assert 120 <= int(pieces[0][-1]) + 1 <= 180, pieces[0][-1]
        for piece, m in zip(pieces, (m0, m1)):
            out = piece[(piece < 120) | (piece >= 180)]
            carried = np.argmin(np.linalg.norm(Y[out, k, None] - X[out], axis=2), axis=1)
            assert np.all(carried == m), (k, m, np.unique(carried))
    assert sorted(src.tolist()) == sorted(list(range(8)) + [a, b])


@pytest.mark.parametrize("seed", [81, 82, 83])
def test_no_cut_where_a_joint_keeps_still_for_a_while(seed):
    """The same take without the swap: every partner rigid with a marker over the whole piece on one
    side of the still stretch is rigid on the other side too (its own segment): no cut."""
    from cagecap.track.fitting.switches import cut_at_switches

    X, _, _, _ = _take(seed, pass_mm=4.0, still=(120, 180))
    Y = X + np.random.default_rng(seed).normal(0.0, 0.3, X.shape)
    P, src = cut_at_switches(Y)
    assert sorted(src.tolist()) == list(range(8))
