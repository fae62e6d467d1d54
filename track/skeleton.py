"""The articulated skeleton of docs/algorithms.md §6: a tree of joints with per-joint DOFs, vectorised FK.

A joint's local matrix is ``T(offset) R_rest D_1 D_2 ...``; each rotational DOF is
``D = D_rot(alpha) D_init`` with ``D_rot`` a rotation about local Z and ``D_init`` the fixed axis
permutation that brings the DOF's axis (x, y or z of the joint frame) onto Z -- which equals a
rotation by ``alpha`` about that axis, and is computed that way.  Translational DOFs (``tx``,
``ty``, ``tz``, normally only the root's) translate along the joint's local axes.  The bone offset
(``offset_mm``, the joint's position in its parent's frame) is applied with the first DOF.
The global matrix is the product along the path from the root: ``G_j = G_parent(j) L_j``.

The pose is one flat parameter vector (P,) -- rotations in radians, translations in mm -- laid out
joint by joint in tree order; ``param_names`` (``"lknee.ry"``), ``param_slice(joint)`` and optional
``lower``/``upper`` limits make it ready for ``scipy.optimize.least_squares``.  ``points(params,
joint_index, local_mm)`` maps markers attached to joints to world positions, the model function of
a marker fit.  World frame: mm, Z up.  At zero rotations every joint frame is parallel to its
parent's (``R_rest`` = identity in the default human), so the rest pose is the template's layout.

Not here: the marker set and body shape of the synthetic actor (synth.actor), and fitting
(a later track module).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from cagecap.core.errors import ConfigError
from cagecap.core.geometry import rodrigues
from cagecap.core.validation import read_yaml

DOF_KINDS = ("tx", "ty", "tz", "rx", "ry", "rz")
_AXIS = {"x": 0, "y": 1, "z": 2}


@dataclass(frozen=True)
class Joint:
    """One joint: its position in the parent frame (mm), DOFs in order, optional limits."""

    name: str
    parent: str | None
    offset_mm: tuple[float, float, float]
    dofs: tuple[str, ...] = ()
    rest_rotvec_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)  # fixed rotation after the offset
    # per DOF (lower, upper): degrees for rotations, mm for translations; None = unlimited
    limits: tuple[tuple[float, float] | None, ...] | None = None

    def to_dict(self) -> dict:
        d: dict[str, Any] = {"name": self.name, "parent": self.parent,
                             "offset_mm": [float(x) for x in self.offset_mm], "dofs": list(self.dofs)}
        if any(self.rest_rotvec_deg):
            d["rest_rotvec_deg"] = [float(x) for x in self.rest_rotvec_deg]
        if self.limits is not None and any(lim is not None for lim in self.limits):
            d["limits"] = [None if lim is None else [float(lim[0]), float(lim[1])] for lim in self.limits]
        return d


def axis_rotations(axis: int, angle: np.ndarray) -> np.ndarray:
    """(F,) rad -> (F, 3, 3) rotations about the local x (0), y (1) or z (2) axis."""
    c, s = np.cos(angle), np.sin(angle)
    R = np.zeros(angle.shape + (3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R[..., axis, axis] = 1.0
    R[..., i, i] = c
    R[..., j, j] = c
    R[..., i, j] = -s
    R[..., j, i] = s
    return R


class Skeleton:
    """A joint tree with a flat pose vector; FK vectorised over frames."""

    def __init__(self, joints: Sequence[Joint], name: str = "skeleton"):
        self.name = name
        self.joints: tuple[Joint, ...] = tuple(_tree_order(joints))
        self.joint_names: list[str] = [j.name for j in self.joints]
        index = {n: i for i, n in enumerate(self.joint_names)}
        self.parents = np.array([-1 if j.parent is None else index[j.parent] for j in self.joints], dtype=np.int64)
        self.offsets = np.array([j.offset_mm for j in self.joints], dtype=np.float64).reshape(-1, 3)
        self.rest_rotations = np.stack([rodrigues(np.radians(np.asarray(j.rest_rotvec_deg, float)))
                                        for j in self.joints])
        names: list[str] = []
        lower: list[float] = []
        upper: list[float] = []
        self._slices: dict[str, slice] = {}
        for j in self.joints:
            start = len(names)
            lims = j.limits or (None,) * len(j.dofs)
            for dof, lim in zip(j.dofs, lims):
                names.append(f"{j.name}.{dof}")
                conv = np.radians if dof[0] == "r" else float
                lower.append(-np.inf if lim is None else conv(lim[0]))
                upper.append(np.inf if lim is None else conv(lim[1]))
            self._slices[j.name] = slice(start, len(names))
        self.param_names: list[str] = names
        self.lower = np.array(lower, dtype=np.float64)
        self.upper = np.array(upper, dtype=np.float64)
        self._index = {n: i for i, n in enumerate(names)}
        self._joint_index = index

    # ------------------------------------------------------------------ layout
    # (one-line read-only properties: duplicates pairs their shape with other classes' properties)
    @property
    def n_joints(self) -> int:
        return len(self.joints)

    @property
    def n_params(self) -> int:
        return len(self.param_names)

    def joint_index(self, name: str) -> int:
        try:
            return self._joint_index[name]
        except KeyError:
            raise ConfigError(f"skeleton {self.name!r}: no joint {name!r}") from None

    def param_index(self, name: str) -> int:
        """``"lknee.ry"`` -> its index in the pose vector."""
        try:
            return self._index[name]
        except KeyError:
            raise ConfigError(f"skeleton {self.name!r}: no parameter {name!r}") from None

    def param_slice(self, joint: str) -> slice:
        """The joint's DOFs in the pose vector."""
        self.joint_index(joint)
        return self._slices[joint]

    def zero_params(self, n_frames: int | None = None) -> np.ndarray:
        """-> (P,) or (F, P) zeros: the rest pose at the world origin."""
        return np.zeros(self.n_params if n_frames is None else (n_frames, self.n_params))

    def children(self, joint: int) -> np.ndarray:
        return np.flatnonzero(self.parents == joint)

    def bone_lengths(self) -> np.ndarray:
        """-> (J,) mm: distance of each joint to its parent (0 for the root)."""
        lengths = np.linalg.norm(self.offsets, axis=1)
        lengths[self.parents < 0] = 0.0
        return lengths

    # ------------------------------------------------------------------ kinematics
    def forward(self, params: np.ndarray) -> np.ndarray:
        """(F, P) or (P,) pose -> (F, J, 4, 4) or (J, 4, 4) global joint transforms (mm)."""
        q = np.asarray(params, dtype=np.float64)
        single = q.ndim == 1
        q = q.reshape(-1, self.n_params)
        F = q.shape[0]
        G = np.empty((F, self.n_joints, 4, 4))
        G[:, :, 3, :] = (0.0, 0.0, 0.0, 1.0)
        for j, joint in enumerate(self.joints):
            R = np.broadcast_to(self.rest_rotations[j], (F, 3, 3))
            t = np.broadcast_to(self.offsets[j], (F, 3)).copy()
            col = self._slices[joint.name].start
            for k, dof in enumerate(joint.dofs):
                a = q[:, col + k]
                if dof[0] == "t":
                    t = t + R[:, :, _AXIS[dof[1]]] * a[:, None]
                else:
                    R = R @ axis_rotations(_AXIS[dof[1]], a)
            p = self.parents[j]
            if p < 0:
                G[:, j, :3, :3] = R
                G[:, j, :3, 3] = t
            else:
                Rp = G[:, p, :3, :3]
                G[:, j, :3, :3] = Rp @ R
                G[:, j, :3, 3] = np.einsum("fij,fj->fi", Rp, t) + G[:, p, :3, 3]
        return G[0] if single else G

    def positions(self, params: np.ndarray) -> np.ndarray:
        """(F, P) or (P,) pose -> (F, J, 3) or (J, 3) mm joint positions."""
        return self.forward(params)[..., :3, 3]

    def points(self, params: np.ndarray, joint_index: np.ndarray, local_mm: np.ndarray,
               transforms: np.ndarray | None = None) -> np.ndarray:
        """(F, P) pose, (M,) joint of each point, (M, 3) mm in that joint's frame -> (F, M, 3) mm world.

        Pass ``transforms`` (F, J, 4, 4) from :meth:`forward` to skip recomputing FK.
        """
        G = self.forward(np.atleast_2d(params)) if transforms is None else transforms
        ji = np.asarray(joint_index, dtype=np.int64).reshape(-1)
        loc = np.asarray(local_mm, dtype=np.float64).reshape(-1, 3)
        Gm = G[:, ji]  # (F, M, 4, 4)
        return np.einsum("fmij,mj->fmi", Gm[..., :3, :3], loc) + Gm[..., :3, 3]

    def clip_to_limits(self, params: np.ndarray) -> np.ndarray:
        return np.clip(params, self.lower, self.upper)

    # ------------------------------------------------------------------ variants and I/O
    def scaled(self, factor: float) -> Skeleton:
        """The same skeleton with every bone offset (and translation limit) scaled by ``factor``."""
        joints = []
        for j in self.joints:
            lims = j.limits
            if lims is not None:
                lims = tuple(None if lim is None or d[0] == "r" else (lim[0] * factor, lim[1] * factor)
                             for d, lim in zip(j.dofs, lims)) if lims else lims
            off = tuple(float(x) * factor for x in j.offset_mm)
            joints.append(replace(j, offset_mm=(off[0], off[1], off[2]), limits=lims))
        return Skeleton(joints, self.name)

    def with_offsets(self, offsets_mm: np.ndarray) -> Skeleton:
        """(J, 3) mm new bone offsets (e.g. fitted bone lengths) -> a new skeleton."""
        off = np.asarray(offsets_mm, dtype=np.float64).reshape(self.n_joints, 3)
        joints = [replace(j, offset_mm=(float(o[0]), float(o[1]), float(o[2]))) for j, o in zip(self.joints, off)]
        return Skeleton(joints, self.name)

    def to_dict(self) -> dict:
        return {"name": self.name, "units": "mm", "joints": [j.to_dict() for j in self.joints]}

    @classmethod
    def from_dict(cls, raw: Any, source: str | None = None) -> Skeleton:
        return skeleton_from_dict(raw, source)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=None, width=120))


