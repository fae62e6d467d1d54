"""The four-frame window: prediction, search, ambiguity by acceleration, greedy assignment."""

from __future__ import annotations

import numpy as np
from cagecap.track.ptv import greedy_assign, match, predict, roll


def test_prediction_is_exact_for_constant_acceleration():
    rng = np.random.default_rng(0)
    p0, v, a = rng.normal(size=(5, 3)) * 100, rng.normal(size=(5, 3)), rng.normal(size=(5, 3)) * 0.1
    t = np.arange(4)[None, :, None]
    path = p0[:, None] + v[:, None] * t + 0.5 * a[:, None] * t ** 2  # (T, 4, 3)
    pred, own = predict(path[:, :3])
    assert own.all()
    np.testing.assert_allclose(pred, path[:, 3], atol=1e-9)


def test_orphans_move_with_their_neighbours():
    hist = np.full((3, 3, 3), np.nan)
    hist[0, 1:] = [[0, 0, 0], [10, 0, 0]]     # moving +10 in x
    hist[1, 1:] = [[50, 0, 0], [60, 0, 0]]
    hist[2, 2] = [30, 5, 0]                  # new, near both
    pred, own = predict(hist, correlation_radius=100)
    assert not own[2]
    np.testing.assert_allclose(pred[2], [40, 5, 0])
    pred_far, _ = predict(hist, correlation_radius=1)
    np.testing.assert_allclose(pred_far[2], [30, 5, 0])  # default displacement (none)


def test_greedy_assignment_resolves_conflicts_by_cost():
    r, c = greedy_assign(np.array([0, 0, 1, 1]), np.array([0, 1, 0, 1]), np.array([1.0, 2.0, 0.5, 3.0]))
    got = dict(zip(r.tolist(), c.tolist()))
    assert got == {1: 0, 0: 1}
    e = np.zeros(0, np.int64)
    assert greedy_assign(e, e, np.zeros(0))[0].size == 0


def test_match_takes_the_single_candidate_and_rejects_far_ones():
    pred = np.array([[0.0, 0.0], [100.0, 0.0]])
    pts = np.array([[1.0, 0.0], [150.0, 0.0]])
    np.testing.assert_array_equal(match(pred, pts, 5.0), [0, -1])


def test_ambiguity_is_resolved_by_looking_one_frame_further():
    # a marker moving +10/frame; two candidates at t+1, equally close to the prediction
    last = np.array([[0.0, 0.0]])
    pred = np.array([[10.0, 0.0]])
    cand = np.array([[10.0, 2.0], [10.0, -2.0]])
    # at t+2 only the path through the second candidate continues
    nxt = np.array([[20.0, -4.0], [60.0, 60.0]])
    assert match(pred, cand, 3.0, last=last, next_points=nxt)[0] == 1
    nxt2 = np.array([[20.0, 4.0]])
    assert match(pred, cand, 3.0, last=last, next_points=nxt2)[0] == 0


def test_exclusive_refuses_a_blob_two_tracks_want_equally():
    pred = np.array([[0.0, 0.0], [2.0, 0.0]])
    merged = np.array([[1.0, 0.0]])
    assert (match(pred, merged, 3.0, exclusive=True) == -1).all()
    # a marker hidden behind another: the blob is clearly the first track's
    own = np.array([[0.1, 0.0]])
    np.testing.assert_array_equal(match(pred, own, 3.0, exclusive=True), [0, -1])


def test_roll_shifts_the_window():
    h = np.arange(2 * 3 * 2, dtype=float).reshape(2, 3, 2)
    new = np.array([[100.0, 101.0], [np.nan, np.nan]])
    r = roll(h, new)
    np.testing.assert_array_equal(r[:, :2], h[:, 1:])
    np.testing.assert_array_equal(r[0, 2], [100, 101])
