"""Generated actors for tests and docs: random humans, marker sets, non-human bodies and props.

- :func:`random_human`: the default skeleton with proportions drawn within anthropometric ranges
  (stature 1500-1950 mm; each segment's length relative to stature 0.92-1.08 times the template's,
  left and right alike; body girth 0.85-1.2).
- Marker sets (:data:`MARKER_SETS`) on a human: ``pig`` (Plug-in-Gait-like, 59 markers), ``clusters``
  (a plate of 4 markers on every segment), ``sparse`` (Plug-in-Gait-like, but the hands carry 1
  marker, the feet 2 and the neck 1: such segments attach by their markers' constant distance to a
  joint), ``upper`` (upper body only: chest, neck, head, shoulders and arms).
- Non-human bodies (:data:`BODIES`): ``arm`` (a robot arm on a pedestal, 5 links, hinge and
  2-DOF joints) and ``quadruped`` (trunk, neck, head, tail, four 2-segment legs: 12 segments), 3
  markers per segment, link lengths drawn from the seed.  They exist so that model building is
  tested on topologies it was not written for.
- Props (:data:`PROPS`): ``box``, a 220 x 160 x 110 mm box with 5 markers, attached to nothing; its
  motion is :func:`prop_pose`.

``make_actor("random:7", markers="clusters", props=("box",))`` parses the CLI's ``--actor`` forms.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from cagecap.core.errors import ConfigError
from cagecap.synth.actor import (
    DEFAULT_MARKER_RADIUS_MM,
    Actor,
    MarkerPlacement,
    Prop,
    human_actor,
    human_capsules,
    pig_markers,
)
from cagecap.track.skeleton import DEFAULT_HEIGHT_MM, Joint, Skeleton

MARKER_SETS = ("pig", "clusters", "sparse", "upper")
BODIES = ("random", "arm", "quadruped")
PROPS = ("box",)
HEIGHT_RANGE_MM = (1500.0, 1950.0)
SEGMENT_SCALE_RANGE = (0.92, 1.08)
GIRTH_RANGE = (0.85, 1.2)
_BASE_MM = 2.0
# segments whose length is drawn together (left and right alike)
_SCALE_GROUPS = {"pelvis": ("pelvis",), "spine": ("spine",), "chest": ("chest",), "neck": ("neck",),
                 "head": ("head",), "clavicle": ("lclavicle", "rclavicle"), "upperarm": ("lshoulder", "rshoulder"),
                 "forearm": ("lelbow", "relbow"), "hand": ("lwrist", "rwrist"), "thigh": ("lhip", "rhip"),
                 "shank": ("lknee", "rknee"), "foot": ("lankle", "rankle")}
_UPPER = {"chest", "neck", "head", "lclavicle", "rclavicle", "lshoulder", "rshoulder", "lelbow", "relbow",
          "lwrist", "rwrist"}
_SPARSE_KEEP = {"lwrist": ("LFIN",), "rwrist": ("RFIN",), "lankle": ("LHEE", "LTOE"), "rankle": ("RHEE", "RTOE"),
                "neck": ("C7",)}


def _rotate_about(d: np.ndarray, u: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues: (3,) direction rotated by ``angle`` rad about unit axis u."""
    return d * np.cos(angle) + np.cross(u, d) * np.sin(angle) + u * (u @ d) * (1 - np.cos(angle))


