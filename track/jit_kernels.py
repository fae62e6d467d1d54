"""The tracker step's compiled kernels (numba): each replaces a stage of a few tens of small numpy
calls by one call, with the same arithmetic.

Imported only by track.kernels once it decides to load them (importing numba costs ~0.4 s): no
other module imports this one.  Every kernel has a numpy twin that gives the same results (to
floating-point rounding); tests/track/test_kernels.py checks both on generated frames.

- :func:`frame_px`: raw px blobs of all cameras -> normalised and undistorted px rows
  (track.frame_blobs.FrameBlobs.from_px; radial lenses, the fixed-point iteration of
  core.geometry.undistort_radial with its stopping rule).
- :func:`refine_points`: DLT + one Gauss-Newton step per point, the outlier test and up to two
  re-fits without the worst view (track.reconstruct.refine_settled with the default methods).
- :func:`fast_regions`: the tracks' predicted blobs in every camera (track.fast_path.fast_regions).
- :func:`fast_match`: the 2D fast path's gating and its greedy exclusive assignment
  (track.fast_path.fast_path with track.ptv.match_edges).
- :func:`drop_doubtful`, :func:`far_from`, :func:`on_tracks`: the fast path's doubtful views and
  the tests of leftover blobs (track.fast_path); :func:`prior_from_normal` (track.triangulate).
"""

from __future__ import annotations

import math

import numba
import numpy as np

_jit = numba.njit(cache=True, nogil=True, error_model="numpy")  # x / 0 -> inf or NaN, as numpy

_DLT_SCALE_MM = 1000.0   # as track.triangulate
_MIN_DEPTH_MM = 1e-9     # as track.triangulate


# ------------------------------------------------------------------------------ undistortion
@_jit
def frame_px(flat, offs, f, c, skew, k1, k2, k3, skewed, eps, max_iter, xf, uf, cam, slot):  # pragma: no cover
    """(n, 2) raw px (cameras one after another, ``offs`` (C + 1,)), per camera f, c (C, 2) px,
    skew (C,), radial k1, k2, k3 (C,) -> fills xf, uf (n + 1, 2) normalised / undistorted px rows
    (NaN row at n), cam, slot (n,)."""
    n = flat.shape[0]
    C = offs.size - 1
    x0 = np.empty(n)
    y0 = np.empty(n)
    for k in range(C):
        for i in range(offs[k], offs[k + 1]):
            cam[i] = k
            slot[i] = i - offs[k]
            yy = (flat[i, 1] - c[k, 1]) / f[k, 1]
            xx = flat[i, 0] - c[k, 0]
            if skewed:
                xx -= skew[k] * yy
            x0[i] = xx / f[k, 0]
            y0[i] = yy
    sc = np.ones(n)
    rho0 = x0 * x0 + y0 * y0
    l1 = np.abs(x0) + np.abs(y0)
    for it in range(max_iter):
        step = -np.inf
        check = it % 3 == 2
        for i in range(n):
            k = cam[i]
            R = rho0[i] * sc[i]
            R *= sc[i]
            poly = (k3[k] * R + k2[k]) * R
            poly += k1[k]
            poly *= R
            poly += 1.0
            sn = 1.0 / poly
            if check:
                d = abs(sn - sc[i]) * l1[i]
                if d > step:  # (NaN ignored, as np.fmax)
                    step = d
            sc[i] = sn
        if check and not step > eps:
            break
    for i in range(n):
        k = cam[i]
        xf[i, 0] = x0[i] * sc[i]
        xf[i, 1] = y0[i] * sc[i]
        uf[i, 0] = xf[i, 0] * f[k, 0] + c[k, 0]
        uf[i, 1] = xf[i, 1] * f[k, 1] + c[k, 1]
    xf[n, 0] = xf[n, 1] = np.nan
    uf[n, 0] = uf[n, 1] = np.nan


