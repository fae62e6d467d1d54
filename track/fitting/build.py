"""Building the actor model from a range-of-motion take: the topology is learned, not assumed.

1. Trajectories repaired (stitching.py: cut at jumps, pieces joined by rigid-group consistency).
2. Segmentation into rigid groups (segmentation.py).
3. Topology (topology.py): joints where rotation centres are consistent, the minimum spanning
   tree over them, rooted at the most central group; isolated groups of >= 3 markers are rigid
   bodies; groups of 1-2 markers attach by their constant distance to a joint.
4. Names (naming.py): generated (``root``, ``j1`` ...), or a template's when its topology matches.
5. Skeleton: every group is a segment whose joint is its rotation centre with its parent (the
   root's: its markers' centroid); joint frames are the groups' frames turned so that they are
   parallel to the world at the reference frame (the frame where most groups are seen): the
   skeleton's rest pose is the actor's pose there.  Hinges are slid along their axis to the foot of
   the perpendicular from their neighbouring joints.  Every joint below the root has 3 rotations
   (hinges 1 with ``hinge_dofs``).
6. Marker model and pose per frame: the closed-form pose from the group frames, refined by the
   per-frame least squares on all markers (globalfit.solve_points), marker offsets re-estimated
   as medians in their joint frames, ``offset_iterations`` times.
7. Quality gates: residuals of every segment and joint in the report; a take that cannot support
   a model raises :class:`ModelRefused` (one line naming what is missing); a marker fit RMS above
   ``max_rms_mm`` refuses unless ``force`` (then the model carries a warning).

Not here: reading replay outputs (model_cli), per-frame use during capture (aided.py).
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from cagecap.core.errors import TrackingError
from cagecap.track.fitting.globalfit import SolveConfig, solve_points
from cagecap.track.fitting.kinematics import Kinematics
from cagecap.track.fitting.model import ActorModel, body_from_markers
from cagecap.track.fitting.naming import Geometry, Naming, generated_names, match_template
from cagecap.track.fitting.segmentation import Segmentation, SegmentationConfig, segment_markers, stitch_fragments
from cagecap.track.fitting.stitching import StitchConfig, clean_trajectories
from cagecap.track.fitting.topology import ModelRefused, Topology, TopologyConfig, learn_topology, to_world
from cagecap.track.rigid import RigidBodyDef
from cagecap.track.skeleton import Joint, Skeleton

ROOT_DOFS = ("tx", "ty", "tz", "rz", "ry", "rx")
BALL_DOFS = ("ry", "rx", "rz")
HINGE_DOFS = ("ry",)


def _rotvec(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> (3,) rotation vector rad."""
    from scipy.spatial.transform import Rotation

    return np.asarray(Rotation.from_matrix(R).as_rotvec())


def _hinge_rest(topo: Topology, Q: dict[int, np.ndarray], g: int, p: int) -> np.ndarray | None:
    """A hinge between p and g (g with a frame) -> the rest rotation turning local y onto its axis
    (in p's joint frame), else None (a ball joint, 3 rotations)."""
    c = topo.edge(p, g)
    if not c.hinge or g not in topo.frames:
        return None
    fg, side = (c.a, c.in_a) if c.in_a is not None else (c.b, c.in_b)
    assert side is not None and side.axis is not None
    u_w = np.einsum("fij,j->fi", topo.frames[fg][0], side.axis)
    u = np.einsum("fji,fj->fi", Q[p], u_w)
    u = u[np.all(np.isfinite(u), axis=1)]
    if not len(u):
        return None
    u = np.median(u * np.sign(u @ u[0])[:, None], axis=0)
    u /= np.linalg.norm(u)
    y = np.array([0.0, 1.0, 0.0])
    ax = np.cross(y, u)
    s, c_ = float(np.linalg.norm(ax)), float(y @ u)
    if s < 1e-9:
        return np.eye(3) if c_ > 0 else np.diag([-1.0, -1.0, 1.0])
    k = ax / s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    th = np.arctan2(s, c_)
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * (K @ K)