def human_markers(marker_set: str) -> list[MarkerPlacement]:
    """The placements of a human marker set (see the module docstring)."""
    pig = pig_markers()
    if marker_set == "pig":
        return pig
    if marker_set == "upper":
        return [m for m in pig if m[1] in _UPPER]
    if marker_set == "sparse":
        return [m for m in pig if m[1] not in _SPARSE_KEEP or m[0] in _SPARSE_KEEP[m[1]]]
    if marker_set == "clusters":
        out: list[MarkerPlacement] = []
        caps = {c[0]: c for c in human_capsules()}
        # base direction of each plate: lateral on limbs, the back on the torso, front of the head
        for joint in ("pelvis", "spine", "chest", "neck", "head", "lclavicle", "rclavicle", "lshoulder",
                      "rshoulder", "lelbow", "relbow", "lwrist", "rwrist", "lhip", "rhip", "lknee", "rknee",
                      "lankle", "rankle"):
            s = -1.0 if joint.startswith("r") else 1.0
            if joint == "head":
                base = [(1, 0.5, 0.5), (1, -0.5, 0.55), (-1, 0.4, 0.6), (0.2, 0.1, 1.0)]
                out += [(f"HEAD{k + 1}", "head", 0.0, d) for k, d in enumerate(base)]
                continue
            a, b = np.array(caps[joint][1], float), np.array(caps[joint][2], float)
            u = (b - a) / np.linalg.norm(b - a)
            d0 = np.array((-1.0, 0, 0.2) if joint in ("pelvis", "spine", "chest", "neck") else
                          (0.3, 0, 1.0) if joint.endswith("ankle") else
                          (0, 0, 1.0) if joint.endswith("clavicle") else (0.2, s, 0.0))
            d0 = d0 - u * (u @ d0)
            d0 /= np.linalg.norm(d0)
            # four plate markers: spread along the segment and around it, no symmetry
            for k, (t, ang) in enumerate(((0.35, -0.35), (0.7, -0.25), (0.45, 0.3), (0.8, 0.42))):
                if joint.endswith("ankle"):  # on the forefoot: near the ankle the shank hides them
                    t = 0.45 + 0.55 * t
                d = _rotate_about(d0, u, ang * s)
                out.append((f"{joint.upper()}{k + 1}", joint, t, (float(d[0]), float(d[1]), float(d[2]))))
        return out
    raise ConfigError(f"--markers: unknown marker set {marker_set!r} (choose from {', '.join(MARKER_SETS)})")


def random_human(seed: int, marker_set: str = "pig", marker_radius_mm: float = DEFAULT_MARKER_RADIUS_MM) -> Actor:
    """A human with proportions drawn from ``seed`` (ranges in the module docstring)."""
    rng = np.random.default_rng([int(seed), 0xAC7])
    height = float(rng.uniform(*HEIGHT_RANGE_MM))
    scale = {}
    for joints in _SCALE_GROUPS.values():
        f = float(rng.uniform(*SEGMENT_SCALE_RANGE))
        for j in joints:
            scale[j] = f
    girth = float(rng.uniform(*GIRTH_RANGE))
    return human_actor(height, marker_radius_mm, human_markers(marker_set), scale, girth)


# --------------------------------------------------------------------------- non-human bodies
def _tree_actor(joints: list[Joint], lengths: dict[str, np.ndarray], radius: dict[str, float], root_height: float,
                rng: np.random.Generator, name: str, marker_radius_mm: float,
                face: dict[str, tuple[float, float, float]] | None = None) -> Actor:
    """A skeleton whose every segment is a capsule (origin -> ``lengths[name]``, joint frame) with 3
    markers on it at different heights and around it.  ``face[name]``: the direction (joint frame)
    the segment's markers face, spread +-70 deg about the capsule's axis around it, as a lab puts
    them where the cameras see them (not under a trunk or between legs); else random around."""
    skel = Skeleton(joints, name)
    labels, mj, off, nrm = [], [], [], []
    ca, cb, cr, cj = [], [], [], []
    standoff = marker_radius_mm + _BASE_MM
    for j, joint in enumerate(skel.joints):
        b = np.asarray(lengths[joint.name], float)
        L = float(np.linalg.norm(b))
        u = b / L
        d0 = np.cross(u, (0.0, 0.0, 1.0) if abs(u[2]) < 0.9 else (1.0, 0.0, 0.0))
        d0 /= np.linalg.norm(d0)
        start, spread = rng.uniform(0, 2 * np.pi), 2.1
        pref = np.asarray(face[joint.name], float) if face and joint.name in face else None
        if pref is not None and np.linalg.norm(pref - (pref @ u) * u) > 1e-6:
            d0 = pref - (pref @ u) * u
            d0 /= np.linalg.norm(d0)
            start, spread = -np.radians(70.0), np.radians(70.0)
        for k, t in enumerate((0.3, 0.55, 0.85)):
            d = _rotate_about(d0, u, start + k * spread + rng.uniform(-0.3, 0.3))
            labels.append(f"{joint.name.upper()}{k + 1}")
            mj.append(j)
            off.append(t * b + (radius[joint.name] + standoff) * d)
            nrm.append(d)
        cj.append(j)
        ca.append(np.zeros(3))
        cb.append(b)
        cr.append(radius[joint.name])
    return Actor(skeleton=skel, labels=tuple(labels), marker_joint=np.array(mj, dtype=np.int64),
                 marker_offset=np.array(off), marker_normal=np.array(nrm), capsule_joint=np.array(cj, dtype=np.int64),
                 capsule_a=np.array(ca), capsule_b=np.array(cb), capsule_radius=np.array(cr),
                 sphere_joint=np.zeros(0, dtype=np.int64), sphere_centre=np.zeros((0, 3)), sphere_radius=np.zeros(0),
                 marker_radius_mm=float(marker_radius_mm), pelvis_height_mm=float(root_height),
                 height_mm=float(root_height + sum(float(np.linalg.norm(v)) for v in lengths.values())))