def _tree_order(joints: Sequence[Joint]) -> list[Joint]:
    names = [j.name for j in joints]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise ConfigError(f"skeleton: duplicate joint names {', '.join(dup)}")
    roots = [j for j in joints if j.parent is None]
    if len(roots) != 1:
        raise ConfigError(f"skeleton: expected exactly one root joint (parent: null), got {len(roots)}")
    for j in joints:
        if j.parent is not None and j.parent not in names:
            raise ConfigError(f"skeleton: joint {j.name!r} has unknown parent {j.parent!r}")
        for d in j.dofs:
            if d not in DOF_KINDS:
                raise ConfigError(f"skeleton: joint {j.name!r}: unknown DOF {d!r} (allowed: {', '.join(DOF_KINDS)})")
        if j.limits is not None and len(j.limits) != len(j.dofs):
            raise ConfigError(f"skeleton: joint {j.name!r}: {len(j.limits)} limits for {len(j.dofs)} DOFs")
    # depth-first from the root, children in the given order: parents always precede children
    out: list[Joint] = []
    stack = [roots[0]]
    while stack:
        j = stack.pop()
        out.append(j)
        stack.extend(reversed([c for c in joints if c.parent == j.name]))
    if len(out) != len(joints):
        raise ConfigError("skeleton: the joints do not form one tree (a cycle?)")
    return out


