"""Rigid bodies (track.rigid): the closed-form pose against generated truth, the model-file entry."""

from __future__ import annotations

from itertools import combinations

import numpy as np
import pytest
from cagecap.core.errors import ConfigError
from cagecap.track.fitting.model import load_model, model_from_dict
from cagecap.track.rigid import RigidBodyDef, quaternion_matrix, quaternions, solve_poses
from cagecap.track.rigid_track import RigidTracker


def _random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return quaternion_matrix(q / np.linalg.norm(q, axis=1, keepdims=True))


def _angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    c = (np.einsum("fij,fij->f", Ra, Rb) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


@pytest.mark.parametrize("seed", [11, 12, 13])
def test_kabsch_recovers_pose_with_missing_markers(seed):
    rng = np.random.default_rng(seed)
    K, F = 6, 400
    # a prop: markers near the corners of a 200 x 150 x 100 mm box, jittered
    corners = np.array([[x, y, z] for x in (-100, 100) for y in (-75, 75) for z in (-50, 50)], float)
    ref = corners[rng.permutation(8)[:K]] + rng.uniform(-15, 15, size=(K, 3))
    ref -= ref.mean(axis=0)
    R = _random_rotations(rng, F)
    t = rng.uniform(-1500, 1500, size=(F, 3))
    X = np.einsum("fij,kj->fki", R, ref) + t[:, None] + rng.normal(scale=0.2, size=(F, K, 3))
    drop = rng.random((F, K)) < 0.3
    X[drop] = np.nan
    Rs, ts, res, ok = solve_poses(ref, X)
    n_seen = (~drop).sum(axis=1)
    assert np.array_equal(ok, n_seen >= 3)
    assert np.allclose(np.linalg.det(Rs), 1.0)
    # the error of the pose's origin (the markers' centroid) and of its rotation
    pos = np.linalg.norm(ts[ok] - t[ok], axis=1)
    ang = _angle_deg(Rs[ok], R[ok])
    full = n_seen[ok] >= 5
    print(f"box, 0.2 mm noise: position RMS {np.sqrt(np.mean(pos ** 2)):.3f} mm, angle RMS "
          f"{np.sqrt(np.mean(ang ** 2)):.3f} deg; with >= 5 of 6 markers {np.sqrt(np.mean(ang[full] ** 2)):.3f} deg")
    assert np.percentile(pos, 95) < 0.5 and np.percentile(ang, 95) < 0.5, (pos.max(), ang.max())
    # the bar (0.5 mm, 0.2 deg) for a prop seen whole: 0.2 mm per axis is about what 8 cameras give at
    # 0.1 px blob noise in the synthetic cage (the rigid replay test measures 0.23 mm residuals)
    assert np.sqrt(np.mean(pos[full] ** 2)) <= 0.5 and np.sqrt(np.mean(ang[full] ** 2)) <= 0.2
    assert 0.05 < np.median(res[ok]) < 0.4  # the residual measures the noise (0.2 mm per axis)
    assert np.all(np.isnan(res[~ok])) and np.all(np.isnan(ts[~ok]))


def test_collinear_markers_give_no_pose():
    ref = np.array([[0, 0, 0], [10, 0, 0], [20, 0, 0], [0, 30, 0.0]]) - [7.5, 7.5, 0]
    X = ref.copy()[None]
    X[0, 3] = np.nan
    _, _, _, ok = solve_poses(ref, X)
    assert not ok[0]


def test_quaternions_round_trip_and_sign():
    rng = np.random.default_rng(3)
    R = _random_rotations(rng, 2000)
    q = quaternions(R)
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0)
    assert np.all(q[:, 0] >= 0)
    assert np.allclose(quaternion_matrix(q), R, atol=1e-9)


def test_from_points_recovers_shape_of_a_moving_body():
    rng = np.random.default_rng(5)
    ref = rng.uniform(-60, 60, size=(5, 3))
    ref -= ref.mean(axis=0)
    R = _random_rotations(rng, 50)
    X = np.einsum("fij,kj->fki", R, ref) + rng.uniform(-500, 500, (50, 1, 3)) + rng.normal(scale=0.1, size=(50, 5, 3))
    body = RigidBodyDef.from_points("wand", [f"w{i}" for i in range(5)], X)
    # the shape (pairwise distances) is what a body frame can be compared on
    d_true = np.linalg.norm(ref[:, None] - ref[None], axis=2)
    d_got = np.linalg.norm(body.reference_mm[:, None] - body.reference_mm[None], axis=2)
    assert np.abs(d_true - d_got).max() < 0.1
    assert np.allclose(body.reference_mm.mean(axis=0), 0.0, atol=1e-9)


