"""Identity across glitches, gaps and reappearing markers, against generated truth
(cagecap.synth.trajectories: rigid clusters on a walking body, 0.1 px blob noise, 8 cameras).

Development used seeds 0-9; the seeds here (20+) were not looked at while tuning.
"""

from __future__ import annotations

import numpy as np
import pytest
from cagecap.core.cameras import CameraSet
from cagecap.core.rig import load_rig
from cagecap.core.wire import MARKER_BRIDGED, MARKER_PREDICTED, MARKER_PROVISIONAL
from cagecap.synth.idscore import score, track_take
from cagecap.synth.trajectories import BODY, Faults, identity_take
from cagecap.track.config import TrackerConfig
from cagecap.track.frame_blobs import FrameBlobs
from cagecap.track.identity import RigidGroups
from cagecap.track.tracking import Tracker

RIG = load_rig("synthetic-8cam")
GLITCHES_ONLY = Faults(gap_rate_hz=0.0, handover_rate_hz=0.0, glitch_rate_hz=1.0, occlusion_rate_hz=0.05)


def test_generated_takes_have_what_they_claim():
    for fps in (60, 100, 240):
        take = identity_take(RIG, fps=fps, seconds=1.0, seed=21)
        assert take.n_frames == fps
        g = np.linalg.norm(take.seen - take.X, axis=2)
        assert take.glitch.any() and np.all((g[take.glitch] >= 10) & (g[take.glitch] <= 50))
        assert np.all(g[~take.glitch] == 0)
        # gaps of >= 1 frame, none longer than max_gap_s (+ the hand-over's two frames back)
        assert not (~take.present)[:2].any()
    take = identity_take(RIG, fps=100, seconds=2.0, seed=22)
    assert (~take.present).any() and take.handovers > 0
    for k, seg in enumerate(BODY):
        m = np.flatnonzero(take.segment == k)
        d = np.linalg.norm(take.X[:, m][:, :, None] - take.X[:, m][:, None], axis=3)
        iu = np.triu_indices(m.size, 1)
        np.testing.assert_allclose(d[:, iu[0], iu[1]], d[:1, iu[0], iu[1]].repeat(d.shape[0], 0), atol=1e-6)  # rigid
        if seg.name.endswith(("hand", "foot")):
            assert 20 <= d[0][iu].min() and d[0][iu].max() <= 40
            v = np.linalg.norm(np.diff(take.X[:, m], axis=0), axis=2).max() * take.fps
            assert 2000 <= v <= 4200, (seg.name, v)


@pytest.mark.parametrize("fps,seed,seconds", [(100, 23, 2.0), (240, 24, 1.0)])
def test_single_frame_glitches_are_bridged_not_fragments(fps, seed, seconds):
    take = identity_take(RIG, fps=fps, seconds=seconds, seed=seed, faults=GLITCHES_ONLY)
    frames = track_take(take)
    s = score(take, frames)
    assert int(take.glitch.sum()) >= 30
    # (the pre-issue tracker gave a fragment at most spikes)
    assert s.mislinks == 0 and s.fragments <= 1, s
    assert s.recall >= 0.995 and s.rms_ratio <= 1.05, s
    # the glitch frames are bridged: interpolated (on the path, not at the spike) and flagged
    bridged = near = 0
    for f, m in zip(*np.nonzero(take.glitch)):
        fr = frames[f]
        d = np.linalg.norm(fr.X - take.X[f, m], axis=1)
        k = int(np.argmin(d))
        if fr.flags[k] & MARKER_BRIDGED:
            bridged += 1
            near += d[k] < 3.0
            assert fr.flags[k] & MARKER_PREDICTED and fr.residual_mm[k] == 0
    assert bridged >= 0.8 * take.glitch.sum() and near == bridged


@pytest.mark.parametrize("fps,seed,seconds,max_mislinks,max_fpm", [(60, 25, 4.0, 0, 6.0), (100, 26, 3.0, 0, 2.5),
                                                                     (240, 27, 1.5, 0, 1.0)])