# ------------------------------------------------------------------------------ triangulation
@_jit
def _solve3(A, b, out, M):  # pragma: no cover
    """3x3 A x = b by Gaussian elimination with partial pivoting (LAPACK's LU for one system);
    NaN where singular.  M: (3, 4) scratch."""
    for i in range(3):
        for j in range(3):
            M[i, j] = A[i, j]
        M[i, 3] = b[i]
    for col in range(3):
        p = col
        for r in range(col + 1, 3):
            if abs(M[r, col]) > abs(M[p, col]):
                p = r
        if M[p, col] == 0.0 or not math.isfinite(M[p, col]):
            out[0] = out[1] = out[2] = np.nan
            return
        if p != col:
            for j in range(4):
                t = M[col, j]
                M[col, j] = M[p, j]
                M[p, j] = t
        for r in range(col + 1, 3):
            g = M[r, col] / M[col, col]
            for j in range(col, 4):
                M[r, j] -= g * M[col, j]
    for i in range(2, -1, -1):
        s = M[i, 3]
        for j in range(i + 1, 3):
            s -= M[i, j] * out[j]
        out[i] = s / M[i, i]


@_jit
def _fit(xo, use, P, f, X, JTJ, err, A, v, b, M):  # pragma: no cover
    """One point: (C, 2) normalised observations, (C,) bool used views -> X (3,) mm (NaN below two
    views or when singular), JTJ (3, 3) the Gauss-Newton normal matrix at the DLT point, err (C,)
    px reprojection errors at X (NaN where not used or behind a camera): track.triangulate's
    dlt_gn_errors for one point.  A (4, 4), v (4,), b (3,), M (3, 4): scratch (no allocation per point)."""
    C = P.shape[0]
    A[:] = 0.0
    n = 0
    for k in range(C):
        if not use[k]:
            continue
        n += 1
        for r in range(2):
            for j in range(4):
                p3, pk = P[k, 2, j], P[k, r, j]
                if j == 3:
                    p3, pk = p3 / _DLT_SCALE_MM, pk / _DLT_SCALE_MM
                v[j] = xo[k, r] * p3 - pk
            for i in range(4):
                for j in range(4):
                    A[i, j] += v[i] * v[j]
    if n < 2:
        for i in range(3):
            A[i, i] += 1.0
    for i in range(3):
        b[i] = -A[i, 3]
    _solve3(A, b, X, M)
    for i in range(3):
        X[i] *= _DLT_SCALE_MM
    # one Gauss-Newton step: d(u_k)/dX = s_k (R_k - u_k R_2), s_k = f_k / z
    for i in range(3):
        b[i] = 0.0
        for j in range(3):
            JTJ[i, j] = 0.0
    for k in range(C):
        if not use[k]:
            continue
        xc0 = P[k, 0, 0] * X[0] + P[k, 0, 1] * X[1] + P[k, 0, 2] * X[2] + P[k, 0, 3]
        xc1 = P[k, 1, 0] * X[0] + P[k, 1, 1] * X[1] + P[k, 1, 2] * X[2] + P[k, 1, 3]
        z = P[k, 2, 0] * X[0] + P[k, 2, 1] * X[1] + P[k, 2, 2] * X[2] + P[k, 2, 3]
        if not abs(z) > _MIN_DEPTH_MM:
            z = _MIN_DEPTH_MM
        for r in range(2):
            u = (xc0 if r == 0 else xc1) / z
            s = f[k, r] / z
            g = (u - xo[k, r]) * f[k, r] * s
            s2 = s * s
            for j in range(3):
                v[j] = P[k, r, j] - u * P[k, 2, j]
            for i in range(3):
                b[i] += g * v[i]
                for j in range(3):
                    JTJ[i, j] += s2 * v[i] * v[j]
    _solve3(JTJ, b, v, M)
    for i in range(3):
        X[i] -= v[i]
    for k in range(C):
        err[k] = np.nan
        if not use[k]:
            continue
        xc0 = P[k, 0, 0] * X[0] + P[k, 0, 1] * X[1] + P[k, 0, 2] * X[2] + P[k, 0, 3]
        xc1 = P[k, 1, 0] * X[0] + P[k, 1, 1] * X[1] + P[k, 1, 2] * X[2] + P[k, 1, 3]
        z = P[k, 2, 0] * X[0] + P[k, 2, 1] * X[1] + P[k, 2, 2] * X[2] + P[k, 2, 3]
        if z > _MIN_DEPTH_MM:
            d0 = (xc0 / z - xo[k, 0]) * f[k, 0]
            d1 = (xc1 / z - xo[k, 1]) * f[k, 1]
            err[k] = math.sqrt(d0 * d0 + d1 * d1)
    if n < 2:
        X[0] = X[1] = X[2] = np.nan
        for k in range(C):
            err[k] = np.nan


