"""The tracker's hook for model-aided tracking (``--model actor.yaml``), one call per frame.

:class:`ModelStage` sits between track.tracking.Tracker and the outputs: it takes the tracker's
frame (ids, 3D points, camera masks, flags) and the frame's normalised blobs per camera, finds the
blobs no published marker used (those not within ``unused_px`` of a marker's reprojection), runs
:class:`~track.fitting.aided.ModelAidedTracker`, and returns a frame of the same type in which every
marker the model knows carries an id of its own (``MODEL_ID_BASE + model index``) and its model
label; tracker points the model did not claim pass through unchanged.  It keeps the fitted pose of
every frame for OUT/skeleton.bvh and OUT/joints.csv (``frame,joint,x,y,z``).

Not here: the per-frame steps themselves (aided.py).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from cagecap.core.wire import MARKER_PREDICTED
from cagecap.track.fitting.aided import SRC_ESTIMATED, SRC_MONOCULAR, SRC_TRACKED, AidedConfig, ModelAidedTracker
from cagecap.track.fitting.bvh import write_bvh
from cagecap.track.fitting.model import ActorModel, load_model

MODEL_ID_BASE = 1_000_000  # ids of model markers in published frames (tracker ids stay below)


class ModelStage:
    """Model-aided labelling + skeleton per frame for the tracker.  ``cams`` is the tracker's
    core.cameras.CameraSet (P (C, 3, 4) normalised, f, c, models)."""

    def __init__(self, model: ActorModel | str | Path, cams: Any, fps: float, unused_px: float = 2.0,
                 config: AidedConfig = AidedConfig()):
        self.model = model if isinstance(model, ActorModel) else load_model(model)
        self.cams = cams
        self.fps = float(fps)
        self.unused_px = float(unused_px)
        P = np.asarray(cams.P, dtype=np.float64)
        R = P[:, :, :3]
        t = P[:, :, 3]
        centres = -np.einsum("cji,cj->ci", R, t)
        self.aided = ModelAidedTracker(self.model, centres, R, config)
        self.names = {MODEL_ID_BASE + m: lab for m, lab in enumerate(self.model.labels)}
        self.frames: list[int] = []
        self.poses: list[np.ndarray] = []
        self.joints: list[np.ndarray] = []
        self.process_ms: list[float] = []

    def label(self, ids: np.ndarray, prefix: str) -> tuple[str, ...]:
        return tuple(self.names.get(int(i), f"{prefix}{int(i):04d}") for i in ids)

    def _unused(self, X: np.ndarray, xn: list[np.ndarray]) -> list[np.ndarray]:
        """Blobs farther than ``unused_px`` from every measured marker's reprojection, per camera."""
        out = []
        P, f = self.cams.P, self.cams.f
        for k, x in enumerate(xn):
            if x.shape[0] == 0 or X.shape[0] == 0:
                out.append(x)
                continue
            Xc = X @ P[k, :, :3].T + P[k, :, 3]
            with np.errstate(divide="ignore", invalid="ignore"):
                proj = Xc[:, :2] / Xc[:, 2:3]
            d = np.linalg.norm((x[:, None, :] - proj[None]) * f[k], axis=2)      # px
            out.append(x[~np.any(d < self.unused_px, axis=1)])
        return out

    def process(self, frame: int, out: Any, xn: list[np.ndarray]) -> Any:
        """(tracker TrackFrame, per-camera (N, 2) normalised blobs) -> TrackFrame with model markers."""
        import time

        t0 = time.perf_counter()
        measured = (out.flags & MARKER_PREDICTED) == 0
        ids, X = out.ids[measured], out.X[measured]
        ncam = out.cameras[:, measured].sum(axis=0)
        res = self.aided.process(ids, X, ncam, self._unused(X, xn))
        self.frames.append(int(frame))
        self.poses.append(res.pose)
        self.joints.append(res.joints)
        M = self.model.n_markers
        have = res.source != 0
        m_idx = np.flatnonzero(have)
        bound = set(int(i) for i in res.track_id[res.track_id >= 0])
        keep = np.array([int(i) not in bound for i in out.ids], dtype=bool)    # tracker points passed through
        C = out.cameras.shape[0]
        pos = {int(i): k for k, i in enumerate(out.ids)}
        cams_m = np.zeros((C, m_idx.size), bool)
        resid = np.full(m_idx.size, -1.0)
        resid_mm = np.full(m_idx.size, -1.0)
        flags = np.zeros(m_idx.size, np.uint8)
        for n, m in enumerate(m_idx):
            tid = int(res.track_id[m])
            if res.source[m] == SRC_TRACKED and tid in pos:
                k = pos[tid]
                cams_m[:, n] = out.cameras[:, k]
                resid[n], resid_mm[n], flags[n] = out.residual[k], out.residual_mm[k], out.flags[k]
            elif res.source[m] == SRC_MONOCULAR:
                resid[n], resid_mm[n] = 0.0, 0.0
                cams_m[int(res.mono_camera[m]), n] = True
            elif res.source[m] == SRC_ESTIMATED:
                flags[n] = MARKER_PREDICTED
            flags[n] |= res.flags[m] & 0xF0
        self.process_ms.append((time.perf_counter() - t0) * 1e3)
        del M
        return type(out)(
            ids=np.concatenate([out.ids[keep], MODEL_ID_BASE + m_idx]).astype(np.int64),
            X=np.concatenate([out.X[keep], res.X[m_idx]]),
            residual=np.concatenate([out.residual[keep], resid]),
            residual_mm=np.concatenate([out.residual_mm[keep], resid_mm]),
            cameras=np.concatenate([out.cameras[:, keep], cams_m], axis=1),
            flags=np.concatenate([out.flags[keep], flags]).astype(np.uint8))

    def write(self, out_dir: str | Path) -> None:
        """OUT/skeleton.bvh and OUT/joints.csv of the frames seen so far."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        sk = self.model.skeleton
        poses = np.array(self.poses) if self.poses else np.zeros((0, sk.n_params))
        write_bvh(out / "skeleton.bvh", sk, poses, self.fps)
        lines = ["frame,joint,x,y,z"]
        for f, J in zip(self.frames, self.joints):
            if not np.all(np.isfinite(J)):
                continue
            lines.extend(f"{f},{name},{p[0]:.3f},{p[1]:.3f},{p[2]:.3f}" for name, p in zip(sk.joint_names, J))
        (out / "joints.csv").write_text("\n".join(lines) + "\n")

    def report(self) -> dict[str, Any]:
        ms = np.array(self.process_ms)
        return {"model": {"markers": self.model.n_markers, "frames": len(self.frames),
                          "ms_median": round(float(np.median(ms)), 3) if ms.size else None,
                          "ms_p99": round(float(np.percentile(ms, 99)), 3) if ms.size else None}}
