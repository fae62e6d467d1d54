"""Association of rigid marker groups with the skeleton's segments (docs/algorithms.md §7.1).

A segment is the rigid body a joint moves (markers on the forearm belong to the elbow's segment).
Automatic association compares the groups with the template in its rest pose: the actor is
assumed to stand near the rest pose in at least one of a few candidate frames (a range-of-motion
take starts and rests in a neutral stance).  For each candidate frame and each heading (yaw) of the
template about the vertical, every group costs its markers' mean distance to each segment's
bone(s); the Hungarian method assigns groups to segments, and the frame/heading with the lowest
total cost wins.  Left and right are told apart by the body's front/back asymmetry (the feet
point forward).  A mapping file corrects or replaces the result (see docs/skeleton.md).

Not here: the segmentation itself (segmentation.py).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from cagecap.core.errors import ConfigError
from cagecap.track.skeleton import Skeleton
from scipy.optimize import linear_sum_assignment

_YAWS = 48
_TRUNC_MM = 40.0


@dataclass(frozen=True)
class Association:
    """``segment`` (M,) joint index per marker (-1 = none), ``cost_mm`` of the best assignment,
    ``frame`` the candidate frame used and ``yaw_deg`` the template heading found."""

    segment: np.ndarray
    cost_mm: float
    frame: int
    yaw_deg: float


def segment_lines(skeleton: Skeleton, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(J, 3) mm joint positions -> line segments (L, 2, 3) mm with their owner joint (L,) and
    whether the owner can carry markers (J,) (joints with DOFs; hands and toes are bone ends)."""
    a, b, owner = [], [], []
    for j in range(skeleton.n_joints):
        kids = skeleton.children(j)
        for c in kids:
            a.append(positions[j])
            b.append(positions[c])
            owner.append(j)
        if kids.size == 0:
            a.append(positions[j])
            b.append(positions[j])
            owner.append(j)
    can = np.array([len(j.dofs) > 0 for j in skeleton.joints])
    return np.stack([np.array(a), np.array(b)], axis=1), np.array(owner), can


def _point_segment_distance(X: np.ndarray, lines: np.ndarray) -> np.ndarray:
    """(N, 3), (L, 2, 3) -> (N, L) mm distance of each point to each line segment."""
    a, b = lines[:, 0], lines[:, 1]
    ab = b - a
    den = np.maximum(np.einsum("li,li->l", ab, ab), 1e-9)
    t = np.clip(np.einsum("nli,li->nl", X[:, None] - a[None], ab) / den, 0.0, 1.0)
    closest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(X[:, None] - closest, axis=-1)


