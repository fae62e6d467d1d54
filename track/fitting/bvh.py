"""BVH export of a fitted skeleton animation (Biovision hierarchy, as Blender and most tools read it).

Conventions of the file written here: Y up (BVH's usual frame; our world is Z up, so a world point
(x, y, z) is written as (x, z, -y)), millimetres (Blender: import with scale 0.001 for metres),
the root with ``Xposition Yposition Zposition Zrotation Xrotation Yrotation`` and every other
joint with ``Zrotation Xrotation Yrotation`` in degrees, i.e. the local rotation is
``Rz(a) Rx(b) Ry(c)`` applied to the child offsets.  Joints without DOFs that have no children
(hands, toes) become ``End Site`` entries; the joint names are the skeleton's.

Not here: the skeleton itself (track.skeleton), the fit (track.fitting.globalfit).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from cagecap.track.fitting.kinematics import Kinematics
from cagecap.track.skeleton import Skeleton

# Z-up world -> Y-up BVH: (x, y, z) -> (x, z, -y)
_C = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def euler_zxy(R: np.ndarray) -> np.ndarray:
    """(F, 3, 3) rotations -> (F, 3) radians (a, b, c) with R = Rz(a) Rx(b) Ry(c)."""
    b = np.arcsin(np.clip(R[:, 2, 1], -1.0, 1.0))
    a = np.arctan2(-R[:, 0, 1], R[:, 1, 1])
    c = np.arctan2(-R[:, 2, 0], R[:, 2, 2])
    return np.stack([a, b, c], axis=1)


def _unwrap(angles: np.ndarray) -> np.ndarray:
    """Keep Euler angles continuous over frames (no 360 deg jumps between neighbours)."""
    return np.unwrap(angles, axis=0) if len(angles) > 1 else angles


def write_bvh(path: str | Path, skeleton: Skeleton, poses: np.ndarray, fps: float) -> None:
    """(F, P) poses (rad, mm) of ``skeleton`` -> a BVH file at ``path`` (F frames at ``fps``).

    Frames whose pose is not finite are written as the previous frame (the first as the rest pose)."""
    poses = np.array(np.atleast_2d(poses), dtype=np.float64)
    F = poses.shape[0]
    ok = np.all(np.isfinite(poses), axis=1)
    last = skeleton.zero_params()
    for f in range(F):
        if ok[f]:
            last = poses[f]
        else:
            poses[f] = last
    kin = Kinematics(skeleton)
    J = skeleton.n_joints
    R, t, _, _ = kin.forward(poses) if F else (np.zeros((0, J, 3, 3)), np.zeros((0, J, 3)), None, None)
    end = [j for j in range(J) if len(skeleton.joints[j].dofs) == 0 and skeleton.children(j).size == 0
           and skeleton.parents[j] >= 0]
    channels = [j for j in range(J) if j not in end]
    # local rotations in the Y-up frame: C R_parent^T R_j C^T
    cols = []
    for j in channels:
        p = skeleton.parents[j]
        Rl = R[:, j] if p < 0 else np.einsum("fji,fjk->fik", R[:, p], R[:, j])
        Rl = _C @ Rl @ _C.T
        ang = np.degrees(_unwrap(euler_zxy(Rl)))
        if p < 0:
            cols.append(t[:, j] @ _C.T)
        cols.append(ang)
    motion = np.concatenate(cols, axis=1) if cols else np.zeros((F, 0))

    lines = ["HIERARCHY"]

    def emit(j: int, depth: int) -> None:
        ind = "  " * depth
        off = _C @ skeleton.offsets[j]
        if j in end:
            lines.extend([f"{ind}End Site", f"{ind}{{", f"{ind}  OFFSET {off[0]:.4f} {off[1]:.4f} {off[2]:.4f}",
                          f"{ind}}}"])
            return
        head = "ROOT" if skeleton.parents[j] < 0 else "JOINT"
        lines.extend([f"{ind}{head} {skeleton.joint_names[j]}", f"{ind}{{"])
        lines.append(f"{ind}  OFFSET {off[0]:.4f} {off[1]:.4f} {off[2]:.4f}")
        if skeleton.parents[j] < 0:
            lines.append(f"{ind}  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation")
        else:
            lines.append(f"{ind}  CHANNELS 3 Zrotation Xrotation Yrotation")
        kids = skeleton.children(j)
        for c in kids:
            emit(int(c), depth + 1)
        if kids.size == 0:  # a leaf with DOFs (the head): BVH wants an end site
            tip = np.zeros(3)
            lines.extend([f"{ind}  End Site", f"{ind}  {{", f"{ind}    OFFSET {tip[0]:.4f} {tip[1]:.4f} {tip[2]:.4f}",
                          f"{ind}  }}"])
        lines.append(f"{ind}}}")

    emit(0, 0)
    lines += ["MOTION", f"Frames: {F}", f"Frame Time: {1.0 / float(fps):.6f}"]
    body = "\n".join(" ".join(f"{v:.4f}" for v in row) for row in motion)
    Path(path).write_text("\n".join(lines) + "\n" + body + ("\n" if F else ""))


def bvh_positions(poses: np.ndarray, skeleton: Skeleton) -> np.ndarray:
    """(F, P) -> (F, J, 3) joint positions in the BVH's Y-up frame (what a reader should see)."""
    return Kinematics(skeleton).forward(np.atleast_2d(poses))[1] @ _C.T
