"""Bundle adjustment of a camera cage over wand observations.

Unknowns: per camera its pose (rvec, tvec) and optionally intrinsics (focal scale, principal
point, k1, k2); per wand frame the wand's centre (3) and direction (2 local angles).  The markers
sit at their known offsets along the direction, so the wand length fixes the scale and the
collinearity is exact.  The reference camera's pose is held fixed (it removes the 6-DOF gauge).

Residuals are reprojection errors in raw pixels (distortion included) with a robust loss
(``soft_l1``, scale ``f_scale_px``); scipy ``least_squares`` (trf + lsmr) gets the analytic
Jacobian as a sparse CSR matrix (each residual row depends on one camera block and one frame
block; see :mod:`track.calib.wand_problem`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from cagecap.core.geometry import CameraModel, rodrigues_inv
from cagecap.track.calib.projection import single_blas_thread
from cagecap.track.calib.wand import WandSpec
from cagecap.track.calib.wand_problem import N_INTR, WandProblem, frame_basis
from scipy.optimize import least_squares
from tqdm import tqdm


@dataclass(frozen=True)
class BundleOptions:
    refine_intrinsics: bool = False
    loss: str = "soft_l1"
    f_scale_px: float = 1.0
    outlier_px: float = 4.0       # observations worse than this after the first pass are dropped
    max_nfev: int = 60
    # lsmr iterations per trust-region step: an inexact step is far cheaper and, from a good start,
    # costs one or two extra outer iterations (measured: 3000 frames x 12 cameras, 4x faster)
    lsmr_maxiter: int = 100
    ftol: float = 1e-6   # relative cost change; 1e-8 only burns evaluations on cost noise (measured)
    progress: bool = True


@dataclass
class BundleResult:
    cameras: list[CameraModel | None]   # refined, reference frame of the bundle; None = not registered
    obs_f: np.ndarray      # (N,) frame index of each marker observation kept
    obs_c: np.ndarray      # (N,) camera index
    obs_m: np.ndarray      # (N,) marker index
    uv: np.ndarray         # (N, 2) px observed
    residuals: np.ndarray  # (N, 2) px projected - observed
    wand_X: np.ndarray     # (F, M, 3) mm fitted wand markers (NaN: frame not used)
    dropped: int           # observations dropped as outliers
    iterations: int
    nfev: int
    seconds: float
    cost_initial: float
    cost_final: float
    residual_seconds: float = 0.0  # one evaluation of all residuals (the floor of any solver)


def bundle_adjust(obs_px: np.ndarray, cams: list[CameraModel], R0: np.ndarray, t0: np.ndarray,
                  registered: np.ndarray, reference: int, X0: np.ndarray, spec: WandSpec,
                  opt: BundleOptions = BundleOptions()) -> BundleResult:
    """(F, C, M, 2) px raw wand observations + initial poses/markers -> refined cameras and wand.

    Frames whose wand was not triangulated (X0 NaN) and unregistered cameras are left out.
    """
    t_start = time.perf_counter()
    F, C, M, _ = obs_px.shape
    frame_ok = ~np.any(np.isnan(X0[..., 0]), axis=1)
    seen = ~np.any(np.isnan(obs_px[..., 0]), axis=2) & registered[None, :] & frame_ok[:, None]   # (F, C)
    frames = np.flatnonzero(seen.any(axis=1))
    fidx = np.full(F, -1)
    fidx[frames] = np.arange(frames.size)
    ff, cc = np.nonzero(seen[frames])
    obs_f = np.repeat(frames[ff], M)
    obs_c = np.repeat(cc, M)
    obs_m = np.tile(np.arange(M), ff.size)
    uv = obs_px[obs_f, obs_c, obs_m]

    off = np.asarray(spec.offsets_mm, float)
    off_c = off - off.mean()
    Xf = X0[frames]
    Q = frame_basis(Xf[:, -1] - Xf[:, 0])
    K0 = np.stack([c.K for c in cams])
    D = max(5, max(c.dist.size for c in cams))
    dist0 = np.zeros((C, D))
    for i, c in enumerate(cams):
        dist0[i, : c.dist.size] = c.dist
    ncam = 6 + (N_INTR if opt.refine_intrinsics else 0)
    cam_x0 = np.zeros((C, ncam))
    for i in np.flatnonzero(registered).tolist():
        cam_x0[i, :3] = rodrigues_inv(R0[i])
        cam_x0[i, 3:6] = t0[i]
    # free parameters: every registered camera's block except the reference camera's pose (the gauge)
    free_cam = np.zeros((C, ncam), bool)
    free_cam[registered] = True
    free_cam[reference, :6] = False
    free = np.concatenate([free_cam.ravel(), np.ones(frames.size * 5, bool)])
    x_full = np.concatenate([cam_x0.ravel(), np.concatenate([Xf.mean(axis=1), np.zeros((frames.size, 2))], 1).ravel()])

    def problem(keep: np.ndarray) -> WandProblem:
        return WandProblem(fidx[obs_f[keep]], obs_c[keep], obs_m[keep], uv[keep], C, frames.size, off_c, Q, K0,
                           dist0, opt.refine_intrinsics, free)

    def full(x: np.ndarray) -> np.ndarray:
        xf = x_full.copy()
        xf[free] = x
        return xf

    keep = np.ones(obs_f.size, bool)
    x = x_full[free]
    nfev = 0
    iters = 0
    cost0 = None
    dropped = 0
    # OpenBLAS threads only contend on the small vector products inside lsmr (measured 2-6x slower on a
    # loaded 2-core machine); the heavy work here is single-threaded numpy and sparse products anyway
    bar = tqdm(total=2 * opt.max_nfev, desc="bundle adjustment", unit="eval", disable=not opt.progress, leave=False)

    def fun(v: np.ndarray, p: WandProblem) -> np.ndarray:
        bar.update(1)
        return p.residuals(full(v))

    with single_blas_thread(), bar:
        for _pass in range(2):
            prob = problem(keep)
            if cost0 is None:
                cost0 = float(0.5 * np.sum(prob.residuals(full(x)) ** 2))
            sol = least_squares(fun, x, jac=lambda v, p=prob: p.jacobian(full(v)), args=(prob,),
                                loss=opt.loss, f_scale=opt.f_scale_px, method="trf", tr_solver="lsmr",
                                tr_options={"maxiter": opt.lsmr_maxiter}, x_scale="jac", ftol=opt.ftol, xtol=1e-10,
                                gtol=1e-10, max_nfev=opt.max_nfev, verbose=0)
            x = sol.x
            nfev += int(sol.nfev)
            iters += int(getattr(sol, "njev", 0) or sol.nfev)
            err = np.linalg.norm(prob.residuals(full(x)).reshape(-1, 2), axis=1)
            bad = np.zeros(obs_f.size, bool)
            bad[np.flatnonzero(keep)[prob.order]] = err > opt.outlier_px
            # drop whole (frame, camera) wand sightings: one bad marker means a misidentified wand
            key = obs_f * C + obs_c
            bad = np.isin(key, key[bad])
            if not bad.any():
                break
            dropped += int(bad.sum())
            keep &= ~bad
    prob = problem(keep)
    xf = full(x)
    t_res = time.perf_counter()
    res_sorted = prob.residuals(xf).reshape(-1, 2)
    t_res = time.perf_counter() - t_res
    res_final = np.empty_like(res_sorted)
    res_final[prob.order] = res_sorted  # back to the order of obs_f[keep]
    cp, wp = prob.split(xf)
    out: list[CameraModel | None] = []
    for i, c in enumerate(cams):
        if not registered[i]:
            out.append(None)
            continue
        R, t, K, dist = prob.camera(cp, i)
        out.append(CameraModel(K=K, dist=dist[: max(c.dist.size, 5 if opt.refine_intrinsics else 0)],
                               rvec=cp[i, :3], tvec=t, image_size=c.image_size))
    wand_X = np.full((F, M, 3), np.nan)
    wand_X[frames] = prob.markers(wp)
    return BundleResult(out, obs_f[keep], obs_c[keep], obs_m[keep], uv[keep], res_final, wand_X, dropped, iters,
                        nfev, time.perf_counter() - t_start, cost0 or 0.0,
                        float(0.5 * np.sum(res_final ** 2)), t_res)