@_jit
def _worst(err, use, reproj, ratio, floor):  # pragma: no cover
    """The outlier test of one point (track.reconstruct._outliers without leave-one-out):
    -> (worst view, its error (inf where the fit failed, -1 no view), bad)."""
    C = err.shape[0]
    worst, w, n, s = 0, -np.inf, 0, 0.0
    for k in range(C):
        e = err[k] if use[k] else -1.0
        if use[k]:
            if math.isnan(e):
                e = np.inf
            n += 1
            e2 = min(e, 1e6)
            s += e2 * e2
        if e > w:
            worst, w = k, e
    rest = math.sqrt((s - w * w) / max(n - 1, 1)) if s - w * w >= 0 else np.nan
    rel = max(floor, ratio * rest) if not math.isnan(rest) else np.nan
    bad = ((w > reproj) or (w > rel)) and n > 2
    return worst, w, bad


@_jit
def refine_points(xf, offs, obs, P, f, reproj, ratio, floor,
                  X, obs_out, res, settled, normal):  # pragma: no cover
    """(n + 1, 2) normalised rows, (C + 1,) offsets, (C, M) blob index per camera (-1 none) ->
    fills X (M, 3) mm, obs_out (C, M) without outliers (all -1 where the point failed), res (M,)
    RMS px (inf where failed), settled (M,) bool, normal (M, 3, 3) J^T J px^2 / mm^2."""
    C, M = obs.shape
    xo = np.zeros((C, 2))
    use = np.zeros(C, np.bool_)
    err = np.empty(C)
    A, v, b, Ms = np.empty((4, 4)), np.empty(4), np.empty(3), np.empty((3, 4))
    for m in range(M):
        for k in range(C):
            o = obs[k, m]
            obs_out[k, m] = o
            use[k] = o >= 0
            if o >= 0:
                xo[k, 0] = xf[offs[k] + o, 0]
                xo[k, 1] = xf[offs[k] + o, 1]
            else:
                xo[k, 0] = xo[k, 1] = 0.0
        _fit(xo, use, P, f, X[m], normal[m], err, A, v, b, Ms)
        settled[m] = True
        for rnd in range(2):
            worst, w, bad = _worst(err, use, reproj, ratio, floor)
            if not bad:
                break
            if rnd == 1:
                settled[m] = False
            use[worst] = False
            obs_out[worst, m] = -1
            xo[worst, 0] = xo[worst, 1] = 0.0
            _fit(xo, use, P, f, X[m], normal[m], err, A, v, b, Ms)
        n, s, wmax = 0, 0.0, 0.0
        for k in range(C):
            if use[k]:
                n += 1
                e = err[k] if not math.isnan(err[k]) else np.inf
                s += e * e
                wmax = max(wmax, e)
        r = math.sqrt(s / n) if n else np.nan
        if n < 2 or wmax > reproj or not math.isfinite(r):
            for k in range(C):
                obs_out[k, m] = -1
            r = np.inf
        res[m] = r


# ------------------------------------------------------------------------------ the 2D fast path
@_jit
def fast_regions(pred, hist2, missing, own, P, f, c, search_px, search_scale, q, radius):  # pragma: no cover
    """(T, 3) predicted mm, (T, C, 3, 2) the tracks' 2D windows px, (T,) frames missing, (T,) own
    motion known -> fills q (C, T, 2) undistorted px where each track's blob is looked for (NaN: not
    looked for) and radius (T,) px."""
    T, C = hist2.shape[0], hist2.shape[1]
    for t in range(T):
        grow = min(1.0 + 0.25 * missing[t], search_scale)
        radius[t] = search_px * (1.0 if own[t] else (grow if missing[t] > 0 else search_scale))
        X0, X1, X2 = pred[t, 0], pred[t, 1], pred[t, 2]
        for k in range(C):
            z = P[k, 2, 0] * X0 + P[k, 2, 1] * X1 + P[k, 2, 2] * X2 + P[k, 2, 3]
            if not z > 0:
                q[k, t, 0] = q[k, t, 1] = np.nan
                continue
            h = hist2[t, k]
            cv0 = h[2, 0] + (h[2, 0] - h[1, 0])
            if missing[t] == 0 and not math.isnan(cv0):  # the track's own 2D window
                for r in range(2):
                    v = h[2, r] - h[1, r]
                    ca = h[2, r] + (v + (v - (h[1, r] - h[0, r])))
                    q[k, t, r] = ca if not math.isnan(ca) else h[2, r] + v
            else:
                for r in range(2):
                    xr = P[k, r, 0] * X0 + P[k, r, 1] * X1 + P[k, r, 2] * X2 + P[k, r, 3]
                    q[k, t, r] = xr / z * f[k, r] + c[k, r]


