"""Initial camera poses from wand observations: essential matrix, then incremental PnP.

1. The pair of cameras that saw the whole wand together most often gets its relative pose from
   the essential matrix (5-point RANSAC on normalised coordinates, ``cv2.findEssentialMat`` /
   ``recoverPose``); the scale comes from the median triangulated wand length.
2. Repeatedly, the camera seeing the most already-triangulated wand markers is added by
   ``solvePnPRansac``; all markers are re-triangulated (multi-view DLT) after each addition.

The first camera of the pair is the reference (identity pose) until the world is aligned.
For a 2-marker wand the marker order per (frame, camera) is unknown: the pair's essential
matrix is estimated from both orders at once (the wrong one is an outlier), each frame keeps the
order that agrees with it, and later cameras take the order matching the reprojection.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from cagecap.core.errors import CalibrationError
from cagecap.core.geometry import CameraModel, rodrigues
from cagecap.track.calib.wand import WandSpec


@dataclass
class InitResult:
    R: np.ndarray            # (C, 3, 3) world -> camera (reference camera = identity); NaN unregistered
    t: np.ndarray            # (C, 3) mm
    registered: np.ndarray   # (C,) bool
    reference: int           # camera index with the identity pose
    X: np.ndarray            # (F, M, 3) mm triangulated markers (NaN: fewer than 2 cameras)
    swapped: np.ndarray      # (F, C) bool: 2-marker wand sightings whose marker order was reversed


def normalise(obs: np.ndarray, cams: list[CameraModel]) -> np.ndarray:
    """(F, C, M, 2) px raw -> (F, C, M, 2) ideal normalised coordinates (NaN kept)."""
    xn = np.full_like(obs, np.nan)
    for c, cam in enumerate(cams):
        pts = obs[:, c].reshape(-1, 2)
        ok = ~np.isnan(pts[:, 0])
        res = np.full_like(pts, np.nan)
        if ok.any():
            res[ok] = cam.pixels_to_normalised(pts[ok])
        xn[:, c] = res.reshape(obs.shape[0], obs.shape[2], 2)
    return xn


def triangulate(xn: np.ndarray, R: np.ndarray, t: np.ndarray, use: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, C, 2) normalised (NaN unseen), (C, 3, 3), (C, 3), (C,) bool -> (N, 3) mm DLT points, (N,) views.

    Points seen by fewer than two used cameras are NaN.
    """
    N, C = xn.shape[:2]
    P = np.concatenate([R, t[:, :, None]], axis=2)                           # (C, 3, 4)
    seen = ~np.isnan(xn[..., 0]) & use[None, :]
    x = np.where(seen[..., None], xn, 0.0)
    w = seen.astype(np.float64)[..., None]
    Pu = np.where(use[:, None, None], P, 0.0)
    A = np.concatenate([w * (x[..., 0:1] * Pu[None, :, 2] - Pu[None, :, 0]),
                        w * (x[..., 1:2] * Pu[None, :, 2] - Pu[None, :, 1])], axis=1)  # (N, 2C, 4)
    nviews = seen.sum(axis=1)
    X = np.full((N, 3), np.nan)
    ok = nviews >= 2
    if ok.any():
        _, _, Vt = np.linalg.svd(A[ok])
        h = Vt[:, -1]
        X[ok] = h[:, :3] / h[:, 3:4]
    return X, nviews


def _pair_counts(full: np.ndarray) -> np.ndarray:
    f = full.astype(np.int64)
    n = f.T @ f
    np.fill_diagonal(n, 0)
    return n