def test_tracker_finds_a_body_among_other_points_and_follows_it():
    rng = np.random.default_rng(8)
    ref = np.array([[60, 0, 0], [-50, 10, 0], [0, 80, 5], [10, -70, 30.0]])
    ref -= ref.mean(axis=0)
    tracker = RigidTracker([RigidBodyDef("box", ("b1", "b2", "b3", "b4"), ref)])
    clutter = rng.uniform(-1000, 1000, size=(30, 3))
    t = np.array([100.0, 200.0, 300.0])
    X = np.vstack([clutter, ref + t])
    ids = np.arange(X.shape[0]) + 10
    rp, took = tracker.process(ids, X)
    assert rp.ok[0] and rp.seen[0] == 4 and took[0] == {30: 0, 31: 1, 32: 2, 33: 3}
    assert np.allclose(rp.t[0], t, atol=1e-9) and np.allclose(rp.R[0], np.eye(3), atol=1e-9)
    # next frame: moved 5 mm, one marker hidden, the points reordered: continuity by id
    order = rng.permutation(33)
    X2 = np.vstack([clutter, ref + t + 5.0])[:33][order]
    ids2 = ids[:33][order]
    rp2, took2 = tracker.process(ids2, X2)
    assert rp2.ok[0] and rp2.seen[0] == 3 and np.allclose(rp2.t[0], t + 5.0, atol=1e-9)
    assert sorted(took2[0].values()) == [0, 1, 2]
    # the points another owner claims are never taken
    rp3, _ = tracker.process(ids, X, taken=np.arange(X.shape[0]) >= 30)
    assert not rp3.ok[0]


def test_model_file_round_trip_and_errors(tmp_path, default_model_dict):
    body = RigidBodyDef("box", ("b1", "b2", "b3"), np.array([[10.0, 0, 0], [-5, 8, 0], [-5, -8, 0]]))
    raw = dict(default_model_dict)
    raw["rigid_bodies"] = [body.to_dict()]
    m = model_from_dict(raw)
    assert m.rigid_bodies[0].labels == ("b1", "b2", "b3")
    path = tmp_path / "actor.yaml"
    m.save(path)
    back = load_model(path)
    assert back.rigid_bodies[0].name == "box"
    assert np.allclose(back.rigid_bodies[0].reference_mm, body.reference_mm)
    bad = dict(raw)
    bad["rigid_bodies"] = [{"name": "box", "markers": ["b1", "b2", "b3"], "reference_mm": [[0, 0, 0]]}]
    with pytest.raises(ConfigError, match=r"rigid_bodies\[0\]\.reference_mm"):
        model_from_dict(bad)
    bad["rigid_bodies"] = [{"name": "box", "markers": ["b1", "b2"], "reference_mm": [[0, 0, 0], [1, 0, 0]]}]
    with pytest.raises(ConfigError, match=r"rigid_bodies\[0\].*at least 3"):
        model_from_dict(bad)
    bad["rigid_bodies"] = [{"name": "box", "labels": ["b1"]}]
    with pytest.raises(ConfigError, match=r"rigid_bodies\[0\]: unknown key"):
        model_from_dict(bad)


@pytest.fixture
def default_model_dict():
    from cagecap.synth.actor import default_actor

    return default_actor().to_dict()


def test_search_keys_on_any_triangle_and_needs_four_markers_to_find_a_body():
    """A 5-marker body whose largest triangle has a marker hidden is still found from the other
    four; three matching points alone never find it (they fit a triangle exactly, right or wrong),
    yet keep it once it is tracked; unposed, its ids stay bound and it resumes when they return."""
    rng = np.random.default_rng(9)
    ref = np.array([[100, 70, 60], [-100, 70, 60], [-100, -70, 60], [40, -70, 60], [117, 0, 15.0]])
    ref -= ref.mean(axis=0)
    body = RigidBodyDef("box", tuple(f"b{k}" for k in range(5)), ref)
    tracker = RigidTracker([body])
    tris = list(combinations(range(5), 3))
    area = [np.linalg.norm(np.cross(ref[b] - ref[a], ref[c] - ref[a])) for a, b, c in tris]
    hidden = tris[int(np.argmax(area))][0]                  # a marker of the largest triangle
    R = _random_rotations(rng, 1)[0]
    t = np.array([-900.0, -700.0, 1100.0])
    clutter = rng.uniform(-1000, 1000, size=(25, 3))
    pts = ref @ R.T + t
    keep = [k for k in range(5) if k != hidden]
    ids = np.arange(25 + 4) + 10
    rp, took = tracker.process(ids, np.vstack([clutter, pts[keep]]))
    assert rp.ok[0] and rp.seen[0] == 4 and sorted(took[0].values()) == keep
    assert _angle_deg(rp.R[:1], R[None])[0] < 1e-4 and np.allclose(rp.t[0], t, atol=1e-6)
    # two of them hidden too: 2 points, no pose, the ids stay bound; back: continuity by id
    rp, _ = tracker.process(ids[:27], np.vstack([clutter, pts[keep[:2]]]))
    assert not rp.ok[0] and tracker.state[0].bound
    rp, took = tracker.process(ids, np.vstack([clutter, pts[keep]]))
    assert rp.ok[0] and rp.seen[0] == 4
    # a fresh tracker, only 3 of the body's points: not found (3 points fit any matching triangle)
    fresh = RigidTracker([body])
    rp, _ = fresh.process(ids[:28], np.vstack([clutter, pts[keep[:3]]]))
    assert not rp.ok[0]


