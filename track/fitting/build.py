"""Building the actor model from a range-of-motion (gym) take: docs/algorithms.md §7 end to end.

1. Segmentation into rigid groups (segmentation.py) and association with the template's segments
   (association.py, correctable by a mapping file).
2. Local method (local.py): inner joints per frame from rotation centres.
3. Scaling: bone lengths = median distances of adjacent local joints; bones the local method cannot
   see (from the root, to hands and toes: no rotation centre defines a bone end) get the template's
   length times the actor's median scale.
4. Pose per frame by inverse kinematics on the local joints, frame after frame from the previous
   pose (globalfit.solve_points); segments whose orientation no joint fixes (head, hands, feet)
   keep the rest orientation there, so their marker offsets come out in the neutral-stance gauge.
5. Marker model: each marker's offset in its joint's frame and distance to its joint (medians).
6. Global method: per-frame least squares on marker-joint distances, distances re-estimated as
   medians, repeated until stable (globalfit.fit_distances); optionally the all-frames variant
   that solves bone lengths too (globalfit.fit_all_frames).
7. Final pose per frame on the full 3D marker model, offsets re-estimated (medians).

Not here: reading replay outputs (model_cli), per-frame use during capture (aided.py).
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from cagecap.core.errors import TrackingError
from cagecap.track.fitting.association import Association, apply_mapping, associate
from cagecap.track.fitting.globalfit import SolveConfig, fit_all_frames, fit_distances, solve_points
from cagecap.track.fitting.kinematics import Kinematics
from cagecap.track.fitting.local import JointSpec, LocalResult, local_joints
from cagecap.track.fitting.model import ActorModel, body_from_markers
from cagecap.track.fitting.segmentation import Segmentation, SegmentationConfig, segment_markers, stitch_fragments
from cagecap.track.fitting.stitching import StitchConfig, clean_trajectories
from cagecap.track.skeleton import Skeleton, default_human

_TWIST_PRIOR = 20.0  # mm/rad


@dataclass(frozen=True)
class BuildConfig:
    """``max_frames``: frames used (evenly strided); ``distance_frames``: frames in the per-frame
    global method; ``distance_iterations``: its re-estimation rounds at most (stops when the
    distances move < ``stable_mm``); ``offset_iterations``: final rounds on the 3D marker model;
    ``all_frames``: also run the all-frames variant on ``all_frames_count`` frames;
    ``association_frames``: candidate frames searched for the rest stance (association.py);
    ``stitching``: how a real tracker's fragments and identity switches are repaired first."""

    segmentation: SegmentationConfig = SegmentationConfig()
    stitching: StitchConfig = StitchConfig()
    max_frames: int = 600
    association_frames: int = 48
    distance_frames: int = 60
    distance_iterations: int = 4
    stable_mm: float = 0.2
    offset_iterations: int = 2
    all_frames: bool = False
    all_frames_count: int = 40


@dataclass
class BuildResult:
    model: ActorModel
    frames: np.ndarray            # (F,) indices into the input frames that were used
    poses: np.ndarray             # (F, P)
    joints: np.ndarray            # (F, J, 3) mm fitted joint positions
    marker_rms_mm: np.ndarray     # (F,)
    segmentation: Segmentation
    association: Association
    local: LocalResult
    report: dict[str, Any] = field(default_factory=dict)


def _root_init(skel: Skeleton, kin: Kinematics, targets: np.ndarray) -> np.ndarray | None:
    """(J, 3) mm joint targets of one frame -> (P,) pose with the root placed by a Kabsch fit of the
    rest-pose joints, or None when fewer than three joints are seen."""
    rest = skel.positions(skel.zero_params())
    ok = np.all(np.isfinite(targets), axis=1)
    if ok.sum() < 3:
        return None
    A, B = rest[ok], targets[ok]
    ma, mb = A.mean(axis=0), B.mean(axis=0)
    U, _, Vt = np.linalg.svd((A - ma).T @ (B - mb))
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1, 1, d]) @ U.T
    q = skel.zero_params()
    root = skel.joints[0]
    sl = skel.param_slice(root.name)
    t = mb - R @ ma
    if root.dofs[:6] == ("tx", "ty", "tz", "rz", "ry", "rx"):
        q[sl.start:sl.start + 3] = t
        q[sl.start + 3] = np.arctan2(R[1, 0], R[0, 0])
        q[sl.start + 4] = -np.arcsin(np.clip(R[2, 0], -1, 1))
        q[sl.start + 5] = np.arctan2(R[2, 1], R[2, 2])
    else:
        for k, dof in enumerate(root.dofs):
            if dof[0] == "t":
                q[sl.start + k] = t["xyz".index(dof[1])]
    return q


