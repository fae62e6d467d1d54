"""The per-frame fit on any joint tree: re-initialisation from labelled markers (a closed-form pose
per segment, then the joint angles) and the tracker's recovery from a diverged pose, against
generated truth on random trees (not the default human)."""

from __future__ import annotations

import numpy as np
import pytest
from cagecap.track.fitting.aided import FIT_OK, FIT_REINIT, FIT_TIMEOUT, ModelAidedTracker
from cagecap.track.fitting.kinematics import Kinematics
from cagecap.track.fitting.model import ActorModel
from cagecap.track.fitting.reinit import reinitialise, tait_bryan
from cagecap.track.skeleton import Joint, Skeleton, axis_rotations

AXES = ("rx", "ry", "rz")


def _random_model(rng: np.random.Generator, n_joints: int) -> ActorModel:
    """A random tree (each joint hangs off an earlier one), 1-3 rotations per joint in random order,
    3 markers per segment off its bone."""
    joints = [Joint("j0", None, (0.0, 0.0, 0.0), ("tx", "ty", "tz", "rz", "ry", "rx"))]
    for j in range(1, n_joints):
        parent = f"j{int(rng.integers(0, j))}"
        off = rng.normal(size=3)
        off = tuple(float(v) for v in 200.0 * off / np.linalg.norm(off))
        dofs = tuple(rng.permutation(AXES)[: int(rng.integers(1, 4))])
        limits = tuple((-100.0, 100.0) for _ in dofs)
        joints.append(Joint(f"j{j}", parent, off, dofs, limits=limits))  # type: ignore[arg-type]
    sk = Skeleton(joints, "random")
    mj = np.repeat(np.arange(n_joints), 3)
    off = rng.normal(scale=60.0, size=(mj.size, 3))
    M = mj.size
    z = np.zeros(0, np.int64)
    return ActorModel(skeleton=sk, labels=tuple(f"m{i}" for i in range(M)), marker_joint=mj, marker_offset=off,
                      marker_distance=np.linalg.norm(off, axis=1), marker_weight=np.ones(M), capsule_joint=z,
                      capsule_a=np.zeros((0, 3)), capsule_b=np.zeros((0, 3)), capsule_radius=np.zeros(0),
                      sphere_joint=z, sphere_centre=np.zeros((0, 3)), sphere_radius=np.zeros(0))


def _pose(rng: np.random.Generator, sk: Skeleton) -> np.ndarray:
    q = np.clip(rng.uniform(-1.2, 1.2, sk.n_params), sk.lower, sk.upper)
    q[:3] = rng.uniform(-1000.0, 1000.0, 3)
    q[3] = rng.uniform(-np.pi, np.pi)
    return q