def _ring_cameras(n: int = 8, radius: float = 3500.0, f_px: float = 1200.0) -> tuple[np.ndarray, np.ndarray]:
    """n normalised cameras [R | t] on a ring at 2.4 m, looking at (0, 0, 1000) mm."""
    P = np.zeros((n, 3, 4))
    for c in range(n):
        a = 2 * np.pi * c / n
        centre = np.array([radius * np.cos(a), radius * np.sin(a), 2400.0])
        z = np.array([0.0, 0.0, 1000.0]) - centre
        z /= np.linalg.norm(z)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])
        P[c, :, :3], P[c, :, 3] = R, -R @ centre
    return P, np.full((n, 2), f_px)


def _triangulate(P: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(V, 3, 4) cameras, (V, 2) normalised blobs -> the point of least reprojection error (DLT,
    then Gauss-Newton)."""
    A = np.concatenate([uv[:, :1] * P[:, 2] - P[:, 0], uv[:, 1:] * P[:, 2] - P[:, 1]])
    X = np.linalg.svd(A)[2][-1]
    X = X[:3] / X[3]
    for _ in range(5):
        Xc = P[:, :, :3] @ X + P[:, :, 3]
        e = (Xc[:, :2] / Xc[:, 2:] - uv).reshape(-1)
        J = ((P[:, :2, :3] - (Xc[:, :2] / Xc[:, 2:])[..., None] * P[:, 2:3, :3]) / Xc[:, 2, None, None]).reshape(-1, 3)
        X = X - np.linalg.lstsq(J, e, rcond=None)[0]
    return X


def test_pose_weighted_by_ray_geometry_is_more_precise_than_equal_weights():
    """Markers triangulated from 2-5 of 8 cameras at 0.1 px: a point seen by 2 cameras is poorly
    known along their rays, so the closed form's equal weights let that into the angle; the pose
    refined by each point's information matrix (ray_information) is closer to the truth, and
    exact data gives the exact pose either way."""
    from cagecap.track.fitting import compiled
    from cagecap.track.rigid import ray_information

    assert compiled.load()
    P, f = _ring_cameras()
    ref = np.array([[100, 70, 64], [-100, 70, 64], [-100, -70, 64], [40, -70, 64], [119, 0, 10.0]])
    ref -= ref.mean(axis=0)
    body = RigidBodyDef("box", tuple(f"b{k}" for k in range(5)), ref)
    rng = np.random.default_rng(31)
    ang = {"equal": [], "rays": []}
    pos = {"equal": [], "rays": []}
    for trial in range(300):
        rv = rng.normal(0, 0.8, 3)
        th = np.linalg.norm(rv)
        K = np.cross(np.eye(3), rv / th)
        R = np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K
        t = np.array([*rng.uniform(-600, 600, 2), rng.uniform(900, 1400)])
        Xt = ref @ R.T + t
        cams = np.zeros((5, 8), bool)
        for k in range(5):
            cams[k, rng.choice(8, size=rng.integers(2, 6), replace=False)] = True
        noise = 0.0 if trial == 0 else 0.1
        X = np.empty((5, 3))
        for k in range(5):
            v = np.flatnonzero(cams[k])
            Xc = P[v, :, :3] @ Xt[k] + P[v, :, 3]
            uv = Xc[:, :2] / Xc[:, 2:] + rng.normal(0, noise, (v.size, 2)) / f[v]
            X[k] = _triangulate(P[v], uv)
        for key, tracker in (("equal", RigidTracker([body])), ("rays", RigidTracker([body], cameras=(P, f)))):
            rp, _ = tracker.process(np.arange(5), X, cams=cams)
            if key == "rays":  # the compiled twin (closed form + refinement in one call): the same pose
                fast, _ = RigidTracker([body], cameras=(P, f), kernel=compiled.rigid_pose).process(
                    np.arange(5), X, cams=cams)
                assert fast.ok[0] and np.allclose(fast.R[0], rp.R[0], rtol=0, atol=1e-10)
                assert np.allclose(fast.t[0], rp.t[0], rtol=0, atol=1e-8)
                assert abs(fast.residual[0] - rp.residual[0]) < 1e-8
            assert rp.ok[0] and rp.seen[0] == 5
            a = np.degrees(np.arccos(np.clip((np.trace(rp.R[0].T @ R) - 1) / 2, -1, 1)))
            if trial == 0:
                assert a < 1e-6 and np.allclose(rp.t[0], t, atol=1e-6)
                continue
            ang[key].append(a)
            pos[key].append(np.linalg.norm(rp.t[0] - t))
        W = ray_information(X, cams, P, f)
        assert np.all(np.linalg.eigvalsh(W) > 0)
    rms = {k: float(np.sqrt(np.mean(np.square(v)))) for k, v in ang.items()}
    prms = {k: float(np.sqrt(np.mean(np.square(v)))) for k, v in pos.items()}
    print(f"angle RMS equal weights {rms['equal']:.4f} deg, by rays {rms['rays']:.4f}; position "
          f"{prms['equal']:.4f} -> {prms['rays']:.4f} mm")
    assert rms["rays"] < 0.9 * rms["equal"] and prms["rays"] < prms["equal"]