# Named, typed gates (duplicates pairs these configs by shape: fields with defaults, each its own setting)
@dataclass(frozen=True)
class BuildConfig:
    """``max_frames``: frames used (evenly strided); ``min_frames``: fewer frames in the take are
    refused; ``offset_iterations``: rounds of pose fit + marker offsets on ``fit_frames`` frames,
    then ``final_iterations`` steps on ``report_frames`` frames (residuals, joints); ``hinge_dofs``:
    joints found to be hinges get one DOF about their axis (a turned joint frame) instead of three
    (off by default: the per-frame model-aided tracker labels far fewer markers with such models,
    measured on the synthetic walk); ``naming_frames``: frames spread over the take on which a
    template's rest pose is compared with the learned body (naming.py); ``max_rms_mm``: the
    largest marker fit RMS of a model written without ``force``; ``stitching``, ``segmentation``,
    ``topology``: the settings of those steps."""

    segmentation: SegmentationConfig = SegmentationConfig()
    stitching: StitchConfig = StitchConfig()
    topology: TopologyConfig = TopologyConfig()
    max_frames: int = 600
    min_frames: int = 200
    offset_iterations: int = 2
    fit_frames: int = 80
    report_frames: int = 100
    hinge_dofs: bool = False
    final_iterations: int = 4
    max_rms_mm: float = 5.0
    naming_frames: int = 40


@dataclass
class BuildResult:
    model: ActorModel
    frames: np.ndarray            # (F,) indices into the input frames that were used
    poses: np.ndarray             # (F, P)
    joints: np.ndarray            # (F, J, 3) mm fitted joint positions, model skeleton order
    marker_rms_mm: np.ndarray     # (F,)
    segmentation: Segmentation
    topology: Topology
    naming: Naming
    labels: list[str] = field(default_factory=list)   # labels after stitching (index space of the groups)
    report: dict[str, Any] = field(default_factory=dict)


# ------------------------------------------------------------------ rotations <-> angles
def euler_yxz(R: np.ndarray) -> np.ndarray:
    """(F, 3, 3) ``Ry(a) Rx(b) Rz(c)`` -> (F, 3) a, b, c rad (the (ry, rx, rz) DOF order)."""
    b = np.arcsin(np.clip(-R[:, 1, 2], -1.0, 1.0))
    a = np.arctan2(R[:, 0, 2], R[:, 2, 2])
    c = np.arctan2(R[:, 1, 0], R[:, 1, 1])
    return np.stack([a, b, c], axis=1)


def euler_zyx(R: np.ndarray) -> np.ndarray:
    """(F, 3, 3) ``Rz(a) Ry(b) Rx(c)`` -> (F, 3) a, b, c rad (the root's (rz, ry, rx) order)."""
    a = np.arctan2(R[:, 1, 0], R[:, 0, 0])
    b = -np.arcsin(np.clip(R[:, 2, 0], -1.0, 1.0))
    c = np.arctan2(R[:, 2, 1], R[:, 2, 2])
    return np.stack([a, b, c], axis=1)


def _nanmean(a: np.ndarray, axis: int) -> np.ndarray:
    """np.nanmean without the warning for all-NaN slices (frames where nothing is seen: NaN)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(a, axis=axis)


def _fill(a: np.ndarray) -> np.ndarray:
    """(F, ...) with NaN frames -> the last finite frame carried forward (then backward)."""
    a = a.copy()
    ok = np.all(np.isfinite(a.reshape(len(a), -1)), axis=1)
    if not ok.any():
        return np.nan_to_num(a)
    idx = np.where(ok, np.arange(len(a)), -1)
    idx = np.maximum.accumulate(idx)
    idx[idx < 0] = int(np.flatnonzero(ok)[0])
    return a[idx]


def _local_median(frame: tuple[np.ndarray, np.ndarray, np.ndarray], P: np.ndarray) -> np.ndarray:
    """(F, 3) world trajectory -> (3,) its median in the group's local coordinates."""
    R, o, _ = frame
    loc = np.einsum("fji,fj->fi", R, P - o)
    ok = np.all(np.isfinite(loc), axis=1)
    return np.median(loc[ok], axis=0) if ok.any() else np.full(3, np.nan)