def _markers(kin: Kinematics, m: ActorModel, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    R, t, _, _ = kin.forward(q[None])
    return (R[0, m.marker_joint] @ m.marker_offset[:, :, None])[..., 0] + t[0, m.marker_joint], t[0]


def _following(m: ActorModel, q: np.ndarray) -> tuple[ModelAidedTracker, np.ndarray]:
    """A tracker already following pose q, every marker's tracker id (100 + index) bound to it."""
    aided = ModelAidedTracker(m)
    ids = np.arange(m.n_markers) + 100
    aided.state.q = q.copy()
    aided.state.bound = {int(t): k for k, t in enumerate(ids)}
    return aided, ids


def test_tait_bryan_inverts_every_axis_order():
    rng = np.random.default_rng(2)
    for axes in ([0, 1, 2], [2, 1, 0], [1, 0, 2], [2, 0, 1], [0, 2, 1], [1, 2, 0]):
        a = rng.uniform(-1.2, 1.2, 3)
        L = np.eye(3)
        for ax, v in zip(axes, a):
            L = L @ axis_rotations(ax, np.array(v))
        assert np.allclose(tait_bryan(L, axes), a)


@pytest.mark.parametrize("seed", [31, 32, 33])
def test_reinitialise_recovers_random_trees_from_labels(seed):
    rng = np.random.default_rng(seed)
    m = _random_model(rng, int(rng.integers(6, 14)))
    kin = Kinematics(m.skeleton)
    lost_rms = 6.0  # AidedConfig.lost_rms_mm: the tracker refuses a re-initialisation worse than this
    for drop in (0.0, 0.15):
        errs, ok = [], 0
        for _ in range(8):
            q = _pose(rng, m.skeleton)
            X, J = _markers(kin, m, q)
            X = X + rng.normal(scale=0.5, size=X.shape)
            X[rng.random(X.shape[0]) < drop] = np.nan  # some markers unseen
            got = reinitialise(kin, m.marker_joint, m.marker_offset, m.marker_weight, X)
            if got is None or got[1] > lost_rms:
                continue
            ok += 1
            _, Jf = _markers(kin, m, got[0])
            errs.append(np.sqrt(np.mean(np.sum((Jf - J) ** 2, axis=1))))
        print(f"seed {seed}: {m.skeleton.n_joints} joints, {drop:.0%} of markers unseen: {ok}/8 accepted, "
              f"joint RMS worst {np.max(errs):.2f} mm")
        # every marker seen: every pose recovered; some unseen: most, and an accepted one is right
        assert ok == 8 if drop == 0 else ok >= 5
        assert np.max(errs) < (3.0 if drop == 0 else 6.0)


def test_tracker_never_carries_a_diverged_pose_and_recovers_from_labels():
    rng = np.random.default_rng(40)
    m = _random_model(rng, 9)
    kin = Kinematics(m.skeleton)
    q = _pose(rng, m.skeleton)
    aided = ModelAidedTracker(m)
    ids = np.arange(m.n_markers) + 100
    # a start pose near the truth (the start search is tested with the human), then smooth motion
    aided.state.q = q + rng.normal(scale=0.01, size=q.size)
    aided.state.bound = {int(i): k for k, i in enumerate(ids)}
    step = rng.normal(scale=0.01, size=q.size)
    step[:3] = 5.0
    statuses, err = [], []
    for f in range(40):
        qt = np.clip(q + f * step, m.skeleton.lower, m.skeleton.upper)
        X, J = _markers(kin, m, qt)
        X = X + rng.normal(scale=0.3, size=X.shape)
        if f == 20:  # the fit diverges (a bad start, a wrong solve): the pose is far off
            aided.state.q = aided.state.q + rng.normal(scale=0.8, size=q.size)
            aided.state.q[:3] += 400.0
        res = aided.process(ids, X)
        statuses.append(res.status)
        if res.fitted:
            err.append(float(np.sqrt(np.mean(np.sum((res.joints - J) ** 2, axis=1)))))
        else:
            assert np.all(np.isnan(res.pose))  # no pose, never the diverged one
    print(f"statuses {statuses}, counts {aided.counts}, worst joint RMS {max(err):.2f} mm")
    # (a frame past its deadline on a loaded machine is published without a pose: FIT_TIMEOUT)
    assert statuses[20] == FIT_REINIT and all(s in (FIT_OK, FIT_TIMEOUT) for s in statuses[21:])
    assert aided.counts.lost == 1 and aided.counts.reinitialised == 1
    assert max(err) < 3.0


def test_compiled_nearest_cost_poses_only_the_markers_chains_and_matches_numpy():
    """The grid searches' cost (compiled.FrameSolver.nearest_cost) poses only the chosen markers'
    joints and their ancestors: on random trees, subsets of markers (one subtree, a few scattered
    ones) and poses, the compiled cost equals the numpy path's (every joint posed)."""
    from cagecap.track.fitting import compiled
    from cagecap.track.fitting.compiled import FrameSolver

    assert compiled.load()
    rng = np.random.default_rng(77)
    for _ in range(12):
        m = _random_model(rng, int(rng.integers(4, 14)))
        kin = Kinematics(m.skeleton)
        solver = FrameSolver(kin, m.marker_joint, m.marker_offset, np.ones(m.n_markers))
        Q = np.stack([_pose(rng, m.skeleton) for _ in range(int(rng.integers(1, 40)))])
        j = int(rng.integers(0, kin.n_joints))
        for which in (kin.ancestors[m.marker_joint, j], rng.random(m.n_markers) < 0.3):
            if not which.any():
                continue
            X, _ = _markers(kin, m, Q[0])
            pts = np.vstack([X[rng.random(m.n_markers) < 0.7] + rng.normal(0, 5.0, (1, 3)),
                             rng.uniform(-1500, 1500, (10, 3))])
            got = solver._nearest_compiled(Q, which, pts, 40.0)
            D = np.minimum(np.linalg.norm(
                np.stack([_markers(kin, m, q)[0][which] for q in Q])[:, :, None] - pts[None, None], axis=3), 40.0)
            assert np.allclose(got, D.min(axis=2).mean(axis=1), rtol=0, atol=1e-9)


def test_monocular_step_in_one_compiled_call_matches_the_per_camera_paths(monkeypatch):
    """Sight.monocular's one call over every camera (compiled.mono_all) gives the intersections and
    cameras of the per-camera compiled loop and of the numpy path: random trees, 8 ring cameras, the
    missing markers' blobs among clutter."""
    from cagecap.track.fitting import compiled
    from cagecap.track.fitting.visibility import Sight

    assert compiled.load()
    rng = np.random.default_rng(5)
    C = 8
    ang = 2 * np.pi * np.arange(C) / C
    centres = np.stack([3500 * np.cos(ang), 3500 * np.sin(ang), np.full(C, 2000.0)], axis=1)
    rots = []
    for c in range(C):
        z = -centres[c] / np.linalg.norm(centres[c])
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        rots.append(np.stack([x, np.cross(z, x), z]))
    R = np.array(rots)
    found = 0
    for _ in range(10):
        m = _random_model(rng, int(rng.integers(4, 12)))
        kin = Kinematics(m.skeleton)
        q = _pose(rng, m.skeleton)
        q[:3] = rng.uniform(-300, 300, 3)
        X, _ = _markers(kin, m, q)
        Rj, tj, _, _ = kin.forward(q[None])
        sight = Sight(m, centres, R, 20.0)
        sight.set_pose(Rj[0], tj[0])
        missing = np.flatnonzero(rng.random(m.n_markers) < 0.5)
        unused = []
        for c in range(C):
            seen = X[rng.random(m.n_markers) < 0.6]
            Xc = (seen - centres[c]) @ R[c].T
            xn = Xc[:, :2] / Xc[:, 2:] + rng.normal(0, 1e-4, (seen.shape[0], 2))
            unused.append(np.vstack([xn, rng.uniform(-0.5, 0.5, (int(rng.integers(0, 6)), 2))]))
        Xf = X + rng.normal(0, 2.0, X.shape)
        one = sight.monocular(missing, Xf, tj[0], unused)
        with monkeypatch.context() as mp:
            mp.setattr(compiled, "mono_all", lambda *a, **k: None)
            per_camera = sight.monocular(missing, Xf, tj[0], unused)
            mp.setattr(compiled, "mono_camera", lambda *a, **k: None)
            numpy_path = sight.monocular(missing, Xf, tj[0], unused)
        for other in (per_camera, numpy_path):
            assert np.array_equal(np.isnan(one[0]), np.isnan(other[0]))
            assert np.allclose(one[0], other[0], rtol=0, atol=1e-9, equal_nan=True)
            assert np.array_equal(one[1], other[1])
        found += int(np.sum(one[1] >= 0))
    assert found > 20
