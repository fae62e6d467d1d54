"""The tracker's own bookkeeping per frame, compiled (numba): the stages of track.tracking around the
reconstruction, each a few tens of numpy calls on arrays of one row per track, in one call each.

Imported only by track.kernels once it loads the compiled kernels (as track.jit_kernels): no other
module imports this one.  Each kernel does the arithmetic of its numpy twin in track.tracking, row by
row; tests/track/test_state_kernels.py checks both on generated takes (the same ids, flags and
cameras every frame, positions to 1e-6 mm).

- :func:`predict`: the tracks' 3D predictions, "own motion known", the 3D link gates and the points
  the 2D fast path looks for (Tracker._prepare with track.ptv.predict);
- :func:`link_gates`: which fast-path links stand before the identity checks, and which of them
  need one (the gates at the start of Tracker.step);
- :func:`advance`: the state moved on by one frame (Tracker._update: the windows, velocities, gap
  counters, the running prediction error and the points the rigid groups learn from);
- :func:`frame_out`: the published markers of the frame (Tracker._births_and_output's output).
"""

from __future__ import annotations

import math

import numba
import numpy as np

_jit = numba.njit(cache=True, nogil=True, error_model="numpy")  # x / 0 -> inf or NaN, as numpy


@_jit
def predict(hist, missing, vel, vel_ok, radius, search_mm, scale, fast_frames, two_cam,
            pred, own, limit, fast):  # pragma: no cover
    """(T, 3, 3) windows mm, (T,) frames missing, (T, 3) velocity mm/frame, (T,) velocity measured ->
    fills (T, 3) predicted mm, (T,) own motion known now, (T,) 3D gates mm, (T, 3) the fast path's
    predictions (NaN: not looked for in 2D).  Tracks without a displacement of their own take the mean
    displacement of the tracks within ``radius`` mm that have one (track.ptv.predict); across a gap,
    and just after one, constant velocity from the last measurement."""
    T = hist.shape[0]
    known = np.zeros(T, np.bool_)
    for t in range(T):
        p1x, p2x = hist[t, 1, 0], hist[t, 2, 0]
        known[t] = not math.isnan(p2x + (p2x - p1x))
        for d in range(3):
            p0, p1, p2 = hist[t, 0, d], hist[t, 1, d], hist[t, 2, d]
            v = p2 - p1
            ca = p2 + (v + (v - (p1 - p0)))
            pred[t, d] = p2 + v if math.isnan(ca) else ca
    for t in range(T):
        if known[t] or not (math.isfinite(hist[t, 2, 0]) and math.isfinite(hist[t, 2, 1])
                            and math.isfinite(hist[t, 2, 2])):
            continue
        # the mean displacement of the correlated neighbours (sum in row order, as the matrix product)
        n = 0
        sx = sy = sz = 0.0
        if radius > 0:
            for k in range(T):
                if not known[k]:
                    continue
                dx = hist[t, 2, 0] - hist[k, 2, 0]
                dy = hist[t, 2, 1] - hist[k, 2, 1]
                dz = hist[t, 2, 2] - hist[k, 2, 2]
                if math.sqrt(dx * dx + dy * dy + dz * dz) <= radius:
                    n += 1
                    sx += hist[k, 2, 0] - hist[k, 1, 0]
                    sy += hist[k, 2, 1] - hist[k, 1, 1]
                    sz += hist[k, 2, 2] - hist[k, 1, 2]
        if n > 0:
            pred[t, 0] = hist[t, 2, 0] + sx / n
            pred[t, 1] = hist[t, 2, 1] + sy / n
            pred[t, 2] = hist[t, 2, 2] + sz / n
        else:
            for d in range(3):
                pred[t, d] = hist[t, 2, d] + 0.0
    for t in range(T):
        if missing[t] > 0 or (not known[t] and vel_ok[t]):
            for d in range(3):
                pred[t, d] = hist[t, 2, d] + vel[t, d]
        own[t] = known[t] and missing[t] == 0
        if own[t]:
            limit[t] = search_mm * 1.0
        elif missing[t] > 0:
            limit[t] = search_mm * (1.0 + 0.25 * missing[t])
        else:
            limit[t] = search_mm * scale
        look = missing[t] <= fast_frames and (own[t] or vel_ok[t] or two_cam)
        for d in range(3):
            fast[t, d] = pred[t, d] if look else np.nan


@_jit
def link_gates(X, obs, res, pred, limit, missing, own, err, lo, hi, has_volume, two_jump, two_res, two_camera,
               check_mm, check_share, linked, support, check):  # pragma: no cover
    """The fast path's points (T, 3) mm, (C, T) views, (T,) px residuals against (T, 3) predictions and
    (T,) gates -> fills (T,) linked, (T,) views, (T,) "the rigid group must agree" (found again after a
    gap, or farther off the prediction than max(``check_mm``, ``check_share`` x the track's usual error
    ``err``)); only points of >= 3 views are checked (two views' depth is too loose)."""
    C, T = obs.shape
    for t in range(T):
        s = 0
        for c in range(C):
            if obs[c, t] >= 0:
                s += 1
        support[t] = s
        dx, dy, dz = X[t, 0] - pred[t, 0], X[t, 1] - pred[t, 1], X[t, 2] - pred[t, 2]
        jump = math.sqrt(dx * dx + dy * dy + dz * dz)
        ok = s >= 2 and jump <= limit[t]
        if ok:
            if has_volume:
                for d in range(3):
                    if not (X[t, d] >= lo[d] and X[t, d] <= hi[d]):
                        ok = False
            elif not (math.isfinite(X[t, 0]) and math.isfinite(X[t, 1]) and math.isfinite(X[t, 2])):
                ok = False
        if ok and s < 3:
            ok = jump <= two_jump and res[t] <= two_res and two_camera and (own[t] or missing[t] > 0)
        linked[t] = ok
        check[t] = ok and s >= 3 and (missing[t] > 0 or not (jump <= max(check_mm, check_share * err[t])))


