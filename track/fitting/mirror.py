"""Labels permuted on a segment: the per-segment label check of model-aided tracking.

Some marker layouts are nearly symmetric on their segment (two hand markers either side of the
hand's axis, a foot's heel and toe when its third marker is hidden, a head's four): the segment
turned about its joint puts its markers onto each other's places, and a fit in that basin
explains every point with the labels permuted, only a little worse than the right one (the
synthetic hand: its third marker 9 mm off; a foot with two markers: heel and toe swapped, the
ankle pulled 40 mm aside).  No marker is missing, so the per-limb check (limbs.py) cannot see it,
and a segment residual alone is no proof (sound segments have a few mm now and then).

So the check is a comparison, not a threshold: in a frame where one of a segment's identified
markers sits more than ``check_mm`` from the fit, the other labellings of that segment's identified
points are tried (every permutation up to ``all_perms`` markers, pair swaps above; with three or
more, only those the segment's own rigid shape cannot tell from the current one): the segment
turned to the permuted labels (the closed-form rotation of its marker offsets onto the points,
with its joint centre when only two markers are seen; its joint's angles set from it), a fit from
there with the permuted labels.  The best replaces the fit only if the segment's markers then fit
``gain`` times better and the whole body no worse: a sound segment is never changed, its own
labelling fits best.  Works for any joint tree and marker set.

Not here: the per-frame flow (aided.py), limbs in a wrong basin (limbs.py).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from cagecap.track.fitting.compiled import FrameSolver
from cagecap.track.fitting.globalfit import SolveConfig
from cagecap.track.fitting.kinematics import Kinematics
from cagecap.track.fitting.reinit import tait_bryan


# Named, typed gates (duplicates pairs these configs by shape: fields with defaults, each its own setting)
@dataclass(frozen=True)
class MirrorConfig:
    """``check_mm``: a segment is checked in a frame where one of its identified markers sits this
    far from the fit; ``gain``: a permuted labelling is taken when its segment residual is below
    this share of the current one (and the whole fit's RMS no higher); ``all_perms``: segments with
    up to this many identified markers try every permutation, more only pair swaps;
    ``max_markers``: segments with more identified markers are not checked; ``max_fits``: permuted
    fits per frame at most (the segments with the largest residual first); ``shape_mm``: with 3 or
    more markers, only permutations whose offsets fit the points rigidly within this of the current
    labelling's rigid fit (RMS) are tried; ``solve``: the fit
    from the turned segment."""

    check_mm: float = 3.0
    gain: float = 0.5
    all_perms: int = 4
    max_markers: int = 6
    max_fits: int = 6
    shape_mm: float = 3.0
    solve: SolveConfig = SolveConfig(iterations=8, prior=1.0, tol_mm=0.05)


def permutations(n: int, every: bool) -> np.ndarray:
    """-> (k, n) the non-identity permutations of n (every one, or the pair swaps only)."""
    if every:
        out = [p for p in itertools.permutations(range(n)) if p != tuple(range(n))]
    else:
        out = []
        for a, b in itertools.combinations(range(n), 2):
            p = list(range(n))
            p[a], p[b] = b, a
            out.append(tuple(p))
    return np.array(out, np.int64).reshape(-1, n)


def rotation_onto(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """(n, 3) points, (n, 3) points -> (3, 3) the rotation R (proper) with R (src - mean) ~ dst - mean."""
    a, b = src - src.mean(axis=0), dst - dst.mean(axis=0)
    U, _, Vt = np.linalg.svd(a.T @ b)
    return (U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt).T


class MirrorCheck:
    """The per-segment label check for one model (see the module docstring)."""

    def __init__(self, kin: Kinematics, marker_joint: np.ndarray, marker_offset: np.ndarray,
                 config: MirrorConfig = MirrorConfig()):
        self.kin = kin
        self.config = config
        self._mj, self._off = marker_joint, marker_offset
        self._perms = {n: permutations(n, n <= config.all_perms) for n in range(2, config.max_markers + 1)}
        sk = kin.skeleton
        self._rots = [[(sk.param_slice(n).start + k, "xyz".index(d[1])) for k, d in enumerate(jt.dofs) if d[0] == "r"]
                      for n, jt in zip(sk.joint_names, sk.joints)]
        self._checked = np.array([bool(r) and 2 <= np.sum(marker_joint == j) for j, r in enumerate(self._rots)])

    def due(self, hit: np.ndarray, obs: np.ndarray, Xf: np.ndarray) -> list[int]:
        """(M,) identified, (M, 3) mm points, (M, 3) mm fitted markers -> the segments to check this
        frame (2 to ``max_markers`` identified markers, one farther than ``check_mm`` from the fit),
        the largest residual first."""
        err = np.where(hit, np.linalg.norm(obs - Xf, axis=1), 0.0)
        worst = np.zeros(self.kin.n_joints)
        np.maximum.at(worst, self._mj, err)
        n_id = np.bincount(self._mj[hit], minlength=self.kin.n_joints)
        ok = self._checked & (worst > self.config.check_mm) & (n_id >= 2) & (n_id <= self.config.max_markers)
        js = np.flatnonzero(ok)
        return js[np.argsort(-worst[js])].tolist()

    def check(self, X: np.ndarray, fit: tuple, solver: FrameSolver) -> tuple[tuple, int]:
        """(K, 3) mm points, the frame's fit (aided.py: assign, hit, obs, pose, RMS, joint frames,
        joints, fitted markers) -> (the fit, segments relabelled)."""
        n_fits, n_swaps = 0, 0
        for j in self.due(fit[1], fit[2], fit[7]):
            assign, hit, obs, q, rms, R, Jf, Xf = fit
            ms = np.flatnonzero((self._mj == j) & hit)
            seg = float(np.sqrt(np.mean(np.sum((obs[ms] - Xf[ms]) ** 2, axis=1))))
            best: tuple | None = None
            for perm in self._plausible(ms, obs, self.config.gain * seg):
                if n_fits >= self.config.max_fits:
                    break
                n_fits += 1
                assign2 = assign.copy()
                assign2[ms[perm]] = assign[ms]          # the point on marker k's place is marker perm[k]
                obs2 = obs.copy()
                obs2[ms[perm]] = obs[ms]
                q0 = self._turned(q, R, Jf, j, self._off[ms[perm]], obs[ms])
                q2, rms2 = solver.solve(q0, obs2, q0, self.config.solve)
                R2, J2 = solver.frames(q2)
                Xf2 = (R2[solver.mj] @ solver.off[:, :, None])[..., 0] + J2[solver.mj]
                if self._better(ms, obs, Xf, rms, obs2, Xf2, rms2) and (best is None or rms2 < best[4]):
                    best = (assign2, hit, obs2, q2, rms2, R2, J2, Xf2)
            if best is not None:
                fit, n_swaps = best, n_swaps + 1
        return fit, n_swaps

    def _plausible(self, ms: np.ndarray, obs: np.ndarray, need: float = np.inf) -> np.ndarray:
        """The permutations of segment markers ``ms`` worth a fit: with 3 or more, those whose
        permuted offsets fit the points rigidly (closed form) within ``shape_mm`` of the current
        labelling's fit (the segment's own shape tells most permutations apart); two markers keep
        their swap (their distance is all their shape).  Only those whose rigid fit's RMS is below
        ``need`` (mm): the whole body's fit places the segment's markers rigidly too, so its segment
        residual is never below that, and a permutation above it cannot win (_better)."""
        perms = self._perms[ms.size]
        if ms.size < 2:
            return perms
        pts = obs[ms] - obs[ms].mean(axis=0)
        src = self._off[ms][np.vstack([np.arange(ms.size), perms])]                       # (k+1, n, 3)
        src = src - src.mean(axis=1, keepdims=True)
        U, S, Vt = np.linalg.svd(np.einsum("kna,nb->kab", src, pts))
        d = np.sign(np.linalg.det(U @ Vt))
        # the rigid fit's residual from the singular values (no rotation needed)
        ss = np.sum(src ** 2, axis=(1, 2)) + np.sum(pts ** 2) - 2 * (S[:, 0] + S[:, 1] + d * S[:, 2])
        rms = np.sqrt(np.maximum(ss, 0.0) / ms.size)
        keep = rms[1:] < need + 1e-9
        if ms.size >= 3:
            keep &= rms[1:] <= rms[0] + self.config.shape_mm
        return perms[keep]

    def _turned(self, q: np.ndarray, R: np.ndarray, Jf: np.ndarray, j: int, off: np.ndarray, pts: np.ndarray
                ) -> np.ndarray:
        """The pose with segment j turned so that its marker offsets ``off`` (n, 3) mm sit on the
        points ``pts`` (n, 3) mm (with its joint centre when n < 3), its joint's angles set from
        that frame; the joints below keep theirs."""
        if off.shape[0] < 3:
            off, pts = np.vstack([off, np.zeros(3)]), np.vstack([pts, Jf[j]])
        Rw = rotation_onto(off, pts)                                                  # segment -> world
        p = int(self.kin.parents[j])
        base = (np.eye(3) if p < 0 else R[p]) @ self.kin.rest[j]
        out = q.copy()
        sk = self.kin.skeleton
        rots = self._rots[j]
        for (i, _), v in zip(rots, tait_bryan(base.T @ Rw, [a for _, a in rots])):
            out[i] = np.clip(v, sk.lower[i], sk.upper[i])
        return out

    def _better(self, ms: np.ndarray, obs: np.ndarray, Xf: np.ndarray, rms: float, obs2: np.ndarray,
                Xf2: np.ndarray, rms2: float) -> bool:
        """Whether the permuted fit beats the current one on the segment's markers ``ms`` by ``gain``
        with the whole fit's RMS no higher."""
        seg = float(np.sqrt(np.mean(np.sum((obs[ms] - Xf[ms]) ** 2, axis=1))))
        seg2 = float(np.sqrt(np.mean(np.sum((obs2[ms] - Xf2[ms]) ** 2, axis=1))))
        return bool(np.isfinite(rms2) and seg2 < self.config.gain * seg and rms2 <= rms)
