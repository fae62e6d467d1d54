"""The tracker's hook for model-aided tracking (``--model actor.yaml``), one call per frame.

:class:`ModelStage` sits between track.tracking.Tracker and the outputs: it takes the tracker's
frame (ids, 3D points, camera masks, flags) and the frame's normalised blobs per camera, poses the
model's rigid bodies (track.rigid_track), finds the blobs no published marker used (those not
within ``unused_px`` of a marker's reprojection), runs
:class:`~track.fitting.aided.ModelAidedTracker`, and returns a frame of the same type in which every
marker the model knows carries an id of its own (``MODEL_ID_BASE + model index``, rigid-body
markers ``RIGID_ID_BASE + 1000 * body + marker``) and its model label; tracker points the model did
not claim pass through unchanged.

It keeps every frame's fit for the outputs (docs/skeleton.md, docs/formats.md):
``OUT/skeleton.bvh`` and ``OUT/joints.csv`` (``frame,joint,x,y,z,fitted``) from the first fitted
frame on, a frame without a fit repeating the last fitted pose with ``fitted`` 0; and
``OUT/rigid_bodies.csv`` (``frame,name,x,y,z,qw,qx,qy,qz,residual``) for the frames a body was
posed in.  ``report()`` gives the fit's residual percentiles and its counts.

Not here: the per-frame steps themselves (aided.py, rigid_track.py).
"""

from __future__ import annotations

import gc
import time
from pathlib import Path
from typing import Any

import numpy as np
from cagecap.core import wire
from cagecap.core.wire import MARKER_PREDICTED
from cagecap.track.fitting import compiled
from cagecap.track.fitting.aided import SRC_ESTIMATED, SRC_MONOCULAR, SRC_TRACKED, AidedConfig, ModelAidedTracker
from cagecap.track.fitting.bvh import write_bvh
from cagecap.track.fitting.model import ActorModel, load_model
from cagecap.track.rigid import RigidPoses, quaternions
from cagecap.track.rigid_track import RigidTracker

MODEL_ID_BASE = 1_000_000  # ids of model markers in published frames (tracker ids stay below)
RIGID_ID_BASE = 2_000_000  # ids of rigid-body markers: + 1000 * body + marker
JOINTS_HEADER = "frame,joint,x,y,z,fitted"
RIGID_HEADER = "frame,name,x,y,z,qw,qx,qy,qz,residual"


