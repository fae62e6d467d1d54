"""The tracker step's compiled kernels: loading them off the hot path, and calling them.

The step's stages (undistortion, the 2D fast path, the refinement of points) are each a few tens
of numpy calls on arrays of tens of rows, where the per-call overhead is most of the time; their
compiled twins (track.jit_kernels, numba) do the same arithmetic in one call each.  Importing numba
and reading the compiled kernels from its disk cache costs about 1 s of CPU, so nothing here
compiles on a frame: :func:`start` loads them in a background thread (the live tracker calls it
after LOAD_AFTER_FRAMES frames) and every stage keeps its numpy path, which gives the same results
to rounding, until :func:`ready`.  A replay of at least LOAD_AFTER_FRAMES frames waits for the load
once (:func:`wait`) before its first frame, so that every frame of a replay takes the same path and
two replays give the same outputs.

CAGECAP_TRACK_KERNELS=0 disables them (the numpy path only).  The kernels are cached on disk next
to track/jit_kernels.py (or in numba's user cache when that folder is not writable); when that cache
is missing (a new install), a child process compiles them first, so that the compiler never holds
the tracker's GIL.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from cagecap.core.jit import KernelLoader

DISABLE_ENV = "CAGECAP_TRACK_KERNELS"  # "0": never use the compiled kernels
# Loading costs about 1 s of CPU (a first compile tens of seconds): the live tracker starts it once it
# has run this many frames (5 s at 100 Hz), a replay when it has this many to do, so short runs
# (tests, a CLI over a few frames) never pay it.
LOAD_AFTER_FRAMES = 500
MAX_ITER = 100  # undistortion iterations at most (core.geometry.UNDISTORT_MAX_ITER)

_jk: Any = None  # the track.jit_kernels module once loaded
_js: Any = None  # the track.jit_state module (the tracker's bookkeeping) once loaded
_jr: Any = None  # the track.jit_rows module (markers.csv rows, track.outputs) once loaded


def _build(numba: Any) -> None:
    """Compile or read the cache (a missing cache is compiled in a child process first), run once, install."""
    global _jk, _js, _jr
    from cagecap.track import jit_kernels, jit_rows, jit_state

    _warm_up(jit_kernels)
    _warm_up_state(jit_state)
    z = np.zeros(1, np.int64)
    # the labels as track.outputs passes them: a read-only view of their bytes (another type to numba)
    jit_rows.csv_rows(0, np.frombuffer(b"a", np.uint8), np.array([0, 1], np.int64), np.zeros((1, 3)), np.zeros(1), z, z,
                      np.empty(200, np.uint8))
    jit_rows.trc_cells(np.zeros((1, 3)), np.empty(63, np.uint8), np.empty(1, np.int64))
    jit_rows.select_rows(z, np.zeros((1, 3)), np.zeros(1), np.zeros((2, 1), np.bool_), np.zeros(1, np.uint8), 1, 64, 7)
    _jk, _js, _jr = jit_kernels, jit_state, jit_rows


# start(): in a background thread (the numpy path serves until ready()); load(): in this thread, or
# wait for the load under way; wait(timeout_s): for a load under way only
LOADER = KernelLoader("track", DISABLE_ENV, _build, module=__name__,
                      cached_sources=[Path(__file__).resolve().parent / f"{m}.py"
                                      for m in ("jit_kernels", "jit_state", "jit_rows")])
ready, start, load, wait = LOADER.ready, LOADER.start, LOADER.load, LOADER.wait


@dataclass(frozen=True, eq=False)
class CameraArrays:
    """A camera group's arrays as the kernels take them (contiguous float64): P (C, 3, 4), f, c (C, 2)
    px, skew (C,), radial k1, k2, k3 (C,) and ``radial`` (False: a lens model with other terms, which
    the undistortion kernel does not handle)."""

    P: np.ndarray
    f: np.ndarray
    c: np.ndarray
    skew: np.ndarray
    k: np.ndarray  # (3, C)
    skewed: bool
    radial: bool


_ARRAYS: weakref.WeakKeyDictionary[Any, CameraArrays] = weakref.WeakKeyDictionary()


def arrays_of(cams: Any) -> CameraArrays:
    """The :class:`CameraArrays` of a core.cameras.CameraSet, made on first use."""
    a = _ARRAYS.get(cams)
    if a is None:
        C = cams.n
        d12 = cams.d12 if cams.d12 is not None else np.zeros((C, 12))
        used = np.flatnonzero((d12 != 0).any(axis=0))
        skew = cams.skew if cams.skew is not None else np.zeros(C)
        a = _ARRAYS[cams] = CameraArrays(
            P=np.ascontiguousarray(cams.P, np.float64), f=np.ascontiguousarray(cams.f, np.float64),
            c=np.ascontiguousarray(cams.c, np.float64), skew=np.ascontiguousarray(skew, np.float64),
            k=np.ascontiguousarray(d12[:, [0, 1, 4]].T, np.float64), skewed=bool(np.any(skew != 0)),
            radial=cams.d12 is not None and cams.skew is not None and bool(np.isin(used, (0, 1, 4)).all()))
    return a


def frame_px(cams: Any, flat: np.ndarray, offs: np.ndarray, eps: float) -> tuple[np.ndarray, ...] | None:
    """(n, 2) raw px, (C + 1,) offsets -> (n + 1, 2) normalised, (n + 1, 2) undistorted px (NaN row at
    n), (n,) camera, (n,) slot; None where the lens model is not radial (the numpy path)."""
    a = arrays_of(cams)
    if not a.radial:
        return None
    n = flat.shape[0]
    xf, uf = np.empty((n + 1, 2)), np.empty((n + 1, 2))
    cam, slot = np.empty(n, np.int64), np.empty(n, np.int64)
    _jk.frame_px(np.ascontiguousarray(flat, np.float64), offs, a.f, a.c, a.skew, a.k[0], a.k[1], a.k[2],
                 a.skewed, eps, MAX_ITER, xf, uf, cam, slot)
    return xf, uf, cam, slot


def refine_points(cams: Any, cfg: Any, xf: np.ndarray, offs: np.ndarray,
                  obs: np.ndarray) -> tuple[np.ndarray, ...]:
    """(n + 1, 2) normalised rows, (C + 1,) offsets, (C, M) blob indices -> X (M, 3) mm, obs (C, M)
    without outliers, residual (M,) px, settled (M,), normal (M, 3, 3) (track.reconstruct.refine_settled
    with the default methods)."""
    a = arrays_of(cams)
    C, M = obs.shape
    X, res, settled = np.empty((M, 3)), np.empty(M), np.empty(M, bool)
    out, normal = np.empty((C, M), np.int64), np.empty((M, 3, 3))
    _jk.refine_points(xf, offs, np.ascontiguousarray(obs, np.int64), a.P, a.f, float(cfg.reprojection_px),
                      float(cfg.outlier_ratio), float(cfg.outlier_floor_px), X, out, res, settled, normal)
    return X, out, res, settled, normal


def fast_regions(cams: Any, cfg: Any, pred: np.ndarray, own: np.ndarray, hist2: np.ndarray,
                 missing: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """track.fast_path.fast_regions: -> (C, T, 2) px (NaN: not looked for), (T,) radii px."""
    a = arrays_of(cams)
    T = pred.shape[0]
    q, radius = np.empty((cams.n, T, 2)), np.empty(T)
    _jk.fast_regions(np.ascontiguousarray(pred, np.float64), np.ascontiguousarray(hist2, np.float64),
                     np.ascontiguousarray(missing, np.int64), np.ascontiguousarray(own, np.bool_), a.P, a.f, a.c,
                     float(cfg.search_2d_px), float(cfg.search_scale), q, radius)
    return q, radius


def fast_match(q: np.ndarray, radius: np.ndarray, up: np.ndarray, offs: np.ndarray, n_blobs: int,
               max_candidates: int) -> np.ndarray:
    """track.fast_path.fast_path's assignment: (C, T, 2) px, (T,) radii, (n + 1, 2) undistorted px of
    the blobs, (C + 1,) offsets -> (C, T) blob index per camera (-1 none)."""
    C, T = q.shape[:2]
    obs = np.empty((C, T), np.int64)
    _jk.fast_match(np.ascontiguousarray(q, np.float64), np.ascontiguousarray(radius, np.float64),
                   np.ascontiguousarray(up, np.float64), offs, n_blobs, max_candidates, obs)
    return obs


def drop_doubtful(bad: np.ndarray, obs: np.ndarray, offs: np.ndarray) -> np.ndarray:
    """track.fast_path.drop_doubtful: (n + 1,) doubtful blobs, (C, T) -> (C, T)."""
    out = np.empty_like(obs)
    _jk.drop_doubtful(bad, np.ascontiguousarray(obs, np.int64), offs, bad.size, out)
    return out


def far_from(q: np.ndarray, pts: np.ndarray, limit: float) -> np.ndarray:
    """(K, 2), (B, 2) px (B >= 1) -> (K,) bool: no point of ``pts`` within ``limit`` px."""
    out = np.empty(q.shape[0], bool)
    _jk.far_from(np.ascontiguousarray(q, np.float64), np.ascontiguousarray(pts, np.float64), float(limit), out)
    return out


def on_tracks(cams: Any, fb: Any, fresh: np.ndarray, X: np.ndarray, limit: float) -> np.ndarray:
    """track.fast_path.not_on_linked: (n,) fresh blobs, (L, 3) linked tracks mm -> the fresh blobs
    farther than ``limit`` px from every track's projection in their camera."""
    a = arrays_of(cams)
    out = fresh.copy()
    _jk.on_tracks(np.flatnonzero(fresh), fb.cam, fb.up_flat, np.ascontiguousarray(X, np.float64), a.P, a.f, a.c,
                  float(limit), out)
    return out


