"""Bundle adjustment of a camera cage over wand observations.

Unknowns: per camera its pose (rvec, tvec) and optionally intrinsics (focal scale, principal
point, k1, k2); per wand frame the wand's centre (3) and direction (2 local angles).  The markers
sit at their known offsets along the direction, so the wand length fixes the scale and the
collinearity is exact.  The reference camera's pose is held fixed (it removes the 6-DOF gauge).

Residuals are reprojection errors in raw pixels (distortion included) with a robust loss
(``soft_l1``, scale ``f_scale_px``); scipy ``least_squares`` (trf + lsmr) uses the explicit
sparsity pattern of the Jacobian (each residual depends on one camera and one frame), so finite
differences cost about (camera params + 5) residual evaluations per iteration.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from acquire.geometry import CameraModel, rodrigues_inv

from .projection import block_sparsity, project_obs, rodrigues_batch
from .wand import WandSpec

N_INTR = 5  # focal scale, cx, cy, k1, k2 (deltas)


@dataclass(frozen=True)
class BundleOptions:
    refine_intrinsics: bool = False
    loss: str = "soft_l1"
    f_scale_px: float = 1.0
    outlier_px: float = 4.0       # observations worse than this after the first pass are dropped
    max_nfev: int = 60
    ftol: float = 1e-8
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


def _frame_basis(d: np.ndarray) -> np.ndarray:
    """(F, 3) unit directions -> (F, 3, 3) rotations Q with Q @ [0, 0, 1] = d."""
    z = d / np.linalg.norm(d, axis=1, keepdims=True)
    helper = np.where(np.abs(z[:, [0]]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    x = np.cross(helper, z)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=2)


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
    centre0 = Xf.mean(axis=1)
    d0 = Xf[:, -1] - Xf[:, 0]
    Q = _frame_basis(d0)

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
    # free parameters: every registered camera's block except the reference camera's pose
    free = np.zeros((C, ncam), bool)
    free[registered] = True
    free[reference, :6] = False
    free_cols = np.concatenate([free.ravel(), np.ones(frames.size * 5, bool)])
    x_full0 = np.concatenate([cam_x0.ravel(), np.concatenate([centre0, np.zeros((frames.size, 2))], 1).ravel()])

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        full = x_full0.copy()
        full[free_cols] = x
        return full[: C * ncam].reshape(C, ncam), full[C * ncam:].reshape(frames.size, 5)

    def model(cp: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        Rc = rodrigues_batch(cp[:, :3])
        K = K0.copy()
        dist = dist0.copy()
        if opt.refine_intrinsics:
            s = 1 + cp[:, 6]
            K[:, 0, 0] *= s
            K[:, 1, 1] *= s
            K[:, 0, 1] *= s
            K[:, 0, 2] += cp[:, 7]
            K[:, 1, 2] += cp[:, 8]
            dist[:, 0] += cp[:, 9]
            dist[:, 1] += cp[:, 10]
        return Rc, cp[:, 3:6], K, dist

    def markers(wp: np.ndarray) -> np.ndarray:
        local = np.concatenate([wp[:, 3:5], np.ones((wp.shape[0], 1))], axis=1)
        d = np.einsum("fij,fj->fi", Q, local / np.linalg.norm(local, axis=1, keepdims=True))
        return wp[:, None, :3] + off_c[None, :, None] * d[:, None, :]                      # (G, M, 3)

    def residual_fn(keep: np.ndarray):
        of, oc, om, ou = fidx[obs_f[keep]], obs_c[keep], obs_m[keep], uv[keep]

        def fun(x: np.ndarray) -> np.ndarray:
            cp, wp = unpack(x)
            Rc, tc, K, dist = model(cp)
            X = markers(wp)[of, om]
            return (project_obs(Rc[oc], tc[oc], X, K[oc], dist[oc]) - ou).ravel()

        n = int(keep.sum())
        sp = block_sparsity(n, x_full0.size, [(oc, ncam, 0), (of, 5, C * ncam)])
        return fun, sp[:, free_cols]

    keep = np.ones(obs_f.size, bool)
    x = x_full0[free_cols]
    nfev = 0
    iters = 0
    cost0 = None
    dropped = 0
    for _pass in range(2):
        fun, sp = residual_fn(keep)
        r_init = fun(x)
        if cost0 is None:
            cost0 = float(0.5 * np.sum(r_init ** 2))
        sol = least_squares(fun, x, jac_sparsity=sp, loss=opt.loss, f_scale=opt.f_scale_px, method="trf",
                            tr_solver="lsmr", x_scale="jac", ftol=opt.ftol, xtol=1e-10, gtol=1e-10,
                            max_nfev=opt.max_nfev, verbose=0)
        x = sol.x
        nfev += int(sol.nfev)
        iters += int(getattr(sol, "njev", 0) or sol.nfev)
        r = fun(x).reshape(-1, 2)
        err = np.linalg.norm(r, axis=1)
        bad = np.zeros(obs_f.size, bool)
        bad[np.flatnonzero(keep)] = err > opt.outlier_px
        # drop whole (frame, camera) wand sightings: one bad marker means a misidentified wand
        key = obs_f * C + obs_c
        bad = np.isin(key, key[bad])
        if not bad.any():
            break
        dropped += int(bad.sum())
        keep &= ~bad
    fun, _ = residual_fn(keep)
    res_final = fun(x).reshape(-1, 2)
    cp, wp = unpack(x)
    Rc, tc, K, dist = model(cp)
    out: list[CameraModel | None] = []
    for i, c in enumerate(cams):
        if not registered[i]:
            out.append(None)
            continue
        out.append(CameraModel(K=K[i], dist=dist[i, : max(c.dist.size, 5 if opt.refine_intrinsics else 0)],
                               rvec=cp[i, :3], tvec=tc[i], image_size=c.image_size))
    wand_X = np.full((F, M, 3), np.nan)
    wand_X[frames] = markers(wp)
    return BundleResult(out, obs_f[keep], obs_c[keep], obs_m[keep], uv[keep], res_final, wand_X, dropped, iters,
                        nfev, time.perf_counter() - t_start, cost0 or 0.0,
                        float(0.5 * np.sum(res_final ** 2)))