# ------------------------------------------------------------------ joint centres per frame
def joint_trajectories(X: np.ndarray, topo: Topology) -> dict[tuple[int, int], np.ndarray]:
    """Every joint of the body tree, keyed (a, b) with a < b -> (F, 3) mm world position per frame:
    the mean of the two sides' rotation centres, each weighted by 1 / its standard error^2.  A
    hinge's centre is undetermined along its axis by the motion; it is put at the foot of the
    perpendicular from the joints next to it that are not hinges (median over frames: a hip or ankle
    is in the knee's plane of flexion, as a shoulder or wrist is in the elbow's); a hinge next to
    placed hinges only, from those, once they are placed; one with no neighbour at all, at the point
    of its axis closest to both groups' markers."""
    pos: dict[tuple[int, int], np.ndarray] = {}
    hinge: dict[tuple[int, int], tuple[int, np.ndarray, np.ndarray]] = {}
    for (p, g), c in topo.edges.items():
        key = (min(p, g), max(p, g))
        sides = [(fg, side) for fg, side in ((c.a, c.in_a), (c.b, c.in_b)) if side is not None]
        est = [to_world(topo.frames[fg], side.centre) for fg, side in sides]
        if len(est) > 1:
            # each side weighted by its centre's certainty (a side that saw a small cap, a clavicle's
            # shrug, knows its centre to 10-30 mm; the other to 1-3)
            w = np.array([1.0 / max(side.sigma, 0.1) ** 2 if np.isfinite(side.sigma) else 1.0 for _, side in sides])
            E = np.stack(est)
            ok = np.isfinite(E[..., 0])
            W = ok * w[:, None]
            pos[key] = np.einsum("sf,sfi->fi", W, np.nan_to_num(E)) / np.where(W.sum(axis=0) > 0, W.sum(axis=0),
                                                                               np.nan)[:, None]
        else:
            pos[key] = est[0]
        if c.hinge:
            fg, side = (c.a, c.in_a) if c.in_a is not None else (c.b, c.in_b)
            assert side is not None and side.axis is not None
            hinge[key] = (fg, _local_median(topo.frames[fg], pos[key]), side.axis)
    out = dict(pos)
    placed = {k for k in pos if k not in hinge}
    todo = dict(hinge)
    while todo:
        ready = {key: [k for k in placed if set(k) & set(key)] for key in todo}
        now = {key: nbs for key, nbs in ready.items() if nbs} or {key: [] for key in todo}
        for key, nbs in now.items():
            fg, a, u = todo.pop(key)
            R, o, _ = topo.frames[fg]
            if nbs:
                t = np.concatenate([(np.einsum("fji,fj->fi", R, out[k] - o) - a) @ u for k in nbs])
            else:   # the markers' closest approach to the axis
                t = np.concatenate([(np.einsum("fji,fj->fi", R, X[:, m] - o) - a) @ u
                                    for g in key for m in topo.groups[g]])
            t = t[np.isfinite(t)]
            if t.size:
                out[key] = to_world(topo.frames[fg], a + float(np.median(t)) * u)
            placed.add(key)
    return out


def _origin(X: np.ndarray, topo: Topology, g: int) -> np.ndarray:
    """(F, 3) mm: a group's frame origin (its markers' weighted centroid) or its markers' mean."""
    if g in topo.frames:
        return to_world(topo.frames[g], np.zeros(3))
    return _nanmean(X[:, topo.groups[g]], axis=1)


# ------------------------------------------------------------------ skeleton and model
def _orientations(topo: Topology, order: list[int], parent: dict[int, int], f0: int, F: int,
                  anchors: dict[int, tuple[np.ndarray, np.ndarray]]) -> dict[int, np.ndarray]:
    """Body group -> (F, 3, 3) joint frame (world <- joint), parallel to the world at the reference
    frame f0 (or to its parent's frame where the group is first seen).  A group without a frame of
    its own (1-2 markers) is turned per frame onto its anchors (``anchors[g]``: its joint (F, 3) and
    the points it carries (F, K, 3): its markers and its children's joints) from their layout at
    the first frame they are seen, where its frame is its parent's."""
    Q: dict[int, np.ndarray] = {}
    for g in order:
        p = parent[g]
        if g not in topo.frames:
            Qp = _fill(Q[p]) if p >= 0 else np.tile(np.eye(3), (F, 1, 1))
            Q[g] = _turned(Qp, *anchors[g], f0)
            continue
        R = topo.frames[g][0]
        ok = np.all(np.isfinite(R.reshape(F, -1)), axis=1)
        if ok[f0] or p < 0:
            A = R[f0 if ok[f0] else int(np.flatnonzero(ok)[0])].T
        else:
            Qp = _fill(Q[p])
            A = R[int(np.flatnonzero(ok)[0])].T @ Qp[int(np.flatnonzero(ok)[0])]
        Q[g] = R @ A
    return Q


