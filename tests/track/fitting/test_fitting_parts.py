"""Building blocks against generated truth: sphere/circle fits, grid weights, segmentation,
kinematics (FK and Jacobians vs finite differences), the solvers."""

from __future__ import annotations

import numpy as np
import pytest
from cagecap.track.fitting.globalfit import SolveConfig, fit_all_frames, fit_distances, solve_points
from cagecap.track.fitting.kinematics import Kinematics
from cagecap.track.fitting.local import fit_sphere, grid_weights, kabsch, reference_frame
from cagecap.track.fitting.segmentation import SegmentationConfig, segment_markers
from cagecap.track.skeleton import default_human


def _sphere_points(rng, c, r, n, cap_deg=70.0):
    th = np.radians(rng.uniform(0, cap_deg, n))
    ph = rng.uniform(0, 2 * np.pi, n)
    d = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], axis=1)
    return c + r * d


def test_sphere_fit_recovers_centre_on_a_cap():
    rng = np.random.default_rng(0)
    c = np.array([10.0, -20.0, 300.0])
    P = _sphere_points(rng, c, 180.0, 400) + rng.normal(0, 0.5, (400, 3))
    fit = fit_sphere(P, grid_weights(P))
    assert fit.axis is None
    assert np.linalg.norm(fit.centre - c) < 1.5
    assert abs(fit.radius - 180.0) < 1.5
    assert 0.3 < fit.rms < 0.8
    assert np.isfinite(fit.sigma) and fit.sigma < 2.0


def test_planar_arc_is_fitted_as_a_circle_with_its_axis():
    rng = np.random.default_rng(1)
    a = np.radians(rng.uniform(-60, 60, 300))
    c = np.array([5.0, 50.0, -10.0])
    P = c + np.stack([120 * np.cos(a), np.zeros_like(a), 120 * np.sin(a)], axis=1) + rng.normal(0, 0.3, (300, 3))
    fit = fit_sphere(P)
    assert fit.axis is not None
    assert abs(abs(fit.axis[1]) - 1.0) < 1e-3
    assert np.linalg.norm(fit.centre - c) < 1.0
    assert abs(fit.radius - 120.0) < 1.0


def test_grid_weights_undo_dwelling():
    P = np.vstack([np.zeros((90, 3)), np.array([[100.0, 0, 0]] * 10)])
    w = grid_weights(P)
    assert w[:90].sum() == pytest.approx(1.0) and w[90:].sum() == pytest.approx(1.0)


def test_kabsch_recovers_a_rigid_motion_with_a_missing_marker():
    rng = np.random.default_rng(2)
    ref = reference_frame(rng.normal(0, 60, (4, 3)), np.ones(4))
    th = 0.7
    R = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]])
    X = (ref @ R.T + [100.0, 200.0, 300.0])[None].repeat(2, axis=0)
    X[1, 2] = np.nan
    Rk, o = kabsch(ref, X, np.ones(4))
    assert np.allclose(Rk, R, atol=1e-9) and np.allclose(o, [100, 200, 300], atol=1e-9)


def test_segmentation_finds_rigid_bodies_and_respects_the_tolerance():
    rng = np.random.default_rng(3)
    F = 300
    bodies = [rng.normal(0, 80, (3, 3)), rng.normal(0, 80, (4, 3))]
    parts = []
    for b, shape in enumerate(bodies):
        a = np.cumsum(rng.normal(0, 0.05, (F, 3)), axis=0)
        body = np.zeros((F, len(shape), 3))
        for f in range(F):
            th = np.linalg.norm(a[f])
            k = a[f] / max(th, 1e-12)
            Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
            Rf = np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * Kx @ Kx
            body[f] = shape @ Rf.T + [f + 300 * b, 0, 1000]
        parts.append(body)
    X = np.concatenate(parts, axis=1) + rng.normal(0, 0.5, (F, 7, 3))
    X[50:80, 1] = np.nan  # a gap must not break the group
    seg = segment_markers(X, SegmentationConfig(tolerance_mm=8.0))
    groups = sorted(tuple(int(i) for i in g) for g in seg.groups)
    assert groups == [(0, 1, 2), (3, 4, 5, 6)]
    assert np.all(seg.weights[:7] > 0.3) and np.all(seg.weights <= 1.0)
    # with a tolerance below the noise spread nothing is rigid
    tight = segment_markers(X, SegmentationConfig(tolerance_mm=0.5))
    assert len(tight.groups) == 7


@pytest.fixture(scope="module")
def kin():
    return Kinematics(default_human())


