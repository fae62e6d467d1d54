"""Writing a synthetic take as a recorded session folder, and its ground truth in SESSION/truth/.

Files of SESSION/truth/ (documented in docs/synthetic.md):
``truth.json`` (metadata), ``markers.csv`` (frame,label,x,y,z), ``joints.csv`` (frame,joint,x,y,z),
``pose.csv`` (frame + one column per skeleton parameter), ``<cam>.csv`` (frame,label,x,y,visible),
``actor.yaml`` (the true skeleton, marker model and body), ``props.csv`` (frame,name,x,y,z,qw,qx,qy,qz:
each prop's pose, prop frame -> world, origin at its markers' centroid; only with props).
truth.json also holds ``segments`` (marker label -> the joint whose segment carries it, or
``prop:NAME``) and ``topology`` ([parent, child] joint pairs of the skeleton).
"""

from __future__ import annotations

import io
import json
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from cagecap.core.errors import SessionError
from cagecap.core.session import SessionWriter
from cagecap.synth.actor import Actor, actor_from_dict
from cagecap.synth.take import SyntheticTake

TRUTH_FORMAT = "cagecap.synth-truth"
TRUTH_VERSION = 1


@dataclass
class Truth:
    """The ground truth of a synthetic session (F frames, M markers, J joints, C cameras)."""

    frames: np.ndarray          # (F,) int64
    labels: list[str]           # M
    markers: np.ndarray         # (F, M, 3) mm
    joint_names: list[str]      # J
    joints: np.ndarray          # (F, J, 3) mm
    cameras: list[str]          # C
    proj: np.ndarray            # (C, F, M, 2) px raw image, NaN behind the camera
    visible: np.ndarray         # (C, F, M) bool
    param_names: list[str] = field(default_factory=list)
    params: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))  # (F, P) rad / mm
    dropped: dict[str, np.ndarray] = field(default_factory=dict)  # camera -> (D,) frames not recorded
    reflections: dict[str, np.ndarray] = field(default_factory=dict)  # camera -> (K, 4) x, y, r px, peak
    actor: Actor | None = None
    meta: dict[str, Any] = field(default_factory=dict)
    prop_names: list[str] = field(default_factory=list)                 # K
    prop_R: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 3, 3)))  # (F, K, 3, 3) prop -> world
    prop_t: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 3)))     # (F, K, 3) mm

    @property
    def segments(self) -> dict[str, str]:
        """marker label -> the joint whose segment carries it (``prop:NAME`` for a prop's markers)."""
        return dict(self.meta.get("segments", {}))


