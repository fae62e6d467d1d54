"""3D points from their observations: triangulation with the configured methods and the
refinement that rejects outlier views.

:func:`triangulate_obs` triangulates (C, M) observations with the tracker's configured methods
(two-view and multi-view); :func:`refine` re-triangulates points from all their blobs and drops
the worst view while it exceeds the bounds (absolute, relative to the other views, and optionally
leave-one-out), returning a :class:`Refinement`.

Not here: which blobs belong together (track.correspondence), the formulas (track.triangulate).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from cagecap.core.cameras import CameraSet
from cagecap.track import kernels
from cagecap.track.config import TrackerConfig
from cagecap.track.frame_blobs import FrameBlobs, gather
from cagecap.track.triangulate import (
    constants_of,
    dlt_gn_errors,
    dlt_linear,
    refine_lm,
    refine_lm_errors,
    reprojection_errors,
)
from cagecap.track.two_view import hartley_sturm, midpoint_multi


def triangulate_obs(cams: CameraSet, cfg: TrackerConfig, x: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(C, M, 2) normalised, (C, M) mask -> (M, 3) mm with the configured methods.

    Points with exactly two views use ``cfg.two_view``; the others ``cfg.triangulation``."""
    M = mask.shape[1]
    X = np.full((M, 3), np.nan)
    if M == 0:
        return X
    n = mask.sum(axis=0)
    two = n == 2
    many = n > 2
    for sel, method in ((two, cfg.two_view), (many, cfg.triangulation)):
        if not sel.any():
            continue
        xs, ms = x[:, sel], mask[:, sel]
        if method == "hartley_sturm":
            X[sel] = _hartley_sturm_pairs(cams, xs, ms)
        elif method == "midpoint":
            X[sel] = midpoint_multi(cams.P, xs, ms)
        else:
            if method == "dlt_lm":  # LM reaches the same optimum from the cheaper linear start
                X[sel] = refine_lm(cams.P, cams.f, xs, ms, dlt_linear(cams.P, xs, ms, constants_of(cams)),
                                   cfg.lm_iterations)
            else:
                X[sel] = dlt_linear(cams.P, xs, ms, constants_of(cams))
    return X