_ROOT_DOFS = ("tx", "ty", "tz", "rz", "ry", "rx")


def robot_arm(seed: int, marker_radius_mm: float = DEFAULT_MARKER_RADIUS_MM) -> Actor:
    """A 5-link robot arm on a pedestal (the root): 2-DOF and hinge joints alternate."""
    rng = np.random.default_rng([int(seed), 0xA53])
    n_links = 5
    L = rng.uniform(180.0, 340.0, n_links)
    joints = [Joint("base", None, (0, 0, 0), _ROOT_DOFS)]
    lengths = {"base": np.array([0.0, 0.0, 160.0])}
    radius = {"base": 70.0}
    parent, parent_len = "base", 160.0
    lim = (-60.0, 60.0)
    for k in range(n_links):
        name = f"link{k + 1}"
        dofs = ("ry", "rx") if k % 2 == 0 else ("ry",)
        joints.append(Joint(name, parent, (0, 0, parent_len), dofs, limits=tuple(lim for _ in dofs)))
        lengths[name] = np.array([0.0, 0.0, float(L[k])])
        radius[name] = float(45.0 - 5.0 * k)
        parent, parent_len = name, float(L[k])
    return _tree_actor(joints, lengths, radius, 350.0, rng, "robot-arm", marker_radius_mm)


def quadruped(seed: int, marker_radius_mm: float = DEFAULT_MARKER_RADIUS_MM) -> Actor:
    """A four-legged animal: trunk (root), neck, head, tail and four legs of two segments."""
    rng = np.random.default_rng([int(seed), 0x0AD])
    trunk = float(rng.uniform(550, 800))
    upper, lower = float(rng.uniform(250, 350)), float(rng.uniform(250, 330))
    ball = ("ry", "rx", "rz")
    lb = ((-45.0, 45.0),) * 3
    joints = [Joint("trunk", None, (0, 0, 0), _ROOT_DOFS),
              Joint("neck", "trunk", (trunk / 2, 0, 60), ball, limits=lb),
              Joint("head", "neck", (160, 0, 200), ball, limits=lb),
              Joint("tail", "trunk", (-trunk / 2, 0, 40), ball, limits=lb)]
    lengths = {"trunk": np.array([trunk / 2, 0.0, 0.0]), "neck": np.array([160.0, 0.0, 200.0]),
               "head": np.array([200.0, 0.0, -40.0]), "tail": np.array([-300.0, 0.0, -60.0])}
    radius = {"trunk": 140.0, "neck": 60.0, "head": 60.0, "tail": 30.0}
    # markers face up on the trunk, neck, head and tail, outward on the legs
    face: dict[str, tuple[float, float, float]] = {k: (0.0, 0.0, 1.0) for k in radius}
    for fb, x in (("f", trunk / 2 - 60), ("h", -trunk / 2 + 60)):
        for side, y in (("l", 110.0), ("r", -110.0)):
            up, lo = f"{fb}{side}upper", f"{fb}{side}lower"
            # a leg swings less toward the other legs than away from them (+ry swings a foot back, +rx
            # to the left): +-45 deg both ways let a front foot reach the hind leg, and the two front
            # (hind) legs pass through each other, their markers within 3 mm (a body no lab has)
            swing = (-45.0, 30.0) if fb == "f" else (-30.0, 45.0)
            spread = (-10.0, 40.0) if side == "l" else (-40.0, 10.0)
            joints += [Joint(up, "trunk", (x, y, -80), ball, limits=(swing, spread, (-45.0, 45.0))),
                       Joint(lo, up, (0, 0, -upper), ("ry",), limits=((-10.0, 90.0),))]
            lengths[up] = np.array([0.0, 0.0, -upper])
            lengths[lo] = np.array([0.0, 0.0, -lower])
            radius[up], radius[lo] = 50.0, 35.0
            face[up] = face[lo] = (0.0, 1.0 if side == "l" else -1.0, 0.0)
    # the root (trunk capsule) spans the back half too: one capsule from the middle forward is enough
    return _tree_actor(joints, lengths, radius, 80.0 + upper + lower + 40.0, rng, "quadruped", marker_radius_mm,
                       face)