@_jit
def fast_match(q, radius, up, offs, n_blobs, max_cand, obs):  # pragma: no cover
    """(C, T, 2) predicted px, (T,) radii, (n + 1, 2) undistorted px of the blobs, (C + 1,) offsets
    -> fills obs (C, T) blob index per camera (-1 none): the nearest ``max_cand`` blobs within
    each region, one greedy assignment over all cameras (each round takes the edges cheapest in
    their track and their blob, ties by the other index), then a blob that is the nearest of two
    or more tracks is given to none unless it is one's at a third of the other's distance."""
    C, T = q.shape[0], q.shape[1]
    cap = C * T * max_cand
    er = np.empty(cap, np.int64)
    ec = np.empty(cap, np.int64)
    ed = np.empty(cap)
    bd = np.empty(max_cand)
    bn = np.empty(max_cand, np.int64)
    E = 0
    for k in range(C):
        for t in range(T):
            r2 = radius[t] * radius[t]
            qx, qy = q[k, t, 0], q[k, t, 1]
            cnt = 0
            for j in range(offs[k + 1] - offs[k]):
                dx = qx - up[offs[k] + j, 0]
                dy = qy - up[offs[k] + j, 1]
                d2 = dx * dx + dy * dy
                if not d2 <= r2:
                    continue
                d = math.sqrt(d2)
                if cnt < max_cand:  # keep the nearest max_cand, ties by blob order
                    pos = cnt
                    cnt += 1
                elif d < bd[max_cand - 1]:
                    pos = max_cand - 1
                else:
                    continue
                while pos > 0 and bd[pos - 1] > d:
                    bd[pos] = bd[pos - 1]
                    bn[pos] = bn[pos - 1]
                    pos -= 1
                bd[pos] = d
                bn[pos] = j
            # edges of one row in blob order (as the distance array lists them)
            for a in range(cnt):
                for b in range(a + 1, cnt):
                    if bn[b] < bn[a]:
                        bn[a], bn[b] = bn[b], bn[a]
                        bd[a], bd[b] = bd[b], bd[a]
            for a in range(cnt):
                er[E] = k * T + t
                ec[E] = offs[k] + bn[a]
                ed[E] = bd[a]
                E += 1
    R = C * T
    out = np.full(R, -1, np.int64)
    ncol = np.zeros(n_blobs, np.int64)
    for e in range(E):
        ncol[ec[e]] += 1
    active = np.ones(E, np.bool_)
    left = E
    best_r = np.empty(R, np.int64)
    best_c = np.empty(n_blobs, np.int64)
    done_c = np.zeros(n_blobs, np.bool_)
    while left:
        best_r[:] = -1
        best_c[:] = -1
        for e in range(E):
            if not active[e]:
                continue
            r, cc = er[e], ec[e]
            b = best_r[r]
            if b < 0 or ed[e] < ed[b] or (ed[e] == ed[b] and cc < ec[b]):
                best_r[r] = e
            b = best_c[cc]
            if b < 0 or ed[e] < ed[b] or (ed[e] == ed[b] and r < er[b]):
                best_c[cc] = e
        for e in range(E):
            if active[e] and best_r[er[e]] == e and best_c[ec[e]] == e:
                out[er[e]] = ec[e]
                done_c[ec[e]] = True
        left = 0
        for e in range(E):
            if active[e] and (out[er[e]] >= 0 or done_c[ec[e]]):
                active[e] = False
            left += active[e]
    shared = False
    for b in range(n_blobs):
        shared |= ncol[b] > 1
    if shared:
        # each track's nearest blob (ties: the first edge); per blob the two nearest such tracks
        first = np.full(R, -1, np.int64)
        for e in range(E):
            b = first[er[e]]
            if b < 0 or ed[e] < ed[b]:
                first[er[e]] = e
        d1 = np.full(n_blobs, np.inf)
        d2 = np.full(n_blobs, np.inf)
        for r in range(R):
            e = first[r]
            if e < 0:
                continue
            d, b = ed[e], ec[e]
            if d < d1[b]:
                d2[b] = d1[b]
                d1[b] = d
            elif d < d2[b]:
                d2[b] = d
        for r in range(R):
            b = out[r]
            if b >= 0 and math.isfinite(d2[b]) and d1[b] * 3.0 > d2[b]:
                out[r] = -1
    for k in range(C):
        for t in range(T):
            a = out[k * T + t]
            obs[k, t] = a - offs[k] if a >= 0 else -1


