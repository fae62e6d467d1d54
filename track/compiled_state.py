"""The Tracker's bookkeeping stages by the compiled kernels (track.jit_state), called when
track.kernels is ready: each fills fresh arrays (or the tracker's own, in place) with what the numpy
code in track.tracking computes, in one call.

Not here: the kernels themselves (track.jit_state), deciding which path runs (track.tracking).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from cagecap.core.wire import MARKER_NEW, MARKER_PREDICTED, MARKER_TWO_CAMERA
from cagecap.track import kernels
from cagecap.track.frame_blobs import FrameBlobs

if TYPE_CHECKING:
    from cagecap.track.tracking import Tracker


def predict(trk: Tracker, fast_frames: int) -> tuple[np.ndarray, ...]:
    """Tracker._prepare's predictions -> (T, 3) mm, (T,) own motion known, (T,) 3D gates mm, (T, 3) the
    2D fast path's predictions (NaN: tracks missing longer than ``fast_frames``, or without motion)."""
    cfg, T = trk.cfg, trk.n_tracks
    pred, own, limit, fast = np.empty((T, 3)), np.empty(T, bool), np.empty(T), np.empty((T, 3))
    kernels.state().predict(trk.hist, trk.missing, trk.vel, trk.vel_ok, float(cfg.correlation_radius_mm),
                            float(cfg.search_3d_mm), float(cfg.search_scale), fast_frames, cfg.min_cameras < 3,
                            pred, own, limit, fast)
    return pred, own, limit, fast


def gates(trk: Tracker, X: np.ndarray, obs: np.ndarray, res: np.ndarray, pred: np.ndarray, limit: np.ndarray,
          own: np.ndarray, check_mm: float, check_share: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step 1's gates of the fast path's (T, 3) points mm, (C, T) views, (T,) px residuals -> (T,) linked,
    (T,) views, the rows whose rigid group must agree."""
    cfg, T = trk.cfg, trk.n_tracks
    vol = trk.cams.volume
    lo, hi = (np.zeros(3), np.zeros(3)) if vol is None else (np.asarray(vol[0], float), np.asarray(vol[1], float))
    linked, support, check = np.empty(T, bool), np.empty(T, np.int64), np.empty(T, bool)
    kernels.state().link_gates(X, np.ascontiguousarray(obs), res, pred, limit, trk.missing, own, trk.err, lo, hi,
                               vol is not None, float(cfg.two_camera_jump_mm), float(cfg.two_camera_residual_px),
                               bool(cfg.two_camera), check_mm, check_share, linked, support, check)
    return linked, support, np.flatnonzero(check)


def advance(trk: Tracker, X: np.ndarray, obs: np.ndarray, linked: np.ndarray, fb: FrameBlobs, pred: np.ndarray,
            own: np.ndarray, clean_mm: float, check_mm: float, check_share: float) -> tuple[np.ndarray, np.ndarray]:
    """The tracker's arrays one frame on, in place (its ``off`` too) -> (T,) clean, (T,) keep."""
    T = trk.n_tracks
    clean, keep = np.empty(T, bool), np.empty(T, bool)
    kernels.state().advance(trk.hist, trk.hist2, trk.vel, trk.vel_ok, trk.last_X, trk.missing, trk.age,
                            trk.confirmed, trk.need, trk.err, linked, X, np.ascontiguousarray(obs), fb.up_flat,
                            fb.offs, fb.n, pred, own, trk.cfg.max_gap_frames, clean_mm, check_mm, check_share,
                            clean, trk.off, keep)
    return clean, keep


def output(trk: Tracker, show: np.ndarray, old: int, depth: np.ndarray, f_mean: np.ndarray) -> tuple[np.ndarray, ...]:
    """The published markers (tracks with ``show``; ``old``: the first new track's row), with the cameras'
    (C, 4) depth rows and (C,) mean focal lengths px -> ids (K,), X (K, 3) mm, residual (K,) px and mm,
    cameras (C, K), flags (K,)."""
    T, C = trk.n_tracks, trk.cams.n
    X, res, res_mm = np.empty((T, 3)), np.empty(T), np.empty(T)
    cm, flags, rows = np.empty((C, T), bool), np.empty(T, np.uint8), np.empty(T, np.int64)
    K = kernels.state().frame_out(show, trk.hist, trk._res, np.ascontiguousarray(trk._obs), trk._linked, depth,
                                  f_mean, old, MARKER_TWO_CAMERA, MARKER_PREDICTED, MARKER_NEW, X, res, res_mm,
                                  cm, flags, rows)
    return trk.ids[rows[:K]], X[:K], res[:K], res_mm[:K], cm[:, :K], flags[:K]