# --------------------------------------------------------------------------- props
def box_prop(name: str = "box", marker_radius_mm: float = DEFAULT_MARKER_RADIUS_MM) -> Prop:
    """A 220 x 160 x 110 mm box with 5 markers (4 on the lid, one corner moved in, 1 on a side)."""
    so = marker_radius_mm + _BASE_MM
    pts = np.array([[100, 70, 55 + so], [-100, 70, 55 + so], [-100, -70, 55 + so], [40, -70, 55 + so],
                    [110 + so, 0, 10]], dtype=np.float64)
    nrm = np.array([[0, 0, 1], [0, 0, 1], [0, 0, 1], [0, 0, 1], [1, 0, 0]], dtype=np.float64)
    c = pts.mean(axis=0)
    return Prop(name, tuple(f"{name.upper()}{k + 1}" for k in range(len(pts))), pts - c, nrm)


def prop_pose(k: int, seed: int, idx: np.ndarray, fps: float, centre_xy: tuple[float, float],
              room_radius_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Prop ``k``'s smooth motion: (F,) frame indices -> R (F, 3, 3), t (F, 3) mm.

    It floats about 1.1 m from the volume centre (beside the actor, out of its reach) at 1-1.4 m
    height, drifting +-250 mm and turning through +-70 deg about every axis (periods of 6-15 s).
    """
    rng = np.random.default_rng([int(seed), 0x9A0, int(k)])
    t = np.asarray(idx, dtype=np.float64) / fps
    ang = float(rng.uniform(0, 2 * np.pi))
    dist = float(min(1100.0, room_radius_mm - 350.0))
    base = np.array([centre_xy[0] + dist * np.cos(ang), centre_xy[1] + dist * np.sin(ang), 1200.0])
    w = 2 * np.pi / rng.uniform(6.0, 15.0, 6)
    ph = rng.uniform(0, 2 * np.pi, 6)
    pos = base + np.stack([250 * np.sin(w[0] * t + ph[0]), 250 * np.sin(w[1] * t + ph[1]),
                           150 * np.sin(w[2] * t + ph[2])], axis=1)
    rv = np.radians(70.0) * np.stack([np.sin(w[3] * t + ph[3]), np.sin(w[4] * t + ph[4]),
                                      np.sin(w[5] * t + ph[5])], axis=1)
    th = np.linalg.norm(rv, axis=1)
    u = rv / np.maximum(th, 1e-12)[:, None]
    K = np.zeros((len(t), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -u[:, 2], u[:, 1], -u[:, 0]
    K = K - K.transpose(0, 2, 1)
    R = np.eye(3) + np.sin(th)[:, None, None] * K + (1 - np.cos(th))[:, None, None] * (K @ K)
    return R, pos


def with_props(actor: Actor, names: Sequence[str]) -> Actor:
    """The actor with props added (``box``; a second box is ``box2`` ...)."""
    from dataclasses import replace

    props = list(actor.props)
    for n in names:
        if n not in PROPS:
            raise ConfigError(f"--prop: unknown prop {n!r} (choose from {', '.join(PROPS)})")
        k = sum(1 for p in props if p.name.startswith(n))
        props.append(box_prop(n if k == 0 else f"{n}{k + 1}", actor.marker_radius_mm))
    return replace(actor, props=tuple(props))


def make_actor(spec: str | None, markers: str | None = None, props: Sequence[str] = (),
               marker_radius_mm: float = DEFAULT_MARKER_RADIUS_MM, height_mm: float | None = None) -> Actor:
    """``--actor`` forms: None (the default human), ``random:SEED``, ``arm:SEED``, ``quadruped:SEED``,
    or a path to an actor.yaml; ``markers`` a human marker set; ``props`` prop names."""
    kind, _, arg = (spec or "").partition(":")
    if spec is None or kind in BODIES:
        try:
            seed = int(arg) if arg else 0
        except ValueError:
            raise ConfigError(f"--actor: expected {kind}:SEED with an integer seed, got {spec!r}") from None
        if kind in ("arm", "quadruped"):
            if markers not in (None, "clusters"):
                raise ConfigError(f"--markers {markers}: the {kind} body carries its own 3-marker clusters")
            actor = robot_arm(seed, marker_radius_mm) if kind == "arm" else quadruped(seed, marker_radius_mm)
        elif kind == "random":
            actor = random_human(seed, markers or "pig", marker_radius_mm)
        else:
            actor = human_actor(height_mm or DEFAULT_HEIGHT_MM, marker_radius_mm, human_markers(markers or "pig"))
    else:
        from cagecap.synth.actor import load_actor

        if markers is not None:
            raise ConfigError("--markers applies to generated actors, not to an actor file")
        actor = load_actor(spec)
    return with_props(actor, props) if props else actor
