"""The tracker through a range of motion: a joint that starts to move after standing still does not
shred its markers into new ids.

The tracker learns rigid groups online from every frame so far; before a joint first moves, the
markers on both sides of it look like one rigid group.  When it starts to move (the next exercise of
a range of motion, fast and accelerating), that group deforms: it must not veto its markers' links
(a deforming group cannot judge), or every marker past the joint loses its id for a frame and comes
back under a new one.  Counted against the generated truth: id changes of markers that stayed in
view of 3 or more cameras."""

from __future__ import annotations

import numpy as np
import pytest


def _breaks_in_view(seed: int, frames: int) -> tuple[int, int, int]:
    """A generated human's range of motion (1 s exercises) through the tracker -> (new ids of markers
    seen by >= 3 cameras at the change and in the 3 frames before it, markers, ids)."""
    from cagecap.core.cameras import CameraSet
    from cagecap.core.rig import load_rig
    from cagecap.synth import SyntheticTake
    from cagecap.synth.bodies import make_actor
    from cagecap.track.config import TrackerConfig
    from cagecap.track.frame_blobs import FrameBlobs
    from cagecap.track.tracking import Tracker

    rig = load_rig("synthetic-8cam")
    take = SyntheticTake(rig, motion="rom", n_frames=frames, seed=seed, actor=make_actor(f"random:{seed}", "pig"),
                         gym_exercise_s=1.0)
    cfg = TrackerConfig.from_mapping(dict(rig.tracker), rig.source_path)
    cams = CameraSet.from_models([take.camera(c).model for c in take.camera_ids], rig.volume_mm, cfg.volume_margin_mm)
    tr = Tracker(cams, cfg, fps=take.fps)
    out = []
    for f in range(frames):
        b = [take.blobs(c, f, noise_px=0.1) for c in range(len(take.camera_ids))]
        px = [np.stack([x["x"], x["y"]], axis=1) if x.size else np.zeros((0, 2)) for x in b]
        tr.step(FrameBlobs.from_px(cams, px))
        out.extend(tr.pop_final())
    out.extend(tr.flush())
    T = take.range_arrays("markers", 0, frames)                                   # (F, M, 3)
    views = np.sum([[take.visible(c, f) for f in range(frames)] for c in range(len(take.camera_ids))], axis=0)
    M = T.shape[1]
    owner_id = np.full((frames, M), -1)
    for f, fr in enumerate(out):
        d = np.linalg.norm(fr.X[:, None] - T[f][None], axis=2)
        if d.size:
            j = d.argmin(axis=1)
            ok = fr.measured & (d[np.arange(j.size), j] < 15.0)
            owner_id[f, j[ok]] = fr.ids[ok]
    breaks = 0  # a new id for a marker that stayed in view (an id taken back later counts too)
    for m in range(M):
        had: set[int] = set()
        for f in np.flatnonzero(owner_id[:, m] >= 0).tolist():
            i = int(owner_id[f, m])
            if had and i not in had and views[max(f - 3, 0):f + 1, m].min() >= 3:
                breaks += 1
            had.add(i)
    ids = len({int(i) for fr in out for i in fr.ids})
    return breaks, M, ids


@pytest.mark.parametrize("seed", [611])
def test_markers_in_view_keep_their_ids_when_a_joint_starts_to_move(seed):
    breaks, M, ids = _breaks_in_view(seed, 320)
    print(f"random:{seed}: {M} markers, {ids} ids, {breaks} new ids in view of >= 3 cameras")
    # measured: 47 new ids (120 ids) when a deforming group still vetoes links, 5 (72 ids) when it cannot judge
    assert breaks <= 20
