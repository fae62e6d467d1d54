"""Segmentation and stitching details on generated two-segment takes (the take of test_switches):
a noisy member of a small plate is not left alone, a real one-marker segment is, and a marker
found again for a moment while its segment moves is stitched back."""

from __future__ import annotations

import numpy as np
import pytest
from test_switches import F, _take


def _with_orbiter(X: np.ndarray) -> np.ndarray:
    """(F, 8, 3) -> (F, 9, 3): a ninth marker circling 60 mm around a point of the child segment
    (a one-marker segment of its own: it moves relative to both groups)."""
    t = np.arange(F) / 100.0
    c = X[:, 4:8].mean(axis=1)
    circle = 60.0 * np.stack([np.cos(2 * np.pi * 0.8 * t), np.sin(2 * np.pi * 0.8 * t), 0.3 * np.sin(t)], axis=1)
    return np.concatenate([X, (c + circle)[:, None]], axis=1)


@pytest.mark.parametrize("seed", [41, 42, 43])
def test_a_noisy_plate_marker_joins_its_group_and_a_lone_segment_stays_alone(seed):
    from cagecap.track.fitting.segmentation import segment_markers

    plate = np.array([[50.0, 0.0, -100.0], [-50.0, 0.0, -100.0], [0.0, 50.0, -160.0], [0.0, -50.0, -160.0]])
    X, _, _, _ = _take(seed, pass_mm=30.0, parent=plate)
    rng = np.random.default_rng(seed)
    Y = _with_orbiter(X) + rng.normal(0.0, 0.3, (F, 9, 3))
    # marker 0 reconstructed 13 mm off towards marker 1 in 4 % of the frames (their blobs touching):
    # its spread to marker 1 is above the 10 mm tolerance, to the other two (7 mm) it is not
    bad = rng.choice(F, size=12, replace=False)
    u = (Y[bad, 1] - Y[bad, 0]) / np.linalg.norm(Y[bad, 1] - Y[bad, 0], axis=1)[:, None]
    Y[bad, 0] += 13.0 * u
    seg = segment_markers(Y)
    groups = sorted(tuple(int(i) for i in g) for g in seg.groups)
    assert seg.spread_mm[0, 1] > 10.0 and np.median(seg.spread_mm[0, 1:4]) <= 10.0
    assert groups == [(0, 1, 2, 3), (4, 5, 6, 7), (8,)], groups


@pytest.mark.parametrize("seed", [61, 62, 63])
def test_a_marker_lost_whenever_its_segment_moves_goes_to_its_own_segment(seed):
    """Child marker 5 is seen only while the joint keeps still (57 % of the take): it is rigid with
    both segments, and must neither bind them into one group nor go to the parent."""
    from cagecap.track.fitting.segmentation import segment_markers

    child = np.array([[50.0, 0.0, -80.0], [0.0, 50.0, -240.0], [-50.0, 0.0, -180.0], [0.0, -50.0, -120.0]])
    X, _, _, b = _take(seed, pass_mm=30.0, onset=170, child=child)
    Y = X + np.random.default_rng(seed).normal(0.0, 0.3, X.shape)
    lost = 5 if b != 5 else 6
    Y[170:, lost] = np.nan
    seg = segment_markers(Y)
    groups = sorted(tuple(int(i) for i in g) for g in seg.groups)
    assert groups == [(0, 1, 2, 3), (4, 5, 6, 7)], groups


@pytest.mark.parametrize("seed", [51, 52])
def test_a_short_piece_seen_while_its_segment_moves_is_stitched_back(seed):
    """A child marker lost while the joint swings except for 21 frames (under a new id, covering none
    of the stitcher's level windows: 20 frames every 10) is joined back to its own trajectory."""
    from cagecap.track.fitting.stitching import clean_trajectories

    X, f0, _, _ = _take(seed, pass_mm=30.0)
    Y = X + np.random.default_rng(seed).normal(0.0, 0.3, X.shape)
    short = np.full((F, 1, 3), np.nan)
    a = f0 + 7
    assert not any(a <= w0 and w0 + 20 <= a + 21 for w0 in range(0, F, 10))
    short[a:a + 21, 0] = Y[a:a + 21, 5]
    Y[f0 - 40:, 5] = np.nan                     # marker 5 lost from 40 frames before f0 ...
    Y = np.concatenate([Y, short], axis=1)      # ... but for 21 frames under a new id
    Y[f0 + 60:, 5] = X[f0 + 60:, 5]             # and found again 60 frames after
    Xs, labels, rep = clean_trajectories(Y, [f"id{i}" for i in range(9)])
    assert Xs.shape[1] == 8 and rep.joins >= 1, rep
    k = labels.index("id5")
    assert np.isfinite(Xs[a:a + 21, k, 0]).all()