def _sequential(kin: Kinematics, targets: np.ndarray, joint: np.ndarray, local: np.ndarray,
                weights: np.ndarray | None, q_start: np.ndarray, root_targets: np.ndarray | None,
                config: SolveConfig, prior_to_rest: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Frame-by-frame solve from the previous pose; the root restarts from a Kabsch fit whenever the
    previous frame's fit was poor (a gap in the data).  ``prior_to_rest``: the prior pulls the
    joint angles (not the root) to the rest pose instead of the previous frame, so DOFs that the
    targets leave free (a straight limb's twist) stay at the neutral stance instead of drifting."""
    root_sl = kin.skeleton.param_slice(kin.skeleton.joints[0].name)
    prior = None
    if prior_to_rest:  # twists are free while a limb is straight: hold them at the neutral stance
        prior = np.where(kin.twist, _TWIST_PRIOR, config.prior)
    F = targets.shape[0]
    poses = np.zeros((F, kin.n_params))
    rms = np.full(F, np.nan)
    q = q_start.copy()
    bad = True
    for f in range(F):
        if bad and root_targets is not None:
            q0 = _root_init(kin.skeleton, kin, root_targets[f])
            if q0 is not None:
                root = kin.skeleton.param_slice(kin.skeleton.joints[0].name)
                q = q.copy()
                q[root] = q0[root]
        ref = None
        if prior_to_rest:
            ref = np.zeros((1, kin.n_params))
            ref[0, root_sl] = q[root_sl]
        qq, e = solve_points(kin, q[None], targets[f:f + 1], joint, local, weights, q_ref=ref, config=config,
                             prior=prior)
        poses[f], rms[f] = qq[0], e[0]
        q = qq[0]
        bad = not np.isfinite(e[0]) or e[0] > 30.0
    return poses, rms


def _marker_stats(kin: Kinematics, poses: np.ndarray, X: np.ndarray, mj: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """-> offsets (M, 3) mm in the markers' joint frames, distances (M,) mm to those joints (medians)."""
    R, t, _, _ = kin.forward(poses)
    local = np.einsum("fmji,fmj->fmi", R[:, mj], X - t[:, mj])
    ok = np.all(np.isfinite(local), axis=2)
    M = len(mj)
    off = np.zeros((M, 3))
    dist = np.zeros(M)
    for m in range(M):
        if ok[:, m].any():
            off[m] = np.median(local[ok[:, m], m], axis=0)
            dist[m] = float(np.median(np.linalg.norm(local[ok[:, m], m], axis=1)))
    return off, dist


def build_model(X: np.ndarray, labels: Sequence[str], template: Skeleton | None = None,
                config: BuildConfig = BuildConfig(), mapping: Mapping[str, Mapping[str, Any]] | None = None,
                source: str = "") -> BuildResult:
    """(F, M, 3) mm labelled marker trajectories of a gym take (NaN = missing) -> the actor model."""
    t0 = time.perf_counter()
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 3 or X.shape[1] != len(labels):
        raise TrackingError(f"build_model: trajectories {X.shape} do not match {len(labels)} labels")
    template = default_human() if template is None else template
    X, labels, stitched = clean_trajectories(X, [str(lab) for lab in labels], config.stitching)
    X, labels = stitch_fragments(X, labels)
    F_all = X.shape[0]
    stride = max(1, int(np.ceil(F_all / config.max_frames)))
    frames = np.arange(0, F_all, stride)
    X = X[frames]
    F, M, _ = X.shape
    seg = segment_markers(X, config.segmentation)
    assoc = associate(X, seg.groups, template, candidates=config.association_frames)
    segment, labels = assoc.segment, [str(lab) for lab in labels]
    if mapping:
        segment, labels = apply_mapping(segment, labels, mapping, template)
    used = np.flatnonzero(segment >= 0)
    if used.size < 3:
        raise TrackingError("build_model: fewer than 3 markers could be put on the skeleton "
                            "(is this a range-of-motion take? a mapping file can say which marker is where)")
    J = template.n_joints
    specs = []
    for j in range(1, J):
        p = int(template.parents[j])
        par, chi = np.flatnonzero(segment == p), np.flatnonzero(segment == j)
        if par.size and chi.size:
            nb = (template.joint_names[p],) + tuple(template.joint_names[c] for c in template.children(j))
            specs.append(JointSpec(template.joint_names[j], par, chi, nb))
    loc = local_joints(X, specs, seg.weights)
    joints_local = np.full((F, J, 3), np.nan)
    for k, name in enumerate(loc.names):
        joints_local[:, template.joint_index(name)] = loc.joints[:, k]

    # bone lengths: measured where both ends are local joints, else the template's times the scale
    lt = template.bone_lengths()
    measured = np.full(J, np.nan)
    for j in range(1, J):
        p = int(template.parents[j])
        d = np.linalg.norm(joints_local[:, j] - joints_local[:, p], axis=1)
        if np.isfinite(d).sum() > 10 and lt[j] > 1e-6:
            measured[j] = float(np.nanmedian(d))
    ratios = measured / np.where(lt > 1e-6, lt, np.nan)
    scale = float(np.nanmedian(ratios)) if np.isfinite(ratios).any() else 1.0
    lengths = np.where(np.isfinite(measured), measured, lt * scale)
    dirs = template.offsets / np.maximum(lt, 1e-12)[:, None]
    skel = template.with_offsets(dirs * lengths[:, None])
    kin = Kinematics(skel)

    # pose per frame from the local joints
    sc = SolveConfig(iterations=10, prior=2.0)
    jidx = np.arange(J)
    poses, _ = _sequential(kin, joints_local, jidx, np.zeros((J, 3)), None, skel.zero_params(), joints_local, sc,
                           prior_to_rest=True)
    mj = segment[used]
    Xu = X[:, used]
    offsets, distances = _marker_stats(kin, poses, Xu, mj)

    # the method's global method on marker-joint distances (own joint + the segment's child joints)
    pm, pj = [], []
    for k, j in enumerate(mj):
        for jj in (j, *template.children(int(j))):
            pm.append(k)
            pj.append(int(jj))
    pair_m, pair_j = np.array(pm), np.array(pj)
    sub = np.linspace(0, F - 1, min(config.distance_frames, F)).round().astype(int)
    R, t, _, _ = kin.forward(poses[sub])
    d_pairs = np.nanmedian(np.linalg.norm(Xu[sub][:, pair_m] - t[:, pair_j], axis=2), axis=0)
    q_sub = poses[sub]
    history = []
    for _ in range(config.distance_iterations):
        q_sub = fit_distances(kin, q_sub, Xu[sub], pair_m, pair_j, d_pairs)
        _, t, _, _ = kin.forward(q_sub)
        d_new = np.nanmedian(np.linalg.norm(Xu[sub][:, pair_m] - t[:, pair_j], axis=2), axis=0)
        change = float(np.nanmax(np.abs(d_new - d_pairs)))
        history.append(round(change, 3))
        d_pairs = d_new
        if change < config.stable_mm:
            break
    if config.all_frames:
        sub2 = sub[np.linspace(0, len(sub) - 1, min(config.all_frames_count, len(sub))).round().astype(int)]
        q_all, L, d_pairs2 = fit_all_frames(kin, poses[sub2], Xu[sub2], pair_m, pair_j, d_pairs)
        ok = (skel.parents >= 0) & np.isfinite(measured)
        lengths = np.where(ok, L, lengths)
        skel = template.with_offsets(dirs * lengths[:, None])
        kin = Kinematics(skel)

    # final: the full 3D marker model, offsets re-estimated
    w = seg.weights[used]
    for _ in range(config.offset_iterations):
        offsets, distances = _marker_stats(kin, poses, Xu, mj)
        poses, rms = _sequential(kin, Xu, mj, offsets, w, poses[0], joints_local, SolveConfig(iterations=6))
    offsets, distances = _marker_stats(kin, poses, Xu, mj)
    cj, ca, cb, cr, sj, sc_, sr = body_from_markers(skel, mj, offsets)
    info = {"source": source, "frames": int(F), "stride": int(stride), "scale": round(scale, 4),
            "markers": int(used.size), "marker_rms_mm": round(float(np.nanmedian(rms)), 3),
            "distance_changes_mm": history, "stitching": stitched.as_dict(),
            "left_out": [labels[i] for i in np.flatnonzero(segment < 0)],
            "association_cost_mm": round(float(assoc.cost_mm), 1),
            "seconds": round(time.perf_counter() - t0, 2)}
    model = ActorModel(skeleton=skel, labels=tuple(labels[i] for i in used), marker_joint=mj,
                       marker_offset=offsets, marker_distance=distances, marker_weight=w,
                       capsule_joint=cj, capsule_a=ca, capsule_b=cb, capsule_radius=cr,
                       sphere_joint=sj, sphere_centre=sc_, sphere_radius=sr, info=info)
    R, t, _, _ = kin.forward(poses)
    return BuildResult(model, frames, poses, t, rms, seg, assoc, loc, info)