def _turned(Qp: np.ndarray, joint: np.ndarray, pts: np.ndarray, f0: int) -> np.ndarray:
    """(F, 3, 3) parent frames, (F, 3) joint, (F, K, 3) carried points -> (F, 3, 3) frames: the
    parent's at the reference frame, turned with the points about the joint (Kabsch on the joint
    and the points; one point: the smallest turn that follows it)."""
    from cagecap.track.fitting.local import kabsch

    F, K, _ = pts.shape
    v = pts - joint[:, None]
    seen = np.all(np.isfinite(v), axis=2)
    both = seen.all(axis=1) & np.all(np.isfinite(Qp.reshape(F, -1)), axis=1)
    if K == 0 or not seen.any():
        return Qp.copy()
    fr = f0 if both[f0] else (int(np.flatnonzero(both)[0]) if both.any() else int(np.flatnonzero(seen.any(1))[0]))
    ref = np.einsum("ji,kj->ki", Qp[fr], np.where(seen[fr][:, None], v[fr], 0.0))   # rest layout in the joint frame
    if K >= 2:
        R, _ = kabsch(np.vstack([np.zeros((1, 3)), ref]), np.concatenate([np.zeros((F, 1, 3)), v], axis=1),
                      np.r_[float(K), np.ones(K)])
        return _fill(np.where(np.isfinite(R), R, Qp))
    # one point: swing the parent's frame so that the point's direction follows
    a = np.einsum("fij,j->fi", Qp, ref[0])
    b = v[:, 0]
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    ax = np.cross(a, b)
    s_, c_ = np.linalg.norm(ax, axis=1), np.einsum("fi,fi->f", a, b)
    u = ax / np.maximum(s_, 1e-12)[:, None]
    Kx = np.zeros((F, 3, 3))
    Kx[:, 0, 1], Kx[:, 0, 2], Kx[:, 1, 2] = -u[:, 2], u[:, 1], -u[:, 0]
    Kx = Kx - Kx.transpose(0, 2, 1)
    th = np.arctan2(s_, c_)[:, None, None]
    S = np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * (Kx @ Kx)
    out = S @ Qp
    return _fill(np.where(np.isfinite(out), out, Qp))


def _in_frame(Q: np.ndarray, origin: np.ndarray, P: np.ndarray) -> np.ndarray:
    """(F, 3, 3) frames, (F, 3) origins, (F, 3) points -> (3,) median of the points in the frame."""
    loc = np.einsum("fji,fj->fi", Q, P - origin)
    ok = np.all(np.isfinite(loc), axis=1)
    return np.median(loc[ok], axis=0) if ok.any() else np.zeros(3)


def initial_poses(skel: Skeleton, order: list[int], names: list[str], parent: dict[int, int],
                  Q: dict[int, np.ndarray], root_pos: np.ndarray, rest: dict[int, np.ndarray | None]
                  ) -> np.ndarray:
    """Closed-form pose per frame from the groups' joint frames -> (F, P); ``rest[g]`` a hinge's
    rest rotation (its one DOF turns about the rotated local y)."""
    F = root_pos.shape[0]
    q = np.zeros((F, skel.n_params))
    for k, g in enumerate(order):
        sl = skel.param_slice(names[k])
        Qg = _fill(Q[g])
        if parent[g] < 0:
            q[:, sl.start:sl.start + 3] = _fill(root_pos)
            q[:, sl.start + 3:sl.start + 6] = euler_zyx(Qg)
        else:
            Qp = _fill(Q[parent[g]])
            L = np.einsum("fji,fjk->fik", Qp, Qg)
            Rr = rest.get(g)
            if Rr is None:
                q[:, sl] = euler_yxz(L)
            else:
                L = Rr.T @ L
                q[:, sl.start] = np.arctan2(L[:, 0, 2], L[:, 0, 0])
    return np.unwrap(q, axis=0)


