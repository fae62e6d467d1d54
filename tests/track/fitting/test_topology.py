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


def _neck_chain(seed: int) -> tuple[Skeleton, np.ndarray, np.ndarray]:
    """A chest (3 markers), a neck carrying one marker 15-30 mm from its base joint (as the sparse set's
    C7 sits at the neck's rotation centre) and a head (4 markers), drawn lengths -> skeleton, marker
    joints (M,), offsets (M, 3) mm."""
    rng = np.random.default_rng([seed, 79])
    neck = float(rng.uniform(80, 140))
    sk = Skeleton([Joint("chest", None, (0, 0, 0), ROOT),
                   Joint("neck", "chest", (0.0, 0.0, float(rng.uniform(180, 240))), BALL,
                         limits=((-50.0, 50.0),) * 3),
                   Joint("head", "neck", (0.0, 0.0, neck), BALL, limits=((-50.0, 50.0),) * 3)], "neck")
    off = [(120.0, 60.0, 50.0), (-110.0, 70.0, 120.0), (20.0, -90.0, 150.0)]
    a = rng.uniform(0, 2 * np.pi)
    r = float(rng.uniform(15, 30))
    off.append((r * np.cos(a) * 0.6, -r * 0.8, r * np.sin(a) * 0.6))   # C7: near the neck's base
    for k in range(4):
        t = k * np.pi / 2 + rng.uniform(-0.3, 0.3)
        off.append((90 * np.cos(t), 90 * np.sin(t), 60.0 + 30.0 * (k % 2)))
    return sk, np.array([0, 0, 0, 1, 2, 2, 2, 2]), np.array(off)


def _neck_exercise(sk: Skeleton, seed: int, per: int = 200) -> np.ndarray:
    """The chest turns and sways, then the neck, then the head, each ``per`` frames -> (F, P)."""
    rng = np.random.default_rng([seed, 80])
    q = sk.zero_params(3 * per)
    t = np.arange(per) / per
    w = np.sin(np.pi * t) ** 2
    q[:, sk.param_index("chest.tz")] = 1200.0
    for j, (name, amp) in enumerate((("chest", (60, 20, 15)), ("neck", (40, 40, 40)), ("head", (40, 40, 40)))):
        for k, ax in enumerate(("rz", "ry", "rx")):
            q[j * per:(j + 1) * per, sk.param_index(f"{name}.{ax}")] = \
                np.radians(amp[k]) * w * np.sin(2 * np.pi * (k + 1) * t + rng.uniform(0, 6))
    return q


@pytest.mark.parametrize("seed", [1, 2, 3, 4, 5, 6])
def test_one_marker_segment_near_its_joint_links_a_free_group(seed):
    """The neck's one marker taken into the chest's group (its spreads to the chest within the tolerance,
    as the segmentation makes it when it sits near the neck's rotation centre): the head has no rotation
    centre in the chest's frame and would be left a free rigid body.  The marker is taken out as its
    own segment, the neck and head joints found; a box moving on its own (a prop) stays a rigid body."""
    from cagecap.synth.bodies import prop_pose
    from cagecap.track.fitting.build import joint_trajectories
    from cagecap.track.fitting.topology import learn_topology

    sk, mj, off = _neck_chain(seed)
    q = _neck_exercise(sk, seed)
    X = sk.points(q, mj, off)
    R, t = prop_pose(0, seed, np.arange(len(q)), 100.0, (0.0, 0.0), 3000.0)
    box = np.array([[110.0, 80.0, 55.0], [-110.0, 80.0, 55.0], [-110.0, -80.0, 55.0], [60.0, -80.0, -55.0]])
    X = np.concatenate([X, np.einsum("fij,kj->fki", R, box) + t[:, None]], axis=1)
    X = X + np.random.default_rng(seed).normal(0.0, 0.5, X.shape)
    groups = [np.array([0, 1, 2, 3]), np.arange(4, 8), np.arange(8, 12)]
    topo = learn_topology(X, groups, np.ones(X.shape[1]))
    g = {int(k[0]) if k.size == 1 else int(k.min()): i for i, k in enumerate(topo.groups)}
    chest, neck, head, prop = g[0], g[3], g[4], g[8]
    assert [int(m) for m in topo.groups[neck]] == [3]
    assert topo.parent[head] == neck and {int(topo.parent[neck]), int(topo.parent[chest])} & {chest, neck}
    assert topo.rigid == [prop]
    pos = joint_trajectories(X, topo)
    G = sk.forward(q)
    e_neck = np.linalg.norm(pos[(min(chest, neck), max(chest, neck))] - G[:, 1, :3, 3], axis=1)
    e_head = np.linalg.norm(pos[(min(neck, head), max(neck, head))] - G[:, 2, :3, 3], axis=1)
    print(f"seed {seed}: neck {np.sqrt(np.mean(e_neck ** 2)):.2f} mm, head {np.sqrt(np.mean(e_head ** 2)):.2f} mm")
    assert np.sqrt(np.mean(e_neck ** 2)) <= 5.0 and np.sqrt(np.mean(e_head ** 2)) <= 5.0