def skeleton_from_dict(raw: Any, source: str | None = None) -> Skeleton:
    """Validate a parsed skeleton mapping (the YAML of :meth:`Skeleton.to_dict`)."""
    from cagecap.core import validation as v

    p = v.Problems()
    m = v.mapping(p, raw, "", ("name", "units", "joints"), required=("joints",))
    if m.get("units", "mm") != "mm":
        p.add("units", f"only mm is supported, got {m.get('units')!r}")
    joints: list[Joint] = []
    raw_joints = m.get("joints")
    if not isinstance(raw_joints, list) or not raw_joints:
        p.add("joints", "expected a non-empty list of joints")
        raw_joints = []
    for i, rj in enumerate(raw_joints):
        path = f"joints[{i}]"
        jm = v.mapping(p, rj, path, ("name", "parent", "offset_mm", "dofs", "rest_rotvec_deg", "limits"),
                       required=("name", "parent", "offset_mm"))
        if not jm:
            continue
        name = v.string(p, jm, "name", path)
        off = v.array(p, jm, "offset_mm", path, (3,))
        rest = v.array(p, jm, "rest_rotvec_deg", path, (3,), default=np.zeros(3))
        dofs = jm.get("dofs") or []
        if not isinstance(dofs, list) or any(d not in DOF_KINDS for d in dofs):
            p.add(v.join(path, "dofs"), f"expected a list of {', '.join(DOF_KINDS)}, got {dofs!r}")
            dofs = []
        limits = None
        if jm.get("limits") is not None:
            lr = jm["limits"]
            if not isinstance(lr, list) or len(lr) != len(dofs):
                p.add(v.join(path, "limits"), f"expected one [lower, upper] or null per DOF ({len(dofs)})")
            else:
                limits = tuple(None if lim is None else (float(lim[0]), float(lim[1])) for lim in lr)
        parent = jm.get("parent")
        if off is None or not isinstance(name, str):
            continue
        joints.append(Joint(name=name, parent=None if parent is None else str(parent),
                            offset_mm=tuple(float(x) for x in off), dofs=tuple(dofs),  # type: ignore[arg-type]
                            rest_rotvec_deg=tuple(float(x) for x in rest), limits=limits))  # type: ignore[arg-type]
    p.raise_if_any(source)
    try:
        return Skeleton(joints, str(m.get("name", "skeleton")))
    except ConfigError as exc:
        raise ConfigError(exc.problems, source) from None


