"""Visibility: facing (docs/algorithms.md §8) and occlusion by the body (capsules, head sphere)."""

from __future__ import annotations

import numpy as np
from cagecap.synth import SyntheticTake
from cagecap.synth.visibility import point_segment_distance, segment_segment_distance

FRONT = ("STRN", "CLAV", "LASI", "RASI")
BACK = ("T10", "RBAK", "LPSI", "RPSI", "C7")


def _front_back_rig(make_rig, yaw_of, **take_kw):  # noqa: ANN001, ANN202
    probe = SyntheticTake(make_rig([[0, 0, 3000]], [[0, 0, 0]]), motion="gym", n_frames=200, seed=4)
    yaw = yaw_of(probe)
    chest = probe.joints(0)[probe.joint_names.index("chest")] + [0, 0, 80]
    fwd = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    rig = make_rig([chest + 3000 * fwd, chest - 3000 * fwd], [chest, chest])
    return SyntheticTake(rig, motion="gym", n_frames=200, seed=4, **take_kw)


def test_far_side_of_torso_is_hidden_from_a_camera_facing_the_chest(make_rig, yaw_of) -> None:
    take = _front_back_rig(make_rig, yaw_of)
    lab = take.labels
    front_cam, back_cam = take.visible(0, 0), take.visible(1, 0)
    for m in FRONT:
        assert front_cam[lab.index(m)] and not back_cam[lab.index(m)], m
    for m in BACK:
        assert back_cam[lab.index(m)] and not front_cam[lab.index(m)], m
    # every marker projects into both images: invisibility comes from the body, not the frame edge
    for c in (0, 1):
        uv = take.projections(c, 0)
        assert np.all(np.isfinite(uv)) and np.all((uv > 0) & (uv < [1280, 1024]))


def test_body_occludes_even_without_the_facing_test(make_rig, yaw_of) -> None:
    """With the facing test off (limit 180 deg), the torso capsules alone hide the far side."""
    take = _front_back_rig(make_rig, yaw_of, facing_limit_deg=180.0)
    lab = take.labels
    for m in ("T10", "RBAK", "LPSI", "RPSI"):
        assert not take.visible(0, 0)[lab.index(m)], m
    for m in ("STRN", "LASI", "RASI"):
        assert not take.visible(1, 0)[lab.index(m)], m
    # and the head sphere hides the back of the head from the front camera
    assert not take.visible(0, 0)[lab.index("LBHD")] and not take.visible(0, 0)[lab.index("RBHD")]
    assert take.visible(0, 0)[lab.index("LFHD")] and take.visible(1, 0)[lab.index("LBHD")]


def test_blobs_are_exactly_the_visible_markers(make_rig, yaw_of) -> None:
    take = _front_back_rig(make_rig, yaw_of)
    for c in (0, 1):
        vis = take.visible(c, 0)
        bl = take.blobs(c, 0)
        uv = take.projections(c, 0)[vis]
        # every visible marker has a blob at its projection (merged blobs aside) and no blob is spurious
        d = np.hypot(bl["x"][:, None] - uv[None, :, 0], bl["y"][:, None] - uv[None, :, 1])
        assert bl.size <= vis.sum() and np.all(d.min(axis=1) < 3.0)
        assert np.sum(d.min(axis=0) < 1e-9) >= vis.sum() - 2 * (vis.sum() - bl.size)


def test_most_markers_seen_by_three_cameras_in_the_8cam_rig(rig8) -> None:
    for motion in ("walk", "gym", "jumps"):
        take = SyntheticTake(rig8, motion=motion, n_frames=128, seed=1)  # one chunk of frames
        seen = np.array([[take.visible(c, f) for c in range(8)] for f in range(0, 128, 8)]).sum(axis=1)
        assert np.mean(seen >= 3) > 0.9, motion
        assert np.mean(seen == 8) < 0.5, motion  # self-occlusion does happen


def test_distance_helpers_against_brute_force() -> None:
    rng = np.random.default_rng(0)
    p, q, a, b = (rng.normal(size=(100, 3)) * 100 for _ in range(4))
    d = segment_segment_distance(p, q, a, b)
    s = np.linspace(0, 1, 101)
    P = p[:, None] + (q - p)[:, None] * s[None, :, None]
    A = a[:, None] + (b - a)[:, None] * s[None, :, None]
    brute = np.linalg.norm(P[:, :, None] - A[:, None], axis=3).min(axis=(1, 2))
    assert np.all(d <= brute + 1e-9) and np.all(brute - d < 2.0)
    c = rng.normal(size=(100, 3)) * 100
    brute_p = np.linalg.norm(P - c[:, None], axis=2).min(axis=1)
    dp = point_segment_distance(c, p, q)
    assert np.all(dp <= brute_p + 1e-9) and np.all(brute_p - dp < 2.0)