@_jit
def advance(hist, hist2, vel, vel_ok, last_X, missing, age, confirmed, need, err, linked, X, obs, up, offs,
            n_blobs, pred, own, max_gap, clean_mm, check_mm, check_share, clean, off, keep):  # pragma: no cover
    """The state one frame on, in place: (T, 3, 3) and (T, C, 3, 2) windows rolled (linked tracks at
    their point ``X`` (T, 3) mm and blobs ``obs`` (C, T) of the undistorted px rows ``up`` (n + 1, 2),
    the others at their coasting prediction; a window restarts after a gap), velocities, last measured
    positions, gap counters, measured frames, confirmation, and the running prediction error of the
    clean points.  Fills (T,) ``clean``: linked on its own prediction ``pred`` (T, 3) within
    ``clean_mm`` with >= 3 views (what the rigid groups learn from), (T,) ``off``: linked farther from
    its prediction than max(``check_mm``, ``check_share`` x its usual error) and (T,) ``keep``: published
    or waiting still (the tracks past the predicted gap go, unless the caller keeps them for a re-link)."""
    C, T = obs.shape
    for t in range(T):
        m = missing[t]
        lk = linked[t]
        fresh = lk and m == 0
        s = 0
        for c in range(C):
            if obs[c, t] >= 0:
                s += 1
        dx, dy, dz = X[t, 0] - pred[t, 0], X[t, 1] - pred[t, 1], X[t, 2] - pred[t, 2]
        jump = math.sqrt(dx * dx + dy * dy + dz * dz)
        cl = lk and own[t] and s >= 3 and jump <= clean_mm
        clean[t] = cl
        off[t] = lk and not (jump <= max(check_mm, check_share * err[t]))
        if cl:
            err[t] = 0.9 * err[t] + 0.1 * jump
        for d in range(3):
            if lk:
                new = X[t, d]
            elif m < max_gap:
                new = hist[t, 2, d] + vel[t, d]
            else:
                new = hist[t, 2, d] + 0.0
            v = X[t, d] - hist[t, 2, d] if fresh else vel[t, d]
            vel[t, d] = v if math.isfinite(v) else 0.0
            if lk and m > 0:  # the window restarts after a gap (predicted positions are not data)
                hist[t, 0, d] = np.nan
                hist[t, 1, d] = np.nan
            else:
                hist[t, 0, d] = hist[t, 1, d]
                hist[t, 1, d] = hist[t, 2, d]
            hist[t, 2, d] = new
            if lk:
                last_X[t, d] = X[t, d]
        for c in range(C):
            row = offs[c] + obs[c, t] if obs[c, t] >= 0 else n_blobs
            for d in range(2):
                hist2[t, c, 0, d] = hist2[t, c, 1, d]
                hist2[t, c, 1, d] = hist2[t, c, 2, d]
                hist2[t, c, 2, d] = up[row, d]
        vel_ok[t] = vel_ok[t] or fresh
        missing[t] = 0 if lk else m + 1
        if lk:
            age[t] += 1
        confirmed[t] = confirmed[t] or age[t] >= need[t]
        keep[t] = missing[t] <= max_gap and (confirmed[t] or lk)


@_jit
def frame_out(show, hist, res, obs, linked, depth, f_mean, old, two_flag, predicted_flag, new_flag,
              X, res_px, res_mm, cameras, flags, rows):  # pragma: no cover
    """The published markers (rows with ``show``) of the tracks' (T, 3, 3) windows, (T,) px residuals
    and (C, T) views: fills X (K, 3) mm, residual px and mm (-1 predicted), cameras (C, K), flags (K,),
    rows (K,) track rows (``old``: the first new track's row); -> K.  The residual in mm is the px
    residual times the mean depth / focal length over the marker's cameras (``depth`` (C, 4) the
    projection matrices' third rows)."""
    C, T = obs.shape
    K = 0
    for t in range(T):
        if not show[t]:
            continue
        rows[K] = t
        lk = linked[t]
        n = 0
        for c in range(C):
            if obs[c, t] >= 0:
                n += 1
        fl = (two_flag if n == 2 else 0) if lk else predicted_flag
        if t >= old:
            fl |= new_flag
        flags[K] = fl
        for d in range(3):
            X[K, d] = hist[t, 2, d]
        acc = 0.0
        m = 0
        for c in range(C):
            seen = lk and obs[c, t] >= 0
            cameras[c, K] = seen
            if seen:
                z = X[K, 0] * depth[c, 0] + X[K, 1] * depth[c, 1] + X[K, 2] * depth[c, 2] + depth[c, 3]
                acc += z / f_mean[c]
                m += 1
        if lk:
            res_px[K] = res[t]
            res_mm[K] = res[t] * (acc / max(1, m)) if res[t] >= 0 else -1.0
        else:
            res_px[K] = -1.0
            res_mm[K] = -1.0
        K += 1
    return K
