"""The tracker's compiled bookkeeping (track.jit_state: prediction, link gates, the state's update, the
published frame) against its numpy twins in track.tracking: the same ids, flags and cameras in every
frame, positions to 1e-6 mm, on generated takes with the faults that exercise every branch (gaps and
re-links, one-frame glitches, hand-overs, births, tracks that wait for their rigid group and end)."""

from __future__ import annotations

import numpy as np
import pytest
from cagecap.core.cameras import CameraSet
from cagecap.core.rig import load_rig
from cagecap.synth.trajectories import identity_take
from cagecap.track import kernels
from cagecap.track.config import TrackerConfig
from cagecap.track.frame_blobs import FrameBlobs
from cagecap.track.tracking import Tracker, TrackFrame

from .conftest import walking_take


@pytest.fixture(scope="module")
def loaded():
    if not kernels.load():
        pytest.skip("numba unavailable")


def _run(cams: CameraSet, cfg: TrackerConfig, blobs: list, fps: float, doubtful: list | None = None,
         compiled: bool = True) -> tuple[list[TrackFrame], list[TrackFrame], Tracker]:
    """-> the frames as published, the final frames, the tracker at the end."""
    with pytest.MonkeyPatch.context() as m:
        if not compiled:
            m.setattr(kernels, "ready", lambda: False)
        tr = Tracker(cams, cfg, fps=fps)
        live, final = [], []
        for f, b in enumerate(blobs):
            tr.prepare()
            live.append(tr.step(FrameBlobs.from_px(cams, b), doubtful[f] if doubtful else None))
            final.extend(tr.pop_final())
        final.extend(tr.flush())
        return live, final, tr


def _same(a: list[TrackFrame], b: list[TrackFrame]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert np.array_equal(x.ids, y.ids) and np.array_equal(x.flags, y.flags)
        assert np.array_equal(x.cameras, y.cameras)
        np.testing.assert_allclose(x.X, y.X, rtol=0, atol=1e-6)
        np.testing.assert_allclose(x.residual, y.residual, rtol=0, atol=1e-9)
        np.testing.assert_allclose(x.residual_mm, y.residual_mm, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("fps,seed", [(60, 311), (100, 312), (240, 313)])
def test_identity_takes_give_the_same_frames(loaded, fps, seed):
    """Takes with gaps, re-links, glitches and hand-overs at three rates, decision lag 1."""
    take = identity_take(load_rig("synthetic-8cam"), fps=fps, seconds=240 / fps if fps > 100 else 2.0, seed=seed)
    cfg = TrackerConfig()
    cams = CameraSet.from_models(take.cams, take.volume, cfg.volume_margin_mm)
    live, final, tr = _run(cams, cfg, take.blobs, take.fps)
    live_np, final_np, tr_np = _run(cams, cfg, take.blobs, take.fps, compiled=False)
    _same(live, live_np)
    _same(final, final_np)
    # the branches were there: re-links, births after the start, tracks ended
    assert sum(tr.relinks.values()) > 0 and tr.births_after_start > 0
    assert tr.relinks == tr_np.relinks and tr.glitches == tr_np.glitches and tr.refused == tr_np.refused
    assert tr.next_id - 1 > tr.n_tracks  # some tracks ended
    np.testing.assert_array_equal(tr.ids, tr_np.ids)
    np.testing.assert_allclose(tr.err, tr_np.err, rtol=0, atol=1e-9)
    off = ~np.eye(tr.n_tracks, dtype=bool)  # (a track's distance to itself is rounding noise of |a|^2 - 2 a.a + |a|^2)
    np.testing.assert_allclose(tr.groups.s1[off], tr_np.groups.s1[off], rtol=1e-9, atol=1e-6)
    np.testing.assert_array_equal(tr.groups.n, tr_np.groups.n)


def test_two_camera_tracks_and_no_volume_give_the_same_frames(loaded):
    """min_cameras 2 (tentative two-view tracks, two-view links fused with the prediction), no rig
    volume, decision lag 0: the other branches of the gates and of the prediction."""
    take = walking_take(n_frames=120, n_markers=30, seed=314)
    cfg = TrackerConfig(min_cameras=2, decision_lag_frames=0)
    cams = CameraSet.from_models(take.cams, None, cfg.volume_margin_mm)
    live, _, tr = _run(cams, cfg, take.blobs, 100.0, take.doubtful)
    live_np, _, _ = _run(cams, cfg, take.blobs, 100.0, take.doubtful, compiled=False)
    _same(live, live_np)
    assert sum(fr.ids.size for fr in live) > 100 * 25