# ------------------------------------------------------------------------------ leftovers and priors
@_jit
def drop_doubtful(bad, obs, offs, n_blobs, out):  # pragma: no cover
    """(n,) doubtful blobs, (C, T) blob index per camera -> fills out (C, T): the same without the
    doubtful views of tracks that keep >= 2 sound ones (track.fast_path.drop_doubtful)."""
    C, T = obs.shape
    for t in range(T):
        sound = 0
        for k in range(C):
            o = obs[k, t]
            if o >= 0 and not bad[offs[k] + o]:
                sound += 1
        for k in range(C):
            o = obs[k, t]
            out[k, t] = -1 if (o >= 0 and sound >= 2 and bad[offs[k] + o]) else o


@_jit
def far_from(q, pts, limit, out):  # pragma: no cover
    """(K, 2) px, (B, 2) px -> fills out (K,) bool: the nearest of ``pts`` is farther than ``limit``
    (track.fast_path.fresh_leftovers; B >= 1)."""
    for i in range(q.shape[0]):
        best = np.inf
        for j in range(pts.shape[0]):
            dx = q[i, 0] - pts[j, 0]
            dy = q[i, 1] - pts[j, 1]
            d = dx * dx + dy * dy
            if d < best:
                best = d
        out[i] = math.sqrt(best) > limit


@_jit
def on_tracks(idx, cam, up, X, P, f, c, limit, fresh):  # pragma: no cover
    """(F,) fresh blob indices, (n,) camera of each blob, (n + 1, 2) undistorted px, (L, 3) linked
    tracks mm -> clears fresh[i] for the blobs within ``limit`` px of a track's projection in their
    camera (track.fast_path.not_on_linked)."""
    l2 = limit * limit
    for a in range(idx.size):
        i = idx[a]
        k = cam[i]
        for m in range(X.shape[0]):
            z = P[k, 2, 0] * X[m, 0] + P[k, 2, 1] * X[m, 1] + P[k, 2, 2] * X[m, 2] + P[k, 2, 3]
            x0 = P[k, 0, 0] * X[m, 0] + P[k, 0, 1] * X[m, 1] + P[k, 0, 2] * X[m, 2] + P[k, 0, 3]
            x1 = P[k, 1, 0] * X[m, 0] + P[k, 1, 1] * X[m, 1] + P[k, 1, 2] * X[m, 2] + P[k, 1, 3]
            du = x0 / z * f[k, 0] + c[k, 0] - up[i, 0]
            dv = x1 / z * f[k, 1] + c[k, 1] - up[i, 1]
            if du * du + dv * dv <= l2:
                fresh[i] = False
                break


@_jit
def prior_from_normal(JTJ, X0, prior, w, out):  # pragma: no cover
    """(N, 3, 3) normal matrices, (N, 3) optimum mm, (N, 3) prior mm -> fills out (N, 3): the optimum
    with the prior (track.triangulate.prior_from_normal)."""
    A = np.empty((3, 3))
    b = np.empty(3)
    s = np.empty(3)
    M = np.empty((3, 4))
    for i in range(X0.shape[0]):
        for r in range(3):
            for q in range(3):
                A[r, q] = JTJ[i, r, q]
            A[r, r] += w
            b[r] = w * (X0[i, r] - prior[i, r]) if math.isfinite(prior[i, r]) else 0.0
        _solve3(A, b, s, M)
        for r in range(3):
            out[i, r] = X0[i, r] - s[r]