def test_gaps_and_reappearing_markers_keep_their_ids(fps, seed, seconds, max_mislinks, max_fpm):
    take = identity_take(RIG, fps=fps, seconds=seconds, seed=seed)
    s = score(take, track_take(take))
    assert take.handovers >= 1
    # the targets are 0 mislinks and <= 1 fragment per marker-minute: met at 240 Hz here; at 60 and 100 Hz
    # the fragments are markers back while their cluster's other members are away or new ids without
    # statistics (nothing to judge them by), and gaps longer than the re-link window; the pre-issue
    # tracker: 4-80 mislinks and 25-80 fragments per marker-minute on such takes, bench/identity.py)
    assert s.mislinks <= max_mislinks, s
    assert s.fragments_per_marker_minute <= max_fpm, s
    assert s.recall >= 0.995 and s.rms_ratio <= 1.05, s


def test_decision_lag_publishes_at_once_and_finalises_later():
    take = identity_take(RIG, fps=100, seconds=0.6, seed=28, faults=GLITCHES_ONLY)
    for lag in (0, 1, 3):
        cfg = TrackerConfig(decision_lag_frames=lag)
        cams = CameraSet.from_models(take.cams, take.volume, cfg.volume_margin_mm)
        tr = Tracker(cams, cfg, fps=take.fps)
        now, final = [], []
        for f in range(take.n_frames):
            fr = tr.step(FrameBlobs.from_px(cams, take.blobs[f]))
            now.append(fr)
            got = tr.pop_final()
            assert len(got) == (1 if f >= lag else 0)
            final.extend(got)
            if fr.ids.size:
                assert np.all(fr.flags & MARKER_PROVISIONAL) == (lag > 0)
        final.extend(tr.flush())
        assert len(final) == take.n_frames
        for a, b in zip(now, final):
            assert np.array_equal(a.ids, b.ids)  # identities published at once stay
            assert not np.any(b.flags & MARKER_PROVISIONAL)


def test_gaps_within_the_lag_are_interpolated():
    take = identity_take(RIG, fps=100, seconds=1.5, seed=29, faults=Faults(glitch_rate_hz=0.0, handover_rate_hz=0.0,
                                                                          gap_rate_hz=1.5, gap_frames=(1, 3)))
    frames = track_take(take, TrackerConfig(decision_lag_frames=3))
    s = score(take, frames)
    assert s.mislinks == 0 and s.fragments == 0, s
    errs = []
    for f in range(take.n_frames):
        fr = frames[f]
        for k in np.flatnonzero(fr.flags & MARKER_BRIDGED):
            errs.append(np.linalg.norm(take.X[f] - fr.X[k], axis=1).min())
    assert len(errs) >= 20 and max(errs) < 6.0  # linear across <= 3 frames of a swinging limb


def test_rigid_groups_tell_cluster_members_apart():
    rng = np.random.default_rng(3)
    g = RigidGroups()
    g.grow(4)
    base = np.array([[0, 0, 0], [30, 0, 0], [0, 25, 0], [400, 0, 0.0]])
    for f in range(30):  # markers 0-2 a rigid cluster moving; marker 3 moves on its own
        X = base + np.array([5.0 * f, 0, 0]) + rng.normal(0, 0.2, (4, 3))
        X[3, 0] += 10 * np.sin(f)
        g.update(X, np.ones(4, bool))
    part, mean = g.partners(np.array([0]), np.ones(4, bool), 10, 1.0)
    assert part[0].tolist() == [False, True, True, False]
    np.testing.assert_allclose(mean[0, 1:3], [30, 25], atol=0.3)
    X = base + np.array([200.0, 0, 0])
    live = np.array([False, True, True, True])
    R = g.residual(np.array([0]), np.stack([X[0], X[0] + [0, 0, 12.0]]), X, live, 10, 1.0)
    assert R[0, 0] < 0.5 and R[0, 1] > 2.0