def associate(X: np.ndarray, groups: Sequence[np.ndarray], skeleton: Skeleton, rest_pose: np.ndarray | None = None,
              candidates: int = 12) -> Association:
    """(F, M, 3) mm trajectories, rigid groups, template skeleton -> segment of every marker.

    ``rest_pose`` (P,) is the template pose the actor is assumed to hold at some point (default:
    all zero angles).  The template is scaled to the markers' vertical extent.
    """
    F, M, _ = X.shape
    q = skeleton.zero_params() if rest_pose is None else np.asarray(rest_pose, dtype=np.float64)
    rest = skeleton.positions(q)
    rest = rest - rest.mean(axis=0)
    seen = np.all(np.isfinite(X), axis=2)
    counts = seen.sum(axis=1)
    cand = np.unique(np.concatenate([np.linspace(0, F - 1, candidates).round().astype(int),
                                     [int(np.argmax(counts[: max(F // 20, 1)]))]]))
    grouped = [g for g in groups if g.size]
    coarse: list[tuple[float, int, np.ndarray]] = []      # (cost, frame, template joints)
    enough = 0.5 * max(int(counts.max()), 1)
    for f in cand:
        vis = seen[f]
        if vis.sum() < enough:
            continue
        P = X[f, vis]
        extent = P[:, 2].max() - P[:, 2].min()
        scale = extent / max(rest[:, 2].max() - rest[:, 2].min(), 1e-9) * 0.93  # markers stand off the joints
        for k in range(_YAWS):
            yaw = 2 * np.pi * k / _YAWS
            c, s = np.cos(yaw), np.sin(yaw)
            Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
            pos = rest @ Rz.T * scale
            pos = pos + (P.mean(axis=0) - pos.mean(axis=0))
            lines, owner, can = segment_lines(skeleton, pos)
            cost, assign = _assign(X[f], seen[f], grouped, lines, owner, can, skeleton.n_joints)
            if assign is not None:
                coarse.append((cost, int(f), pos))
    coarse.sort(key=lambda e: e[0])
    # refine the best few, and the best heading of every frame: re-centre the template on its assignment
    top = coarse[:8]
    per_frame: dict[int, tuple[float, int, np.ndarray]] = {}
    for e in coarse:
        per_frame.setdefault(e[1], e)
    refined: list[tuple[float, int, np.ndarray, np.ndarray]] = []
    for cost, f, pos in top + [e for e in per_frame.values() if not any(e is t for t in top)]:
        for _ in range(3):
            lines, owner, can = segment_lines(skeleton, pos)
            cost, assign = _assign(X[f], seen[f], grouped, lines, owner, can, skeleton.n_joints)
            if assign is None:
                break
            pos = pos + _mean_residual(X[f], seen[f], grouped, assign, lines, owner)
        if assign is not None:
            refined.append((cost, f, pos, assign))
    # consensus: one frame's costs hardly tell left from right when the actor is away from the rest
    # stance (most groups at the cap); the assignment that fits the best frames together wins
    refined.sort(key=lambda e: e[0])
    pool = refined[:max(8, len(refined) // 3)]
    best: tuple[float, int, float, np.ndarray] | None = None
    best_total = np.inf
    tried: set[bytes] = set()
    for cost, f, pos, assign in pool:
        if assign.tobytes() in tried:
            continue
        tried.add(assign.tobytes())
        total = sum(_fixed_cost(X[g], seen[g], grouped, skeleton, p, assign) for _, g, p, _ in pool)
        if total < best_total:
            best_total = total
            d = pos[skeleton.children(0)[0]] - pos[0] if skeleton.n_joints > 1 else np.zeros(3)
            best = (cost, f, float(np.degrees(np.arctan2(d[1], d[0]))), assign)
    segment = np.full(M, -1, dtype=np.int64)
    if best is None:
        return Association(segment, float("inf"), -1, 0.0)
    for g, j in zip(grouped, best[3]):
        segment[g] = j
    return Association(segment, best[0], best[1], best[2])


def _costs(Xf: np.ndarray, seen: np.ndarray, groups: Sequence[np.ndarray], lines: np.ndarray, owner: np.ndarray,
           n_joints: int) -> np.ndarray:
    """-> (G, J) distance of each group's centroid to each joint's bones (inf if unseen).

    The centroid, not the markers: markers stand off the bone on all sides, their centroid lies
    near the bone, which makes the cost far more selective (left/right, front/back)."""
    C = np.full((len(groups), n_joints), np.inf)
    cents = []
    rows = []
    for gi, g in enumerate(groups):
        v = g[seen[g]]
        if v.size:
            cents.append(Xf[v].mean(axis=0))
            rows.append(gi)
    if not rows:
        return C
    d = _point_segment_distance(np.array(cents), lines)       # (n, L)
    per_joint = np.full((len(rows), n_joints), np.inf)
    np.minimum.at(per_joint.T, owner, d.T)
    C[rows] = per_joint
    return C


def _assign(Xf, seen, groups, lines, owner, can, n_joints) -> tuple[float, np.ndarray | None]:
    C = _costs(Xf, seen, groups, lines, owner, n_joints)
    C[:, ~can] = np.inf
    rows_ok = np.isfinite(C).any(axis=1)
    if not rows_ok.any():
        return float("inf"), None
    Cf = np.where(np.isfinite(C), C, 1e9)
    # one-to-one over the joints that can carry markers only: with more groups than such joints
    # (a marker split into two trajectories splits its group) the extra groups must not be pushed
    # onto a bone end (a hand group on a toe); they join their nearest segment instead
    cols = np.flatnonzero(can)
    r, c = linear_sum_assignment(Cf[:, cols])
    assign = np.argmin(Cf, axis=1)              # groups left over by a one-to-one match: nearest segment
    assign[r] = cols[c]
    sizes = np.array([g.size for g in groups], dtype=np.float64)
    # truncated: a limb held away from the rest pose costs at most _TRUNC_MM, so the heading is
    # decided by the parts that match (the feet point forward, which tells left from right)
    per = np.minimum(Cf[np.arange(len(groups)), assign], _TRUNC_MM)
    total = float(np.sum(per * sizes) / sizes.sum())
    return total, assign


def _fixed_cost(Xf, seen, groups, skeleton, pos, assign) -> float:
    """Truncated cost of a given assignment with the template at ``pos`` (as ``_assign``)."""
    lines, owner, can = segment_lines(skeleton, pos)
    C = _costs(Xf, seen, groups, lines, owner, skeleton.n_joints)
    C[:, ~can] = np.inf
    per = np.minimum(np.where(np.isfinite(C), C, 1e9)[np.arange(len(groups)), assign], _TRUNC_MM)
    sizes = np.array([g.size for g in groups], dtype=np.float64)
    return float(np.sum(per * sizes) / sizes.sum())


def _mean_residual(Xf, seen, groups, assign, lines, owner) -> np.ndarray:
    """Mean offset from each assigned group's closest bone point to the group's centroid: the
    translation that best fits the template to the assignment."""
    res = []
    for g, j in zip(groups, assign):
        v = g[seen[g]]
        L = lines[owner == j]
        if v.size == 0 or L.size == 0:
            continue
        c = Xf[v].mean(axis=0)
        a, b = L[:, 0], L[:, 1]
        ab = b - a
        t = np.clip(np.einsum("li,li->l", c - a, ab) / np.maximum(np.einsum("li,li->l", ab, ab), 1e-9), 0, 1)
        cl = a + t[:, None] * ab
        k = int(np.argmin(np.linalg.norm(c - cl, axis=1)))
        res.append(c - cl[k])
    if not res:
        return np.zeros(3)
    return np.mean(res, axis=0)


# ---------------------------------------------------------------- mapping file
def load_mapping(path: str | Path) -> dict[str, dict[str, str]]:
    """A mapping file -> {marker label: {"segment": joint name, "label": new label}}.

    Format (YAML)::

        markers:
          M007: lelbow                 # marker M007 sits on the lelbow segment (the forearm)
          M012: {segment: pelvis, label: LASI}
          M030: {segment: null}        # not part of the model
    """
    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(f"cannot read mapping file: {exc}", str(path)) from exc
    return parse_mapping(raw, str(path))


def parse_mapping(raw: Any, source: str | None = None) -> dict[str, dict[str, str]]:
    problems: list[str] = []
    if not isinstance(raw, Mapping) or set(raw) - {"markers"}:
        raise ConfigError("expected a mapping with one key 'markers'", source)
    out: dict[str, dict[str, str]] = {}
    for label, entry in (raw.get("markers") or {}).items():
        if isinstance(entry, str) or entry is None:
            entry = {"segment": entry}
        if not isinstance(entry, Mapping) or set(entry) - {"segment", "label"}:
            problems.append(f"markers.{label}: expected a segment name or {{segment, label}}")
            continue
        out[str(label)] = {k: v for k, v in entry.items()}
    if problems:
        raise ConfigError(problems, source)
    return out


def apply_mapping(segment: np.ndarray, labels: Sequence[str], mapping: Mapping[str, Mapping[str, Any]],
                  skeleton: Skeleton, source: str | None = None) -> tuple[np.ndarray, list[str]]:
    """Override the automatic association and labels -> (segment (M,), labels)."""
    seg = segment.copy()
    new_labels = list(labels)
    index = {lab: i for i, lab in enumerate(labels)}
    problems = []
    for lab, entry in mapping.items():
        if lab not in index:
            problems.append(f"markers.{lab}: no marker with this label in the take")
            continue
        i = index[lab]
        if "segment" in entry:
            name = entry["segment"]
            if name is None:
                seg[i] = -1
            elif name not in skeleton.joint_names:
                problems.append(f"markers.{lab}.segment: no joint {name!r} in the skeleton")
            else:
                seg[i] = skeleton.joint_names.index(name)
        if entry.get("label"):
            new_labels[i] = str(entry["label"])
    if len(set(new_labels)) != len(new_labels):
        problems.append("labels: the mapping makes two markers share a label")
    if problems:
        raise ConfigError(problems, source)
    return seg, new_labels