# ------------------------------------------------------------------------------ new-marker search
@_jit
def epipolar_pairs(sel, cam, slot, up, F, eps, fresh, use_fresh, out):  # pragma: no cover
    """(N,) available blob indices (flat, camera order), (n,) camera and slot of each blob, (n + 1, 2)
    undistorted px, (C, C, 3, 3) fundamental matrices -> fills out (E, 4) cam_a, blob_a, cam_b, blob_b
    of the pairs within ``eps`` px of each other's epipolar line (both ways), cam_a < cam_b, in the
    order of track.correspondence's full search; with ``use_fresh`` only pairs with a fresh blob
    ((N,) bool).  -> E."""
    N = sel.size
    C = F.shape[0]
    fwd = np.empty((N, C, 3))  # line of blob a in image j: F[c_a, j] h_a
    bwd = np.empty((N, C, 3))  # line of blob b in image i: h_b^T F[i, c_b]
    for a in range(N):
        i = sel[a]
        h0, h1 = up[i, 0], up[i, 1]
        ca = cam[i]
        for j in range(C):
            for r in range(3):
                fwd[a, j, r] = F[ca, j, r, 0] * h0 + F[ca, j, r, 1] * h1 + F[ca, j, r, 2]
                bwd[a, j, r] = h0 * F[j, ca, 0, r] + h1 * F[j, ca, 1, r] + F[j, ca, 2, r]
    E = 0
    for a in range(N):
        ca = cam[sel[a]]
        for b in range(N):
            ib = sel[b]
            cb = cam[ib]
            if not ca < cb or (use_fresh and not (fresh[a] or fresh[b])):
                continue
            ln = fwd[a, cb]
            num = abs(ln[0] * up[ib, 0] + ln[1] * up[ib, 1] + ln[2])
            d_ab = num / math.hypot(ln[0], ln[1])
            bk = bwd[b, ca]
            d_ba = num / math.hypot(bk[0], bk[1])
            if max(d_ab, d_ba) <= eps:
                out[E, 0] = ca
                out[E, 1] = slot[sel[a]]
                out[E, 2] = cb
                out[E, 3] = slot[ib]
                E += 1
    return E


@_jit
def join_views(X, obs, avail, up, offs, P, f, c, radius, out):  # pragma: no cover
    """(M, 3) points mm, (C, M) observations, (n,) available blobs -> fills out (C, M): where a camera
    has none and the point is in front of it, the nearest available blob within ``radius`` px of the
    point's projection (track.correspondence._join)."""
    C, M = obs.shape
    for k in range(C):
        for m in range(M):
            o = obs[k, m]
            out[k, m] = o
            if o >= 0:
                continue
            z = P[k, 2, 0] * X[m, 0] + P[k, 2, 1] * X[m, 1] + P[k, 2, 2] * X[m, 2] + P[k, 2, 3]
            if not z > 0:
                continue
            x0 = P[k, 0, 0] * X[m, 0] + P[k, 0, 1] * X[m, 1] + P[k, 0, 2] * X[m, 2] + P[k, 0, 3]
            x1 = P[k, 1, 0] * X[m, 0] + P[k, 1, 1] * X[m, 1] + P[k, 1, 2] * X[m, 2] + P[k, 1, 3]
            u = x0 / z * f[k, 0] + c[k, 0]
            v = x1 / z * f[k, 1] + c[k, 1]
            best, arg = np.inf, -1
            for j in range(offs[k + 1] - offs[k]):
                i = offs[k] + j
                if not avail[i]:
                    continue
                du, dv = u - up[i, 0], v - up[i, 1]
                d = math.sqrt(du * du + dv * dv)
                if d < best:
                    best, arg = d, j
            if arg >= 0 and best <= radius:
                out[k, m] = arg