def initialise(xn: np.ndarray, spec: WandSpec, f_px: np.ndarray, min_frames: int = 10) -> InitResult:
    """(F, C, M, 2) normalised wand observations -> initial poses of every camera that can be reached."""
    F, C, M, _ = xn.shape
    xn = xn.copy()
    swapped = np.zeros((F, C), bool)
    full = ~np.any(np.isnan(xn[..., 0]), axis=2)                             # (F, C)
    pairs = _pair_counts(full)
    a, b = np.unravel_index(int(np.argmax(pairs)), pairs.shape)
    if pairs[a, b] < min_frames:
        raise CalibrationError(f"no two cameras saw the wand together in {min_frames} or more frames "
                               f"(best: {int(pairs[a, b])}); wave the wand where cameras overlap")
    both = full[:, a] & full[:, b]
    pa, pb = xn[both, a], xn[both, b]                                         # (G, M, 2)
    thr = 1.0 / float(np.mean(f_px[[a, b]]))                                  # 1 px in normalised units
    if M == 2:
        # both orders as candidate correspondences; RANSAC keeps the consistent one
        ea = np.concatenate([pa.reshape(-1, 2), pa.reshape(-1, 2)])
        eb = np.concatenate([pb.reshape(-1, 2), pb[:, ::-1].reshape(-1, 2)])
    else:
        ea, eb = pa.reshape(-1, 2), pb.reshape(-1, 2)
    E, mask = cv2.findEssentialMat(ea, eb, np.eye(3), method=cv2.RANSAC, prob=0.9999, threshold=thr,
                                   maxIters=5000)
    if E is None or E.shape[0] < 3:
        raise CalibrationError("the essential matrix between the two best-connected cameras could not be estimated")
    E = E[:3]
    if M == 2:
        sa = _sampson(E, pa.reshape(-1, 2), pb.reshape(-1, 2)).reshape(-1, 2).sum(1)
        sb = _sampson(E, pa.reshape(-1, 2), pb[:, ::-1].reshape(-1, 2)).reshape(-1, 2).sum(1)
        swap = np.flatnonzero(both)[sb < sa]
        xn[swap, b] = xn[swap, b, ::-1]
        swapped[swap, b] = ~swapped[swap, b]
        pb = xn[both, b]
        ea, eb = pa.reshape(-1, 2), pb.reshape(-1, 2)
    _, Rb, tb, _ = cv2.recoverPose(E, ea, eb, np.eye(3))
    R = np.full((C, 3, 3), np.nan)
    t = np.full((C, 3), np.nan)
    reg = np.zeros(C, bool)
    R[a], t[a] = np.eye(3), np.zeros(3)
    R[b], t[b] = Rb, tb.reshape(3)
    reg[[a, b]] = True
    X, _ = triangulate(_by_point(xn), np.nan_to_num(R), np.nan_to_num(t), reg)
    X = X.reshape(F, M, 3)
    lengths = np.linalg.norm(X[:, -1] - X[:, 0], axis=1)
    scale = spec.length_mm / float(np.nanmedian(lengths))
    t[b] *= scale
    X *= scale
    while not reg.all():
        known = ~np.any(np.isnan(X[..., 0]), axis=1)                          # (F,) wand triangulated
        cand = [(int(np.sum(full[:, c] & known)), c) for c in range(C) if not reg[c]]
        n_best, c = max(cand)
        if n_best < min_frames:
            break
        fr = full[:, c] & known
        if M == 2:
            _order_by_reprojection(xn, X, fr, c, swapped)
        obj = X[fr].reshape(-1, 3)
        img = xn[fr, c].reshape(-1, 2)
        ok, rv, tv, inl = cv2.solvePnPRansac(obj, img, np.eye(3), None, reprojectionError=3.0 / f_px[c],
                                             iterationsCount=500, confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
        if not ok or inl is None or len(inl) < 6:
            break
        inl = inl.reshape(-1)
        rv, tv = cv2.solvePnPRefineLM(obj[inl], img[inl], np.eye(3), None, rv, tv)
        R[c], t[c] = rodrigues(rv.reshape(3)), tv.reshape(3)
        reg[c] = True
        X, _ = triangulate(_by_point(xn), np.nan_to_num(R), np.nan_to_num(t), reg)
        X = X.reshape(F, M, 3)
    if M == 2:
        for _ in range(2):  # frames outside the pairwise steps: order them against the full rig
            _reorder_all(xn, X, R, t, reg, swapped)
            X = triangulate(_by_point(xn), np.nan_to_num(R), np.nan_to_num(t), reg)[0].reshape(F, M, 3)
    return InitResult(R, t, reg, int(a), X, swapped)


def _sampson(E: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    h1 = np.hstack([x1, np.ones((len(x1), 1))])
    h2 = np.hstack([x2, np.ones((len(x2), 1))])
    Ex1 = h1 @ E.T
    Etx2 = h2 @ E
    num = np.sum(h2 * Ex1, axis=1) ** 2
    return num / (Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2)


def _order_by_reprojection(xn: np.ndarray, X: np.ndarray, fr: np.ndarray, c: int, swapped: np.ndarray) -> None:
    """2-marker wand: order camera c's two markers per frame like the registered cameras' order.

    RANSAC PnP on all frames with each order taken as-is: the true order wins about half the
    frames, enough for RANSAC; under that pose each frame keeps the order that reprojects better.
    """
    obj = X[fr].reshape(-1, 3)
    img = xn[fr, c]
    best = None
    for trial in (img, img[:, ::-1]):
        ok, rv, tv, inl = cv2.solvePnPRansac(obj, trial.reshape(-1, 2), np.eye(3), None, reprojectionError=0.01,
                                             iterationsCount=300, flags=cv2.SOLVEPNP_EPNP)
        n = 0 if inl is None else len(inl)
        if ok and (best is None or n > best[0]):
            best = (n, rv, tv)
    if best is None:
        return
    Rc = rodrigues(best[1].reshape(3))
    Xc = X[fr] @ Rc.T + best[2].reshape(1, 1, 3)
    proj = Xc[..., :2] / Xc[..., 2:3]                                         # (G, 2, 2)
    keep = np.sum(np.linalg.norm(proj - img, axis=2), axis=1)
    swap = np.sum(np.linalg.norm(proj - img[:, ::-1], axis=2), axis=1)
    idx = np.flatnonzero(fr)[swap < keep]
    xn[idx, c] = xn[idx, c, ::-1]
    swapped[idx, c] = ~swapped[idx, c]


def _by_point(xn: np.ndarray) -> np.ndarray:
    """(F, C, M, 2) -> (F * M, C, 2): one row per (frame, marker), as triangulate wants."""
    F, C, M, _ = xn.shape
    return xn.transpose(0, 2, 1, 3).reshape(F * M, C, 2)


def _reorder_all(xn: np.ndarray, X: np.ndarray, R: np.ndarray, t: np.ndarray, reg: np.ndarray,
                 swapped: np.ndarray) -> None:
    """2-marker wand: in every registered camera, keep per frame the marker order closer to the reprojection."""
    known = ~np.any(np.isnan(X[..., 0]), axis=1)
    for c in np.flatnonzero(reg):
        fr = known & ~np.any(np.isnan(xn[:, c, :, 0]), axis=1)
        if not fr.any():
            continue
        Xc = X[fr] @ R[c].T + t[c]
        proj = Xc[..., :2] / Xc[..., 2:3]
        img = xn[fr, c]
        keep = np.sum(np.linalg.norm(proj - img, axis=2), axis=1)
        swap = np.sum(np.linalg.norm(proj - img[:, ::-1], axis=2), axis=1)
        idx = np.flatnonzero(fr)[swap < keep]
        xn[idx, c] = xn[idx, c, ::-1]
        swapped[idx, c] = ~swapped[idx, c]