@pytest.mark.parametrize("seed", [71, 72, 73, 74, 75, 76, 77, 78])
def test_a_lone_id_that_carried_another_marker_for_a_while_joins_its_group(seed):
    """Child marker b's id follows parent marker a for 20 frames (7 %) while the joint swings (an identity
    switch left in; a's own id unseen then): b's spreads to its mates are far above the tolerance and it
    would be a group of its own or bind the groups (5 of these 8 cases without the repair).  The frames
    where it sits at a's levels to a's mates are dropped and b joins the child; the orbiter (a one-marker
    segment of its own) stays alone."""
    from cagecap.track.fitting.segmentation import segment_markers

    X, f0, a, b = _take(seed, pass_mm=8.0)
    Y = _with_orbiter(X) + np.random.default_rng(seed).normal(0.0, 0.3, (F, 9, 3))
    run = np.arange(f0, f0 + 20)
    Y[run, b] = Y[run, a]
    Y[run, a] = np.nan
    seg = segment_markers(Y)
    groups = sorted(tuple(int(i) for i in g) for g in seg.groups)
    assert groups == [(0, 1, 2, 3), (4, 5, 6, 7), (8,)], groups
    assert set(seg.dropped) <= {b} and all(np.isin(f, run).all() for f in seg.dropped.values())


def _lost_near_parent(seed: int) -> tuple[np.ndarray, int]:
    """(F, 9, 3): the take of :func:`test_a_marker_lost_whenever_its_segment_moves_goes_to_its_own_segment`
    with child marker 5 70 mm from parent marker 3 (its child mates >= 120 mm away), seen only while the
    joint keeps still, and found again under a ninth id for 40 frames while the joint swings."""
    parent = np.array([[50.0, 0.0, -100.0], [-50.0, 0.0, -100.0], [0.0, 50.0, -160.0], [0.0, -50.0, -200.0]])
    child = np.array([[50.0, 0.0, -120.0], [0.0, -45.0, -20.0], [-50.0, 0.0, -180.0], [0.0, 50.0, -240.0]])
    X, _, _, b = _take(seed, pass_mm=30.0, onset=170, parent=parent, child=child)
    assert b != 5                                   # _take moves marker b: not the one placed here
    Y = X + np.random.default_rng(seed).normal(0.0, 0.3, X.shape)
    piece = np.full((F, 1, 3), np.nan)
    piece[200:240, 0] = Y[200:240, 5]
    Y[170:, 5] = np.nan
    return np.concatenate([Y, piece], axis=1), b


@pytest.mark.parametrize("seed", [62, 63, 64, 65, 66, 69])
def test_a_marker_seen_only_while_still_is_placed_by_its_piece_seen_while_moving(seed):
    """Child marker 5, seen only while the joint keeps still, is rigid with both segments and nearer the
    parent's markers (70 mm against >= 120 mm to its own): by distance it went to the parent (6 of these
    6 cases without ``_told_by_piece``).  Its piece seen while the joint swings (a ninth id, never seen
    with it) keeps 5's distances to the child's markers and moves relative to the parent's: both join
    the child."""
    from cagecap.track.fitting.segmentation import segment_markers

    Y, _ = _lost_near_parent(seed)
    seg = segment_markers(Y)
    groups = sorted(tuple(int(i) for i in g) for g in seg.groups)
    assert groups == [(0, 1, 2, 3), (4, 5, 6, 7, 8)], groups


def _knee_take(seed: int) -> np.ndarray:
    """(F, 6, 3) mm: a thigh with 2 markers (0, 1), a marker 2 on the knee's hinge axis, 50 mm out from
    the joint (rigid with both sides), a shank with 3 (3-5); 119 mm from the shank's nearest marker,
    150 from the thigh's; the thigh moves and turns in the room, the knee bends 0-70 deg; 0.3 mm noise."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    t = np.arange(F) / 100.0
    R = Rotation.from_rotvec(np.stack([0.4 * np.sin(1.3 * t + rng.uniform(0, 6)), 0.3 * np.sin(0.9 * t),
                                       0.6 * t], axis=1))
    p = np.stack([300 * np.sin(0.5 * t), 200 * np.cos(0.4 * t), 900 + 40 * np.sin(t)], axis=1)
    joint = np.array([0.0, 0.0, -250.0])
    thigh = np.array([[40.0, 0.0, -100.0], [-40.0, 30.0, -160.0], [50.0, 0.0, -250.0]])
    shank = np.array([[0.0, 40.0, -100.0], [30.0, -30.0, -160.0], [-30.0, 0.0, -220.0]])
    ang = np.radians(35.0) * (1 - np.cos(2 * np.pi * 2.0 * t / t[-1] + rng.uniform(0, 1)))
    bend = Rotation.from_rotvec(ang[:, None] * np.array([1.0, 0.0, 0.0]))
    local = np.concatenate([np.repeat(thigh[None], F, axis=0),
                            joint + np.einsum("fij,mj->fmi", bend.as_matrix(), shank)], axis=1)
    X = p[:, None] + np.einsum("fij,fmj->fmi", R.as_matrix(), local)
    return X + rng.normal(0.0, 0.3, X.shape)


@pytest.mark.parametrize("seed", [81, 82, 83, 84, 85, 86, 87, 88])
def test_a_marker_on_a_hinge_axis_gives_the_two_marker_side_its_frame(seed):
    """Marker 2 on the knee's axis is rigid with the thigh and the shank and nearer neither by 0.6: it
    goes to the thigh, which without it has 2 markers and no frame (by the smaller worst spread, noise
    alone, it went to the shank on 4 of these 8 cases)."""
    from cagecap.track.fitting.segmentation import segment_markers

    seg = segment_markers(_knee_take(seed))
    groups = sorted(tuple(int(i) for i in g) for g in seg.groups)
    assert max(seg.spread_mm[2, [0, 1, 3, 4, 5]]) <= 10.0
    assert groups == [(0, 1, 2), (3, 4, 5)], groups