def prior_from_normal(JTJ: np.ndarray, X0: np.ndarray, prior: np.ndarray, w: float) -> np.ndarray:
    """track.triangulate.prior_from_normal: (N, 3, 3), (N, 3), (N, 3) mm -> (N, 3) mm."""
    out = np.empty_like(X0)
    _jk.prior_from_normal(np.ascontiguousarray(JTJ, np.float64), np.ascontiguousarray(X0, np.float64),
                          np.ascontiguousarray(prior, np.float64), float(w), out)
    return out


def epipolar_pairs(cams: Any, fb: Any, sel: np.ndarray, eps_px: float,
                   fresh: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """track.correspondence._pair_candidates: (N,) available blob indices (flat), (N,) fresh or None
    (every pair) -> (E,) cam_a, blob_a, cam_b, blob_b."""
    N = sel.size
    out = np.empty((N * (N - 1) // 2, 4), np.int64)
    use = fresh is not None
    E = _jk.epipolar_pairs(sel, fb.cam, fb.slot, fb.up_flat, np.ascontiguousarray(cams.F, np.float64),
                           float(eps_px), fresh if use else np.zeros(N, bool), use, out)
    return out[:E, 0].copy(), out[:E, 1].copy(), out[:E, 2].copy(), out[:E, 3].copy()


def join_views(cams: Any, fb: Any, avail: np.ndarray, X: np.ndarray, obs: np.ndarray,
               radius_px: float) -> np.ndarray:
    """track.correspondence._join: (M, 3) mm, (C, M) -> (C, M) with the nearest available blobs joined."""
    a = arrays_of(cams)
    out = np.empty(obs.shape, np.int64)  # C order always: the signature warmed up (obs may come in F order)
    _jk.join_views(np.ascontiguousarray(X, np.float64), np.ascontiguousarray(obs, np.int64),
                   np.ascontiguousarray(avail, np.bool_), fb.up_flat, fb.offs, a.P, a.f, a.c, float(radius_px), out)
    return out


def seed_points(cams: Any, fb: Any, ca: np.ndarray, ba: np.ndarray, cb: np.ndarray, bb: np.ndarray) -> np.ndarray:
    """track.correspondence.reconstruct's two-view seeds: (E,) cameras and blobs of the pairs -> (E, 3) mm,
    each pair's linear DLT (track.triangulate.dlt_linear of the two views)."""
    a = arrays_of(cams)
    X = np.empty((ca.size, 3))
    _jk.seed_points(np.ascontiguousarray(ca, np.int64), np.ascontiguousarray(ba, np.int64),
                    np.ascontiguousarray(cb, np.int64), np.ascontiguousarray(bb, np.int64), fb.xn_flat, fb.offs, a.P, X)
    return X


def select_points(obs: np.ndarray, res: np.ndarray, offs: np.ndarray, min_support: int) -> np.ndarray:
    """track.correspondence._select: (C, K) observations (the blobs the winners take are removed from the
    others in place, as there), (K,) residuals, (C + 1,) offsets -> the indices of the points chosen."""
    # C order always (the signature warmed up): the search's obs come in F order after its column selections
    o = obs if obs.dtype == np.int64 and obs.flags.c_contiguous and obs.flags.writeable else np.ascontiguousarray(
        obs, np.int64)
    out = np.empty(obs.shape[1], np.int64)
    n = _jk.select_points(o, np.ascontiguousarray(res, np.float64), np.ascontiguousarray(offs, np.int64),
                          int(min_support), out)
    if o is not obs:
        obs[...] = o
    return out[:n]


def _warm_up(jk: Any) -> None:
    """One call of each kernel with the argument types the tracker passes, so that no frame waits
    for the compiler (or the disk cache)."""
    C, T, n = 2, 2, 4
    P = np.zeros((C, 3, 4))
    P[:, 0, 0] = P[:, 1, 1] = P[:, 2, 2] = 1.0
    P[:, 2, 3] = 1000.0
    f, c = np.full((C, 2), 1000.0), np.zeros((C, 2))
    offs = np.array([0, 2, 4], np.int64)
    flat = np.zeros((n, 2))
    xf, uf = np.empty((n + 1, 2)), np.empty((n + 1, 2))
    cam, slot = np.empty(n, np.int64), np.empty(n, np.int64)
    z = np.zeros(C)
    jk.frame_px(flat, offs, f, c, z, z, z, z, False, 1e-12, MAX_ITER, xf, uf, cam, slot)
    obs = np.zeros((C, T), np.int64)
    jk.refine_points(xf, offs, obs, P, f, 1.0, 4.0, 0.3, np.empty((T, 3)), np.empty((C, T), np.int64),
                     np.empty(T), np.empty(T, bool), np.empty((T, 3, 3)))
    q, radius = np.empty((C, T, 2)), np.empty(T)
    jk.fast_regions(np.zeros((T, 3)), np.zeros((T, C, 3, 2)), np.zeros(T, np.int64), np.ones(T, np.bool_),
                    P, f, c, 4.0, 2.0, q, radius)
    jk.fast_match(q, radius, uf, offs, n, 4, obs)
    jk.drop_doubtful(np.zeros(n + 1, bool), obs, offs, n + 1, obs.copy())
    jk.far_from(flat, flat, 0.5, np.empty(n, bool))
    jk.on_tracks(np.arange(n), cam, uf, np.zeros((T, 3)), P, f, c, 2.0, np.ones(n, bool))
    jk.prior_from_normal(np.ones((T, 3, 3)), np.zeros((T, 3)), np.zeros((T, 3)), 1.0, np.empty((T, 3)))
    jk.epipolar_pairs(np.arange(n), cam, slot, uf, np.zeros((C, C, 3, 3)), 1.0, np.ones(n, bool), True,
                      np.empty((n * n, 4), np.int64))
    jk.join_views(np.zeros((T, 3)), obs, np.ones(n, np.bool_), uf, offs, P, f, c, 1.0, obs.copy())
    jk.select_points(obs.copy(), np.zeros(T), offs, 2, np.empty(T, np.int64))
    e = np.zeros(1, np.int64)
    jk.seed_points(e, e, e + 1, e, xf, offs, P, np.empty((1, 3)))


# ------------------------------------------------------------------------------ the tracker's bookkeeping
def rows() -> Any:
    """The track.jit_rows kernels (call only when :func:`ready`): markers.csv rows (track.outputs)."""
    return _jr


def state() -> Any:
    """The track.jit_state kernels (call only when :func:`ready`): Tracker calls them on its own arrays."""
    return _js


def _warm_up_state(js: Any) -> None:
    """track.jit_state's kernels once, with the argument types the tracker passes."""
    C, T, n = 2, 2, 4
    hist, hist2 = np.zeros((T, 3, 3)), np.zeros((T, C, 3, 2))
    i, b, x = np.zeros(T, np.int64), np.ones(T, np.bool_), np.zeros(T)
    v3 = np.zeros((T, 3))
    obs, offs, up = np.zeros((C, T), np.int64), np.array([0, 2, 4], np.int64), np.zeros((n + 1, 2))
    js.predict(hist, i, v3, b, 300.0, 25.0, 2.0, 2, False, np.empty((T, 3)), np.empty(T, np.bool_), np.empty(T),
               np.empty((T, 3)))
    js.link_gates(v3, obs, x, v3, x, i, b, x, np.zeros(3), np.ones(3), True, 6.0, 1.0, True, 4.0, 2.0,
                  np.empty(T, np.bool_), np.empty(T, np.int64), np.empty(T, np.bool_))
    js.advance(hist, hist2, v3.copy(), b.copy(), v3.copy(), i.copy(), i.copy(), b.copy(), i, x.copy(), b, v3, obs,
               up, offs, n, v3, b, 10, 8.0, 4.0, 2.0, np.empty(T, np.bool_), np.empty(T, np.bool_),
               np.empty(T, np.bool_))
    js.frame_out(b, hist, x, obs, b, np.zeros((C, 4)), np.ones(C), T, 2, 1, 4, np.empty((T, 3)), np.empty(T),
                 np.empty(T), np.empty((C, T), np.bool_), np.empty(T, np.uint8), np.empty(T, np.int64))
