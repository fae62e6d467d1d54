"""The virtual actor: a skeleton, a Plug-in-Gait-like marker set and a body of capsules and a sphere.

Markers are attached to joint frames (the segment that a joint moves): each has a label, the
joint, a local offset (mm) and an outward unit normal in that frame (for the facing test of
docs/algorithms.md §8).  The body is capsules (segment p0-p1 in a joint frame, radius) plus a head
sphere; markers sit ``marker_radius + 2 mm`` outside the surface they are stuck on.  The whole
actor round-trips through ``actor.yaml`` (``Actor.to_dict`` / ``actor_from_dict``).

Not here: the motions (motions.py) and cameras (render.py, take.py).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from cagecap.core.errors import ConfigError
from cagecap.core.validation import read_yaml
from cagecap.track.skeleton import (
    DEFAULT_HEIGHT_MM,
    DEFAULT_PELVIS_HEIGHT_MM,
    Skeleton,
    default_human,
    skeleton_from_dict,
)

DEFAULT_MARKER_RADIUS_MM = 7.0  # 14 mm retro-reflective markers
_BASE_MM = 2.0  # marker base between skin and sphere


@dataclass(frozen=True, eq=False)
class Prop:
    """A rigid prop attached to nothing: K markers at ``offset`` (K, 3) mm in the prop's frame (origin
    at the markers' centroid) with outward ``normal`` (K, 3); its motion is synth.props'."""

    name: str
    labels: tuple[str, ...]
    offset: np.ndarray
    normal: np.ndarray

    def to_dict(self) -> dict:
        return {"name": self.name, "markers": [
            {"label": lab, "offset_mm": [round(float(x), 4) for x in o], "normal": [round(float(x), 4) for x in n]}
            for lab, o, n in zip(self.labels, self.offset, self.normal)]}


def prop_from_dict(raw: Any) -> Prop:
    mk = raw["markers"]
    return Prop(str(raw["name"]), tuple(str(m["label"]) for m in mk),
                np.array([m["offset_mm"] for m in mk], dtype=np.float64).reshape(-1, 3),
                np.array([m["normal"] for m in mk], dtype=np.float64).reshape(-1, 3))


@dataclass(frozen=True, eq=False)
class Actor:
    """Skeleton + markers (M) + capsules (S) + spheres (H); all arrays in joint frames, mm."""

    skeleton: Skeleton
    labels: tuple[str, ...]
    marker_joint: np.ndarray     # (M,) int joint index
    marker_offset: np.ndarray    # (M, 3) mm
    marker_normal: np.ndarray    # (M, 3) unit
    capsule_joint: np.ndarray    # (S,) int
    capsule_a: np.ndarray        # (S, 3) mm
    capsule_b: np.ndarray        # (S, 3) mm
    capsule_radius: np.ndarray   # (S,) mm
    sphere_joint: np.ndarray     # (H,) int
    sphere_centre: np.ndarray    # (H, 3) mm
    sphere_radius: np.ndarray    # (H,) mm
    marker_radius_mm: float = DEFAULT_MARKER_RADIUS_MM
    pelvis_height_mm: float = DEFAULT_PELVIS_HEIGHT_MM  # root height when standing straight
    height_mm: float = DEFAULT_HEIGHT_MM
    props: tuple[Prop, ...] = ()  # rigid props in the scene, attached to nothing

    @property
    def n_markers(self) -> int:
        return len(self.labels)

    def segment_markers(self) -> dict[str, list[str]]:
        """joint name -> labels of the markers on its segment."""
        out: dict[str, list[str]] = {}
        for lab, j in zip(self.labels, self.marker_joint):
            out.setdefault(self.skeleton.joint_names[int(j)], []).append(lab)
        return out

    def to_dict(self) -> dict:
        names = self.skeleton.joint_names

        def r(a: np.ndarray) -> list:
            return [round(float(x), 4) for x in a]

        return {
            "format": "cagecap.actor", "version": 1,
            "height_mm": float(self.height_mm), "pelvis_height_mm": float(self.pelvis_height_mm),
            "marker_radius_mm": float(self.marker_radius_mm),
            "skeleton": self.skeleton.to_dict(),
            "markers": [{"label": lab, "joint": names[int(j)], "offset_mm": r(o), "normal": r(n)}
                        for lab, j, o, n in zip(self.labels, self.marker_joint, self.marker_offset,
                                                self.marker_normal)],
            "capsules": [{"joint": names[int(j)], "a_mm": r(a), "b_mm": r(b), "radius_mm": float(rad)}
                         for j, a, b, rad in zip(self.capsule_joint, self.capsule_a, self.capsule_b,
                                                 self.capsule_radius)],
            "spheres": [{"joint": names[int(j)], "centre_mm": r(c), "radius_mm": float(rad)}
                        for j, c, rad in zip(self.sphere_joint, self.sphere_centre, self.sphere_radius)],
            **({"props": [p.to_dict() for p in self.props]} if self.props else {}),
        }

    def save(self, path: str | Path) -> None:
        Path(path).write_text(yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=None, width=120))


def actor_from_dict(raw: Any, source: str | None = None) -> Actor:
    """Parse the mapping of :meth:`Actor.to_dict` (e.g. SESSION/truth/actor.yaml)."""
    try:
        skel = skeleton_from_dict(raw["skeleton"], source)
        ji = skel.joint_index
        mk = raw["markers"]
        caps = raw.get("capsules", [])
        sph = raw.get("spheres", [])
        return Actor(
            skeleton=skel, labels=tuple(str(m["label"]) for m in mk),
            marker_joint=np.array([ji(m["joint"]) for m in mk], dtype=np.int64),
            marker_offset=np.array([m["offset_mm"] for m in mk], dtype=np.float64).reshape(-1, 3),
            marker_normal=np.array([m["normal"] for m in mk], dtype=np.float64).reshape(-1, 3),
            capsule_joint=np.array([ji(c["joint"]) for c in caps], dtype=np.int64),
            capsule_a=np.array([c["a_mm"] for c in caps], dtype=np.float64).reshape(-1, 3),
            capsule_b=np.array([c["b_mm"] for c in caps], dtype=np.float64).reshape(-1, 3),
            capsule_radius=np.array([c["radius_mm"] for c in caps], dtype=np.float64),
            sphere_joint=np.array([ji(s["joint"]) for s in sph], dtype=np.int64),
            sphere_centre=np.array([s["centre_mm"] for s in sph], dtype=np.float64).reshape(-1, 3),
            sphere_radius=np.array([s["radius_mm"] for s in sph], dtype=np.float64),
            marker_radius_mm=float(raw.get("marker_radius_mm", DEFAULT_MARKER_RADIUS_MM)),
            pelvis_height_mm=float(raw.get("pelvis_height_mm", DEFAULT_PELVIS_HEIGHT_MM)),
            height_mm=float(raw.get("height_mm", DEFAULT_HEIGHT_MM)),
            props=tuple(prop_from_dict(p) for p in raw.get("props") or []),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"not a valid actor description: {exc!r}", source) from exc


def load_actor(path: str | Path) -> Actor:
    path = Path(path)
    raw = read_yaml(path, "actor file")
    return actor_from_dict(raw, str(path))


# ------------------------------------------------------------------------- the default actor
# Body primitives of the template (1770 mm), in joint frames.  Torso parts are capsules across
# the body (left-right axis) so that they are wide and deep like a torso.
_CAPSULES: list[tuple[str, tuple[float, float, float], tuple[float, float, float], float]] = [
    ("pelvis", (0, -70, -30), (0, 70, -30), 110),
    ("spine", (0, -60, 80), (0, 60, 80), 100),
    ("chest", (0, -55, 110), (0, 55, 110), 105),
    ("neck", (0, 0, 0), (0, 0, 110), 55),
]
for _p, _s in (("l", 1), ("r", -1)):
    _CAPSULES += [
        (f"{_p}clavicle", (0, 0, 0), (-20, 150 * _s, 10), 40),
        (f"{_p}shoulder", (0, 0, 0), (0, 0, -290), 45),
        (f"{_p}elbow", (0, 0, 0), (0, 0, -255), 38),
        (f"{_p}wrist", (0, 0, 0), (0, 0, -150), 30),
        (f"{_p}hip", (0, 0, 0), (0, 0, -420), 70),
        (f"{_p}knee", (0, 0, 0), (0, 0, -410), 50),
        (f"{_p}ankle", (-50, 0, -45), (150, 0, -55), 40),
    ]
_HEAD = ("head", (20, 0, 95), 100)

# Markers: (label, joint, t along the joint's capsule axis, outward direction); "head" markers
# use the sphere and ignore t.  Left/right placements differ slightly (as in Plug-in-Gait's
# asymmetric UPA/THI/TIB heights) so that a labeller can tell the sides apart.
MarkerPlacement = tuple[str, str, float, tuple[float, float, float]]
_MARKERS: list[MarkerPlacement] = [
    ("LASI", "pelvis", 1.0, (1, 0.2, 0.4)), ("RASI", "pelvis", 0.0, (1, -0.2, 0.4)),
    ("LPSI", "pelvis", 0.8, (-1, 0.2, 0.5)), ("RPSI", "pelvis", 0.2, (-1, -0.2, 0.5)),
    ("T10", "spine", 0.5, (-1, 0, 0)), ("LWST", "spine", 1.0, (0.3, 1, 0)), ("RWST", "spine", 0.0, (0.3, -1, 0)),
    ("CLAV", "chest", 0.5, (1, 0, 0.7)), ("STRN", "chest", 0.5, (1, 0, -0.3)),
    ("RBAK", "chest", 0.1, (-1, -0.3, 0.3)),
    ("C7", "neck", 0.1, (-1, 0, 0)), ("LNCK", "neck", 0.5, (0.2, 1, 0)), ("RNCK", "neck", 0.6, (0.2, -1, 0)),
    ("LFHD", "head", 0, (1, 0.45, 0.35)), ("RFHD", "head", 0, (1, -0.45, 0.35)),
    ("LBHD", "head", 0, (-1, 0.45, 0.35)), ("RBHD", "head", 0, (-1, -0.45, 0.35)),
]
for _P, _p, _s, _k in (("L", "l", 1, 0.0), ("R", "r", -1, 0.1)):
    _MARKERS += [
        (f"{_P}SHO", f"{_p}clavicle", 1.0, (0, 0, 1)), (f"{_P}CLA", f"{_p}clavicle", 0.5, (0.6, 0, 1)),
        (f"{_P}SCP", f"{_p}clavicle", 0.7, (-1, 0, 0.3)),
        (f"{_P}UPA", f"{_p}shoulder", 0.5 + _k, (0, _s, 0)), (f"{_P}UPB", f"{_p}shoulder", 0.35, (1, 0.3 * _s, 0)),
        (f"{_P}ELB", f"{_p}shoulder", 1.0, (-0.3, _s, 0)),
        (f"{_P}FRM", f"{_p}elbow", 0.5 - _k, (0, _s, 0)), (f"{_P}WRA", f"{_p}elbow", 1.0, (1, 0.3 * _s, 0)),
        (f"{_P}WRB", f"{_p}elbow", 1.0, (-1, 0.3 * _s, 0)),
        (f"{_P}FIN", f"{_p}wrist", 0.6, (0.4, _s, 0)), (f"{_P}HNA", f"{_p}wrist", 0.25, (1, 0.5 * _s, 0)),
        (f"{_P}HNB", f"{_p}wrist", 0.25, (-1, 0.5 * _s, 0)),
        (f"{_P}THI", f"{_p}hip", 0.5 + _k, (0, _s, 0)), (f"{_P}KNE", f"{_p}hip", 1.0, (0, _s, 0)),
        (f"{_P}THA", f"{_p}hip", 0.35, (1, 0.2 * _s, 0)),
        (f"{_P}TIB", f"{_p}knee", 0.5 + _k, (0, _s, 0)), (f"{_P}ANK", f"{_p}knee", 1.0, (0, _s, 0)),
        (f"{_P}TIA", f"{_p}knee", 0.3, (1, 0.2 * _s, 0)),
        (f"{_P}HEE", f"{_p}ankle", 0.0, (-1, 0, 0.2)), (f"{_P}TOE", f"{_p}ankle", 0.95, (0.3, 0, 1)),
        (f"{_P}MT5", f"{_p}ankle", 0.7, (0, _s, 0.3)),
    ]


def default_actor(height_mm: float = DEFAULT_HEIGHT_MM,
                  marker_radius_mm: float = DEFAULT_MARKER_RADIUS_MM) -> Actor:
    """The default actor (23 joints, 59 markers) scaled to ``height_mm``."""
    return human_actor(height_mm, marker_radius_mm)


def human_actor(height_mm: float = DEFAULT_HEIGHT_MM, marker_radius_mm: float = DEFAULT_MARKER_RADIUS_MM,
                markers: Sequence[MarkerPlacement] | None = None, segment_scale: Mapping[str, float] | None = None,
                girth: float = 1.0) -> Actor:
    """A human on the default skeleton: overall ``height_mm``, each segment's length times
    ``segment_scale[joint]`` (the segment a joint moves: its capsule and its children's offsets),
    body radii times ``girth``; ``markers`` placements (default the Plug-in-Gait-like set)."""
    k = height_mm / DEFAULT_HEIGHT_MM
    sc = dict(segment_scale or {})
    base = default_human(height_mm)
    joints = []
    for j in base.joints:
        f = sc.get(j.parent, 1.0) if j.parent is not None else 1.0
        o = tuple(float(x) * f for x in j.offset_mm)
        joints.append(replace(j, offset_mm=(o[0], o[1], o[2])))
    skel = Skeleton(joints, base.name)
    ji = skel.joint_index
    caps = {name: (np.array(a, float) * k * sc.get(name, 1.0), np.array(b, float) * k * sc.get(name, 1.0),
                   rad * k * girth) for name, a, b, rad in _CAPSULES}
    h_c, h_r = np.array(_HEAD[1], float) * k * sc.get("head", 1.0), _HEAD[2] * k * sc.get("head", 1.0)
    standoff = marker_radius_mm + _BASE_MM
    labels, mj, off, nrm = [], [], [], []
    for label, joint, t, d in (_MARKERS if markers is None else markers):
        n = np.array(d, float)
        n /= np.linalg.norm(n)
        if joint == "head":
            p = h_c + (h_r + standoff) * n
        else:
            a, b, rad = caps[joint]
            p = a + t * (b - a) + (rad + standoff) * n
        labels.append(label)
        mj.append(ji(joint))
        off.append(p)
        nrm.append(n)
    # standing straight: hip, knee and ankle offsets below the pelvis plus the foot below the ankle
    leg = -sum(skel.offsets[ji(f"l{n}"), 2] for n in ("hip", "knee", "ankle"))
    foot = (DEFAULT_PELVIS_HEIGHT_MM - 900.0) * k * sc.get("lankle", 1.0)
    return Actor(
        skeleton=skel, labels=tuple(labels), marker_joint=np.array(mj, dtype=np.int64),
        marker_offset=np.array(off).reshape(-1, 3), marker_normal=np.array(nrm).reshape(-1, 3),
        capsule_joint=np.array([ji(c[0]) for c in _CAPSULES], dtype=np.int64),
        capsule_a=np.array([caps[c[0]][0] for c in _CAPSULES]),
        capsule_b=np.array([caps[c[0]][1] for c in _CAPSULES]),
        capsule_radius=np.array([caps[c[0]][2] for c in _CAPSULES]),
        sphere_joint=np.array([ji(_HEAD[0])], dtype=np.int64), sphere_centre=h_c[None, :],
        sphere_radius=np.array([h_r]), marker_radius_mm=float(marker_radius_mm),
        pelvis_height_mm=float(leg + foot), height_mm=float(height_mm),
    )


def pig_markers() -> list[MarkerPlacement]:
    """The default Plug-in-Gait-like placements: (label, joint, t along the capsule, direction)."""
    return list(_MARKERS)


def human_capsules() -> list[tuple[str, tuple[float, float, float], tuple[float, float, float], float]]:
    """The default human's body capsules (joint, a, b, radius) at 1770 mm, joint frames."""
    return list(_CAPSULES)
