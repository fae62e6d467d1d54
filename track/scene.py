"""What SceneDescription.models says about an actor model: its skeleton and its rigid bodies.

``scene_models(model) -> tuple[dict, ...]`` (plain msgpack-able maps, docs/protocol.md):

- ``{"kind": "skeleton", "name", "joints": [J names], "parents": [J ints, -1 = root],
  "offsets_mm": [[x, y, z] * J] (each joint's rest offset from its parent), "labels": [M marker
  labels], "marker_joints": [M joint indices]}``, the skeleton the ``pose`` messages fill in;
- one ``{"kind": "rigid_body", "name", "labels": [K], "reference_mm": [[x, y, z] * K]}`` per rigid
  body of the model (marker positions in the body's own frame).

Built once per tracker run, off the per-frame path.  Not here: the per-frame poses (wire.Pose).
"""

from __future__ import annotations

from typing import Any


def scene_models(model: Any) -> tuple[dict[str, Any], ...]:
    """An ActorModel (track.fitting.model) -> the SceneDescription ``models`` entries."""
    sk = model.skeleton
    out: list[dict[str, Any]] = [] if not model.labels else [{  # a props-only model has no actor
        "kind": "skeleton", "name": str(sk.name), "joints": [str(n) for n in sk.joint_names],
        "parents": [int(p) for p in sk.parents.tolist()],
        "offsets_mm": [[float(x) for x in row] for row in sk.offsets.tolist()],
        "labels": [str(lab) for lab in model.labels],
        "marker_joints": [int(j) for j in model.marker_joint.tolist()]}]
    for rb in getattr(model, "rigid_bodies", ()):
        out.append({"kind": "rigid_body", "name": str(rb.name), "labels": [str(lab) for lab in rb.labels],
                    "reference_mm": [[float(x) for x in row] for row in rb.reference_mm.tolist()]})
    return tuple(out)
