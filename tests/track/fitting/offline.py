"""Run the tracker's FramePipeline over a recorded session's blobs in-process (no workers, no sockets):
the same per-frame code as `cagecap replay --blobs`, fast enough for tests and the bench."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from cagecap.core.session import SessionReader
from cagecap.track.config import TrackerConfig
from cagecap.track.outputs import MarkerRecording
from cagecap.track.service import FramePipeline


@dataclass
class _Frame:
    frame: int
    packets: list


@dataclass
class _Packet:
    blobs: np.ndarray


def run_offline(session: str | Path, out: str | Path, model: str | None = None) -> FramePipeline:
    """-> the pipeline, with ``frame_ms``: each frame's wall time through it (ms)."""
    reader = SessionReader(session)
    rig = reader.rig
    cfg = TrackerConfig.from_mapping(dict(rig.tracker), rig.source_path)
    pipe = FramePipeline(rig, cfg, model, realtime=False)  # as a replay: no time budgets
    blobs = {c: reader.camera(c).blobs() for c in rig.camera_ids}
    first, last = reader.frame_range()
    frame_ms: list[float] = []
    with MarkerRecording(out, rig.fps, cfg.label_prefix, first) as rec:
        if pipe.model_stage is not None:
            rec.names = pipe.model_stage.names
        for f in range(first, last + 1):
            packets = [_Packet(blobs[c][f]) if f in blobs[c] else None for c in rig.camera_ids]
            t0 = time.perf_counter()
            res = pipe.process(_Frame(f, packets))  # type: ignore[arg-type]
            frame_ms.append((time.perf_counter() - t0) * 1e3)
            m = res.measured
            rec.add(f, res.ids[m], res.X[m], res.residual_mm[m], res.n_cameras[m])
    if pipe.model_stage is not None:
        pipe.model_stage.write(out)
    pipe.frame_ms = frame_ms  # type: ignore[attr-defined]
    return pipe
