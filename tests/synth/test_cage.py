"""Virtual cages (synth.cage) and the tracker's yardstick (synth.evaluation) against what they claim."""

from __future__ import annotations

import numpy as np
import pytest
from cagecap.synth import SyntheticTake
from cagecap.synth.cage import RING, actor_with_markers, ring_rig
from cagecap.synth.evaluation import score_tracking, take_arrays


@pytest.mark.parametrize("n", [2, 5, 16, 32])
def test_ring_rig_cameras_surround_and_see_the_volume(n: int) -> None:
    rig = ring_rig(n)
    assert len(rig.cameras) == n and all(c.calibrated and c.backend == "synthetic" for c in rig.cameras)
    centres = np.array([m.center for m in rig.models()])
    np.testing.assert_allclose(np.hypot(centres[:, 0], centres[:, 1]), RING.radius_mm, atol=1e-6)
    assert set(np.round(centres[:, 2]).tolist()) <= set(RING.heights_mm)
    assert len({tuple(np.round(c, 3)) for c in centres}) == n  # no two cameras in one place
    target = np.array([RING.target_mm])
    for m in rig.models():  # the aim point lands at the principal point
        np.testing.assert_allclose(m.project(target)[0], m.K[:2, 2], atol=1e-6)


def test_actor_with_markers_is_the_same_actor_with_fewer_markers(rig8) -> None:
    full = SyntheticTake(rig8, motion="walk", n_frames=5, seed=4)
    for n, seed in ((12, 0), (30, 7), (full.actor.n_markers, 1)):
        actor = actor_with_markers(full.actor, n, seed)
        part = SyntheticTake(rig8, motion="walk", n_frames=5, seed=4, actor=actor)
        keep = [full.labels.index(lab) for lab in part.labels]
        assert len(part.labels) == n and keep == sorted(keep)
        for f in part.frames:
            np.testing.assert_allclose(part.markers(f), full.markers(f)[keep], atol=1e-9)
    with pytest.raises(ValueError, match="n_markers"):
        actor_with_markers(full.actor, full.actor.n_markers + 1)


def test_take_arrays_and_the_score_of_a_perfect_and_a_faulty_tracker(rig8) -> None:
    st = SyntheticTake(rig8, motion="walk", n_frames=6, seed=2, static_reflections=3)
    a = take_arrays(st, noise_px=0.05)
    F, M = a.X.shape[:2]
    assert a.vis.shape == (F, len(a.cams), M) and len(a.blobs) == F == len(a.truth_id)
    for f in range(F):
        for c in range(len(a.cams)):
            ids, xy = a.truth_id[f][c], a.blobs[f][c]
            assert np.sum(ids == -1) == 3  # the camera's three reflections
            # an isolated spot (no other spot within 10 px) is one blob at its marker's projection
            uv_all = st.projections(c, int(st.frames[f]))
            spots = np.vstack([uv_all[a.vis[f, c]], st.static_reflections(c)[:, :2]])
            d = np.linalg.norm(spots[:, None] - spots[None], axis=2) + np.eye(len(spots)) * 1e9
            isolated = set(np.flatnonzero(a.vis[f, c])[d.min(axis=1)[:int(a.vis[f, c].sum())] > 10].tolist())
            sel = np.array([i in isolated for i in ids])
            assert sel.sum() >= 0.5 * a.vis[f, c].sum()
            assert np.all(np.linalg.norm(xy[sel] - uv_all[ids[sel]], axis=1) < 0.5)
    seen = a.vis.sum(axis=1) >= 2
    perfect = [(np.flatnonzero(seen[f]), a.X[f][seen[f]]) for f in range(F)]
    s = score_tracking(a, perfect)
    assert (s.recall, s.rms_mm, s.ghosts_per_frame, s.switches) == (1.0, 0.0, 0.0, 0)
    faulty = []
    for f, (ids, xyz) in enumerate(perfect):
        xyz = xyz + np.array([0.0, 0.0, 1.0])  # 1 mm off, one ghost per frame, two ids swapped at frame 3
        ids = ids.copy()
        if f >= 3:
            ids[[0, 1]] = ids[[1, 0]]
        faulty.append((np.append(ids, 999), np.vstack([xyz, [[5000.0, 0.0, 0.0]]])))
    s = score_tracking(a, faulty)
    assert s.recall == 1.0 and s.rms_mm == pytest.approx(1.0) and s.ghosts_per_frame == 1.0
    assert s.switches == 2 and s.n_ids == len(perfect[0][0])