def _marker_stats(kin: Kinematics, poses: np.ndarray, X: np.ndarray, mj: np.ndarray) -> np.ndarray:
    """-> offsets (M, 3) mm: each marker's median position in its joint's frame."""
    R, t, _, _ = kin.forward(poses)
    local = np.einsum("fmji,fmj->fmi", R[:, mj], X - t[:, mj])
    out = np.zeros((len(mj), 3))
    for m in range(len(mj)):
        ok = np.all(np.isfinite(local[:, m]), axis=1)
        if ok.any():
            out[m] = np.median(local[ok, m], axis=0)
    return out


def _solve(kin: Kinematics, poses: np.ndarray, X: np.ndarray, mj: np.ndarray, offsets: np.ndarray, w: np.ndarray,
           sc: SolveConfig, rounds: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """(F, P) start poses, (F, M, 3) mm markers -> solved (F, P), (F,) RMS mm.  A frame that stays far
    off the rest (its closed-form start was poor: a segment's frame missing there, carried from
    another frame) starts again from the pose of the nearest frame that fitted, kept if better."""
    poses, rms = solve_points(kin, poses, X, mj, offsets, w, config=sc)
    for _ in range(rounds):
        ok = np.isfinite(rms)
        if not ok.any():
            break
        bad = np.flatnonzero(ok & (rms > max(3.0 * float(np.median(rms[ok])), 2.0)))
        good = np.flatnonzero(ok & (rms <= max(3.0 * float(np.median(rms[ok])), 2.0)))
        if bad.size == 0 or good.size == 0:
            break
        near = good[np.clip(np.searchsorted(good, bad), 0, good.size - 1)]
        prev = good[np.clip(np.searchsorted(good, bad) - 1, 0, good.size - 1)]
        near = np.where(np.abs(prev - bad) < np.abs(near - bad), prev, near)
        long = SolveConfig(iterations=4 * sc.iterations, prior=sc.prior)
        for start in (poses[bad], poses[near]):  # more steps from where it is, or from a neighbour
            q2, r2 = solve_points(kin, start, X[bad], mj, offsets, w, config=long)
            better = r2 < rms[bad]
            poses[bad[better]], rms[bad[better]] = q2[better], r2[better]
    return poses, rms


def _refuse_without_body(seg: Segmentation, topo: Topology, n_markers: int) -> None:
    grouped = [g for g in topo.groups if g.size]
    if len(grouped) == 1 and grouped[0].size == n_markers:
        raise ModelRefused(f"all {n_markers} markers move as one rigid body in this take: no joint can be found; "
                           "record a range of motion that moves every joint")
    framed = len(topo.frames)
    raise ModelRefused(f"no two of the {len(grouped)} rigid groups ({framed} with 3 or more markers) turn about a "
                       "consistent rotation centre: no joint found; record a range of motion that moves every joint")


def build_model(X: np.ndarray, labels: Sequence[str], template: Skeleton | None = None,
                config: BuildConfig = BuildConfig(), source: str = "", force: bool = False) -> BuildResult:
    """(F, M, 3) mm labelled marker trajectories of a range-of-motion take (NaN = missing) -> the model.

    Raises :class:`ModelRefused` when the take cannot support a model (too short, nothing moves,
    a template that does not fit, marker fit RMS above ``config.max_rms_mm`` without ``force``)."""
    t0 = time.perf_counter()
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 3 or X.shape[1] != len(labels):
        raise TrackingError(f"build_model: trajectories {X.shape} do not match {len(labels)} labels")
    if X.shape[0] < config.min_frames:
        raise ModelRefused(f"the take has {X.shape[0]} frames; a model needs at least {config.min_frames} frames "
                           "of a range of motion that moves every joint")
    X, labels, stitched = clean_trajectories(X, [str(lab) for lab in labels], config.stitching)
    X, labels = stitch_fragments(X, labels)
    stride = max(1, int(np.ceil(X.shape[0] / config.max_frames)))
    frames = np.arange(0, X.shape[0], stride)
    X = X[frames]
    F, M, _ = X.shape
    seg = segment_markers(X, config.segmentation)
    if seg.dropped:   # frames where a lone marker's id carried another marker (an identity switch left in)
        X = X.copy()
        for m, f in seg.dropped.items():
            X[f, m] = np.nan
    topo = learn_topology(X, list(seg.groups), seg.weights, config.topology)
    if len(topo.order) < 2:
        _refuse_without_body(seg, topo, M)
    edge_pos = joint_trajectories(X, topo)
    origin = {g: _origin(X, topo, g) for g in topo.order}
    seen_groups = np.sum([np.isfinite(topo.frames[g][1][:, 0]) for g in topo.order if g in topo.frames], axis=0)
    f0 = int(np.argmax(seen_groups))  # the first frame where most groups are seen
    if template is None:
        naming = generated_names(topo)
    else:
        # the reference frame and frames spread over the take (naming goes by the median over them)
        fs = np.r_[f0, np.linspace(0, F - 1, config.naming_frames).round().astype(int)]
        cent = {g: _nanmean(X[fs][:, topo.groups[g]], axis=1) for g in topo.order}
        geo = Geometry({k: v[fs] for k, v in edge_pos.items()}, {g: v[fs] for g, v in origin.items()}, cent)
        naming = match_template(topo, template, geo)
    order, parent = naming.order, naming.parent

    def jw(g: int) -> np.ndarray:
        p = parent[g]
        return origin[g] if p < 0 else edge_pos[(min(p, g), max(p, g))]

    # skeleton: joints in the body's tree order, rest pose = the reference frame's pose
    anchors = {g: (jw(g), np.stack([jw(c) for c in order if parent[c] == g]
                                   + [X[:, m] for m in topo.groups[g]], axis=1))
               for g in order if g not in topo.frames}
    Q = _orientations(topo, order, parent, f0, F, anchors)
    rest = {g: _hinge_rest(topo, Q, g, parent[g]) if config.hinge_dofs else None for g in order if parent[g] >= 0}
    for g, Rr in rest.items():
        if Rr is not None:  # a hinge's joint frame turns its local y onto the axis
            Q[g] = Q[g] @ Rr
    joints = []
    for k, g in enumerate(order):
        p = parent[g]
        if p < 0:
            joints.append(Joint(naming.names[k], None, (0.0, 0.0, 0.0), ROOT_DOFS))
            continue
        off = _in_frame(Q[p], jw(p), jw(g))
        Rr = rest[g]
        rv = (0.0, 0.0, 0.0) if Rr is None else tuple(float(x) for x in np.degrees(_rotvec(Rr)))
        joints.append(Joint(naming.names[k], naming.names[order.index(p)],
                            (float(off[0]), float(off[1]), float(off[2])), HINGE_DOFS if Rr is not None else BALL_DOFS,
                            rest_rotvec_deg=(rv[0], rv[1], rv[2])))
    skel = Skeleton(joints + naming.end_joints(), naming.skeleton_name)
    kin = Kinematics(skel)
    seg_of_group = {g: skel.joint_index(naming.names[k]) for k, g in enumerate(order)}

    # marker model: the body's markers, offsets in their joint frames
    used = np.array([m for g in order for m in topo.groups[g]], dtype=np.int64)
    mj = np.array([seg_of_group[g] for g in order for _ in topo.groups[g]], dtype=np.int64)
    offsets = np.array([_in_frame(Q[g], jw(g), X[:, m]) for g in order for m in topo.groups[g]]).reshape(-1, 3)
    w = seg.weights[used]
    Xu = X[:, used]
    poses = initial_poses(skel, order, naming.names, parent, Q, jw(order[0]), rest)
    # offsets from a subset of frames (the per-frame solve dominates the build's time), then every frame
    sub = np.unique(np.linspace(0, F - 1, min(F, config.fit_frames)).round().astype(int))
    sc = SolveConfig(iterations=8, prior=0.5)
    for _ in range(config.offset_iterations):
        poses[sub], _ = _solve(kin, poses[sub], Xu[sub], mj, offsets, w, sc)
        offsets = _marker_stats(kin, poses[sub], Xu[sub], mj)
    # the model's residuals and joints on evenly spread frames (every frame would cost minutes)
    fin = np.unique(np.linspace(0, F - 1, min(F, config.report_frames)).round().astype(int))
    frames, poses, Xu = frames[fin], poses[fin], Xu[fin]
    poses, rms = _solve(kin, poses, Xu, mj, offsets, w, SolveConfig(iterations=config.final_iterations, prior=0.5))
    R, t, _, _ = kin.forward(poses)
    pred = np.einsum("fmij,mj->fmi", R[:, mj], offsets) + t[:, mj]
    err = np.linalg.norm(pred - Xu, axis=2)
    marker_rms = float(np.sqrt(np.nanmean(err ** 2)))

    report = _report(topo, parent, skel, mj, err, seg_of_group, labels)
    rigid = tuple(_rigid_body(X, topo, g, labels, i) for i, g in enumerate(topo.rigid))
    info: dict[str, Any] = {
        "source": source, "frames": int(F), "stride": int(stride), "markers": int(used.size),
        "segments": len(order), "root": naming.names[0], "template": naming.template,
        "marker_rms_mm": round(marker_rms, 3), "stitching": stitched.as_dict(),
        "rigid_bodies": [b.name for b in rigid],
        "not_placed": {labels[m]: why for m, why in {**seg.unplaced, **topo.unplaced}.items()},
        **report, "seconds": round(time.perf_counter() - t0, 2)}
    if marker_rms > config.max_rms_mm:
        if not force:
            worst = max(report["segment_rms_mm"].items(), key=lambda kv: kv[1])
            raise ModelRefused(f"marker fit RMS {marker_rms:.1f} mm is above {config.max_rms_mm:g} mm (worst "
                               f"segment {worst[0]}: {worst[1]:.1f} mm); not written "
                               "(--force writes it with a warning)")
        info["warning"] = (f"written with --force: marker fit RMS {marker_rms:.2f} mm is above "
                           f"{config.max_rms_mm:g} mm; do not trust this model")
    cj, ca, cb, cr, sj, sc_, sr = body_from_markers(skel, mj, offsets, head="head" if "head" in skel.joint_names
                                                    else None)
    model = ActorModel(skeleton=skel, labels=tuple(labels[i] for i in used), marker_joint=mj,
                       marker_offset=offsets, marker_distance=np.linalg.norm(offsets, axis=1), marker_weight=w,
                       capsule_joint=cj, capsule_a=ca, capsule_b=cb, capsule_radius=cr,
                       sphere_joint=sj, sphere_centre=sc_, sphere_radius=sr, info=info, rigid_bodies=rigid)
    _, tj, _, _ = kin.forward(poses)
    return BuildResult(model, frames, poses, tj, rms, seg, topo, naming, list(labels), info)


def _rigid_body(X: np.ndarray, topo: Topology, g: int, labels: Sequence[str], i: int) -> RigidBodyDef:
    """A rigid group -> its body definition: reference shape (the group frame's mean shape,
    re-centred on the markers' centroid, axes of the world at the first frame it is fully seen)."""
    R, o, ref = topo.frames[g]
    ok = np.all(np.isfinite(R.reshape(len(R), -1)), axis=1)
    Rf = R[int(np.flatnonzero(ok)[0])]
    shape = ref @ Rf.T
    return RigidBodyDef(f"rigid{i + 1}", tuple(labels[m] for m in topo.groups[g]), shape - shape.mean(axis=0))


def _report(topo: Topology, parent: dict[int, int], skel: Skeleton, mj: np.ndarray, err: np.ndarray,
            seg_of_group: dict[int, int], labels: Sequence[str]) -> dict[str, Any]:
    """Residuals of every segment (marker fit RMS) and joint (rotation-centre fit, two-sided disagreement)."""
    seg_rms = {}
    for j in seg_of_group.values():
        e = err[:, mj == j]
        seg_rms[skel.joint_names[j]] = round(float(np.sqrt(np.nanmean(e ** 2))), 3) if np.isfinite(e).any() else None
    joint = {}
    for g, p in parent.items():
        if p < 0:
            continue
        c = topo.edge(p, g)
        joint[skel.joint_names[seg_of_group[g]]] = {
            "parent": skel.joint_names[seg_of_group[p]], "fit_rms_mm": round(float(c.rms), 3),
            "disagreement_mm": None if not np.isfinite(c.disagreement) else round(float(c.disagreement), 3),
            "hinge": bool(c.hinge)}
    segments = {skel.joint_names[j]: [labels[m] for m in topo.groups[g]] for g, j in seg_of_group.items()}
    return {"segment_rms_mm": seg_rms, "joints": joint, "segment_markers": segments}
