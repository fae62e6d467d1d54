"""Forward kinematics with per-DOF world axes and pivots, for analytic Jacobians.

``Kinematics(skeleton).forward(q)`` computes, batched over frames, the global joint transforms (as
track.skeleton.Skeleton.forward does) plus, for every pose parameter, its axis in world and the
point it turns about.  A rotational DOF turning by ``da`` moves a point X rigidly attached below it
by ``axis x (X - pivot) da``; a translational DOF moves it by ``axis da``.  Which points a DOF moves
is fixed by the tree: ``frame_dofs[j]`` (the DOFs that move joint j's frame, its own included) and
``position_dofs[j]`` (those that move joint j's origin: the ancestors' DOFs and its own translations).

Not here: the solvers (globalfit.py).
"""

from __future__ import annotations

import numpy as np
from cagecap.track.skeleton import Skeleton

_AXIS = {"x": 0, "y": 1, "z": 2}


class Kinematics:
    """Precomputed DOF layout of a skeleton; ``forward`` is vectorised over frames."""

    def __init__(self, skeleton: Skeleton):
        self.skeleton = skeleton
        J, P = skeleton.n_joints, skeleton.n_params
        self.n_joints, self.n_params = J, P
        self.dof_joint = np.zeros(P, dtype=np.int64)
        self.dof_rot = np.zeros(P, dtype=bool)
        self.dof_axis = np.zeros(P, dtype=np.int64)
        self._joint_dofs: list[list[tuple[int, bool, int]]] = []
        for j, joint in enumerate(skeleton.joints):
            start = skeleton.param_slice(joint.name).start
            dl = []
            for k, dof in enumerate(joint.dofs):
                i = start + k
                self.dof_joint[i] = j
                self.dof_rot[i] = dof[0] == "r"
                self.dof_axis[i] = _AXIS[dof[1]]
                dl.append((i, dof[0] == "r", _AXIS[dof[1]]))
            self._joint_dofs.append(dl)
        anc = np.zeros((J, J), dtype=bool)  # anc[j, a]: a is j or an ancestor of j
        for j in range(J):
            a = j
            while a >= 0:
                anc[j, a] = True
                a = int(skeleton.parents[a])
        self.ancestors = anc
        self.frame_dofs = anc[:, self.dof_joint]                          # (J, P)
        strict = anc & ~np.eye(J, dtype=bool)
        self.position_dofs = strict[:, self.dof_joint] | (np.eye(J, dtype=bool)[:, self.dof_joint]
                                                          & ~self.dof_rot[None, :])
        self.offsets = skeleton.offsets.copy()
        self.rest = skeleton.rest_rotations.copy()
        self.parents = skeleton.parents.copy()
        self._rest_identity = np.allclose(self.rest, np.eye(3))
        self._setup_levels()
        self.twist = self._twist_dofs()

    def _twist_dofs(self) -> np.ndarray:
        """(P,) bool: rotations about the joint's own bone (the axis along the offset of its child).

        A twist is invisible in joint positions while the limb below is straight; solvers pull it
        harder toward the reference pose."""
        out = np.zeros(self.n_params, dtype=bool)
        for j in range(self.n_joints):
            kids = np.flatnonzero(self.parents == j)
            if kids.size != 1 or j == 0:
                continue
            b = self.offsets[kids[0]]
            nb = np.linalg.norm(b)
            if nb < 1e-9:
                continue
            for i, rot, ax in self._joint_dofs[j]:
                axis = self.rest[j][:, ax]
                if rot and abs(axis @ b) / nb > 0.9:
                    out[i] = True
        return out

    def _setup_levels(self) -> None:
        """Layout for the level-by-level FK: up to 3 rotation slots per joint (unused slots turn by a
        zero angle), the root's translations first.  Other layouts use the joint-by-joint loop."""
        J = self.n_joints
        self._fast = True
        slot_param = np.full((J, 3), self.n_params, dtype=np.int64)   # index n_params = a zero angle
        slot_axis = np.zeros((J, 3), dtype=np.int64)
        self._root_t: list[tuple[int, int]] = []
        for j, dl in enumerate(self._joint_dofs):
            rots = [(i, ax) for i, rot, ax in dl if rot]
            trans = [(i, ax) for i, rot, ax in dl if not rot]
            if len(rots) > 3 or (trans and (j != 0 or dl[:len(trans)] != [(i, False, ax) for i, ax in trans])):
                self._fast = False
            for k, (i, ax) in enumerate(rots[:3]):
                slot_param[j, k], slot_axis[j, k] = i, ax
            if j == 0:
                self._root_t = trans
        self._slot_param, self._slot_axis = slot_param, slot_axis
        base = (np.arange(J * 3) * 9).reshape(J, 3)
        i1, i2 = (slot_axis + 1) % 3, (slot_axis + 2) % 3
        self._flat = tuple((base + r * 3 + c).ravel() for r, c in
                           ((slot_axis, slot_axis), (i1, i1), (i2, i2), (i1, i2), (i2, i1)))
        self._eye = np.eye(3)
        depth = np.zeros(J, dtype=np.int64)
        for j in range(1, J):
            depth[j] = depth[self.parents[j]] + 1
        self._levels = [np.flatnonzero(depth == d) for d in range(1, int(depth.max()) + 1)] if J > 1 else []
        # which slot each rotational parameter sits in
        self._param_slot = np.full(self.n_params, -1, dtype=np.int64)
        for j in range(J):
            for k in range(3):
                if slot_param[j, k] < self.n_params:
                    self._param_slot[slot_param[j, k]] = j * 3 + k

    def forward(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(F, P) pose -> R (F, J, 3, 3), t (F, J, 3) mm, axes (F, P, 3), pivots (F, P, 3) mm."""
        q = np.atleast_2d(np.asarray(q, dtype=np.float64))
        if self._fast:
            return self._forward_levels(q)
        F = q.shape[0]
        J, P = self.n_joints, self.n_params
        Rg = np.empty((F, J, 3, 3))
        tg = np.empty((F, J, 3))
        axes = np.empty((F, P, 3))
        piv = np.empty((F, P, 3))
        c, s = np.cos(q), np.sin(q)
        for j in range(J):
            p = self.parents[j]
            if p < 0:
                R = np.broadcast_to(self.rest[j], (F, 3, 3))
                t = np.broadcast_to(self.offsets[j], (F, 3))
            else:
                R = Rg[:, p] if self._rest_identity else Rg[:, p] @ self.rest[j]
                t = tg[:, p] + Rg[:, p] @ self.offsets[j]
            for i, rot, ax in self._joint_dofs[j]:
                axes[:, i] = R[:, :, ax]
                piv[:, i] = t
                if rot:
                    R = _rotate(R, ax, c[:, i], s[:, i])
                else:
                    t = t + R[:, :, ax] * q[:, i:i + 1]
            Rg[:, j] = R
            tg[:, j] = t
        return Rg, tg, axes, piv

    def _forward_levels(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Level-by-level FK: every joint's local rotation at once, then one matmul per tree level."""
        F = q.shape[0]
        J, P = self.n_joints, self.n_params
        qa = np.concatenate([q, np.zeros((F, 1))], axis=1)[:, self._slot_param]      # (F, J, 3)
        c, s = np.cos(qa), np.sin(qa)
        A = np.zeros((F, J * 27))                                                    # slot rotations
        f_one, f_c1, f_c2, f_sn, f_sp = self._flat
        A[:, f_one] = 1.0
        c = c.reshape(F, -1)
        s = s.reshape(F, -1)
        A[:, f_c1] = c
        A[:, f_c2] = c
        A[:, f_sn] = -s
        A[:, f_sp] = s
        A = A.reshape(F, J, 3, 3, 3)
        P1 = A[:, :, 0] if self._rest_identity else self.rest[None] @ A[:, :, 0]     # (F, J, 3, 3)
        P2 = P1 @ A[:, :, 1]
        L = P2 @ A[:, :, 2]
        Rg = np.empty((F, J, 3, 3))
        tg = np.empty((F, J, 3))
        t0 = np.repeat(self.offsets[:1], F, axis=0)
        for i, a in self._root_t:
            t0 = t0 + self.rest[0][:, a] * q[:, i:i + 1]
        Rg[:, 0] = L[:, 0]
        tg[:, 0] = t0
        for lev in self._levels:
            par = self.parents[lev]
            Rp = Rg[:, par]
            Rg[:, lev] = Rp @ L[:, lev]
            tg[:, lev] = tg[:, par] + (Rp @ self.offsets[lev][..., None])[..., 0]
        # parent rotations of every joint (identity-rest root: the world)
        Rpar = np.empty((F, J, 3, 3))
        Rpar[:, 0] = self._eye
        Rpar[:, 1:] = Rg[:, self.parents[1:]]
        pre = np.stack([Rpar @ (self.rest[None] if not self._rest_identity else self._eye),
                        Rpar @ P1, Rpar @ P2], axis=2)                                  # (F, J, 3, 3, 3)
        axes = np.empty((F, P, 3))
        piv = np.empty((F, P, 3))
        rot = self._param_slot >= 0
        ps = self._param_slot[rot]
        pj, pk = ps // 3, ps % 3
        axes[:, rot] = pre[:, pj, pk, :, self._slot_axis[pj, pk]].transpose(1, 0, 2) if F else pre[:, pj, pk, :, 0]
        piv[:, rot] = tg[:, pj]
        for i, a in self._root_t:
            axes[:, i] = self.rest[0][:, a]
            piv[:, i] = t0
        return Rg, tg, axes, piv

    def point_jacobian(self, X: np.ndarray, joint: np.ndarray, axes: np.ndarray, piv: np.ndarray,
                       dofs: np.ndarray) -> np.ndarray:
        """(F, M, 3) mm points moving with ``joint`` (M,), FK axes/pivots, DOF mask (J, P) ->
        (F, M, 3, P) d point / d pose (mm per rad or mm per mm)."""
        mask = dofs[joint]                                        # (M, P)
        a = axes[:, None, :, :]
        v = X[:, :, None, :] - piv[:, None, :, :]                 # (F, M, P, 3)
        Jm = np.empty(v.shape[:3] + (3,))
        # axis x v, written out: np.cross is slow on small arrays
        Jm[..., 0] = a[..., 1] * v[..., 2] - a[..., 2] * v[..., 1]
        Jm[..., 1] = a[..., 2] * v[..., 0] - a[..., 0] * v[..., 2]
        Jm[..., 2] = a[..., 0] * v[..., 1] - a[..., 1] * v[..., 0]
        tr = ~self.dof_rot
        if tr.any():
            Jm[:, :, tr] = axes[:, None, tr]
        Jm *= mask[None, :, :, None]
        return Jm.transpose(0, 1, 3, 2)


def _rotate(R: np.ndarray, axis: int, c: np.ndarray, s: np.ndarray) -> np.ndarray:
    """R (F, 3, 3) @ rotation about local ``axis`` by the angle with cosines c, sines s (F,)."""
    out = R.copy()
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    ri, rj = R[:, :, i], R[:, :, j]
    out[:, :, i] = ri * c[:, None] + rj * s[:, None]
    out[:, :, j] = rj * c[:, None] - ri * s[:, None]
    return out