class _Index:
    """Tracker ids (K,) -> their positions: ``at(ids)`` -> (indices (n,), found (n,) bool)."""

    def __init__(self, ids: np.ndarray):
        self._order = np.argsort(ids, kind="stable")
        self._sorted = ids[self._order]

    def __call__(self, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self._sorted.size == 0:
            return np.zeros(query.size, np.int64), np.zeros(query.size, bool)
        p = np.minimum(np.searchsorted(self._sorted, query), self._sorted.size - 1)
        return self._order[p], self._sorted[p] == query


class ModelStage:
    """Model-aided labelling + skeleton + rigid bodies per frame for the tracker.  ``cams`` is the
    tracker's core.cameras.CameraSet (P (C, 3, 4) normalised, f, c, models)."""

    def __init__(self, model: ActorModel | str | Path, cams: Any, fps: float, unused_px: float = 2.0,
                 config: AidedConfig = AidedConfig(), realtime: bool = True):
        """``realtime`` False (a replay): no per-frame deadline and the start search runs to its end
        on the frame it starts on, so the outputs do not depend on the machine's load."""
        from dataclasses import replace

        from threadpoolctl import threadpool_limits

        # the compiled per-frame fit (numba's disk cache serves in about half a second; a missing cache is
        # compiled in a child process first): a replay waits for it, so that every frame takes one path;
        # live, it loads in the background and the numpy solver (the same results) serves until then, so
        # that the tracker answers SIGINT/SIGTERM at once even on a new install
        if realtime:
            compiled.start()
        else:
            compiled.load()
        # what the imports left (numba's and the tracker's: about 140 000 objects) is frozen out of the
        # cyclic collector: a full collection scanning it took 165 ms in the middle of a frame
        gc.collect()
        gc.freeze()
        if not realtime:
            config = replace(config, deadline_ms=float("inf"), start=replace(config.start, budget_ms=float("inf")))

        self.model = model if isinstance(model, ActorModel) else load_model(model)
        self.cams = cams
        self.fps = float(fps)
        self.unused_px = float(unused_px)
        P = np.asarray(cams.P, dtype=np.float64)
        R = P[:, :, :3]
        t = P[:, :, 3]
        centres = -np.einsum("cji,cj->ci", R, t)
        # props-only model files have no markers on a skeleton: no actor to fit
        self.aided = ModelAidedTracker(self.model, centres, R, config) if self.model.n_markers else None
        self.rigid = (RigidTracker(self.model.rigid_bodies, cameras=(P, np.asarray(cams.f, dtype=np.float64)),
                                   kernel=compiled.rigid_pose)
                      if self.model.rigid_bodies else None)
        self.names = {MODEL_ID_BASE + m: lab for m, lab in enumerate(self.model.labels)}
        for b, body in enumerate(self.model.rigid_bodies):
            self.names.update({RIGID_ID_BASE + 1000 * b + k: lab for k, lab in enumerate(body.labels)})
        self.frames: list[int] = []
        self.poses: list[np.ndarray] = []
        self.joints: list[np.ndarray] = []
        self.fitted: list[bool] = []
        self.fit_rms: list[float] = []
        self.process_ms: list[float] = []
        self.rigid_poses: list[tuple[int, RigidPoses]] = []
        # the per-frame solvers multiply small matrices: BLAS threads only cost (restored by close())
        self._blas = threadpool_limits(limits=1, user_api="blas")

    def label(self, ids: np.ndarray, prefix: str) -> tuple[str, ...]:
        return tuple(self.names.get(int(i), f"{prefix}{int(i):04d}") for i in ids)

    def _unused(self, X: np.ndarray, xn: list[np.ndarray]) -> list[np.ndarray]:
        """Blobs farther than ``unused_px`` from every measured marker's reprojection, per camera
        (all cameras' blobs against all markers at once)."""
        n = np.array([x.shape[0] for x in xn])
        if X.shape[0] == 0 or n.sum() == 0:
            return list(xn)
        P, f = np.asarray(self.cams.P), np.asarray(self.cams.f, dtype=np.float64)              # f (C, 2) px
        Xc = np.einsum("cij,kj->cki", P[:, :, :3], X) + P[:, None, :, 3]                   # (C, K, 3)
        with np.errstate(divide="ignore", invalid="ignore"):
            proj = Xc[..., :2] / Xc[..., 2:3]                                               # (C, K, 2)
        cam = np.repeat(np.arange(len(xn)), n)
        blobs = np.concatenate([x.reshape(-1, 2) for x in xn])
        keep = compiled.far_blobs(proj, f, blobs, cam, self.unused_px)
        return [blobs[cam == k][keep[cam == k]] for k in range(len(xn))]

    def process(self, frame: int, out: Any, xn: list[np.ndarray]) -> Any:
        """(tracker TrackFrame, per-camera (N, 2) normalised blobs) -> TrackFrame with model markers."""
        t0 = time.perf_counter()
        measured = (out.flags & MARKER_PREDICTED) == 0
        ids, X = out.ids[measured], out.X[measured]
        ncam = out.cameras[:, measured].sum(axis=0)
        C = out.cameras.shape[0]
        at = _Index(out.ids)
        claimed = np.zeros(out.ids.size, bool)
        # the new rows, in blocks: (model ids, X (n, 3), residual px, residual mm, cameras (n, C), flags)
        blocks: list[tuple[np.ndarray, ...]] = []

        def taken_rows(k: np.ndarray, model_ids: np.ndarray, x: np.ndarray, extra: np.ndarray | int) -> tuple:
            """Tracker points (indices k into ``out``) relabelled as model markers."""
            claimed[k] = True
            return (model_ids, x, out.residual[k], out.residual_mm[k], out.cameras[:, k].T,
                    out.flags[k].astype(np.int64) | extra)

        taken = np.zeros(ids.size, bool)
        if self.rigid is not None:
            # the actor's points of the last frame are not the props'
            actor = set(self.aided.state.bound) if self.aided is not None else set()
            rp, took = self.rigid.process(ids, X, np.isin(ids, np.fromiter(actor, np.int64, len(actor))),
                                          out.cameras[:, measured].T)
            self.rigid_poses.append((int(frame), rp))
            for b, got in enumerate(took):
                if got:
                    ks = np.fromiter(got.keys(), np.int64, len(got))
                    ms = np.fromiter(got.values(), np.int64, len(got))
                    taken[ks] = True
                    blocks.append(taken_rows(at(ids[ks])[0], RIGID_ID_BASE + 1000 * b + ms, X[ks], 0))
        if self.aided is not None:
            keep_pts = ~taken
            res = self.aided.process(ids[keep_pts], X[keep_pts], ncam[keep_pts],
                                     self._unused(X, xn))
            self.frames.append(int(frame))
            self.poses.append(res.pose)
            self.joints.append(res.joints)
            self.fitted.append(res.fitted)
            self.fit_rms.append(res.fit_rms_mm)
            m = np.flatnonzero(res.source != 0)
            k, found = at(res.track_id[m])
            src = res.source[m]
            trk, mono, est = (src == SRC_TRACKED) & found, src == SRC_MONOCULAR, src == SRC_ESTIMATED
            m, k, trk, mono, est = (v[trk | mono | est] for v in (m, k, trk, mono, est))
            extra = res.flags[m].astype(np.int64) & 0xF0
            cams = np.zeros((m.size, C), bool)
            cams[np.flatnonzero(mono), res.mono_camera[m[mono]]] = True
            r = np.where(mono, 0.0, -1.0)
            rows = [MODEL_ID_BASE + m, res.X[m], r.copy(), r, cams, extra | np.where(est, MARKER_PREDICTED, 0)]
            if trk.any():  # tracker points the model labelled keep their measurements
                tracked = taken_rows(k[trk], MODEL_ID_BASE + m[trk], res.X[m[trk]], extra[trk])
                for col, v in zip(rows, tracked):
                    col[trk] = v
            blocks.append(tuple(rows))
        keep = ~claimed
        self.process_ms.append((time.perf_counter() - t0) * 1e3)
        cols = [np.concatenate([blk[i] for blk in blocks]) if blocks else None for i in range(6)]
        n = 0 if cols[0] is None else cols[0].size
        empty = (np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0), np.zeros(0), np.zeros((0, C), bool),
                 np.zeros(0, np.int64))
        new_ids, new_X, new_res, new_res_mm, new_cams, new_flags = (c if c is not None else e
                                                                    for c, e in zip(cols, empty))
        return type(out)(
            ids=np.concatenate([out.ids[keep], new_ids.astype(np.int64)]).astype(np.int64),
            X=np.concatenate([out.X[keep], new_X.reshape(n, 3)]),
            residual=np.concatenate([out.residual[keep], new_res.astype(np.float64)]),
            residual_mm=np.concatenate([out.residual_mm[keep], new_res_mm.astype(np.float64)]),
            cameras=np.concatenate([out.cameras[:, keep], new_cams.reshape(n, C).T], axis=1),
            flags=np.concatenate([out.flags[keep], new_flags.astype(np.uint8)]).astype(np.uint8))

    def messages(self, frame: int, seq: int) -> list[wire.Message]:
        """The latest frame's wire messages: its Pose (with an actor; joints NaN without a fit) and
        one RigidBody per body (docs/protocol.md)."""
        out: list[wire.Message] = []
        if self.aided is not None and self.joints:
            sk = self.model.skeleton
            out.append(wire.Pose(frame=frame, seq=seq, joints=self.joints[-1], parents=sk.parents,
                                 names=tuple(sk.joint_names), skeleton=sk.name))
        if self.rigid_poses:
            rp = self.rigid_poses[-1][1]
            q = quaternions(rp.R)
            for b, name in enumerate(rp.names):
                okb = bool(rp.ok[b])
                p = rp.t[b] if okb else np.full(3, np.nan)
                qq = q[b] if okb else np.full(4, np.nan)
                out.append(wire.RigidBody(frame=frame, seq=seq, name=name, position=(p[0], p[1], p[2]),
                                          quaternion=(qq[0], qq[1], qq[2], qq[3]), residual=float(rp.residual[b]),
                                          markers=int(rp.seen[b]), tracked=okb))
        return out

    def write(self, out_dir: str | Path) -> None:
        """OUT/skeleton.bvh, OUT/joints.csv (with an actor) and OUT/rigid_bodies.csv (with bodies)."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        if self.aided is not None:
            self._write_skeleton(out)
        if self.rigid is not None:
            lines = [RIGID_HEADER]
            for f, rp in self.rigid_poses:
                q = quaternions(rp.R)
                for b in np.flatnonzero(rp.ok):
                    p, qq = rp.t[b], q[b]
                    lines.append(f"{f},{rp.names[b]},{p[0]:.3f},{p[1]:.3f},{p[2]:.3f},{qq[0]:.6f},{qq[1]:.6f},"
                                 f"{qq[2]:.6f},{qq[3]:.6f},{rp.residual[b]:.4f}")
            (out / "rigid_bodies.csv").write_text("\n".join(lines) + "\n")

    def _write_skeleton(self, out: Path) -> None:
        """From the first fitted frame on; a frame without a fit repeats the last fitted pose and is
        marked ``fitted`` 0 in joints.csv (never a rest pose)."""
        sk = self.model.skeleton
        fitted = np.array(self.fitted, bool)
        first = int(np.argmax(fitted)) if fitted.any() else len(self.frames)
        poses = np.array(self.poses[first:]).reshape(-1, sk.n_params)
        joints = np.array(self.joints[first:]).reshape(-1, sk.n_joints, 3)
        for i in range(1, poses.shape[0]):
            if not fitted[first + i]:
                poses[i], joints[i] = poses[i - 1], joints[i - 1]
        write_bvh(out / "skeleton.bvh", sk, poses, self.fps)
        lines = [JOINTS_HEADER]
        for i, f in enumerate(self.frames[first:]):
            flag = int(fitted[first + i])
            lines.extend(f"{f},{name},{p[0]:.3f},{p[1]:.3f},{p[2]:.3f},{flag}"
                         for name, p in zip(sk.joint_names, joints[i]))
        (out / "joints.csv").write_text("\n".join(lines) + "\n")

    def report(self) -> dict[str, Any]:
        ms = np.array(self.process_ms)
        rep: dict[str, Any] = {"model": {
            "markers": self.model.n_markers, "frames": len(self.process_ms),
            "ms_median": round(float(np.median(ms)), 3) if ms.size else None,
            "ms_p99": round(float(np.percentile(ms, 99)), 3) if ms.size else None}}
        if self.aided is not None:
            c = self.aided.counts
            rms = np.array(self.fit_rms, np.float64)[np.array(self.fitted, bool)]
            rep["model"].update({
                "frames_fitted": int(np.sum(self.fitted)), "frames_without_fit": c.no_pose,
                "lost": c.lost, "reinitialisations": c.reinitialised, "starts": c.started,
                "timeouts": c.timeouts, "limb_searches": c.limb_searches, "limb_relocations": c.limb_relocations,
                "label_swaps": c.label_swaps,
                "fit_residual_mm": ({k: round(float(np.percentile(rms, p)), 3) for k, p in
                                     (("p50", 50), ("p90", 90), ("p99", 99), ("max", 100))} if rms.size else None)})
        if self.rigid is not None:
            bodies = {}
            for b, name in enumerate(self.rigid.names):
                res = np.array([rp.residual[b] for _, rp in self.rigid_poses if rp.ok[b]])
                bodies[name] = {"frames_posed": int(res.size), "frames": len(self.rigid_poses),
                                "residual_mm_p50": round(float(np.median(res)), 4) if res.size else None,
                                "residual_mm_p99": round(float(np.percentile(res, 99)), 4) if res.size else None}
            rep["rigid_bodies"] = bodies
        return rep

    def close(self) -> None:
        self._blas.restore_original_limits()
