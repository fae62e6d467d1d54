"""The learned topology's joints and names against generated truth, without cameras or a tracker
(each case a second or two): hinge centres along their axis on generated 1-DoF joints with random
marker placements, and a template's names (left and right) on random human actors."""

from __future__ import annotations

import numpy as np
import pytest
from cagecap.track.skeleton import Joint, Skeleton

ROOT = ("tx", "ty", "tz", "rz", "ry", "rx")
BALL = ("ry", "rx", "rz")


def _chain(seed: int) -> tuple[Skeleton, np.ndarray, np.ndarray, list[np.ndarray]]:
    """A root, a limb on a ball joint and a lower limb on a hinge: drawn lengths, the hinge axis turned
    about the bone by a drawn angle, 3 markers per segment at drawn heights, on one side of the segment
    (as a lab puts them where the cameras see them: their centroid 20-60 mm off the axis along the
    hinge) -> skeleton, marker joints (M,), offsets (M, 3) mm, marker groups."""
    rng = np.random.default_rng([seed, 77])
    upper, lower = rng.uniform(250, 450, 2)
    turn = float(rng.uniform(-90, 90))   # the hinge axis, about the upper limb's bone
    sk = Skeleton([Joint("root", None, (0, 0, 0), ROOT),
                   Joint("upper", "root", (float(rng.uniform(-60, 60)), 110.0, -80.0), BALL,
                         limits=((-45.0, 45.0),) * 3),
                   Joint("lower", "upper", (0.0, 0.0, -float(upper)), ("ry",), rest_rotvec_deg=(0.0, 0.0, turn),
                         limits=((-10.0, 90.0),))], "chain")
    mj, off = [], []
    for j, (length, radius) in enumerate(((200.0, 120.0), (upper, 50.0), (lower, 35.0))):
        face = rng.uniform(0, 2 * np.pi)
        for k in range(3):   # spread along and around the segment (no marker within ~40 mm of another)
            t, a = 0.25 + 0.3 * k + rng.uniform(-0.08, 0.08), face + (k - 1) * 1.2 + rng.uniform(-0.25, 0.25)
            mj.append(j)
            off.append((radius * np.cos(a), radius * np.sin(a), -t * length if j else t * length - 100.0))
    mj_a = np.array(mj)
    return sk, mj_a, np.array(off), [np.flatnonzero(mj_a == j) for j in range(3)]


def _exercise(sk: Skeleton, seed: int, per: int = 200) -> np.ndarray:
    """The root turns and sways, then the ball joint, then the hinge, each ``per`` frames -> (F, P)."""
    rng = np.random.default_rng([seed, 78])
    F = 3 * per
    q = sk.zero_params(F)
    t = np.arange(per) / per
    w = np.sin(np.pi * t) ** 2
    q[:, sk.param_index("root.tz")] = 1000.0
    for k, name in enumerate(("root.rz", "root.ry", "root.rx")):
        phase = rng.uniform(0, 6)
        q[:per, sk.param_index(name)] = np.radians([60, 20, 15][k]) * w * np.sin(2 * np.pi * (k + 1) * t + phase)
    for k, name in enumerate(("upper.ry", "upper.rx", "upper.rz")):
        q[per:2 * per, sk.param_index(name)] = np.radians(40) * w * np.sin(2 * np.pi * (k + 1) * t + rng.uniform(0, 6))
    q[2 * per:, sk.param_index("lower.ry")] = np.radians(40 + 45 * np.sin(2 * np.pi * t - np.pi / 2)) * w
    return q


@pytest.mark.parametrize("seed", [1, 2, 3, 4, 5, 6])
def test_hinge_centre_is_placed_along_its_axis_within_5mm(seed):
    from cagecap.track.fitting.build import joint_trajectories
    from cagecap.track.fitting.topology import learn_topology

    sk, mj, off, groups = _chain(seed)
    q = _exercise(sk, seed)
    X = sk.points(q, mj, off) + np.random.default_rng(seed).normal(0.0, 0.5, (len(q), len(mj), 3))
    topo = learn_topology(X, groups, np.ones(len(mj)))
    assert sorted(topo.edges) == [(0, 1), (1, 2)] or sorted((min(k), max(k)) for k in topo.edges) == [(0, 1), (1, 2)]
    assert topo.edge(1, 2).hinge and not topo.edge(0, 1).hinge
    pos = joint_trajectories(X, topo)
    G = sk.forward(q)
    knee = np.linalg.norm(pos[(1, 2)] - G[:, 2, :3, 3], axis=1)
    hip = np.linalg.norm(pos[(0, 1)] - G[:, 1, :3, 3], axis=1)
    # the markers' own circle centres sit 20-60 mm along the axis: the slide to the hip's plane is what is tested
    axis = G[:, 2, :3, 1]
    along = np.einsum("fi,fi->f", pos[(1, 2)] - G[:, 2, :3, 3], axis)
    print(f"seed {seed}: hip {np.sqrt(np.mean(hip ** 2)):.2f} mm, knee {np.sqrt(np.mean(knee ** 2)):.2f} mm "
          f"(along its axis {np.median(along):+.2f} mm)")
    assert np.sqrt(np.mean(hip ** 2)) <= 3.0
    assert np.sqrt(np.mean(knee ** 2)) <= 5.0 and abs(float(np.median(along))) <= 5.0


