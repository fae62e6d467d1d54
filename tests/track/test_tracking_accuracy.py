"""Accuracy of reconstruction + tracking against generated truth (the tracker's accuracy bars).

The synthetic cage (synth): 8 calibrated cameras, the walking actor's ~60 markers with
body self-occlusion, merged spots, 2 static reflections per camera, blobs with 0.1 px noise.
"""

from __future__ import annotations

import numpy as np
import pytest
from cagecap.core.cameras import CameraSet
from cagecap.core.wire import MARKER_NEW, MARKER_PREDICTED
from cagecap.track.config import TrackerConfig
from cagecap.track.frame_blobs import FrameBlobs
from cagecap.track.tracking import Tracker

from .conftest import Take, evaluate, walking_take


def track(take: Take, cfg: TrackerConfig | None = None):
    cfg = cfg or TrackerConfig()
    cams = CameraSet.from_models(take.cams, take.volume, cfg.volume_margin_mm)
    tr = Tracker(cams, cfg)
    out, flags = [], []
    for f in range(len(take.blobs)):
        xn = [cams.normalise(c, take.blobs[f][c]) for c in range(cams.n)]
        fr = tr.step(xn, take.doubtful[f] if take.doubtful else None)
        m = fr.measured
        out.append((fr.ids[m], fr.X[m]))
        flags.append(fr.flags)
    return out, flags


@pytest.fixture(scope="module")
def walk1000() -> Take:
    return walking_take(1000, seed=0)


def test_walk_1000_frames_meets_the_bars(walk1000):
    out, _ = track(walk1000)
    s = evaluate(walk1000, out)
    assert walk1000.X.shape[1] >= 40
    assert walk1000.blobs[0][0].shape[0] >= 2  # reflections are in the data
    assert s.recall >= 0.995, s
    assert s.rms_mm <= 0.5, s
    assert s.switches == 0, s
    assert s.ghosts_per_frame < 0.1, s


def test_markers_are_acquired_in_any_frame(walk1000):
    # start the tracker at frame 500: it must find the markers there, not only in frame 0
    sub = Take(walk1000.cams, walk1000.X[500:700], walk1000.vis[500:700], walk1000.blobs[500:700], [],
               walk1000.volume, doubtful=walk1000.doubtful[500:700])
    out, flags = track(sub)
    assert out[0][0].size >= 0.9 * np.sum(sub.vis[0].sum(axis=0) >= 3)
    assert np.all(flags[0] & MARKER_NEW)
    s = evaluate(sub, out)
    assert s.recall >= 0.99 and s.switches == 0


def test_ids_survive_a_total_blackout_of_a_few_frames():
    take = walking_take(n_frames=120, seed=3)
    for f in range(60, 64):  # every camera loses everything for 4 frames
        take.blobs[f] = [np.zeros((0, 2)) for _ in take.cams]
        take.vis[f] = False
    cfg = TrackerConfig()
    cams = CameraSet.from_models(take.cams, take.volume, cfg.volume_margin_mm)
    tr = Tracker(cams, cfg)
    before = after = None
    for f in range(120):
        fr = tr.step([cams.normalise(c, take.blobs[f][c]) for c in range(cams.n)])
        if f == 59:
            before = set(fr.ids[fr.measured].tolist())
        if 60 <= f < 64:
            assert np.all(fr.flags & MARKER_PREDICTED)  # predicted across the gap, flagged
        if f == 66:
            after = set(fr.ids[fr.measured].tolist())
    assert before and after
    assert len(before & after) >= 0.9 * len(before)  # the same ids come back


def test_ghosts_from_static_reflections_do_not_become_markers():
    take = walking_take(n_frames=150, n_markers=20, reflections=6, seed=5)
    out, _ = track(take)
    s = evaluate(take, out)
    assert s.ghosts_per_frame < 0.05
    assert s.switches == 0


@pytest.mark.parametrize("n_cams,n_markers", [(2, 15), (16, 59), (32, 40)])  # 59: all the actor wears
def test_any_number_of_cameras(n_cams, n_markers):
    take = walking_take(n_frames=60, n_markers=n_markers, n_cams=n_cams, seed=n_cams)
    if n_cams == 2:  # only two views exist: allow 2-camera markers, confirmed over 3 frames
        cfg = TrackerConfig(min_cameras=2)
        take.vis[:] = take.vis & take.vis.all(axis=1, keepdims=True)  # truth: what both see
    else:
        cfg = TrackerConfig()
    out, _ = track(take, cfg)
    s = evaluate(take, out)
    assert s.switches == 0
    assert s.recall >= (0.9 if n_cams == 2 else 0.99), s
    assert s.rms_mm <= (1.5 if n_cams == 2 else 0.5), s


def test_prepare_between_frames_changes_nothing_and_pipeline_blobs_match():
    # the live tracker computes the next frame's predictions after publishing (Tracker.prepare):
    # the result must be what a step without it gives, bit for bit; and the pipeline's one-pass
    # FrameBlobs (flat undistortion) must equal the per-camera normalisation
    take = walking_take(n_frames=80, n_markers=30, seed=7)
    cfg = TrackerConfig()
    cams = CameraSet.from_models(take.cams, take.volume, cfg.volume_margin_mm)
    a, b = Tracker(cams, cfg), Tracker(cams, cfg)
    for f in range(80):
        raw = take.blobs[f]
        fb = FrameBlobs.from_px(cams, raw)
        xn = [cams.normalise(c, raw[c]) for c in range(cams.n)]
        for k in range(cams.n):
            np.testing.assert_allclose(fb.xn[k], xn[k], atol=1e-12)
        fa = a.step(xn)
        fbr = b.step(fb)
        b.prepare()
        assert np.array_equal(fa.ids, fbr.ids) and np.array_equal(fa.flags, fbr.flags)
        np.testing.assert_allclose(fa.X, fbr.X, atol=1e-9)
    assert a.n_tracks >= 25
