"""Deterministic motions of the virtual actor: ``gym``, ``walk``, ``jumps``.

Each motion maps take-relative frame indices (F,) to poses (F, P) of the actor's skeleton, for any
index (random access: the take is evaluated lazily in chunks), from smooth closed-form curves.

- ``gym``: range of motion.  The root, then every joint (left and right together) in turn is
  exercised through wide angles on all its rotational axes at once (Lissajous curves of 1, 1.5
  and 2.5 cycles per exercise, ramped in and out), the rest of the body in a neutral stance.
  An exercise lasts ``gym_exercise_s`` if given, else ``max(2 s, n_frames / n_exercises)``: a
  take of 24 s (2400 frames at 100 Hz) or more reaches every joint; the schedule loops after it.
- ``walk``: walking around a circle (a loop) inside the volume at 1.2 m/s, 1.1 s gait cycle.
- ``jumps``: jumping jacks, 0.9 s per cycle (arms 0 -> 160 deg abduction, two hops per cycle).
- ``rom``: range of motion for any skeleton (humans, the robot arm, the quadruped of synth.bodies):
  the root first (turns and sways in place; a robot arm's pedestal stays put), then every joint
  that moves markers (an upper-body marker set leaves the legs still) on its own, in tree order
  (left and right separately), through up to +-45 deg on each of its
  rotational DOFs (within its limits: centre ``clip(0, lo + a, hi - a)``, amplitude
  ``a = min(45, 0.4 (hi - lo))``), Lissajous curves of 1, 1.5 and 2 cycles, ramped in and out with
  C1 windows so that velocities stay continuous.  An exercise lasts ``max(1 s, n_frames / n)`` (or
  the take's ``gym_exercise_s``): a 30 s take (the CLI's default for rom) gives the default human
  1.5 s per joint.

Conventions: the actor faces +X at zero yaw; flexion is about the joint's y axis (negative
brings a limb forward), abduction about x (positive moves a left limb outward, negative a
right one), twist about z.  Angles below are in degrees.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from cagecap.core.errors import ConfigError
from cagecap.synth.actor import Actor
from cagecap.track.skeleton import PoseBuilder

MOTIONS = ("gym", "walk", "jumps", "rom")
SIDES = (("l", 1.0), ("r", -1.0))


@dataclass(frozen=True)
class MotionContext:
    actor: Actor
    n_frames: int
    fps: float
    seed: int
    centre_xy: tuple[float, float] = (0.0, 0.0)
    room_radius_mm: float = 1500.0  # the largest circle around centre_xy inside the volume
    gym_exercise_s: float | None = None  # None: max(GYM_MIN_EXERCISE_S, take length / exercises)


def _neutral(actor: Actor, F: int) -> PoseBuilder:
    pose = PoseBuilder.zeros(actor.skeleton, F)
    pose.set("pelvis.tz", np.full(F, actor.pelvis_height_mm), degrees=False)
    for p, s in SIDES:
        pose.set(f"{p}shoulder.rx", np.full(F, 15.0 * s))
        pose.set(f"{p}elbow.ry", np.full(F, -10.0))
    return pose


def _window(tau: np.ndarray, ramp: float = 0.12) -> np.ndarray:
    """Ramp in and out over an exercise: 0 at both ends, 1 on the plateau between (C1-smooth)."""
    a = np.clip(tau / ramp, 0.0, 1.0)
    b = np.clip((1.0 - tau) / ramp, 0.0, 1.0)
    return (a * a * (3 - 2 * a)) * (b * b * (3 - 2 * b))


# Gym exercises: joint group -> per DOF (centre, amplitude) in degrees (left side; the right side
# mirrors abduction, i.e. rx and rz, by its side sign).  Frequencies are cycles per exercise.
_FREQS = (1.0, 1.5, 2.5)
GYM_MIN_EXERCISE_S = 2.0
_GYM: list[tuple[str, list[tuple[str, float, float]]]] = [
    ("pelvis", [("rz", 0, 60), ("ry", 0, 25), ("rx", 0, 20)]),
    ("spine", [("ry", 10, 30), ("rx", 0, 25), ("rz", 0, 35)]),
    ("chest", [("ry", 5, 25), ("rx", 0, 22), ("rz", 0, 30)]),
    ("neck", [("ry", 0, 35), ("rx", 0, 30), ("rz", 0, 45)]),
    ("head", [("ry", 0, 35), ("rx", 0, 30), ("rz", 0, 50)]),
    ("clavicle", [("rz", 0, 25), ("rx", 10, 25)]),
    ("shoulder", [("ry", -40, 70), ("rx", 70, 55), ("rz", 0, 60)]),
    ("elbow", [("ry", -70, 60), ("rz", 0, 60)]),
    ("wrist", [("ry", 0, 55), ("rx", 0, 28)]),
    ("hip", [("ry", -35, 45), ("rx", 15, 25), ("rz", 0, 35)]),
    ("knee", [("ry", 65, 60)]),
    ("ankle", [("ry", -5, 30), ("rx", 0, 22)]),
]
GYM_JOINT_GROUPS = tuple(g for g, _ in _GYM)


def gym_schedule(ctx: MotionContext) -> tuple[int, int]:
    """-> (frames per exercise, number of exercises)."""
    if ctx.gym_exercise_s is not None:
        return max(2, int(round(ctx.gym_exercise_s * ctx.fps))), len(_GYM)
    per = max(int(round(GYM_MIN_EXERCISE_S * ctx.fps)), ctx.n_frames // len(_GYM))
    return per, len(_GYM)


def gym(ctx: MotionContext, idx: np.ndarray) -> np.ndarray:
    F = idx.size
    pose = _neutral(ctx.actor, F)
    per, n_ex = gym_schedule(ctx)
    ex = (idx // per) % n_ex
    tau = (idx % per) / per
    w = _window(tau)
    rng = np.random.default_rng([ctx.seed, 7])
    phases = rng.uniform(0, 2 * np.pi, size=(n_ex, 3))
    # face a seeded direction, stand at the volume centre
    yaw = float(rng.uniform(-180, 180))
    pose.set("pelvis.tx", np.full(F, ctx.centre_xy[0]), degrees=False)
    pose.set("pelvis.ty", np.full(F, ctx.centre_xy[1]), degrees=False)
    pose.set("pelvis.rz", np.full(F, yaw))
    for e, (group, dofs) in enumerate(_GYM):
        sel = ex == e
        if not np.any(sel):
            continue
        we, te = w[sel], tau[sel]
        joints = [(group, 1.0)] if group in ("pelvis", "spine", "chest", "neck", "head") else \
            [(p + group, s) for p, s in SIDES]
        for joint, s in joints:
            for k, (dof, centre, amp) in enumerate(dofs):
                name = f"{joint}.{dof}"
                mirror = s if dof in ("rx", "rz") else 1.0
                col = pose.skeleton.param_index(name)
                cur = np.degrees(pose.params[sel, col])
                target = mirror * (centre + amp * np.sin(2 * np.pi * _FREQS[k] * te + phases[e, k]))
                if group == "pelvis":  # the root swings about its (seeded) heading, not about zero
                    target = target + cur
                pose.params[sel, col] = np.radians(cur + we * (target - cur))
        if group == "pelvis":
            # the root also translates: sway and squat a little
            pose.add("pelvis.tx", np.where(sel, 150 * w * np.sin(2 * np.pi * tau), 0), degrees=False)
            pose.add("pelvis.ty", np.where(sel, 150 * w * np.sin(4 * np.pi * tau), 0), degrees=False)
            pose.add("pelvis.tz", np.where(sel, -60 * w * (1 - np.cos(2 * np.pi * 3 * tau)) / 2, 0),
                     degrees=False)
    return pose.params


# Each motion is a table of joint curves: the motions share that shape (duplicates pairs them), not their values.
def walk(ctx: MotionContext, idx: np.ndarray) -> np.ndarray:
    F = idx.size
    pose = _neutral(ctx.actor, F)
    t = idx / ctx.fps
    rng = np.random.default_rng([ctx.seed, 11])
    theta0 = float(rng.uniform(0, 2 * np.pi))
    direction = 1.0 if rng.uniform() < 0.5 else -1.0
    radius = float(np.clip(ctx.room_radius_mm - 500.0, 400.0, 1300.0))
    speed = 1200.0 * np.clip(radius / 1300.0, 0.6, 1.0)  # mm/s
    theta = theta0 + direction * speed * t / radius
    phi = 2 * np.pi * t / 1.1 + float(rng.uniform(0, 2 * np.pi))
    heading = theta + direction * np.pi / 2
    pose.set("pelvis.tx", ctx.centre_xy[0] + radius * np.cos(theta), degrees=False)
    pose.set("pelvis.ty", ctx.centre_xy[1] + radius * np.sin(theta), degrees=False)
    pose.add("pelvis.tz", -15 + 15 * np.cos(2 * phi), degrees=False)
    pose.set("pelvis.rz", np.degrees(heading) + 6 * np.sin(phi))
    pose.set("pelvis.rx", 3 * np.sin(phi))
    pose.set("spine.rz", -4 * np.sin(phi))
    pose.set("chest.rz", -4 * np.sin(phi))
    pose.set("spine.ry", np.full(F, 4.0))
    pose.set("head.rz", 15 * np.sin(2 * np.pi * t / 4.3))
    pose.set("head.ry", 8 * np.sin(2 * np.pi * t / 3.1))
    for p, s in SIDES:
        ph = phi if s > 0 else phi + np.pi
        pose.set(f"{p}hip.ry", -22 * np.sin(ph) - 5)
        pose.set(f"{p}hip.rx", s * (2 + 2 * np.cos(ph)))
        pose.set(f"{p}knee.ry", 8 + 52 * np.clip(np.sin(ph + 0.9), 0, None) ** 2)
        pose.set(f"{p}ankle.ry", 12 * np.sin(ph + 1.2))
        pose.set(f"{p}shoulder.ry", 22 * np.sin(ph))
        pose.set(f"{p}elbow.ry", -25 + 12 * np.sin(ph))
        pose.set(f"{p}shoulder.rz", np.full(F, -10.0 * s))
    return pose.params


def jumps(ctx: MotionContext, idx: np.ndarray) -> np.ndarray:
    F = idx.size
    pose = _neutral(ctx.actor, F)
    t = idx / ctx.fps
    rng = np.random.default_rng([ctx.seed, 13])
    off = rng.uniform(-300, 300, size=2)
    yaw = float(rng.uniform(-180, 180))
    p = (t / 0.9 + float(rng.uniform(0, 1))) % 1.0
    spread = (1 - np.cos(2 * np.pi * p)) / 2  # 0 closed -> 1 open -> 0
    hop = np.sin(4 * np.pi * p)  # > 0 in flight, < 0 landing crouch
    flight = np.clip(hop, 0, None)
    crouch = np.clip(-hop, 0, None)
    pose.set("pelvis.tx", np.full(F, ctx.centre_xy[0] + off[0]), degrees=False)
    pose.set("pelvis.ty", np.full(F, ctx.centre_xy[1] + off[1]), degrees=False)
    pose.add("pelvis.tz", 110 * flight - 70 * crouch, degrees=False)
    pose.set("pelvis.rz", np.full(F, yaw))
    pose.set("head.ry", 10 * crouch)
    for side, s in SIDES:
        pose.set(f"{side}shoulder.rx", s * (15 + 150 * spread))
        pose.set(f"{side}shoulder.rz", s * 30 * spread)
        pose.set(f"{side}clavicle.rx", s * 20 * spread)
        pose.set(f"{side}elbow.ry", -10 - 20 * spread)
        pose.set(f"{side}wrist.ry", 15 * np.sin(2 * np.pi * p))
        pose.set(f"{side}hip.rx", s * 18 * spread)
        pose.set(f"{side}hip.ry", -25 * crouch)
        pose.set(f"{side}knee.ry", 50 * crouch + 10 * flight)
        pose.set(f"{side}ankle.ry", -15 * crouch + 25 * flight)
    return pose.params


ROM_MIN_EXERCISE_S = 1.0
ROM_DEFAULT_S = 30.0
_ROM_FREQS = (1.0, 1.5, 2.0)


def rom_exercises(actor: Actor) -> list[int]:
    """Joint indices exercised in turn by ``rom`` (the root first unless it is a fixed pedestal)."""
    skel = actor.skeleton
    carries = np.zeros(skel.n_joints, bool)  # a joint moves markers: on its segment or below it
    for j in np.unique(actor.marker_joint):
        while j >= 0:
            carries[j] = True
            j = skel.parents[j]
    moving = [j for j in range(1, skel.n_joints) if carries[j] and any(d[0] == "r" for d in skel.joints[j].dofs)]
    return moving if skel.name == "robot-arm" else [0] + moving


def rom(ctx: MotionContext, idx: np.ndarray) -> np.ndarray:
    F = idx.size
    skel = ctx.actor.skeleton
    human = skel.name == "default-human"
    pose = _neutral(ctx.actor, F) if human else PoseBuilder.zeros(skel, F)
    root = skel.joints[0].name
    rng = np.random.default_rng([ctx.seed, 17])
    yaw = 0.0 if skel.name == "robot-arm" else float(rng.uniform(-180, 180))
    pose.set(f"{root}.tx", np.full(F, ctx.centre_xy[0]), degrees=False)
    pose.set(f"{root}.ty", np.full(F, ctx.centre_xy[1]), degrees=False)
    pose.set(f"{root}.tz", np.full(F, ctx.actor.pelvis_height_mm), degrees=False)
    pose.set(f"{root}.rz", np.full(F, yaw))
    ex_joints = rom_exercises(ctx.actor)
    if ctx.gym_exercise_s is not None:  # the take's exercise_s option: a fixed exercise length
        per = max(2, int(round(ctx.gym_exercise_s * ctx.fps)))
    else:
        per = max(int(round(ROM_MIN_EXERCISE_S * ctx.fps)), ctx.n_frames // max(len(ex_joints), 1))
    ex = (idx // per) % len(ex_joints)
    tau = (idx % per) / per
    w = _window(tau)
    phases = rng.uniform(0, 2 * np.pi, size=(len(ex_joints), 3))
    for e, j in enumerate(ex_joints):
        sel = ex == e
        if not np.any(sel):
            continue
        joint = skel.joints[j]
        if j == 0:  # the root turns about its heading and sways in place
            dofs = [("rz", yaw, 60.0), ("ry", 0.0, 20.0), ("rx", 0.0, 15.0)]
        else:
            dofs = []
            lims = joint.limits or (None,) * len(joint.dofs)
            for dof, lim in zip(joint.dofs, lims):
                if dof[0] != "r":
                    continue
                lo, hi = lim if lim is not None else (-90.0, 90.0)
                a = min(45.0, 0.4 * (hi - lo))
                dofs.append((dof, float(np.clip(0.0, lo + a, hi - a)), a))
        for k, (dof, centre, amp) in enumerate(dofs[:3]):
            col = skel.param_index(f"{joint.name}.{dof}")
            cur = np.degrees(pose.params[sel, col])
            target = centre + amp * np.sin(2 * np.pi * _ROM_FREQS[k] * tau[sel] + phases[e, k])
            pose.params[sel, col] = np.radians(cur + w[sel] * (target - cur))
        if j == 0:
            pose.add(f"{root}.tx", np.where(sel, 120 * w * np.sin(2 * np.pi * tau), 0), degrees=False)
            pose.add(f"{root}.ty", np.where(sel, 120 * w * np.sin(4 * np.pi * tau), 0), degrees=False)
    return pose.params


_FUNCS: dict[str, Callable[[MotionContext, np.ndarray], np.ndarray]] = {"gym": gym, "walk": walk, "jumps": jumps,
                                                                         "rom": rom}


def motion_params(name: str, ctx: MotionContext, idx: np.ndarray) -> np.ndarray:
    """(F,) take-relative frame indices -> (F, P) poses of ``ctx.actor.skeleton`` (rad, mm)."""
    if name not in _FUNCS:
        raise ConfigError(f"synthetic.motion: unknown motion {name!r} (choose from {', '.join(MOTIONS)})")
    idx = np.asarray(idx, dtype=np.int64).reshape(-1)
    return _FUNCS[name](ctx, idx)
