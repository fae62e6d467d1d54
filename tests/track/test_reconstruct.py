"""Correspondence + reconstruction of one frame from scratch, and the tracker config schema."""

from __future__ import annotations

import numpy as np
import pytest
from cagecap.core import validation as v
from cagecap.core.cameras import CameraSet
from cagecap.core.errors import ConfigError
from cagecap.core.rig import rig_from_dict
from cagecap.track.config import TrackerConfig, validate_tracker
from cagecap.track.correspondence import reconstruct

from .conftest import walking_take


@pytest.fixture(scope="module")
def take():
    return walking_take(n_frames=3, n_markers=40, seed=11)


def _frame(take, f, cfg):
    cams = CameraSet.from_models(take.cams, take.volume, cfg.volume_margin_mm)
    xn = [cams.normalise(c, take.blobs[f][c]) for c in range(cams.n)]
    return cams, reconstruct(cams, cfg, xn)


@pytest.mark.parametrize("method", ["dlt_lm", "dlt", "midpoint"])
def test_first_frame_reconstruction(take, method):
    cfg = TrackerConfig(triangulation=method)
    cams, pts = _frame(take, 0, cfg)
    truth = take.X[0]
    seen3 = take.vis[0].sum(axis=0) >= 3
    d = np.linalg.norm(pts.X[:, None] - truth[None], axis=2)
    nearest = d.min(axis=1)
    assert np.sum(nearest > 5) == 0  # no ghost, the reflections included
    found = np.unique(d.argmin(axis=1))
    assert set(np.flatnonzero(seen3)) <= set(found.tolist())
    assert np.sqrt(np.mean(nearest ** 2)) < (0.6 if method == "dlt_lm" else 1.0)
    assert np.all(pts.support >= 3)
    # every blob is used by at most one point
    for c in range(cams.n):
        used = pts.obs[c][pts.obs[c] >= 0]
        assert used.size == np.unique(used).size


def test_the_blobs_of_a_point_are_the_marker_s_blobs(take):
    cfg = TrackerConfig()
    cams, pts = _frame(take, 1, cfg)
    truth_id = take.truth_id[1]
    for k in range(pts.X.shape[0]):
        ids = {int(truth_id[c][pts.obs[c, k]]) for c in range(cams.n) if pts.obs[c, k] >= 0}
        assert len(ids) == 1 and -1 not in ids


def test_two_camera_points_only_when_allowed(take):
    cfg = TrackerConfig()
    cams = CameraSet.from_models(take.cams, take.volume, cfg.volume_margin_mm)
    xn = [cams.normalise(c, take.blobs[0][c]) if c < 2 else np.zeros((0, 2)) for c in range(cams.n)]
    assert reconstruct(cams, cfg, xn).X.shape[0] == 0
    two = reconstruct(cams, cfg, xn, min_support=2)
    both = take.vis[0, 0] & take.vis[0, 1]
    assert two.X.shape[0] >= 0.8 * both.sum()


def test_empty_input_gives_empty_arrays(take):
    cfg = TrackerConfig()
    cams = CameraSet.from_models(take.cams)
    pts = reconstruct(cams, cfg, [np.zeros((0, 2)) for _ in range(cams.n)])
    assert pts.X.shape == (0, 3) and pts.obs.shape == (cams.n, 0) and pts.residual.shape == (0,)


def test_tracker_section_is_validated_with_paths(rig8):
    p = v.Problems()
    validate_tracker(p, {"epipolar_px": -1, "bogus": 1, "triangulation": "magic", "min_cameras": 1}, "tracker")
    text = "\n".join(p.items)
    for key in ("tracker.epipolar_px", "tracker.bogus", "tracker.triangulation", "tracker.min_cameras"):
        assert key in text
    rig = rig8.to_dict()
    rig["tracker"] = {"max_gap_frames": "ten"}
    with pytest.raises(ConfigError, match="tracker.max_gap_frames"):
        rig_from_dict(rig)
    rig["tracker"] = {"max_gap_frames": 5, "two_view": "hartley_sturm"}
    cfg = TrackerConfig.from_mapping(rig_from_dict(rig).tracker)
    assert cfg.max_gap_frames == 5 and cfg.two_view == "hartley_sturm"
    with pytest.raises(ConfigError):
        cfg.with_overrides(nonsense=1)