def _wrist_chain(seed: int) -> tuple[Skeleton, np.ndarray, np.ndarray]:
    """A forearm (the root) and a hand on a ball joint whose first axis runs along the forearm, tilted by
    a drawn 15-30 deg: two forearm markers 35-50 mm up that axis, 5-12 mm off it, one 120-200 mm up the
    bone; 3 hand markers 50-110 mm beyond the joint -> skeleton, marker joints (M,), offsets (M, 3) mm
    in the joints' frames."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng([seed, 81])
    tilt = np.radians(float(rng.uniform(15, 30)))
    wrist = float(rng.uniform(230, 290))
    Rr = Rotation.from_rotvec([-(np.pi / 2 - tilt), 0.0, 0.0]).as_matrix()   # its y: the first axis
    sk = Skeleton([Joint("forearm", None, (0, 0, 0), ROOT),
                   Joint("hand", "forearm", (0.0, 0.0, -wrist), BALL,
                         rest_rotvec_deg=(-float(np.degrees(np.pi / 2 - tilt)), 0.0, 0.0),
                         limits=((-60.0, 60.0),) * 3)], "wrist")
    joint, u = np.array([0.0, 0.0, -wrist]), Rr[:, 1]
    n1 = np.cross(u, [1.0, 0.0, 0.0])
    n1 /= np.linalg.norm(n1)
    n2 = np.cross(u, n1)
    off = []
    a0 = rng.uniform(0, 2 * np.pi)
    for a, r in ((a0, rng.uniform(5, 12)), (a0 + rng.uniform(2.0, 4.0), rng.uniform(5, 12))):
        off.append(joint - rng.uniform(35, 50) * u + r * (np.cos(a) * n1 + np.sin(a) * n2))
    a = rng.uniform(0, 2 * np.pi)
    off.append(np.array([35.0 * np.cos(a), 35.0 * np.sin(a), -wrist + float(rng.uniform(120, 200))]))
    for a, d in ((a0 + 0.3, 50.0), (a0 + 2.2, 80.0), (a0 + 4.0, 110.0)):   # along the bone beyond the wrist
        off.append(Rr.T @ np.array([25.0 * np.cos(a), 25.0 * np.sin(a), -d]))
    return sk, np.array([0, 0, 0, 1, 1, 1]), np.array(off)


def _wrist_exercise(sk: Skeleton, seed: int, per: int = 200) -> np.ndarray:
    """The forearm turns and sways, then the hand +-45 deg about the joint's first axis, then +-55 deg
    about each of the other two, each ``per`` frames -> (F, P)."""
    rng = np.random.default_rng([seed, 82])
    q = sk.zero_params(4 * per)
    t = np.arange(per) / per
    w = np.sin(np.pi * t) ** 2
    q[:, sk.param_index("forearm.tz")] = 1200.0
    for k, ax in enumerate(("rz", "ry", "rx")):
        q[:per, sk.param_index(f"forearm.{ax}")] = np.radians((60, 20, 15)[k]) * w * np.sin(2 * np.pi * (k + 1) * t
                                                                                             + rng.uniform(0, 6))
    for k, (ax, amp) in enumerate((("ry", 45.0), ("rx", 55.0), ("rz", 55.0))):
        q[(k + 1) * per:(k + 2) * per, sk.param_index(f"hand.{ax}")] = np.radians(amp) * w * np.sin(2 * np.pi * t
                                                                                                    + rng.uniform(0, 6))
    return q


@pytest.mark.parametrize("seed", [1, 2, 3, 4, 5, 6, 7, 8])
def test_joint_whose_child_frame_sees_one_short_arc_is_found(seed):
    """The hand's first marker unseen while the hand turns about its joint's second and third axes (as a
    hand marker hides in a deep bend): the hand's frame sees the forearm turn only through +-15 deg about
    one oblique axis, where the forearm's far marker draws a planar arc (a circle whose centre lies
    along the axis, far from the wrist) and the near ones too little to fit.  The forearm's frame sees
    the hand's markers on spheres about the wrist.  The wrist is that centre, verified as a fixed
    point of the hand's frame; a box moving on its own (a prop) stays a rigid body."""
    from cagecap.synth.bodies import prop_pose
    from cagecap.track.fitting.build import joint_trajectories
    from cagecap.track.fitting.topology import learn_topology

    sk, mj, off = _wrist_chain(seed)
    q = _wrist_exercise(sk, seed)
    X = sk.points(q, mj, off)
    per = len(q) // 4
    X[2 * per:, 3] = np.nan
    R, t = prop_pose(0, seed, np.arange(len(q)), 100.0, (0.0, 0.0), 3000.0)
    box = np.array([[110.0, 80.0, 55.0], [-110.0, 80.0, 55.0], [-110.0, -80.0, 55.0], [60.0, -80.0, -55.0]])
    X = np.concatenate([X, np.einsum("fij,kj->fki", R, box) + t[:, None]], axis=1)
    X = X + np.random.default_rng(seed).normal(0.0, 0.5, X.shape)
    groups = [np.arange(0, 3), np.arange(3, 6), np.arange(6, 10)]
    topo = learn_topology(X, groups, np.ones(X.shape[1]))
    assert sorted((min(k), max(k)) for k in topo.edges) == [(0, 1)]
    assert topo.rigid == [2]
    e = np.linalg.norm(joint_trajectories(X, topo)[(0, 1)] - sk.forward(q)[:, 1, :3, 3], axis=1)
    print(f"seed {seed}: wrist {np.sqrt(np.nanmean(e ** 2)):.2f} mm, fixed point {topo.edge(0, 1).fixed}")
    assert np.sqrt(np.nanmean(e ** 2)) <= 6.0