def _named_truth(actor: str, markers: str, frames: int = 800):
    """A ROM take of a random human -> the body tree as the build would learn it (its segments as groups,
    the truth's joints as the joint positions) and the template's geometry on frames spread over it."""
    from cagecap.core.rig import load_rig
    from cagecap.synth import SyntheticTake
    from cagecap.synth.bodies import make_actor
    from cagecap.track.fitting.naming import Geometry
    from cagecap.track.fitting.topology import Topology

    a = make_actor(actor, markers)
    take = SyntheticTake(load_rig("synthetic-8cam"), motion="rom", n_frames=frames, seed=5, actor=a,
                         gym_exercise_s=frames / 100.0 / 20)
    sk = a.skeleton
    X = take.range_arrays("markers", 0, frames)
    J = take.range_arrays("joints", 0, frames)
    segs = sorted({int(j) for j in a.marker_joint})
    groups = [np.flatnonzero(a.marker_joint == j) for j in segs]
    # a learned tree's groups come in no particular order: shuffle them
    perm = np.random.default_rng(len(actor)).permutation(len(segs))
    groups = [groups[i] for i in perm]
    joint_of = [segs[i] for i in perm]
    gi = {j: g for g, j in enumerate(joint_of)}
    parent = np.full(len(groups), -2)
    for g, j in enumerate(joint_of):
        p = int(sk.parents[j])
        while p >= 0 and p not in gi:
            p = int(sk.parents[p])
        parent[g] = gi[p] if p >= 0 else -1
    order = [gi[j] for j in segs]
    topo = Topology(groups, {}, parent, order[0], order, {}, [], [])
    fs = np.linspace(0, frames - 1, 40).round().astype(int)
    edge = {(min(g, int(parent[g])), max(g, int(parent[g]))): J[fs, joint_of[g]] for g in range(len(groups))
            if parent[g] >= 0}
    cent = {g: X[fs][:, groups[g]].mean(axis=1) for g in range(len(groups))}
    origin = {order[0]: cent[order[0]]}
    return topo, Geometry(edge, origin, cent), {g: sk.joint_names[j] for g, j in enumerate(joint_of)}


@pytest.mark.parametrize("markers", ["sparse", "pig"])
def test_template_names_left_and_right_from_the_geometry(markers):
    from cagecap.track.fitting.naming import match_template
    from cagecap.track.skeleton import default_human

    for seed in (6101, 6111, 6121, 6131):
        topo, geo, truth = _named_truth(f"random:{seed}", markers)
        naming = match_template(topo, default_human(), geo)
        got = dict(zip(naming.order, naming.names))
        wrong = {truth[g]: got[g] for g in got if got[g] != truth[g]}
        assert not wrong, f"random:{seed} {markers}: {wrong}"


@pytest.mark.parametrize("seed", [1, 2, 3, 4, 5, 6, 7, 8])
def test_hinge_whose_frame_is_lost_while_it_bends_is_found(seed):
    """The lower limb's first marker unseen whenever the hinge bends past 30 deg (as a lab's knee marker
    hides in a deep bend): its frame sees a short arc only, its other markers the whole swing.  The
    joint is found, as a hinge, its centre on the true axis (the slide along it goes with the axis'
    angle times the bone, see docs/skeleton.md)."""
    from cagecap.track.fitting.build import joint_trajectories
    from cagecap.track.fitting.topology import learn_topology

    sk, mj, off, groups = _chain(seed)
    q = _exercise(sk, seed)
    X = sk.points(q, mj, off) + np.random.default_rng(seed).normal(0.0, 0.5, (len(q), len(mj), 3))
    X[np.degrees(q[:, sk.param_index("lower.ry")]) > 30.0, groups[2][0]] = np.nan
    topo = learn_topology(X, groups, np.ones(len(mj)))
    assert sorted((min(k), max(k)) for k in topo.edges) == [(0, 1), (1, 2)]
    assert topo.edge(1, 2).hinge
    G = sk.forward(q)
    d = joint_trajectories(X, topo)[(1, 2)] - G[:, 2, :3, 3]
    u = G[:, 2, :3, 1]
    perp = np.linalg.norm(d - np.einsum("fi,fi->f", d, u)[:, None] * u, axis=1)
    print(f"seed {seed}: off the axis {np.sqrt(np.mean(perp ** 2)):.2f} mm")
    assert np.sqrt(np.mean(perp ** 2)) <= 5.0
