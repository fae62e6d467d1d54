"""Wand calibration of a recorded session: blobs -> wand -> initial poses -> bundle adjustment -> world.

:func:`load_wand_observations` reads every camera's blobs (blobs.csv, else detects them in the
recorded images) and finds the wand per frame; :func:`calibrate_wand` runs the rest and reports
per camera (observations, RMS px, wand-length error of freely triangulated wands) with flags for
cameras that saw too little.  The world is then placed by :mod:`track.calib.origin`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from cagecap.core.blobs import blobs_xy
from cagecap.core.errors import CagecapError, CalibrationError
from cagecap.core.geometry import CameraModel
from cagecap.core.rig import Rig
from cagecap.core.session import CameraTake, SessionReader
from cagecap.track.calib.bundle import BundleOptions, BundleResult, bundle_adjust
from cagecap.track.calib.wand import WandFinder, WandSpec, find_wand
from cagecap.track.calib.wand_init import initialise, normalise, triangulate
from tqdm import tqdm


@dataclass(frozen=True)
class WandOptions:
    spec: WandSpec
    finder: WandFinder = WandFinder()
    bundle: BundleOptions = BundleOptions()
    min_frames: int = 10      # a camera with fewer wand frames cannot be calibrated (error)
    few_frames: int = 100     # a camera with fewer wand frames is flagged in the report
    exclude: tuple[str, ...] = ()
    progress: bool = True


@dataclass(frozen=True)
class CameraReport:
    id: str
    wand_frames: int          # frames in which the whole wand was found
    observations: int         # marker observations in the final bundle adjustment
    rms_px: float
    wand_error_mean_mm: float  # freely triangulated wand length - true length, frames this camera saw
    wand_error_std_mm: float
    flag: str = ""            # why this camera's calibration is weak ("" = fine)


@dataclass
class WandObservations:
    rig: Rig                  # the session's rig (intrinsics)
    camera_ids: list[str]
    intrinsics: list[CameraModel]
    frames: np.ndarray        # (F,) frame numbers
    obs: np.ndarray           # (F, C, M, 2) px raw wand markers, NaN = not found
    blob_counts: np.ndarray   # (F, C) blobs per frame


@dataclass
class WandCalibration:
    data: WandObservations
    cameras: list[CameraModel]       # final, in the bundle's world until aligned
    reports: list[CameraReport]
    bundle: BundleResult
    wand_error_mean_mm: float
    wand_error_std_mm: float
    warnings: list[str] = field(default_factory=list)


def _take_blobs(reader: SessionReader, cam_id: str, progress: bool) -> dict[int, np.ndarray]:
    take: CameraTake = reader.camera(cam_id)
    if take.has_blobs():
        return take.blobs()
    if not take.has_images:
        raise CalibrationError(f"camera {cam_id}: {take.folder} has neither blobs.csv nor images to detect from")
    from cagecap.detect.detector import Detector

    det = Detector.from_camera(reader.rig.camera(cam_id), base_dir=reader.path)
    out = {}
    try:
        for f in tqdm(take.frames, desc=f"detecting {cam_id}", unit="frame", disable=not progress, leave=False):
            out[int(f)] = det.detect(take.image(int(f)))
    finally:
        take.close()
    return out


def load_wand_observations(session: str | Path, opt: WandOptions) -> WandObservations:
    """A session folder -> the wand found in every camera's frames."""
    try:
        reader = SessionReader(session)
    except CagecapError as exc:
        raise CalibrationError(str(exc)) from exc
    ids = [c for c in reader.camera_ids if c not in opt.exclude]
    unknown = [c for c in opt.exclude if c not in reader.camera_ids]
    if unknown:
        raise CalibrationError(f"--exclude: no camera {', '.join(unknown)} in {session} "
                               f"(have: {', '.join(reader.camera_ids)})")
    intr = []
    for cid in ids:
        cfg = reader.rig.camera(cid)
        if cfg.calibration is None:
            raise CalibrationError(f"camera {cid}: {reader.path / 'rig.yaml'} holds no intrinsics (K, dist) for it; "
                                   "calibrate them first (cagecap calibrate intrinsics) and put them in the rig")
        cal = cfg.calibration
        intr.append(CameraModel(K=cal.K, dist=cal.dist, image_size=cfg.resolution))
    per_cam = [_take_blobs(reader, cid, opt.progress) for cid in ids]
    frames = np.array(sorted(set().union(*[set(b) for b in per_cam])), dtype=np.int64)
    if frames.size == 0:
        raise CalibrationError(f"{session}: no frames recorded")
    empty = np.zeros((0, 2))
    F, C, M = frames.size, len(ids), opt.spec.markers
    obs = np.full((F, C, M, 2), np.nan)
    counts = np.zeros((F, C), np.int64)
    for c, blobs in enumerate(tqdm(per_cam, desc="finding the wand", unit="cam", disable=not opt.progress,
                                   leave=False)):
        xy = [blobs_xy(blobs[int(f)]) if int(f) in blobs else empty for f in frames]
        counts[:, c] = [len(p) for p in xy]
        obs[:, c] = find_wand(xy, intr[c], opt.spec, opt.finder)
    return WandObservations(reader.rig, ids, intr, frames, obs, counts)