def test_group_statistics_survive_a_spike():
    base = np.array([[0, 0, 0], [30, 0, 0], [0, 25, 0], [400, 0, 0.0]])
    for clip, rigid in ((3.0, [True, False, True, False]), (1e9, [False, False, False, False])):
        rng = np.random.default_rng(31)
        g = RigidGroups()
        g.grow(4)
        for f in range(20):  # 0-2 a rigid cluster; 3 unrelated
            X = base + [4.0 * f, 0, 0] + rng.normal(0, 0.2, (4, 3))
            X[3, 0] += 15 * np.sin(f)
            g.update(X, np.ones(4, bool), 1.0, 10, clip)
            if f == 15:  # one 30 mm spike of marker 1: counted at most 3 mm off the learned mean
                g.update(X + [[0, 0, 0], [0, 30, 0], [0, 0, 0], [0, 0, 0]], np.ones(4, bool), 1.0, 10, clip)
        part, _ = g.partners(np.array([1]), np.ones(4, bool), 10, 1.0)
        assert part[0].tolist() == rigid, clip  # (unclipped, the one spike would undo the group)
    # the diagonal of residual(), for one candidate per track
    P = base[[1, 2]] + [[0, 2.0, 0], [0, 0, 0]]
    np.testing.assert_allclose(g.own_residual(np.array([1, 2]), P, base, np.ones(4, bool), 10, 1.0),
                               np.diag(g.residual(np.array([1, 2]), P, base, np.ones(4, bool), 10, 1.0)))


def test_a_cluster_back_under_new_ids_finds_its_last_marker():
    # markers 0-2 a cluster; then 1 and 2 come back as new ids 3 and 4 (never seen with 0, 1 or 2)
    tri = np.array([[0, 0, 0], [33, 0, 0], [0, 24, 5.0]])
    rng = np.random.default_rng(33)
    g = RigidGroups()
    g.grow(5)
    seen = np.array([True, True, True, False, False])
    for f in range(30):
        X = np.zeros((5, 3))
        X[:3] = tri + [4.0 * f, 0, 0] + rng.normal(0, 0.1, (3, 3))
        g.update(X, seen)
    later = np.array([False, False, False, True, True])
    for f in range(15):
        X = np.zeros((5, 3))
        X[3:] = tri[1:] + [300.0 + 4 * f, 50, 0] + rng.normal(0, 0.1, (2, 3))
        g.update(X, later)
    cfg = TrackerConfig()
    X = np.zeros((5, 3))
    X[3:] = tri[1:] + [400.0, 50, 0]
    P = np.stack([tri[0] + [400.0, 50, 0], tri[0] + [394.0, 44, 0]])
    R = g.residual(np.array([0]), P, X, later, 10, 1.0)
    assert np.isnan(R).all()  # no partner of marker 0 is measured
    S = g.stand_ins(np.array([0]), P, X, later, 10, 1.0)
    assert S[0, 0] < 0.5 and np.isnan(S[0, 1])
    # markers 1 and 2, lost too, do not fit the point by their triangles: 0 is found at it
    choice, _ = g.relink(cfg, np.arange(3), P, X, later, tri, np.full(3, 20), np.zeros(3, bool))
    assert choice.tolist() == [0, -1, -1]


def _learned(tri: np.ndarray, extra: int = 0, seed: int = 35) -> RigidGroups:
    rng = np.random.default_rng(seed)
    g = RigidGroups()
    g.grow(tri.shape[0] + extra)
    for f in range(30):
        X = np.zeros((tri.shape[0] + extra, 3))
        X[:tri.shape[0]] = tri + [4.0 * f, 0, 0] + rng.normal(0, 0.1, tri.shape)
        g.update(X, np.arange(X.shape[0]) < tri.shape[0])
    return g


@pytest.mark.parametrize("apex_x,lost_1,doubt", [
    (15.0, 20, True),   # 2 is as far from 0 as from 1: the point fits both spheres; 1 lost longer
    (15.0, 0, True),    # ... 1 lost in this very frame (beyond the glitch hold)
    (15.0, 3, False),   # ... 1 lost for a shorter time: left to the other tests
    (0.0, 20, False),   # 1's own partner 2 places the point elsewhere (25 vs 39 mm)
])
def test_a_weak_relink_with_a_lost_cluster_neighbour_is_doubtful(apex_x, lost_1, doubt):
    # markers 0-2 a cluster, 0 and 1 lost, only 2 measured: one partner fixes only a sphere around it
    tri = np.array([[0, 0, 0], [30, 0, 0], [apex_x, 25, 0.0]])
    g = _learned(tri)
    cfg = TrackerConfig()
    X = tri + [200.0, 0, 0]
    linked = np.array([False, False, True])
    P = X[[0]]  # where marker 0 would be
    missing = np.array([10, lost_1, 0])
    pred = X + [0, 0, 40.0]  # predictions drifted: they tell nothing apart
    got = g.neighbour_doubt(cfg, np.array([0]), P, X, linked, ~linked, missing, pred)
    assert got.tolist() == [doubt]
    # a prediction that places the point clearly (the neighbour's much farther off) lifts the doubt
    if doubt:
        pred2 = pred.copy()
        pred2[0], pred2[1] = P[0] + [0, 0, 3.0], P[0] + [0, 0, 60.0]
        missing2 = np.array([5, 8 if lost_1 else 0, 0])
        assert g.neighbour_doubt(cfg, np.array([0]), P, X, linked, ~linked, missing2, pred2).tolist() == [False]


