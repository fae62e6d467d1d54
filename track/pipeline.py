"""The tracker's per-frame work: a frame's packets -> its blobs, undistorted -> tracked 3D markers.

:class:`FramePipeline` is what the tracker process (track.service) runs on each assembled frame, and
what tests and benches run in-process on recorded blobs.  It decides when the compiled kernels load
(live: in the background after 500 frames; a long replay: before its first frame).

Not here: sockets, assembly, outputs (track.service), the tracking itself (track.tracking).
"""

from __future__ import annotations

from collections.abc import Mapping
from importlib import import_module
from typing import Any

import numpy as np
from cagecap.core import wire
from cagecap.core.blobs import BLOB_DTYPE
from cagecap.core.cameras import CameraSet
from cagecap.core.rig import Rig
from cagecap.track import kernels
from cagecap.track.assembly import AssembledFrame
from cagecap.track.config import TrackerConfig
from cagecap.track.frame_blobs import FrameBlobs
from cagecap.track.tracking import Tracker, TrackFrame

_FIELDS: Mapping[str, Any] = BLOB_DTYPE.fields or {}
# a BLOB_DTYPE record seen as its (x, y) pair and its roundness only (the rest of its 36 bytes skipped)
_XY_ROUNDNESS = np.dtype({"names": ["xy", "roundness"], "formats": [("<f8", (2,)), "<f4"],
                          "offsets": [_FIELDS["x"][1], _FIELDS["roundness"][1]], "itemsize": BLOB_DTYPE.itemsize})
assert _FIELDS["y"][1] == _FIELDS["x"][1] + 8 and _FIELDS["x"][0] == _FIELDS["y"][0] == np.dtype("<f8")
_KERNEL_WAIT_S = 60.0  # a replay waits this long at most for the kernels (a first compile, on a loaded machine)


class FramePipeline:
    """Per frame: per-camera blobs (px) -> undistorted normalised -> tracked 3D markers."""

    def __init__(self, rig: Rig, cfg: TrackerConfig, model: str | None = None, realtime: bool = True):
        self.cfg = cfg
        self.cams = CameraSet.from_models(rig.models(), rig.volume_mm, cfg.volume_margin_mm)
        self.tracker = Tracker(self.cams, cfg, fps=float(rig.fps))
        self._empty_blobs = np.zeros(0, BLOB_DTYPE)
        self._labels: dict[int, str] = {}  # generated label per id (ids are never reused)
        self.model_stage = None
        self.realtime = realtime
        self._frames = 0
        self._wait_kernels = False
        if realtime:  # what a crowded frame may need (track.ptv.kdtree) now, not as a stall mid-take
            import_module("scipy.spatial")
        if model:
            from cagecap.track.fitting.hook import ModelStage

            # a replay waits for every frame: no time budgets, so that it gives the same outputs twice
            self.model_stage = ModelStage(model, self.cams, float(rig.fps), realtime=realtime)

    def frame_blobs(self, packets: list[wire.BlobPacket | None]) -> tuple[FrameBlobs, np.ndarray]:
        """A frame's packets -> its :class:`FrameBlobs` (all cameras undistorted in one pass: per-camera
        calls cost about 0.25 ms each) and the flat (n,) "doubtful" mask (elongated blobs, roundness
        known and below the bound: maybe two merged markers)."""
        blobs = [self._empty_blobs if p is None else p.blobs for p in packets]
        sizes = [b.size for b in blobs]
        if not sum(sizes):
            xy, r = np.zeros((0, 2)), np.zeros(0, np.float32)
        elif all(b.dtype == BLOB_DTYPE and b.flags.c_contiguous for b in blobs):  # what the wire gives
            # the packets' buffers joined as bytes (one copy, no array call per camera), then x, y and
            # roundness read through one dtype that names only them (numpy's promotion of structured
            # dtypes, field by field, costs more)
            rec = np.frombuffer(b"".join([b.data for b in blobs]), _XY_ROUNDNESS)
            xy, r = np.ascontiguousarray(rec["xy"]), rec["roundness"]
        else:  # blobs from elsewhere than the wire: by field
            allb = np.concatenate([b[["x", "y", "roundness"]] for b in blobs])
            xy = np.empty((allb.size, 2))
            xy[:, 0] = allb["x"]
            xy[:, 1] = allb["y"]
            r = allb["roundness"]
        return FrameBlobs.from_px(self.cams, xy, sizes), (r > 0) & (r < self.cfg.min_roundness)

    def plan_replay(self, n_frames: int) -> None:
        """A replay of ``n_frames``: long enough to be worth the kernels' load, it starts the load now
        and its first frame waits for it, so that all its frames take one path (short ones, e.g.
        tests, take the numpy path throughout and never pay the load)."""
        if n_frames >= kernels.LOAD_AFTER_FRAMES:
            kernels.start()
            self._wait_kernels = True

    def process(self, frame: AssembledFrame) -> TrackFrame:
        if self._wait_kernels:
            kernels.wait(_KERNEL_WAIT_S)
            self._wait_kernels = False
        self._frames += 1
        if self.realtime and self._frames == kernels.LOAD_AFTER_FRAMES:
            kernels.start()  # in the background: the numpy path serves until they are ready
        fb, doubtful = self.frame_blobs(frame.packets)
        out = self.tracker.step(fb, doubtful)
        if self.model_stage is not None:
            out = self.model_stage.process(frame.frame, out, fb.xn)
        return out

    def labels(self, ids: np.ndarray) -> tuple[str, ...]:
        if self.model_stage is not None:
            return self.model_stage.label(ids, self.cfg.label_prefix)
        cache = self._labels
        try:
            return tuple([cache[i] for i in ids.tolist()])
        except KeyError:
            for i in ids.tolist():
                if i not in cache:
                    cache[i] = f"{self.cfg.label_prefix}{i:04d}"
            return tuple([cache[i] for i in ids.tolist()])