def _hartley_sturm_pairs(cams: CameraSet, x: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Two-view points (exactly two True per column) -> (M, 3) mm, all camera pairs in one batch."""
    M = mask.shape[1]
    idx = np.argsort(~mask, axis=0, kind="stable")[:2]  # the two camera indices per point
    ci, cj = idx[0], idx[1]
    cols = np.arange(M)
    up = cams.to_pixels(x)
    y1, y2 = hartley_sturm(cams.F[ci, cj], up[ci, cols], up[cj, cols])
    xs = np.full_like(x, np.nan)
    xs[ci, cols] = (y1 - cams.c[ci]) / cams.f[ci]
    xs[cj, cols] = (y2 - cams.c[cj]) / cams.f[cj]
    return dlt_linear(cams.P, xs, mask, constants_of(cams))


def _screen_errors(cams: CameraSet, cfg: TrackerConfig, x: np.ndarray,
                   mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """:func:`screen` -> (M, 3) mm, the (C, M) px reprojection errors at them and the (M, 3, 3)
    Gauss-Newton normal matrices of the fit (None with LM iterations)."""
    consts = constants_of(cams)
    if cfg.lm_iterations <= 1:  # one Gauss-Newton step from the linear start
        X, err, JTJ = dlt_gn_errors(cams.P, cams.f, x, mask, normal=True, consts=consts)
        return X, err, JTJ
    X0 = dlt_linear(cams.P, x, mask, consts)
    X, err = refine_lm_errors(cams.P, cams.f, x, mask, X0, max(1, cfg.lm_iterations))
    return X, err, None


def screen(cams: CameraSet, cfg: TrackerConfig, x: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(C, M, 2), (C, M) -> (M, 3) mm: DLT + Gauss-Newton/LM, whatever the configured methods (the
    triangulation used to judge observations)."""
    consts = constants_of(cams)
    if cfg.lm_iterations <= 1:
        return dlt_gn_errors(cams.P, cams.f, x, mask, consts=consts)[0]
    return refine_lm(cams.P, cams.f, x, mask, dlt_linear(cams.P, x, mask, consts), max(1, cfg.lm_iterations))


def _leave_one_out(cams: CameraSet, cfg: TrackerConfig, x: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(C, S, 2), (C, S) -> (C, S) px: each view's error against the point triangulated without it (0 elsewhere)."""
    C, S = mask.shape
    out = np.zeros((C, S))
    for c in range(C):
        sub = np.flatnonzero(mask[c])
        if sub.size == 0:
            continue
        m = mask[:, sub].copy()
        m[c] = False
        Xc = screen(cams, cfg, x[:, sub], m)
        e = reprojection_errors(cams.P[c:c + 1], cams.f[c:c + 1], x[c:c + 1, sub], mask[c:c + 1, sub], Xc)[0]
        out[c, sub] = np.where(np.isfinite(e), e, 1e6)
    return out


@dataclass(frozen=True, eq=False)
class Refinement:
    """What :func:`refine_settled` gives for M points.

    ``X`` (M, 3) mm; ``obs`` (C, M) blob index per camera with outliers removed (-1; a whole column
    -1 where the point failed); ``residual`` (M,) RMS px (inf where it failed); ``settled`` (M,)
    bool: refining the result again would not change it (its last outlier test passed); ``normal``
    (M, 3, 3) J^T J px^2 / mm^2 of the final fits, or None when the configured methods do not end
    with that fit (for :func:`track.triangulate.prior_from_normal`)."""

    X: np.ndarray
    obs: np.ndarray
    residual: np.ndarray
    settled: np.ndarray
    normal: np.ndarray | None


def refine(cams: CameraSet, cfg: TrackerConfig, xn: list[np.ndarray] | FrameBlobs, obs: np.ndarray,
           final: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(C, M) observations -> X (M, 3) mm, obs with outliers removed (-1), residual (M,) RMS px.

    Triangulates from all observations, drops the worst one while it exceeds the bound (twice at
    most, never below two views) and re-triangulates those points; ``final`` applies the
    configured triangulation methods to the result.  Points left with an observation over the
    bound, or fewer than two, lose all observations (obs column all -1, residual inf).
    """
    r = refine_settled(cams, cfg, xn, obs, final)
    return r.X, r.obs, r.residual


def refine_with_normal(cams: CameraSet, cfg: TrackerConfig, xn: list[np.ndarray] | FrameBlobs,
                       obs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """:func:`refine` and the (M, 3, 3) Gauss-Newton normal matrices J^T J (px^2 / mm^2) of the
    final fits (None when the configured methods do not end with that fit), to add a prior with
    :func:`track.triangulate.prior_from_normal`."""
    r = refine_settled(cams, cfg, xn, obs, True)
    return r.X, r.obs, r.residual, r.normal


def final_is_screen(cfg: TrackerConfig) -> bool:
    """The final pass of :func:`refine` does nothing beyond its screening one (the defaults)."""
    return (not cfg.leave_one_out and cfg.two_view == "dlt_lm" and cfg.triangulation == "dlt_lm"
            and cfg.lm_iterations >= 1)


def _observed_errors(err: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(C, M) px errors, (C, M) mask -> errors where observed (inf where the fit failed), -1 elsewhere."""
    out = np.where(mask, err, -1.0)
    out[np.isnan(out)] = np.inf
    return out


def _outliers(cams: CameraSet, cfg: TrackerConfig, x: np.ndarray, mask: np.ndarray, err_f: np.ndarray,
              n: np.ndarray, final: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One outlier test -> (M,) worst view per point, its error, (M,) bool "drop the worst view".

    A view is an outlier above the absolute bound or above ``outlier_ratio`` times the other views'
    RMS (a merged or wrong blob stands out against them), never below three views.  The
    least-squares fit spreads one bad view over all, so with ``leave_one_out`` (final pass only)
    each view of a point whose worst error is above the floor is judged against the fit without it."""
    M = err_f.shape[1]
    worst = err_f.argmax(axis=0)
    w = err_f[worst, np.arange(M)]
    e2 = np.minimum(err_f, 1e6)
    e2 *= e2
    e2[~mask] = 0.0
    with np.errstate(invalid="ignore", divide="ignore"):
        rest = np.sqrt((e2.sum(axis=0) - w * w) / np.maximum(n - 1, 1))
    rel = np.maximum(cfg.outlier_floor_px, cfg.outlier_ratio * rest)
    bad = ((w > cfg.reprojection_px) | (w > rel)) & (n > 2)
    if final and cfg.leave_one_out:
        sus = np.flatnonzero(~bad & (n > 3) & (w > cfg.outlier_floor_px))
        if sus.size:
            loo = _leave_one_out(cams, cfg, x[:, sus], mask[:, sus])
            lw = np.argmax(loo, axis=0)
            lv = loo[lw, np.arange(sus.size)]
            srt = np.sort(loo, axis=0)
            second = srt[-2] if srt.shape[0] >= 2 else np.zeros(sus.size)
            hit = (lv > cfg.reprojection_px) | (lv > np.maximum(2 * cfg.outlier_floor_px,
                                                                  cfg.outlier_ratio * second))
            bad[sus[hit]] = True
            worst[sus[hit]] = lw[hit]
    return worst, w, bad


def refine_settled(cams: CameraSet, cfg: TrackerConfig, xn: list[np.ndarray] | FrameBlobs,
                   obs: np.ndarray, final: bool = True) -> Refinement:
    """:func:`refine` with the ``settled`` flags and the normal matrices (a :class:`Refinement`).

    Up to two rounds: test every point's worst view (:func:`_outliers`), drop it where it fails and
    re-screen those points only.  Points still bad after the second round are not settled.  The
    final pass then applies the configured methods where they differ from the screening fit.
    With the default methods and the compiled kernels loaded, one compiled call does all of it
    point by point (the rounds treat each point on its own)."""
    if kernels.ready() and isinstance(xn, FrameBlobs) and final_is_screen(cfg) and cfg.lm_iterations == 1:
        return Refinement(*kernels.refine_points(cams, cfg, xn.xn_flat, xn.offs, obs))
    obs = obs.copy()
    M = obs.shape[1]
    settled = np.ones(M, bool)
    x, mask = gather(xn, obs)
    X, err, normal = _screen_errors(cams, cfg, x, mask)
    n = np.add.reduce(mask.view(np.uint8), axis=0, dtype=np.int64)
    err_f = _observed_errors(err, mask)
    changed = False
    w = np.zeros(M)
    for rnd in range(2):
        if M == 0:
            break
        worst, w, bad = _outliers(cams, cfg, x, mask, err_f, n, final)
        if not np.count_nonzero(bad):
            break
        if rnd == 1:
            settled = ~bad  # re-screened but not tested again
        sub = np.flatnonzero(bad)
        mask[worst[bad], sub] = False
        obs[worst[bad], sub] = -1
        n[sub] -= 1
        X[sub], err_s, normal_sub = _screen_errors(cams, cfg, x[:, sub], mask[:, sub])
        if normal is not None and normal_sub is not None:
            normal[sub] = normal_sub
        err_f[:, sub] = _observed_errors(err_s, mask[:, sub])
        changed = True
    if final and M:
        redo = np.zeros(M, bool)
        if cfg.two_view != "dlt_lm":
            redo |= n == 2
        if cfg.triangulation != "dlt_lm" or cfg.lm_iterations < 1:
            redo |= n > 2
        if np.count_nonzero(redo):
            X[redo] = triangulate_obs(cams, cfg, x[:, redo], mask[:, redo])
            e = reprojection_errors(cams.P, cams.f, x[:, redo], mask[:, redo], X[redo])
            err_f[:, redo] = _observed_errors(e, mask[:, redo])
            normal = None
            changed = True
    err = np.maximum(err_f, 0.0)  # 0 where not observed
    with np.errstate(invalid="ignore", divide="ignore"):
        res = np.sqrt((err * err).sum(axis=0) / n)
    wmax = err.max(axis=0, initial=0.0) if changed or M == 0 else np.maximum(w, 0.0)
    bad = (n < 2) | (wmax > cfg.reprojection_px) | ~np.isfinite(res)
    obs[:, bad] = -1
    res[bad] = np.inf
    return Refinement(X, obs, res, settled, normal)