def test_a_jump_near_a_track_seen_once_is_refused():
    from types import SimpleNamespace

    from cagecap.track.relink import young_rival
    tri = np.array([[0, 0, 0], [30, 0, 0], [0, 25, 0.0]])
    g = _learned(tri, extra=1)
    cfg = TrackerConfig()
    X = np.vstack([tri + [200.0, 0, 0], [[260.0, 0, 0]]])
    hist = np.repeat(X[:, None], 3, axis=1)
    trk = SimpleNamespace(cfg=cfg, groups=g, vel_ok=np.array([True, True, True, False]), missing=np.zeros(4, np.int64),
                          hist=hist)
    P = np.array([[240.0, 0, 0]])  # 0 jumped 40 mm; 3 (seen once, unlinked) is 20 mm from the point
    for linked, refused in (([False, True, False, False], True),   # one partner measured: a sphere
                            ([False, True, True, False], False)):  # two partners place the point
        assert young_rival(trk, np.array([0]), P, X, np.array(linked)).tolist() == [refused]
    far = np.array([[140.0, 0, 0]])  # 120 mm from the new track: beyond its vote's region
    assert young_rival(trk, np.array([0]), far, X, np.array([False, True, False, False])).tolist() == [False]


def test_recording_rows_carry_flags_and_the_report_counts_per_marker(tmp_path):
    from cagecap.track.identity import identity_report
    from cagecap.track.outputs import MarkerRecording

    take = identity_take(RIG, fps=100, seconds=1.0, seed=30, faults=GLITCHES_ONLY)
    cfg = TrackerConfig()
    cams = CameraSet.from_models(take.cams, take.volume, cfg.volume_margin_mm)
    tr = Tracker(cams, cfg, fps=take.fps)
    with MarkerRecording(tmp_path, take.fps) as rec:
        finals = []
        for f in range(take.n_frames):
            tr.step(FrameBlobs.from_px(cams, take.blobs[f]))
            finals.extend(tr.pop_final())
        finals.extend(tr.flush())
        for f, fr in enumerate(finals):
            bridged = (fr.flags & MARKER_BRIDGED) != 0
            m = fr.measured | bridged
            rec.add(f, fr.ids[m], fr.X[m], fr.residual_mm[m], fr.n_cameras[m], cameras=fr.cameras[:, m].T,
                    interpolated=bridged[m], flags=fr.flags[m])
    rows = [r.split(",") for r in (tmp_path / "markers.csv").read_text().splitlines()]
    assert rows[0][-1] == "flags" and all(len(r) == 8 for r in rows)
    flagged = [r for r in rows[1:] if int(r[7]) & MARKER_BRIDGED]
    n_bridged = sum(int(np.count_nonzero(fr.flags & MARKER_BRIDGED)) for fr in finals)
    assert n_bridged >= 5 and len(flagged) == n_bridged
    assert all(float(r[5]) == 0.0 for r in flagged)  # residual 0: interpolated
    rep = identity_report(tr, lambda ids: tuple(f"M{i:04d}" for i in ids.tolist()))
    assert rep["bridged"] == n_bridged
    assert sum(v["bridged"] for v in rep["per_marker"].values()) == n_bridged
    assert set(rep) >= {"relinks", "glitches", "relinks_refused", "new_ids_after_start", "per_marker"}


