"""A synthetic wand dance (and L-frame) for tests and benchmarks, generated from a calibrated rig.

:func:`wand_motion` moves a wand with markers at ``offsets_mm`` along its axis smoothly through a
volume; :func:`observe` projects points into every camera (distortion included), adds Gaussian
pixel noise and drops points outside the image or behind the camera; :func:`write_wand_session`
writes the result as a session folder (frames.csv + blobs.csv, no images) whose rig.yaml holds
the cameras' intrinsics only, which is what ``cagecap calibrate wand`` starts from.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
from cagecap.core.blobs import make_blobs
from cagecap.core.geometry import CameraModel
from cagecap.core.rig import Rig
from cagecap.core.session import SessionWriter

DEFAULT_OFFSETS_MM = (0.0, 200.0, 500.0)
DEFAULT_LFRAME_MM = ((0.0, 0.0, 0.0), (400.0, 0.0, 0.0), (800.0, 0.0, 0.0), (0.0, 600.0, 0.0))


def wand_motion(n_frames: int, offsets_mm: tuple[float, ...] = DEFAULT_OFFSETS_MM,
                volume_mm: tuple[tuple[float, ...], tuple[float, ...]] = ((-1800, -1800, 200), (1800, 1800, 2300)),
                seed: int = 0) -> np.ndarray:
    """-> (F, M, 3) mm marker positions of a wand waved smoothly (random walk) through the volume."""
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(volume_mm[0], float), np.asarray(volume_mm[1], float)
    # smooth random trajectory: a sum of random low-frequency sinusoids per axis, mapped into the volume
    t = np.arange(n_frames)[:, None]
    centre = np.zeros((n_frames, 3))
    for _ in range(4):
        freq = rng.uniform(0.002, 0.02, 3)
        phase = rng.uniform(0, 2 * np.pi, 3)
        centre += np.sin(2 * np.pi * freq * t + phase)
    centre = (centre - centre.min(0)) / np.ptp(centre, axis=0)
    centre = lo + centre * (hi - lo)
    ang = np.zeros((n_frames, 2))
    for _ in range(3):
        freq = rng.uniform(0.005, 0.03, 2)
        phase = rng.uniform(0, 2 * np.pi, 2)
        ang += np.sin(2 * np.pi * freq * t + phase)
    azim = ang[:, 0] * np.pi
    elev = ang[:, 1] / 3 * (np.pi / 2.2)
    d = np.stack([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)], axis=1)
    off = np.asarray(offsets_mm, float)
    off = off - off.mean()
    return centre[:, None, :] + off[None, :, None] * d[:, None, :]


def observe(cams: list[CameraModel], X: np.ndarray, noise_px: float = 0.2, seed: int = 1,
            merge_px: float = 4.0) -> np.ndarray:
    """C cameras, (F, M, 3) mm -> (F, C, M, 2) px with noise; NaN where unseen.

    Markers closer than ``merge_px`` in an image would merge into one blob: both are dropped.
    """
    rng = np.random.default_rng(seed)
    F, M, _ = X.shape
    out = np.full((F, len(cams), M, 2), np.nan)
    for ci, cam in enumerate(cams):
        uv = cam.project(X.reshape(-1, 3)).reshape(F, M, 2)
        uv = uv + rng.normal(0, noise_px, uv.shape)
        ok = cam.in_image(uv.reshape(-1, 2), margin_px=1.0).reshape(F, M)
        d = np.linalg.norm(uv[:, :, None, :] - uv[:, None, :, :], axis=3)
        d[:, np.arange(M), np.arange(M)] = np.inf
        ok &= ~np.any(d < merge_px, axis=2)
        uv[~ok] = np.nan
        out[:, ci] = uv
    return out


def intrinsics_only(rig: Rig) -> Rig:
    """The rig with every camera's extrinsics removed (K and dist kept)."""
    cams = []
    for c in rig.cameras:
        cal = c.calibration
        if cal is not None:
            cal = CameraModel(K=cal.K, dist=cal.dist, image_size=cal.image_size)
        cams.append(replace(c, calibration=cal))
    return rig.with_cameras(cams)


def write_observations(path: str | Path, rig: Rig, uv: np.ndarray, first_frame: int = 0,
                       clutter_per_frame: float = 0.0, seed: int = 2) -> Path:
    """(F, C, M, 2) px -> a session folder with blobs.csv per camera (NaN points left out).

    ``clutter_per_frame``: mean number of extra spurious blobs per camera and frame (reflections).
    """
    rng = np.random.default_rng(seed)
    path = Path(path)
    F = uv.shape[0]
    period_ns = int(round(1e9 / rig.fps))
    with SessionWriter(path, intrinsics_only(rig), write_images=False, flush_every=1000) as w:
        for ci, c in enumerate(rig.cameras):
            wdt, hgt = c.resolution
            for f in range(F):
                pts = uv[f, ci]
                pts = pts[~np.isnan(pts[:, 0])]
                n_extra = rng.poisson(clutter_per_frame) if clutter_per_frame > 0 else 0
                if n_extra:
                    pts = np.vstack([pts, rng.uniform((0, 0), (wdt - 1, hgt - 1), (n_extra, 2))])
                blobs = make_blobs(pts[:, 0], pts[:, 1], area=np.full(len(pts), 12.0),
                                   peak=np.full(len(pts), 250.0), mean=np.full(len(pts), 200.0),
                                   roundness=np.full(len(pts), 0.95))
                w.write(c.id, first_frame + f, (first_frame + f) * period_ns, blobs=blobs)
    return path


def write_wand_session(path: str | Path, rig: Rig, n_frames: int = 1000,
                       offsets_mm: tuple[float, ...] = DEFAULT_OFFSETS_MM, noise_px: float = 0.2, seed: int = 0,
                       clutter_per_frame: float = 0.0) -> tuple[Path, np.ndarray]:
    """Generate and write a wand dance; -> (session path, (F, M, 3) mm true marker positions)."""
    X = wand_motion(n_frames, offsets_mm, seed=seed)
    uv = observe(rig.models(), X, noise_px, seed=seed + 1)
    return write_observations(path, rig, uv, clutter_per_frame=clutter_per_frame, seed=seed + 2), X


def write_lframe_session(path: str | Path, rig: Rig, points_mm=DEFAULT_LFRAME_MM, n_frames: int = 10,
                         noise_px: float = 0.2, seed: int = 5) -> Path:
    """A static L-frame lying on the floor at the world origin, seen for ``n_frames`` frames."""
    P = np.asarray(points_mm, float)
    X = np.broadcast_to(P, (n_frames, *P.shape)).copy()
    uv = observe(rig.models(), X, noise_px, seed=seed)
    return write_observations(path, rig, uv, seed=seed + 1)