def load_skeleton(path: str | Path) -> Skeleton:
    """A skeleton template YAML file -> :class:`Skeleton`."""
    path = Path(path)
    raw = read_yaml(path, "skeleton template")
    if isinstance(raw, Mapping) and "skeleton" in raw:  # an actor.yaml holds the skeleton under a key
        raw = raw["skeleton"]
    return skeleton_from_dict(raw, str(path))


# --------------------------------------------------------------------- the default human
# Template height 1770 mm (floor to head top with the pelvis at DEFAULT_PELVIS_HEIGHT_MM), actor
# facing +X, left = +Y, Z up; every frame parallel to the world at the rest pose.
DEFAULT_HEIGHT_MM = 1770.0
DEFAULT_PELVIS_HEIGHT_MM = 995.0

_SPINE3 = ("ry", "rx", "rz")  # flexion (about left-right), lateral bend (about forward), twist (about up)


@dataclass(frozen=True)
class _Side:
    s: float  # +1 left, -1 right
    p: str    # "l" / "r"


def _lim(*pairs: tuple[float, float] | None) -> tuple[tuple[float, float] | None, ...]:
    return tuple(pairs)


def _mirror(side: float) -> Callable[[float, float], tuple[float, float]]:
    """Limits of an abduction/twist DOF for a side: the right side's range is the left's negated."""
    def ab(lo: float, hi: float) -> tuple[float, float]:
        return (lo, hi) if side > 0 else (-hi, -lo)
    return ab