# ------------------------------------------------------------------------------ the new-marker search's selection
@_jit
def select_points(obs, res, offs, min_support, out):  # pragma: no cover
    """track.correspondence._select: (C, K) blob per camera and point (-1 none; the blobs the winners
    take are removed from the points still in the running, in place), (K,) residuals, (C + 1,) flat
    blob offsets -> fills out (K,) with the points chosen, round after round, each round in index
    order; returns their number.  The same rules: score = cameras * 1000 - min(residual, 999); a
    point wins a round when no other point still in the running scores higher on any of its blobs;
    among winners sharing a blob only the first (lowest index) keeps it, and a winner that is not the
    first on every one of its blobs waits; the rest lose the blobs taken and drop out below
    ``min_support`` cameras.  NaN residuals order as numpy's maximum and comparisons do."""
    C, K = obs.shape
    nb = offs[C] + 1
    gid = np.empty((C, K), np.int64)
    support = np.zeros(K, np.int64)
    for c in range(C):
        for k in range(K):
            o = obs[c, k]
            if o >= 0:
                gid[c, k] = o + offs[c]
                support[k] += 1
            else:
                gid[c, k] = -1
    score = np.empty(K)
    alive = np.empty(K, np.bool_)
    for k in range(K):
        r = res[k]
        score[k] = support[k] * 1000.0 - (r if (r < 999.0 or r != r) else 999.0)
        alive[k] = support[k] >= min_support
    used = np.zeros(nb, np.bool_)
    best = np.full(nb, -np.inf)
    first = np.full(nb, -1, np.int64)
    win = np.empty(K, np.int64)
    n_out = 0
    while True:
        n_alive = 0
        for k in range(K):
            if alive[k]:
                n_alive += 1
                s = score[k]
                for c in range(C):
                    g = gid[c, k]
                    if g >= 0 and (s != s or s > best[g]):
                        best[g] = s
        if n_alive == 0:
            break
        nw = 0
        for k in range(K):
            if alive[k]:
                ok = True
                s = score[k]
                for c in range(C):
                    g = gid[c, k]
                    if g >= 0 and s < best[g]:
                        ok = False
                        break
                if ok:
                    win[nw] = k
                    nw += 1
        for i in range(nw):
            k = win[i]
            for c in range(C):
                g = gid[c, k]
                if g >= 0 and first[g] < 0:
                    first[g] = i
        start = n_out
        for i in range(nw):
            k = win[i]
            lose = False
            for c in range(C):
                g = gid[c, k]
                if g >= 0 and first[g] != i:
                    lose = True
                    break
            if not lose:
                out[n_out] = k
                n_out += 1
        for k in range(K):  # the round's scratch back to its start
            if alive[k]:
                for c in range(C):
                    g = gid[c, k]
                    if g >= 0:
                        best[g] = -np.inf
                        first[g] = -1
        if n_out == start:
            break
        for i in range(start, n_out):
            k = out[i]
            alive[k] = False
            for c in range(C):
                g = gid[c, k]
                if g >= 0:
                    used[g] = True
        for k in range(K):
            if alive[k]:
                n = 0
                for c in range(C):
                    g = gid[c, k]
                    if g >= 0:
                        if used[g]:
                            gid[c, k] = -1
                            obs[c, k] = -1
                        else:
                            n += 1
                support[k] = n
                r = res[k]
                score[k] = n * 1000.0 - (r if (r < 999.0 or r != r) else 999.0)
                alive[k] = n >= min_support
    return n_out


# ------------------------------------------------------------------------------ the new-marker search's seeds
@_jit
def seed_points(ca, ba, cb, bb, xf, offs, P, X):  # pragma: no cover
    """track.correspondence.reconstruct's two-view seeds: (E,) camera and blob of each pair's two views,
    (n + 1, 2) normalised rows, (C + 1,) offsets -> fills X (E, 3) mm with each pair's linear DLT
    (track.triangulate.dlt_linear; NaN where singular), its normal matrix as _fit builds it."""
    E = ca.size
    A, v, b, M = np.empty((4, 4)), np.empty(4), np.empty(3), np.empty((3, 4))
    for e in range(E):
        A[:] = 0.0
        for side in range(2):
            k = ca[e] if side == 0 else cb[e]
            i = offs[k] + (ba[e] if side == 0 else bb[e])
            for r in range(2):
                for j in range(4):
                    p3, pk = P[k, 2, j], P[k, r, j]
                    if j == 3:
                        p3, pk = p3 / _DLT_SCALE_MM, pk / _DLT_SCALE_MM
                    v[j] = xf[i, r] * p3 - pk
                for p in range(4):
                    for q in range(4):
                        A[p, q] += v[p] * v[q]
        for p in range(3):
            b[p] = -A[p, 3]
        _solve3(A, b, X[e], M)
        for p in range(3):
            X[e, p] *= _DLT_SCALE_MM
