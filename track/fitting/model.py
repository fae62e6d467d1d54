"""The actor model (actor.yaml): the skeleton scaled to the actor plus the marker model.

Each marker of the model has a label, the segment (joint) it rides on, its offset in that joint's
frame (mm), its distance to that joint (mm) and a weight; the body for occlusion tests is a
cylinder per segment (radius from the markers' distance to the bone) and a head sphere.  The file
is plain YAML meant to be read and corrected by a person; it uses the same keys as the synthetic
actor's truth file (SESSION/truth/actor.yaml), so either can be loaded as a model.

Not here: how a model is built from a take (build.py), how it is used per frame (aided.py).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from cagecap.core.errors import ConfigError
from cagecap.core.validation import read_yaml
from cagecap.track.rigid import RigidBodyDef, rigid_bodies_from_list
from cagecap.track.skeleton import Joint, Skeleton, skeleton_from_dict

MODEL_FORMAT = "cagecap.actor"
MODEL_VERSION = 1
MARKER_STANDOFF_MM = 9.0  # marker centre above the skin: 7 mm radius + 2 mm base


@dataclass(frozen=True, eq=False)
class ActorModel:
    """Skeleton + M markers + body primitives (S cylinders, H spheres), all in joint frames, mm."""

    skeleton: Skeleton
    labels: tuple[str, ...]
    marker_joint: np.ndarray       # (M,) int joint index (the segment the marker rides on)
    marker_offset: np.ndarray      # (M, 3) mm in that joint's frame
    marker_distance: np.ndarray    # (M,) mm to that joint
    marker_weight: np.ndarray      # (M,) in (0, 1]
    capsule_joint: np.ndarray      # (S,)
    capsule_a: np.ndarray          # (S, 3) mm
    capsule_b: np.ndarray          # (S, 3) mm
    capsule_radius: np.ndarray     # (S,) mm
    sphere_joint: np.ndarray       # (H,)
    sphere_centre: np.ndarray      # (H, 3) mm
    sphere_radius: np.ndarray      # (H,) mm
    info: dict[str, Any] = field(default_factory=dict)
    rigid_bodies: tuple[RigidBodyDef, ...] = ()    # props with a 6-DoF pose each (track.rigid)

    @property
    def n_markers(self) -> int:
        return len(self.labels)

    def to_dict(self) -> dict:
        names = self.skeleton.joint_names

        def r(a: np.ndarray, nd: int = 2) -> list:
            return [round(float(x), nd) for x in a]

        out: dict[str, Any] = {"format": MODEL_FORMAT, "version": MODEL_VERSION}
        if self.info:
            out["built"] = self.info
        if self.n_markers == 0 and self.rigid_bodies:  # a props-only file: no actor
            out["rigid_bodies"] = [b.to_dict() for b in self.rigid_bodies]
            return out
        out["skeleton"] = self.skeleton.to_dict()
        out["markers"] = [
            {"label": str(lab), "joint": names[int(j)], "offset_mm": r(o), "distance_mm": round(float(d), 2),
             "weight": round(float(w), 3)}
            for lab, j, o, d, w in zip(self.labels, self.marker_joint, self.marker_offset, self.marker_distance,
                                       self.marker_weight)]
        out["capsules"] = [{"joint": names[int(j)], "a_mm": r(a), "b_mm": r(b), "radius_mm": round(float(rad), 1)}
                           for j, a, b, rad in zip(self.capsule_joint, self.capsule_a, self.capsule_b,
                                                   self.capsule_radius)]
        out["spheres"] = [{"joint": names[int(j)], "centre_mm": r(c), "radius_mm": round(float(rad), 1)}
                          for j, c, rad in zip(self.sphere_joint, self.sphere_centre, self.sphere_radius)]
        if self.rigid_bodies:
            out["rigid_bodies"] = [b.to_dict() for b in self.rigid_bodies]
        return out

    def save(self, path: str | Path) -> None:
        head = ("# cagecap actor model: skeleton scaled to the actor + marker model (mm, joint frames).\n"
                "# Correct by hand if needed: a marker's joint (segment), its label; offsets are in the\n"
                "# joint's frame, distance_mm is the marker's distance to that joint.\n")
        Path(path).write_text(head + yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=None,
                                                    width=110))


def model_from_dict(raw: Any, source: str | None = None) -> ActorModel:
    """Parse an actor model mapping (ours, or a synthetic truth actor.yaml)."""
    if not isinstance(raw, Mapping):
        raise ConfigError("expected a mapping (an actor model file)", source)
    if raw.get("format", MODEL_FORMAT) != MODEL_FORMAT:
        raise ConfigError(f"format: expected {MODEL_FORMAT!r}, got {raw.get('format')!r}", source)
    if ("skeleton" not in raw or "markers" not in raw) and not raw.get("rigid_bodies"):
        raise ConfigError("an actor model needs 'skeleton' and 'markers' (or only 'rigid_bodies')", source)
    # a props-only file (rigid bodies, no actor) gets a one-joint placeholder skeleton and no markers
    skel = skeleton_from_dict(raw["skeleton"], source) if "skeleton" in raw else Skeleton(
        [Joint("origin", None, (0.0, 0.0, 0.0))], "none")
    problems: list[str] = []
    labels, mj, off, dist, wt = [], [], [], [], []
    for i, m in enumerate(raw.get("markers") or []):
        where = f"markers[{i}]"
        try:
            joint = str(m["joint"])
            if joint not in skel.joint_names:
                problems.append(f"{where}.joint: no joint {joint!r} in the skeleton")
                continue
            o = np.asarray(m["offset_mm"], dtype=np.float64).reshape(3)
            labels.append(str(m["label"]))
            mj.append(skel.joint_names.index(joint))
            off.append(o)
            dist.append(float(m.get("distance_mm", np.linalg.norm(o))))
            wt.append(float(m.get("weight", 1.0)))
        except (KeyError, TypeError, ValueError) as exc:
            problems.append(f"{where}: expected label, joint, offset_mm[3] ({exc})")
    if len(set(labels)) != len(labels):
        problems.append("markers: labels must be unique")

    def prims(key: str, fields: tuple[str, ...]) -> list[tuple]:
        out = []
        for i, c in enumerate(raw.get(key) or []):
            try:
                if str(c["joint"]) not in skel.joint_names:
                    problems.append(f"{key}[{i}].joint: no joint {c['joint']!r}")
                    continue
                out.append((skel.joint_names.index(str(c["joint"])),) + tuple(
                    np.asarray(c[f], dtype=np.float64) for f in fields))
            except (KeyError, TypeError, ValueError) as exc:
                problems.append(f"{key}[{i}]: expected joint, {', '.join(fields)} ({exc})")
        return out

    caps = prims("capsules", ("a_mm", "b_mm", "radius_mm"))
    sph = prims("spheres", ("centre_mm", "radius_mm"))
    try:
        bodies = rigid_bodies_from_list(raw.get("rigid_bodies"))
        if not bodies and raw.get("props"):  # a synthetic truth actor.yaml: its props are rigid bodies
            bodies = rigid_bodies_from_list([
                {"name": pr["name"], "markers": [m["label"] for m in pr["markers"]],
                 "reference_mm": [m["offset_mm"] for m in pr["markers"]]} for pr in raw["props"]])
    except (KeyError, TypeError) as exc:
        problems.append(f"props: expected name and markers with label, offset_mm ({exc})")
        bodies = ()
    except ConfigError as exc:
        problems.extend(exc.problems)
        bodies = ()
    if problems:
        raise ConfigError(problems, source)
    return ActorModel(
        skeleton=skel, labels=tuple(labels), marker_joint=np.array(mj, dtype=np.int64),
        marker_offset=np.array(off, dtype=np.float64).reshape(-1, 3),
        marker_distance=np.array(dist, dtype=np.float64), marker_weight=np.array(wt, dtype=np.float64),
        capsule_joint=np.array([c[0] for c in caps], dtype=np.int64),
        capsule_a=np.array([c[1] for c in caps], dtype=np.float64).reshape(-1, 3),
        capsule_b=np.array([c[2] for c in caps], dtype=np.float64).reshape(-1, 3),
        capsule_radius=np.array([float(c[3]) for c in caps], dtype=np.float64),
        sphere_joint=np.array([s[0] for s in sph], dtype=np.int64),
        sphere_centre=np.array([s[1] for s in sph], dtype=np.float64).reshape(-1, 3),
        sphere_radius=np.array([float(s[2]) for s in sph], dtype=np.float64),
        info=dict(raw.get("built") or {}),
        rigid_bodies=bodies,
    )


def load_model(path: str | Path) -> ActorModel:
    """actor.yaml -> :class:`ActorModel` (errors name the file and the key)."""
    path = Path(path)
    raw = read_yaml(path, "actor model")
    return model_from_dict(raw, str(path))


def body_from_markers(skeleton: Skeleton, marker_joint: np.ndarray, marker_offset: np.ndarray,
                      head: str | None = "head") -> tuple[np.ndarray, ...]:
    """Occlusion bodies from the marker model: per segment with a child a cylinder from the joint to
    its (first) child, radius = the markers' mean distance from that axis minus the marker standoff;
    the head a sphere around its markers.  -> (cap_joint, a, b, radius, sph_joint, centre, radius)."""
    cj, ca, cb, cr = [], [], [], []
    sj, sc, sr = [], [], []
    scale = float(np.median(skeleton.bone_lengths()[skeleton.parents >= 0]))
    for j in range(skeleton.n_joints):
        on = marker_joint == j
        name = skeleton.joint_names[j]
        if head is not None and name == head and on.sum() >= 2:
            c = marker_offset[on].mean(axis=0)
            sj.append(j)
            sc.append(c)
            sr.append(max(float(np.linalg.norm(marker_offset[on] - c, axis=1).mean()) - MARKER_STANDOFF_MM, 30.0))
            continue
        kids = skeleton.children(j)
        if kids.size == 0:
            continue
        b = skeleton.offsets[kids[0]] if kids.size == 1 else skeleton.offsets[kids].mean(axis=0)
        L = float(np.linalg.norm(b))
        if L < 1e-6:
            continue
        u = b / L
        if on.any():
            o = marker_offset[on]
            radial = np.linalg.norm(o - np.outer(o @ u, u), axis=1)
            rad = max(float(radial.mean()) - MARKER_STANDOFF_MM, 15.0)
        else:
            rad = 0.25 * scale
        cj.append(j)
        ca.append(np.zeros(3))
        cb.append(b)
        cr.append(rad)
    return (np.array(cj, dtype=np.int64), np.array(ca).reshape(-1, 3), np.array(cb).reshape(-1, 3),
            np.array(cr), np.array(sj, dtype=np.int64), np.array(sc).reshape(-1, 3), np.array(sr))
