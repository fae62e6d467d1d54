"""The per-segment label check of the per-frame fit (mirror.py) on random trees: a segment whose two
markers sit nearly mirror-symmetric about its axis is turned half a turn with those two labels
swapped (every marker still identified: neither the loss gate nor the per-limb check can see it);
the check puts labels and joints right on the next frame, and never fires on sound frames."""

from __future__ import annotations

import numpy as np
import pytest
from cagecap.track.fitting.kinematics import Kinematics
from cagecap.track.fitting.mirror import MirrorCheck, permutations
from cagecap.track.fitting.model import ActorModel
from cagecap.track.fitting.reinit import tait_bryan
from cagecap.track.skeleton import Joint, Skeleton
from test_reinit import _following, _markers, _pose, _random_model


def _with_mirror_segment(m: ActorModel, rng: np.random.Generator) -> tuple[ActorModel, int, int, int]:
    """The random tree with a last joint (3 rotations) on a leaf whose 3 markers are: one on its axis,
    two either side of it, 6 mm short of mirror images -> (model, joint, marker b, marker b')."""
    sk = m.skeleton
    leaf = [j for j in range(1, sk.n_joints) if not np.any(sk.parents == j)][0]
    joints = list(sk.joints) + [Joint("hand", sk.joint_names[leaf], (0.0, 0.0, 150.0), ("rx", "ry", "rz"),
                                      limits=((-180.0, 180.0),) * 3)]  # type: ignore[arg-type]
    sk2 = Skeleton(joints, "random")
    j = sk2.joint_names.index("hand")
    old = np.array([sk2.joint_names.index(n) for n in sk.joint_names])        # the tree may be reordered
    off = np.array([[0.0, 0.0, 90.0], [45.0, 0.0, 45.0], [-45.0, 4.0, 49.0]])
    off = off @ np.linalg.qr(rng.normal(size=(3, 3)))[0].T  # the segment's axes in any direction
    mj = np.concatenate([old[m.marker_joint], [j, j, j]])
    offs = np.vstack([m.marker_offset, off])
    M = mj.size
    z = np.zeros(0, np.int64)
    m2 = ActorModel(skeleton=sk2, labels=tuple(f"m{i}" for i in range(M)), marker_joint=mj, marker_offset=offs,
                    marker_distance=np.linalg.norm(offs, axis=1), marker_weight=np.ones(M), capsule_joint=z,
                    capsule_a=np.zeros((0, 3)), capsule_b=np.zeros((0, 3)), capsule_radius=np.zeros(0),
                    sphere_joint=z, sphere_centre=np.zeros((0, 3)), sphere_radius=np.zeros(0))
    return m2, j, M - 2, M - 1


def _half_turned(kin: Kinematics, m: ActorModel, q: np.ndarray, j: int) -> np.ndarray:
    """The pose with segment j turned half a turn about the axis from its joint to its first marker."""
    R, _, _, _ = kin.forward(q[None])
    a = m.marker_offset[np.flatnonzero(m.marker_joint == j)[0]]
    u = a / np.linalg.norm(a)
    turn = 2 * np.outer(u, u) - np.eye(3)                                 # half a turn about u
    p = int(kin.parents[j])
    L = (R[0, p] @ kin.rest[j]).T @ R[0, j] @ turn
    out = q.copy()
    sl = m.skeleton.param_slice(m.skeleton.joint_names[j])
    out[sl] = tait_bryan(L, [0, 1, 2])
    return out


def test_permutations():
    assert permutations(3, True).shape == (5, 3) and permutations(5, False).shape == (10, 5)
    assert not np.any(np.all(permutations(4, True) == np.arange(4), axis=1))


@pytest.mark.parametrize("seed", [61, 62, 63])
def test_mirror_labels_swapped_on_a_segment_are_put_right(seed):
    rng = np.random.default_rng(seed)
    m, j, b, b2 = _with_mirror_segment(_random_model(rng, 7), rng)
    kin = Kinematics(m.skeleton)
    q = _pose(rng, m.skeleton)
    step = rng.normal(scale=0.004, size=q.size)
    step[:3] = 3.0
    aided, ids = _following(m, q)
    err, wrong, swaps_before = [], [], 0
    for f in range(24):
        qt = np.clip(q + f * step, m.skeleton.lower, m.skeleton.upper)
        X, J = _markers(kin, m, qt)
        X = X + rng.normal(scale=0.3, size=X.shape)
        if f == 10:  # the segment half a turn off, its two side markers' labels swapped, all identified
            st = aided.state
            st.q, st.q_prev = _half_turned(kin, m, st.q, j), None
            st.bound = {int(ids[k]): {b: b2, b2: b}.get(k, k) for k in range(m.n_markers)}
            swaps_before = aided.counts.label_swaps
        res = aided.process(ids, X)
        assert res.fitted, f"frame {f}: {aided.counts}"
        err.append(float(np.linalg.norm(res.joints[j] - J[j]) + np.linalg.norm(res.X[b] - X[b])))
        wrong.append(int(np.sum(res.track_id != ids)))
    print(f"seed {seed}: hand joint + side marker error before {max(err[:10]):.2f} mm, at the swap {err[10]:.1f} mm, "
          f"after {max(err[11:]):.2f} mm; wrong labels {wrong}; counts {aided.counts}")
    assert swaps_before == 0                     # never on the sound frames
    assert aided.counts.label_swaps >= 1 and aided.counts.lost == 0
    assert max(wrong[11:]) == 0 and max(err[11:]) < 3.0


def test_no_check_fires_on_sound_frames_of_random_trees():
    """30 frames of 5 random trees with 0.5 mm noise and markers dropping out: no relabelling."""
    fired = 0
    for seed in range(71, 76):
        rng = np.random.default_rng(seed)
        m = _random_model(rng, 9)
        kin = Kinematics(m.skeleton)
        q = _pose(rng, m.skeleton)
        aided, ids = _following(m, q)
        for f in range(30):
            X, _ = _markers(kin, m, np.clip(q + f * 0.01, m.skeleton.lower, m.skeleton.upper))
            X = X + rng.normal(scale=0.5, size=X.shape)
            keep = rng.random(X.shape[0]) > 0.1
            aided.process(ids[keep], X[keep])
        fired += aided.counts.label_swaps
        assert MirrorCheck(kin, m.marker_joint, m.marker_offset)._checked.any()
    assert fired == 0