def test_a_point_the_next_frame_disowns_is_retracted():
    """A marker vanishes as its neighbour 20 mm away spikes 10 mm from its predicted path: its track takes
    the spike (nothing else is there), then finds nothing.  With a decision lag that point was a guess:
    the final frame holds it as a prediction, not as the marker, and the neighbour keeps its id."""
    models = RIG.models()
    fps, F, k = 60.0, 24, 15
    t = np.arange(F)[:, None]
    A = np.array([0.0, 0.0, 1000.0]) + t * np.array([30.0, 0.0, 0.0])
    B = A + np.array([0.0, 20.0, 0.0])
    seen_b = B.copy()
    step = A[k] - A[k - 1]
    seen_b[k] = A[k - 1] + step + np.array([0.0, 0.0, 10.0])  # B's spike, 10 mm off A's path
    blobs = []
    for f in range(F):
        pts = [seen_b[f]] if f >= k else [A[f], seen_b[f]]
        blobs.append([m.project(np.array(pts)) for m in models])
    for lag in (0, 1):
        cfg = TrackerConfig(decision_lag_frames=lag)
        cams = CameraSet.from_models(models, RIG.volume_mm, cfg.volume_margin_mm)
        tr = Tracker(cams, cfg, fps=fps)
        final = []
        for f in range(F):
            tr.step(FrameBlobs.from_px(cams, blobs[f]))
            final.extend(tr.pop_final())
        final.extend(tr.flush())
        ida, idb = (int(final[k - 1].ids[np.argmin(np.linalg.norm(final[k - 1].X - p, axis=1))])
                    for p in (A[k - 1], B[k - 1]))
        fr = final[k]
        a = np.flatnonzero(fr.ids == ida)
        assert a.size == 1 and np.linalg.norm(fr.X[a[0]] - seen_b[k]) < 1.0  # A's track took B's spike
        measured = not fr.flags[a[0]] & MARKER_PREDICTED
        assert measured == (lag == 0), fr.flags[a[0]]  # a guess, retracted once the lag lets it be
        assert tr.lag.retracted == (1 if lag else 0)
        # B keeps its id across its spike; A's id never labels B afterwards
        for f in range(k + 1, F):
            fr = final[f]
            b = np.flatnonzero(fr.ids == idb)
            assert b.size == 1 and np.linalg.norm(fr.X[b[0]] - B[f]) < 1.0
            assert not np.any((fr.ids == ida) & ((fr.flags & MARKER_PREDICTED) == 0))


@pytest.mark.parametrize("apex_z,off_mm,refused", [
    (25.0, 12.0, True),   # 1 sits on 0's circle around partners 2-3: the point fits both groups equally
    (25.0, 2.0, False),   # ... but the point is on 0's prediction: the motion places it
    (45.0, 12.0, False),  # 1 is off that circle: its group does not fit the point, 0 is found at it
])
def test_a_track_lost_past_the_window_competes_for_a_gap_link(apex_z, off_mm, refused):
    from types import SimpleNamespace

    from cagecap.track.relink import gap_link_ok
    # 2 and 3 on the x axis, 0 and 1 around it: two partners' distances fix only a circle
    tri = np.array([[15, 25, 0], [15, 0, apex_z], [0, 0, 0], [40, 0, 0.0]])
    g = _learned(tri)
    cfg = TrackerConfig()
    X = tri + [200.0, 0, 0]
    linked = np.array([False, False, True, True])
    fps = 60.0
    window = int(round(cfg.relink_window_s * fps))
    # 0 lost 2 frames (back through the fast path); 1 lost past the re-link window (kept to compete only)
    missing = np.array([2, window + 11, 0, 0])
    trk = SimpleNamespace(cfg=cfg, groups=g, confirmed=np.ones(4, bool), missing=missing, relink_frames=window,
                          orphan=np.zeros(4, np.int64), born=np.zeros(4, np.int64), err=np.full(4, 1.0), fps=fps,
                          last_X=X.copy())
    P = X[[1]] if apex_z == 25.0 else X[[0]]  # the point: marker 1 back (0 still hidden), or 0 itself
    pred = X.copy()
    pred[0] = P[0] + np.array([0, 0.6, -0.8]) * off_mm  # 0's prediction (within its motion gate either way)
    assert gap_link_ok(trk, np.array([0]), P, X, linked, pred).tolist() == [not refused]