def wand_lengths(cams: list[CameraModel | None], obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(F, C, M, 2) px -> (F,) mm freely triangulated end-to-end wand length (NaN: < 2 cameras), (F, C) used."""
    F, C, M, _ = obs.shape
    use = np.array([c is not None for c in cams])
    xn = normalise(obs, [c if c is not None else CameraModel(K=np.eye(3)) for c in cams])
    full = ~np.any(np.isnan(xn[..., 0]), axis=2) & use[None]
    xn[~full] = np.nan
    R = np.stack([c.R if c is not None else np.eye(3) for c in cams])
    t = np.stack([c.t if c is not None else np.zeros(3) for c in cams])
    X, _ = triangulate(xn.transpose(0, 2, 1, 3).reshape(F * M, C, 2), R, t, use)
    X = X.reshape(F, M, 3)
    return np.linalg.norm(X[:, -1] - X[:, 0], axis=1), full


def calibrate_wand(data: WandObservations, opt: WandOptions) -> WandCalibration:
    """Wand observations -> bundle-adjusted cameras (world of the reference camera) and per-camera reports."""
    F, C, M, _ = data.obs.shape
    full = ~np.any(np.isnan(data.obs[..., 0]), axis=2)
    per_cam = full.sum(axis=0)
    never = [data.camera_ids[c] for c in range(C) if per_cam[c] == 0]
    if never:
        raise CalibrationError(f"camera(s) {', '.join(never)} never saw the wand ({M} collinear markers) in any of "
                               f"{F} frames: check the camera and its blobs, or leave it out with --exclude")
    weak = [f"{data.camera_ids[c]} ({per_cam[c]})" for c in range(C) if per_cam[c] < opt.min_frames]
    if weak:
        raise CalibrationError(f"camera(s) {', '.join(weak)} saw the whole wand in fewer than {opt.min_frames} "
                               "frames: wave the wand in their view longer, or leave them out with --exclude")
    f_px = np.array([c.K[0, 0] for c in data.intrinsics])
    xn = normalise(data.obs, data.intrinsics)
    init = initialise(xn, opt.spec, f_px, opt.min_frames)
    if not init.registered.all():
        lost = [data.camera_ids[c] for c in range(C) if not init.registered[c]]
        raise CalibrationError(f"camera(s) {', '.join(lost)} could not be placed: too few wand frames shared with "
                               "cameras already placed; wave the wand where they overlap with others")
    obs = data.obs
    if M == 2:  # the initialisation ordered the two markers consistently; carry that order over
        obs = obs.copy()
        obs[init.swapped] = obs[init.swapped][:, ::-1]
    res = bundle_adjust(obs, data.intrinsics, init.R, init.t, init.registered, init.reference, init.X,
                        opt.spec, opt.bundle)
    cams = [c for c in res.cameras if c is not None]
    lengths, seen = wand_lengths(list(res.cameras), obs)
    err = lengths - opt.spec.length_mm
    reports, warnings = [], []
    for c in range(C):
        m = res.obs_c == c
        r = res.residuals[m]
        e = err[seen[:, c] & ~np.isnan(err)]
        flag = ""
        if per_cam[c] < opt.few_frames:
            flag = f"saw the whole wand in only {per_cam[c]} frames (< {opt.few_frames}): weakly calibrated"
        rms = float(np.sqrt(np.mean(np.sum(r * r, axis=1)))) if r.size else float("nan")
        if not flag and rms > 1.0:
            flag = f"RMS {rms:.2f} px is high: wrong intrinsics, or wand misidentified"
        if flag:
            warnings.append(f"camera {data.camera_ids[c]}: {flag}")
        reports.append(CameraReport(data.camera_ids[c], int(per_cam[c]), int(m.sum()), rms,
                                    float(np.mean(e)) if e.size else float("nan"),
                                    float(np.std(e)) if e.size else float("nan"), flag))
    ok = ~np.isnan(err)
    return WandCalibration(data, cams, reports, res, float(np.mean(err[ok])) if ok.any() else float("nan"),
                           float(np.std(err[ok])) if ok.any() else float("nan"), warnings)
