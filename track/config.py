"""The rig file's ``tracker:`` section: schema, defaults and the frozen :class:`TrackerConfig`.

``validate_tracker(problems, raw, path)`` is called by core.rig while a rig loads and reports
every problem with its path; :meth:`TrackerConfig.from_mapping` builds the settings the tracker
runs with (docs/tracking.md lists every key).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from typing import Any

from cagecap.core import validation as v
from cagecap.core.errors import ConfigError

MULTI_VIEW_METHODS = ("dlt_lm", "dlt", "midpoint")
TWO_VIEW_METHODS = ("hartley_sturm", "midpoint", "dlt_lm", "dlt")


@dataclass(frozen=True)
class TrackerConfig:
    """Reconstruction, tracking and frame-assembly settings (units in the names)."""

    # reconstruction (docs/algorithms.md §4)
    epipolar_px: float = 2.0          # max distance of a candidate to the epipolar line
    reprojection_px: float = 1.0      # max reprojection error of an observation joining a point
    outlier_ratio: float = 4.0        # an observation this many times the others' RMS error is dropped
    outlier_floor_px: float = 0.3     # ... when it is also above this
    min_roundness: float = 0.7        # rounder blobs are sound; others (maybe merged) are used only when needed
    leave_one_out: bool = False       # judge views of >= 4-camera points against the fit without them
    min_cameras: int = 3              # a new marker needs this many cameras (or confirmation)
    two_camera: bool = True           # allow 2-camera points (binocular step, tentative tracks)
    prior_sigma_mm: float = 2.0       # 2-camera points are fused with the predicted position (0 = off) ...
    blob_sigma_px: float = 0.2        # ... weighted by these two uncertainties
    two_camera_residual_px: float = 0.3  # ... and only with at most this reprojection error
    two_camera_jump_mm: float = 6.0   # a 2-camera point continues a track only this close to its prediction
    triangulation: str = "dlt_lm"     # many views: dlt_lm | dlt | midpoint
    two_view: str = "dlt_lm"          # exactly two views: dlt_lm | hartley_sturm | midpoint | dlt
    lm_iterations: int = 1            # 1: one Gauss-Newton step from the DLT (at the optimum to 1e-3 mm); > 1: LM steps
    volume_margin_mm: float = 300.0   # points outside the rig volume + margin are rejected
    # tracking (docs/algorithms.md §5)
    search_2d_px: float = 4.0         # 2D fast path: search radius around the predicted blob
    search_3d_mm: float = 25.0        # 3D tracking: search radius around the predicted point
    search_scale: float = 3.0         # enlarged-region retry: radii times this factor
    correlation_radius_mm: float = 300.0  # neighbours whose motion predicts a new marker's
    max_gap_frames: int = 10          # predict across gaps up to this long, then end the track
    confirm_frames: int = 3           # a tentative (2-camera) track is published after this many
    max_speed_mm_per_frame: float = 80.0  # displacements above this are not one marker
    decision_lag_frames: int = 1      # a frame's identities are final this many frames later (0-3)
    relink_window_s: float = 0.5      # a lost marker is re-linked by its rigid group for this long
    glitch_mm: float = 60.0           # a new point this close to a just-lost track may be its one-frame spike
    rigid_tolerance_mm: float = 3.0   # a re-found marker's distances to its rigid group agree this well
    rigid_std_mm: float = 1.0         # pairs of markers whose distance varies less are one rigid group
    rigid_min_frames: int = 10        # ... after this many frames seen together
    label_prefix: str = "M"           # generated labels: M0001, M0002, ...
    # frame assembly
    deadline_periods: float = 2.0     # a frame is closed this many frame periods after its first packet
    dead_after_frames: int = 20       # a camera missing this many frames in a row is dead (not waited for)

    @classmethod
    def from_mapping(cls, raw: Mapping[str, Any] | None, source: str | None = None) -> TrackerConfig:
        """Validate ``raw`` (a rig's tracker section) and return the settings; raises ConfigError."""
        p = v.Problems()
        cfg = _parse(p, raw or {}, "tracker")
        p.raise_if_any(source)
        return cfg

    def with_overrides(self, **kw: Any) -> TrackerConfig:
        bad = [k for k in kw if k not in {f.name for f in fields(self)}]
        if bad:
            raise ConfigError(f"tracker: unknown setting(s) {', '.join(bad)}")
        return replace(self, **kw)


TRACKER_KEYS = tuple(f.name for f in fields(TrackerConfig))

_POSITIVE = ("two_camera_jump_mm", "two_camera_residual_px", "blob_sigma_px", "epipolar_px", "reprojection_px",
             "outlier_ratio", "outlier_floor_px", "search_2d_px", "search_3d_mm", "correlation_radius_mm",
             "max_speed_mm_per_frame", "deadline_periods", "relink_window_s", "glitch_mm", "rigid_tolerance_mm",
             "rigid_std_mm")


def _parse(p: v.Problems, raw: Mapping[str, Any], path: str) -> TrackerConfig:
    m = v.mapping(p, raw, path, TRACKER_KEYS)
    d = TrackerConfig()
    kw: dict[str, Any] = {}
    for name in _POSITIVE:
        kw[name] = v.number(p, m, name, path, getattr(d, name), minimum=0, exclusive_min=True)
    kw["min_roundness"] = v.number(p, m, "min_roundness", path, d.min_roundness, minimum=0, maximum=1)
    kw["prior_sigma_mm"] = v.number(p, m, "prior_sigma_mm", path, d.prior_sigma_mm, minimum=0)
    kw["volume_margin_mm"] = v.number(p, m, "volume_margin_mm", path, d.volume_margin_mm, minimum=0)
    kw["search_scale"] = v.number(p, m, "search_scale", path, d.search_scale, minimum=1)
    kw["min_cameras"] = v.number(p, m, "min_cameras", path, d.min_cameras, minimum=2, integer=True)
    kw["lm_iterations"] = v.number(p, m, "lm_iterations", path, d.lm_iterations, minimum=0, integer=True)
    kw["max_gap_frames"] = v.number(p, m, "max_gap_frames", path, d.max_gap_frames, minimum=0, integer=True)
    kw["confirm_frames"] = v.number(p, m, "confirm_frames", path, d.confirm_frames, minimum=1, integer=True)
    kw["decision_lag_frames"] = v.number(p, m, "decision_lag_frames", path, d.decision_lag_frames, minimum=0,
                                         maximum=3, integer=True)
    kw["rigid_min_frames"] = v.number(p, m, "rigid_min_frames", path, d.rigid_min_frames, minimum=2, integer=True)
    kw["dead_after_frames"] = v.number(p, m, "dead_after_frames", path, d.dead_after_frames, minimum=1,
                                       integer=True)
    kw["two_camera"] = v.boolean(p, m, "two_camera", path, d.two_camera)
    kw["leave_one_out"] = v.boolean(p, m, "leave_one_out", path, d.leave_one_out)
    kw["triangulation"] = v.string(p, m, "triangulation", path, d.triangulation, choices=MULTI_VIEW_METHODS)
    kw["two_view"] = v.string(p, m, "two_view", path, d.two_view, choices=TWO_VIEW_METHODS)
    kw["label_prefix"] = v.string(p, m, "label_prefix", path, d.label_prefix, pattern=r"[A-Za-z_][A-Za-z0-9_]*")
    return TrackerConfig(**kw)


def validate_tracker(p: v.Problems, raw: Mapping[str, Any], path: str) -> None:
    """Append every problem of a rig's ``tracker:`` mapping to ``p`` (paths under ``path``)."""
    _parse(p, raw, path)
