"""The Detector: one camera's frames -> 2D blobs, configured from the rig, changeable while running.

    det = Detector.from_camera(camera_config)            # core.rig.CameraConfig
    blobs = det.detect(frame)                           # (N,) BLOB_DTYPE, sorted by y then x
    det.update({"threshold": 80})                       # validated; ConfigError names the key

Per frame: segmentation plane (segment.py) -> the lit pixels and their blobs (pixels.py), or for
morphology, circle fits and dense frames a row-band pre-scan, windows and labelling in the windows
(prescan.py, measure.py) -> centre refinement -> area/roundness/aspect filters -> max-marker
tightening -> temporal correlation.  The settings are compiled into an immutable plan
that ``update`` swaps in one assignment, so a control thread may update while a worker detects.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from cagecap.core.blobs import empty_blobs
from cagecap.core.errors import ConfigError, DetectionError
from cagecap.detect import kernels, shape
from cagecap.detect.config import DetectorConfig
from cagecap.detect.formats import PixelFormat, check_frame, to_gray
from cagecap.detect.formats import pixel_format as _pixel_format
from cagecap.detect.masks import AutomaskLearner, keep_maps, load_mask, rasterise, save_mask
from cagecap.detect.measure import Morphology, measure
from cagecap.detect.pixels import pixel_blobs
from cagecap.detect.prescan import Buffers, prescan, windows
from cagecap.detect.segment import Segmenter
from cagecap.detect.temporal import correlate, nearest_distance

_MORPH_SHAPES = {"ellipse": cv2.MORPH_ELLIPSE, "rect": cv2.MORPH_RECT, "cross": cv2.MORPH_CROSS}


@dataclass(frozen=True)
class _Plan:
    cfg: DetectorConfig
    seg: Segmenter
    morph: Morphology | None
    keep: np.ndarray | None        # (H, W) bool, False = masked
    keep_cells: np.ndarray | None  # (Hc, Wc) bool


class Detector:
    """Marker detector of one camera (not thread-safe for concurrent ``detect`` calls)."""

    def __init__(self, config: DetectorConfig | Mapping[str, Any] | None = None, *,
                 resolution: tuple[int, int], pixel_format: str = "Mono8",
                 base_dir: str | Path | None = None, background: np.ndarray | None = None):
        self.resolution = (int(resolution[0]), int(resolution[1]))
        try:
            self.format: PixelFormat = _pixel_format(pixel_format)
        except DetectionError as exc:
            raise ConfigError(f"pixel_format: {exc}") from exc
        self.base_dir = Path(base_dir) if base_dir is not None else None
        cfg = config if isinstance(config, DetectorConfig) else DetectorConfig.from_mapping(config or {})
        self._background = None if background is None else self._background_plane(background, "background")
        self._automask: np.ndarray | None = None
        self._learner: AutomaskLearner | None = None
        self._prev: np.ndarray | None = None
        self._tighten_steps = 0
        self._frames = 0
        self._last_count_ok = True
        self.last_tighten_steps = 0  # tightening steps the last frame needed (max_markers)
        self._bufs = Buffers()
        self._plan = self._compile(cfg, load_files=True)

    @classmethod
    def from_camera(cls, camera: Any, base_dir: str | Path | None = None) -> Detector:
        """A detector from an core.rig.CameraConfig (its resolution, pixel_format and detector mapping)."""
        cfg = DetectorConfig.from_mapping(camera.detector, f"cameras[{camera.id}].detector")
        return cls(cfg, resolution=tuple(camera.resolution), pixel_format=camera.pixel_format, base_dir=base_dir)

    # -- configuration ---------------------------------------------------------------------------
    @property
    def config(self) -> DetectorConfig:
        return self._plan.cfg

    def update(self, changes: Mapping[str, Any] | DetectorConfig) -> DetectorConfig:
        """Apply changed settings (a partial ``detector:`` mapping, or a whole DetectorConfig) at once."""
        new = changes if isinstance(changes, DetectorConfig) else self._plan.cfg.merged(changes)
        self._plan = self._compile(new, load_files=new.background != self._plan.cfg.background
                                   or new.automask.image != self._plan.cfg.automask.image)
        return new

    def _resolve(self, name: str) -> Path:
        p = Path(name)
        if not p.is_absolute() and self.base_dir is not None:
            p = self.base_dir / p
        return p

    def _background_plane(self, image: np.ndarray, where: str) -> np.ndarray:
        """An empty-scene image (mono, or colour in the camera's format/BGR) -> the plane's dtype (H, W)."""
        w, h = self.resolution
        img = np.asarray(image)
        if img.shape[:2] != (h, w):
            raise ConfigError(f"{where}: background image is {img.shape[1]}x{img.shape[0]}, camera is {w}x{h}")
        if img.ndim == 3:
            if self.format.is_colour and img.shape[2] == self.format.channels:
                img = to_gray(check_frame(img, self.format, self.resolution), self.format)
            else:
                img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
        if img.dtype != self.format.dtype:
            img = (img.astype(np.float64) * (self.format.scale if img.dtype == np.uint8 else 1.0))
            img = img.clip(0, self.format.max_value).astype(self.format.dtype)
        return np.ascontiguousarray(img)

    def _compile(self, cfg: DetectorConfig, load_files: bool) -> _Plan:
        bg_cfg = cfg.background
        if load_files and bg_cfg.mode == "subtract" and bg_cfg.image:
            path = self._resolve(bg_cfg.image)
            img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise ConfigError(f"detector.background.image: cannot read {str(path)!r}")
            self._background = self._background_plane(img, "detector.background.image")
        if load_files and cfg.automask.image:
            path = self._resolve(cfg.automask.image)
            if path.is_file():
                self._automask = load_mask(path, self.resolution, "detector.automask.image")
        bg = self._background if bg_cfg.mode == "subtract" else None
        seg = Segmenter(cfg, self.format, bg, self._bufs)
        mc = cfg.morphology
        morph = None
        if mc.op != "none":
            morph = Morphology(mc.op, cv2.getStructuringElement(_MORPH_SHAPES[mc.shape], (mc.size_px, mc.size_px)),
                               mc.iterations)
        static = rasterise(cfg.masks, self.resolution)
        masked = static
        if self._automask is not None:
            masked = self._automask if masked is None else (masked | self._automask)
        keep, keep_cells = keep_maps(masked)
        return _Plan(cfg, seg, morph, keep, keep_cells)

    # -- background --------------------------------------------------------------------------------
    def set_background(self, image: np.ndarray) -> None:
        """Use this empty-scene image for background subtraction (mode subtract)."""
        self._background = self._background_plane(image, "background")
        self._plan = self._compile(self._plan.cfg, load_files=False)

    def learn_background(self, frames: Iterable[np.ndarray]) -> np.ndarray:
        """Frames of the empty scene -> their per-pixel median, set as the background and returned."""
        stack = [check_frame(f, self.format, self.resolution) for f in frames]
        if not stack:
            raise DetectionError("learn_background needs at least one frame")
        med = np.median(np.stack(stack), axis=0).astype(self.format.dtype)
        self.set_background(med)
        return med

    @property
    def background(self) -> np.ndarray | None:
        return self._background

    # -- auto-masking ------------------------------------------------------------------------------
    def learn_automask(self, frames: Iterable[np.ndarray]) -> np.ndarray:
        """Frames of the empty volume -> (H, W) bool mask of pixels lit in most of them, now active."""
        learner = AutomaskLearner(self._plan.cfg.automask, self.resolution)
        plan = self._plan
        for f in frames:
            learner.add(self._lit(plan, f))
        if learner.frames == 0:
            raise DetectionError("learn_automask needs at least one frame of the empty volume")
        return self._set_automask(learner.mask())

    def automask_update(self, frame: np.ndarray) -> bool:
        """Feed one empty-volume frame; after ``automask.frames`` of them the mask is active (True)."""
        if self._learner is None:
            self._learner = AutomaskLearner(self._plan.cfg.automask, self.resolution)
        self._learner.add(self._lit(self._plan, frame))
        if not self._learner.done:
            return False
        self._set_automask(self._learner.mask())
        self._learner = None
        return True

    def _lit(self, plan: _Plan, frame: np.ndarray) -> np.ndarray:
        prep = plan.seg.prepare(check_frame(frame, self.format, self.resolution))
        return np.greater(prep.plane, prep.thr)

    def _set_automask(self, mask: np.ndarray) -> np.ndarray:
        self._automask = mask
        self._plan = self._compile(self._plan.cfg, load_files=False)
        return mask

    def clear_automask(self) -> None:
        self._automask, self._learner = None, None
        self._plan = self._compile(self._plan.cfg, load_files=False)

    @property
    def automask(self) -> np.ndarray | None:
        """(H, W) bool learnt mask (True = masked) or None."""
        return self._automask

    def save_automask(self, path: str | Path) -> None:
        if self._automask is None:
            raise DetectionError("no auto-mask has been learnt yet")
        save_mask(self._automask, path)

    @property
    def mask(self) -> np.ndarray | None:
        """(H, W) bool of every masked pixel (static and auto), or None."""
        keep = self._plan.keep
        return None if keep is None else ~keep

    # -- detection ---------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the previous frame (temporal correlation) and the adaptive tightening."""
        self._prev, self._tighten_steps = None, 0

    def detect(self, frame: np.ndarray) -> np.ndarray:
        """(H, W[, C]) frame of the camera's pixel format -> (N,) BLOB_DTYPE px, sorted by y then x."""
        plan = self._plan
        cfg = plan.cfg
        frame = check_frame(frame, self.format, self.resolution)
        self._frames += 1
        if self._frames == kernels.LOAD_AFTER_FRAMES:  # a long-running detector: worth compiling for
            kernels.start()
        if cfg.segmentation == "hough":
            blobs = self._filter(plan, *shape.hough_blobs(plan.seg.prepare(frame), cfg, plan.keep,
                                                          self.format.scale))
        else:
            blobs = self._detect_blobs(plan, frame)
        if cfg.temporal.enabled:
            if self._prev is not None and self._prev.size:
                blobs = correlate(blobs, self._prev, cfg.temporal.max_distance_px, cfg.temporal.slack)
            self._prev = blobs
        if cfg.max_markers and blobs.size > cfg.max_markers:
            keep = np.argsort(-(blobs["peak"] * blobs["area"]), kind="stable")[:cfg.max_markers]
            if self._prev is not None and self._prev.size:
                keep = np.argsort(nearest_distance(blobs, self._prev), kind="stable")[:cfg.max_markers]
            blobs = blobs[np.sort(keep)]
        return blobs

    def _detect_blobs(self, plan: _Plan, frame: np.ndarray) -> np.ndarray:
        cfg = plan.cfg
        # adaptive tightening: start from the level that sufficed last frame, relax one step per frame
        steps = self._tighten_steps
        if steps and self._last_count_ok:
            steps -= 1
        while True:
            blobs = self._run(plan, frame, steps * cfg.tighten_step)
            if not cfg.max_markers or blobs.size <= cfg.max_markers or steps >= cfg.max_tighten_steps:
                break
            steps += 1
        self._last_count_ok = not cfg.max_markers or blobs.size < cfg.max_markers
        self._tighten_steps = steps
        self.last_tighten_steps = steps
        return blobs

    def _run(self, plan: _Plan, frame: np.ndarray, tighten: float) -> np.ndarray:
        cfg = plan.cfg
        prep = plan.seg.prepare(frame, tighten)
        parts: list[tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]] = []
        found = None
        if plan.morph is None and cfg.centre != "circle_fit":  # the lit-pixel path (pixels.py)
            found = pixel_blobs(prep, plan.seg, plan.keep, self._bufs, tighten, bool(cfg.max_aspect),
                                cfg.centre == "mean")
        if found is not None:
            parts.append(found)
        else:  # the windowed path: pre-scan (prescan.py), windows, measure (measure.py)
            regions = prescan(prep.plane, prep.thr, plan.keep_cells, self._bufs)
            if regions is None:
                return empty_blobs()
            h_w = (self.resolution[1], self.resolution[0])
            for win in windows(regions, h_w, plan.keep):
                strength, value, offset, scale = plan.seg.score(win, prep, tighten)
                parts.append(measure(win, strength, value, offset, plan.morph, cfg.centre == "circle_fit", scale,
                                     want_aspect=bool(cfg.max_aspect), mean_centre=cfg.centre == "mean"))
        parts = [p for p in parts if p[0].size]
        if not parts:
            return empty_blobs()
        if len(parts) == 1:
            blobs, aspect, extra = parts[0]
        else:
            blobs, aspect = np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
            extra = {k: np.concatenate([p[2][k] for p in parts]) for k in parts[0][2]}
        if cfg.centre == "mean":
            blobs["x"], blobs["y"] = extra["mean_x"], extra["mean_y"]
        elif cfg.centre == "circle_fit":
            ok = np.isfinite(extra["fit_x"])
            blobs["x"][ok], blobs["y"][ok] = extra["fit_x"][ok], extra["fit_y"][ok]
            blobs["radius"][ok] = extra["fit_r"][ok]
        blobs = self._filter(plan, blobs, aspect)
        if cfg.centre == "hough" and blobs.size:
            blobs = shape.refine_hough(blobs, prep.plane, cfg, self.format.scale)
        return blobs

    def _filter(self, plan: _Plan, blobs: np.ndarray, aspect: np.ndarray) -> np.ndarray:
        cfg = plan.cfg
        ok = None
        if cfg.min_area_px > 1.0:  # every blob has at least one pixel (a Hough disc at least pi px^2)
            ok = blobs["area"] >= cfg.min_area_px
        if cfg.max_area_px:
            ok = _and(ok, blobs["area"] <= cfg.max_area_px)
        if cfg.min_roundness:
            ok = _and(ok, blobs["roundness"] >= cfg.min_roundness)
        if cfg.max_aspect:
            ok = _and(ok, aspect <= cfg.max_aspect)
        if ok is not None:
            blobs = blobs[ok]
        return blobs[np.lexsort((blobs["x"], blobs["y"]))]


def _and(a: np.ndarray | None, b: np.ndarray) -> np.ndarray:
    return b if a is None else a & b