def default_human(height_mm: float = DEFAULT_HEIGHT_MM) -> Skeleton:
    """The default 23-joint human skeleton scaled to ``height_mm`` (standing height)."""
    J = Joint
    joints = [
        J("pelvis", None, (0, 0, 0), ("tx", "ty", "tz", "rz", "ry", "rx")),
        J("spine", "pelvis", (0, 0, 110), _SPINE3, limits=_lim((-40, 60), (-35, 35), (-45, 45))),
        J("chest", "spine", (0, 0, 160), _SPINE3, limits=_lim((-30, 45), (-30, 30), (-40, 40))),
        J("neck", "chest", (0, 0, 220), _SPINE3, limits=_lim((-50, 60), (-45, 45), (-60, 60))),
        J("head", "neck", (0, 0, 110), _SPINE3, limits=_lim((-50, 50), (-45, 45), (-70, 70))),
    ]
    for side in (_Side(1.0, "l"), _Side(-1.0, "r")):
        s, p = side.s, side.p
        # abduction is +rx on the left and -rx on the right; limits mirror accordingly
        ab = _mirror(s)
        joints += [
            J(f"{p}clavicle", "chest", (0, 25 * s, 190), ("rz", "rx"), limits=_lim(ab(-30, 30), ab(-20, 40))),
            J(f"{p}shoulder", f"{p}clavicle", (-20, 150 * s, 10), ("ry", "rx", "rz"),
              limits=_lim((-180, 60), ab(-30, 180), (-90, 90))),
            J(f"{p}elbow", f"{p}shoulder", (0, 0, -290), ("ry", "rz"), limits=_lim((-150, 5), (-90, 90))),
            J(f"{p}wrist", f"{p}elbow", (0, 0, -255), ("ry", "rx"), limits=_lim((-80, 80), ab(-40, 40))),
            J(f"{p}hand", f"{p}wrist", (0, 0, -90)),
        ]
    for side in (_Side(1.0, "l"), _Side(-1.0, "r")):
        s, p = side.s, side.p
        ab = _mirror(s)
        joints += [
            J(f"{p}hip", "pelvis", (0, 90 * s, -70), ("ry", "rx", "rz"),
              limits=_lim((-120, 30), ab(-30, 50), (-45, 45))),
            J(f"{p}knee", f"{p}hip", (0, 0, -420), ("ry",), limits=_lim((-5, 150))),
            J(f"{p}ankle", f"{p}knee", (0, 0, -410), ("ry", "rx"), limits=_lim((-50, 40), ab(-30, 30))),
            J(f"{p}toe", f"{p}ankle", (140, 0, -65)),
        ]
    skel = Skeleton(joints, "default-human")
    return skel if abs(height_mm - DEFAULT_HEIGHT_MM) < 1e-9 else skel.scaled(height_mm / DEFAULT_HEIGHT_MM)


@dataclass(frozen=True)
class PoseBuilder:
    """Fill an (F, P) pose array by parameter name, angles in degrees (motion scripts use this)."""

    skeleton: Skeleton
    params: np.ndarray = field(repr=False)

    @classmethod
    def zeros(cls, skeleton: Skeleton, n_frames: int) -> PoseBuilder:
        return cls(skeleton, skeleton.zero_params(n_frames))

    def set(self, name: str, value: Any, degrees: bool = True) -> None:
        i = self.skeleton.param_index(name)
        self.params[:, i] = np.radians(value) if degrees and name.split(".")[-1][0] == "r" else value

    def add(self, name: str, value: Any, degrees: bool = True) -> None:
        i = self.skeleton.param_index(name)
        self.params[:, i] += np.radians(value) if degrees and name.split(".")[-1][0] == "r" else value