def quaternion_wxyz(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> (..., 4) unit quaternions (w, x, y, z), w >= 0."""
    from scipy.spatial.transform import Rotation

    shape = R.shape[:-2]
    q = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()  # x, y, z, w
    q = np.concatenate([q[:, 3:], q[:, :3]], axis=1)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q.reshape(shape + (4,))


def segment_names(actor: Actor) -> dict[str, str]:
    """marker label -> segment (joint name, or ``prop:NAME``) of an actor and its props."""
    names = actor.skeleton.joint_names
    out = {lab: names[int(j)] for lab, j in zip(actor.labels, actor.marker_joint)}
    for p in actor.props:
        out.update({lab: f"prop:{p.name}" for lab in p.labels})
    return out


def _csv_rows(frames: np.ndarray, names: list[str], values: np.ndarray, fmt: str) -> str:
    """(F,), N names, (F, N, K) -> csv rows 'frame,name,v1,..,vK'."""
    buf = io.StringIO()
    K = values.shape[2]
    line = "{},{}," + ",".join([fmt] * K) + "\n"
    for f, block in zip(frames.tolist(), values):
        for name, row in zip(names, block.tolist()):
            buf.write(line.format(f, name, *row))
    return buf.getvalue()


def truth_of(take: SyntheticTake, blob_noise_px: float = 0.0) -> Truth:
    """The take's ground truth in memory (the arrays ``load_truth`` returns, without the files)."""
    frames = take.frames
    F = frames.size
    C = len(take.cameras)
    proj = np.zeros((C, F, len(take.labels), 2))
    vis = np.zeros((C, F, len(take.labels)), dtype=bool)
    for cam in take.cameras:
        for k, f in enumerate(frames.tolist()):
            proj[cam.index, k] = take.projections(cam.index, f)
            vis[cam.index, k] = take.visible(cam.index, f)
    names = take.actor.skeleton.param_names
    dropped = {c.id: take.dropped_frames(c.index) for c in take.cameras}
    meta: dict[str, Any] = {
        "format": TRUTH_FORMAT, "version": TRUTH_VERSION, "motion": take.motion, "seed": take.seed,
        "start_frame": take.start_frame, "n_frames": take.n_frames, "fps": take.fps,
        "cameras": take.camera_ids, "labels": take.labels, "joint_names": take.joint_names,
        "param_names": names, "marker_radius_mm": take.actor.marker_radius_mm,
        "segments": segment_names(take.actor), "props": take.prop_names,
        "topology": [[take.joint_names[int(p)], take.joint_names[j]]
                     for j, p in enumerate(take.actor.skeleton.parents) if p >= 0],
        "blob_noise_px": float(blob_noise_px),
        "dropped": {k: v.tolist() for k, v in dropped.items()},
        "reflections": {c.id: np.round(take.static_reflections(c.index), 4).tolist() for c in take.cameras},
        "camera_options": {c.id: {"seed": c.seed, "noise_dn": c.noise_dn, "static_reflections": c.static_reflections,
                                  "marker_style": c.marker_style, "background": c.background,
                                  "spot_gain": c.spot_gain} for c in take.cameras},
    }
    return Truth(frames=frames, labels=take.labels, markers=take.range_arrays("markers", take.start_frame, F),
                 joint_names=take.joint_names, joints=take.range_arrays("joints", take.start_frame, F),
                 cameras=take.camera_ids, proj=proj, visible=vis, param_names=list(names),
                 params=take.range_arrays("params", take.start_frame, F),
                 dropped=dropped, reflections={c.id: take.static_reflections(c.index) for c in take.cameras},
                 actor=take.actor, meta=meta, prop_names=take.prop_names,
                 prop_R=take.range_arrays("prop_R", take.start_frame, F),
                 prop_t=take.range_arrays("prop_t", take.start_frame, F))


def write_truth(take: SyntheticTake, folder: str | Path, blob_noise_px: float = 0.0) -> Path:
    """Write the take's truth files into ``folder`` (created); returns the folder."""
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    t = truth_of(take, blob_noise_px)
    (out / "markers.csv").write_text("frame,label,x,y,z\n" + _csv_rows(t.frames, t.labels, t.markers, "{:.4f}"))
    (out / "joints.csv").write_text("frame,joint,x,y,z\n" + _csv_rows(t.frames, t.joint_names, t.joints, "{:.4f}"))
    buf = io.StringIO()
    np.savetxt(buf, np.column_stack([t.frames, t.params]), delimiter=",",
               fmt=["%d"] + ["%.10g"] * len(t.param_names))
    (out / "pose.csv").write_text("frame," + ",".join(t.param_names) + "\n" + buf.getvalue())
    for i, cam in enumerate(t.cameras):
        vals = np.concatenate([t.proj[i], t.visible[i, ..., None].astype(np.float64)], axis=2)
        text = _csv_rows(t.frames, t.labels, vals, "{:.5f}").replace(".00000\n", "\n")
        (out / f"{cam}.csv").write_text("frame,label,x,y,visible\n" + text)
    if t.prop_names:
        pose = np.concatenate([t.prop_t, quaternion_wxyz(t.prop_R)], axis=2)
        (out / "props.csv").write_text("frame,name,x,y,z,qw,qx,qy,qz\n"
                                       + _csv_rows(t.frames, t.prop_names, pose, "{:.6f}"))
    take.actor.save(out / "actor.yaml")
    (out / "truth.json").write_text(json.dumps(t.meta, indent=1) + "\n")
    return out


def write_session(take: SyntheticTake, out_dir: str | Path, images: bool = True, blobs: bool = True, *,
                  blob_noise_px: float = 0.0, overwrite: bool = False, progress: bool = False) -> Path:
    """Write the take as a recorded session folder (docs/architecture.md) plus ``truth/``; returns its path.

    Dropped frames of a camera are absent from its frames.csv (no image, no blobs).  blobs.csv
    holds :meth:`SyntheticTake.blobs` with ``blob_noise_px``.
    """
    out = Path(out_dir)
    rig = take.rig.with_cameras([take.rig.camera(c) for c in take.camera_ids])
    frames = take.frames
    it: Any = frames
    if progress:
        from tqdm import tqdm

        it = tqdm(frames, desc=f"synth {take.motion}", unit="frame")
    # PNG encoding dominates (OpenCV releases the GIL): encode cameras in a small thread pool; the
    # take itself is only used from this thread, and each camera's frames stay in order.
    with SessionWriter(out, rig, take.camera_ids, write_images=images, write_blobs=blobs,
                       flush_every=64, overwrite=overwrite) as writer, \
            ThreadPoolExecutor(max_workers=max(1, min(4, os.cpu_count() or 1))) as pool:
        for f in it:
            frame = int(f)
            ts = take.timestamp_ns(frame)
            jobs = []
            for cam in take.cameras:
                if take.is_dropped(cam.index, frame):
                    continue
                img = take.render(cam.index, frame) if images else None
                bl = take.blobs(cam.index, frame, blob_noise_px) if blobs else None
                jobs.append(pool.submit(writer.write, cam.id, frame, ts, img, bl))
            for job in jobs:
                job.result()
    write_truth(take, out / "truth", blob_noise_px)
    return out


def _read_named_csv(path: Path, n_rows: int, n_values: int) -> np.ndarray:
    """A 'frame,name,v...' csv -> (rows, n_values) float64 of the value columns."""
    if not path.is_file():
        raise SessionError(f"{path}: missing truth file")
    data = np.loadtxt(path, delimiter=",", skiprows=1, usecols=range(2, 2 + n_values), ndmin=2, dtype=np.float64)
    if data.shape[0] != n_rows:
        raise SessionError(f"{path}: expected {n_rows} rows, found {data.shape[0]}")
    return data


def load_truth(session_dir: str | Path) -> Truth:
    """SESSION (or SESSION/truth) -> :class:`Truth` arrays."""
    folder = Path(session_dir)
    if not (folder / "truth.json").is_file():
        folder = folder / "truth"
    meta_path = folder / "truth.json"
    if not meta_path.is_file():
        raise SessionError(f"{session_dir}: no truth/truth.json (not a synthetic session?)")
    meta = json.loads(meta_path.read_text())
    if meta.get("format") != TRUTH_FORMAT:
        raise SessionError(f"{meta_path}: format {meta.get('format')!r}, expected {TRUTH_FORMAT!r}")
    labels, jn, cams = list(meta["labels"]), list(meta["joint_names"]), list(meta["cameras"])
    F, M, J = int(meta["n_frames"]), len(labels), len(jn)
    frames = np.arange(int(meta["start_frame"]), int(meta["start_frame"]) + F, dtype=np.int64)
    markers = _read_named_csv(folder / "markers.csv", F * M, 3).reshape(F, M, 3)
    joints = _read_named_csv(folder / "joints.csv", F * J, 3).reshape(F, J, 3)
    proj = np.zeros((len(cams), F, M, 2))
    vis = np.zeros((len(cams), F, M), dtype=bool)
    for i, c in enumerate(cams):
        d = _read_named_csv(folder / f"{c}.csv", F * M, 3).reshape(F, M, 3)
        proj[i] = d[..., :2]
        vis[i] = d[..., 2] > 0.5
    names = list(meta.get("param_names", []))
    params = np.zeros((F, len(names)))
    if (folder / "pose.csv").is_file():
        params = np.loadtxt(folder / "pose.csv", delimiter=",", skiprows=1, ndmin=2)[:, 1:]
    pn = list(meta.get("props", []))
    prop_R, prop_t = np.zeros((F, len(pn), 3, 3)), np.zeros((F, len(pn), 3))
    if pn:
        from scipy.spatial.transform import Rotation

        d = _read_named_csv(folder / "props.csv", F * len(pn), 7).reshape(F, len(pn), 7)
        prop_t = d[..., :3]
        prop_R = Rotation.from_quat(d[..., [4, 5, 6, 3]].reshape(-1, 4)).as_matrix().reshape(F, len(pn), 3, 3)
    actor = None
    if (folder / "actor.yaml").is_file():
        actor = actor_from_dict(yaml.safe_load((folder / "actor.yaml").read_text()), str(folder / "actor.yaml"))
    return Truth(frames=frames, labels=labels, markers=markers, joint_names=jn, joints=joints, cameras=cams,
                 proj=proj, visible=vis, param_names=names, params=params,
                 dropped={k: np.asarray(v, dtype=np.int64) for k, v in meta.get("dropped", {}).items()},
                 reflections={k: np.asarray(v, dtype=np.float64).reshape(-1, 4)
                              for k, v in meta.get("reflections", {}).items()},
                 actor=actor, meta=meta, prop_names=pn, prop_R=prop_R, prop_t=prop_t)