def _random_pose(sk, rng, n):
    q = rng.normal(0, 0.5, (n, sk.n_params))
    q[:, :3] = rng.normal(0, 500, (n, 3))
    return np.clip(q, sk.lower, sk.upper)


def test_forward_matches_the_skeleton_and_jacobians_match_finite_differences(kin):
    sk = kin.skeleton
    rng = np.random.default_rng(4)
    q = _random_pose(sk, rng, 3)
    R, t, ax, pv = kin.forward(q)
    G = sk.forward(q)
    assert np.abs(G[..., :3, :3] - R).max() < 1e-12 and np.abs(G[..., :3, 3] - t).max() < 1e-9
    loc = rng.normal(0, 60, (sk.n_joints, 3))
    ji = np.arange(sk.n_joints)
    X = np.einsum("fmij,mj->fmi", R, loc) + t
    Jm = kin.point_jacobian(X, ji, ax, pv, kin.frame_dofs)
    Jp = kin.point_jacobian(t, ji, ax, pv, kin.position_dofs)
    h = 1e-6
    for i in range(sk.n_params):
        dq = np.zeros(sk.n_params)
        dq[i] = h
        Rp, tp, _, _ = kin.forward(q + dq)
        Rm, tm, _, _ = kin.forward(q - dq)
        Xp = np.einsum("fmij,mj->fmi", Rp, loc) + tp
        Xm = np.einsum("fmij,mj->fmi", Rm, loc) + tm
        assert np.abs((Xp - Xm) / (2 * h) - Jm[..., i]).max() < 1e-4
        assert np.abs((tp - tm) / (2 * h) - Jp[..., i]).max() < 1e-4


def test_solvers_recover_a_pose_from_markers(kin):
    sk = kin.skeleton
    rng = np.random.default_rng(5)
    q_true = _random_pose(sk, rng, 4) * np.where(kin.dof_rot, 0.6, 1.0)
    joint = np.repeat(np.arange(1, sk.n_joints), 3)
    local = rng.normal(0, 50, (joint.size, 3))
    R, t, _, _ = kin.forward(q_true)
    X = np.einsum("fmij,mj->fmi", R[:, joint], local) + t[:, joint]
    q0 = q_true + np.where(kin.dof_rot, rng.normal(0, 0.15, q_true.shape), rng.normal(0, 30, q_true.shape))
    q, rms = solve_points(kin, q0, X, joint, local, config=SolveConfig(iterations=30, prior=0.01, tol_mm=1e-6))
    assert np.all(rms < 0.05)
    R2, t2, _, _ = kin.forward(q)
    assert np.abs(t2 - t).max() < 0.1
    # the method's global method on marker-joint distances keeps the joints where they are
    pm = np.arange(joint.size)
    d = np.linalg.norm(X[0] - t[0, joint], axis=1)
    qd = fit_distances(kin, q_true[:1] + np.where(kin.dof_rot, 0.03, 5.0), X[:1], pm, joint, d)
    _, td, _, _ = kin.forward(qd)
    assert np.sqrt(np.mean(np.sum((td - t[:1]) ** 2, axis=2))) < 2.0


def test_all_frames_variant_solves_bone_lengths(kin):
    sk = kin.skeleton
    rng = np.random.default_rng(6)
    F = 8
    q_true = _random_pose(sk, rng, F) * np.where(kin.dof_rot, 0.5, 1.0)
    joint = np.repeat(np.arange(1, sk.n_joints), 3)
    local = rng.normal(0, 50, (joint.size, 3))
    R, t, _, _ = kin.forward(q_true)
    X = np.einsum("fmij,mj->fmi", R[:, joint], local) + t[:, joint]
    # pairs: each marker with its own joint and that joint's children (all rigid with its segment)
    pm, pj = [], []
    for m, j in enumerate(joint):
        for jj in (j, *sk.children(int(j))):
            pm.append(m)
            pj.append(int(jj))
    pm, pj = np.array(pm), np.array(pj)
    d = np.linalg.norm(X[0, pm] - t[0, pj], axis=1)
    wrong = Kinematics(sk.with_offsets(sk.offsets * 1.04))  # bones 4 % too long
    q, lengths, _ = fit_all_frames(wrong, q_true, X, pm, pj, d, max_nfev=20)
    true_len = sk.bone_lengths()
    sel = true_len > 1e-6
    assert np.median(np.abs(lengths[sel] - true_len[sel])) < 0.5 * np.median(0.04 * true_len[sel])
