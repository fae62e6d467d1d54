"""SyntheticTake: a virtual actor performing a motion in front of a rig's calibrated cameras.

Everything is computed lazily in chunks of frames and is deterministic given the seed, so any
frame of any camera can be asked for in any order (the synthetic camera backend relies on this).
Frame numbers are absolute: ``start_frame .. start_frame + n_frames - 1``.

Option precedence, per camera: keyword arguments > the camera's ``source:`` mapping > the rig's
``synthetic:`` section > defaults (see docs/synthetic.md for every option).
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from cagecap.core.blobs import BLOB_DTYPE, empty_blobs
from cagecap.core.errors import AcquisitionError, ConfigError
from cagecap.core.geometry import CameraModel
from cagecap.core.rig import CameraConfig, Rig
from cagecap.detect.config import DetectorConfig
from cagecap.synth.actor import Actor, default_actor
from cagecap.synth.bodies import prop_pose
from cagecap.synth.motions import MOTIONS, MotionContext, motion_params
from cagecap.synth.render import FrameRenderer, RenderOptions, add_spots, splitmix64, unit_hash
from cagecap.synth.visibility import facing, occluded
from scipy.special import erf

CHUNK = 128
_CACHE_CHUNKS = 4
TIME_ORIGIN_NS = 1_767_225_600_000_000_000  # 2026-01-01T00:00:00Z: fixed so that output is deterministic
IR_PEAK_DN = 220.0
SPOT_SIGMA_PER_RADIUS = 1 / 1.6  # sigma = radius_px / 1.6: the spot's > 60 DN disc is about the marker disc
MIN_SIGMA_PX = 0.55
COLOUR_MARKER_RADIUS_MM = 20.0  # table-tennis balls
TAKE_OPTIONS = ("noise_dn", "static_reflections", "drop_frames", "marker_style", "background", "spot_gain",
                "colour_markers", "actor_height_mm", "marker_radius_mm", "black_level_dn", "facing_limit_deg",
                "cameras", "actor", "gym_exercise_s")
MARKER_STYLES = ("ir", "colour")
BACKGROUNDS = ("none", "cluttered")


@dataclass(frozen=True, eq=False)
class SynthCamera:
    """One camera's resolved synthetic settings."""

    id: str
    index: int
    model: CameraModel
    width: int
    height: int
    seed: int
    noise_dn: float
    static_reflections: int
    drop_frames: tuple[int, ...] | float
    marker_style: str
    background: str
    spot_gain: float
    threshold_dn: float


def _opt(p: list[str], where: str, val: Any, kind: str) -> Any:
    if kind == "number":
        if isinstance(val, bool) or not isinstance(val, int | float) or val < 0:
            p.append(f"{where}: expected a number >= 0, got {val!r}")
            return None
        return float(val)
    if kind == "count":
        if isinstance(val, bool) or not isinstance(val, int) or val < 0:
            p.append(f"{where}: expected an integer >= 0, got {val!r}")
            return None
        return int(val)
    if kind == "drop":
        if isinstance(val, int | float) and not isinstance(val, bool) and 0 <= val < 1:
            return float(val)
        if isinstance(val, list | tuple) and all(isinstance(x, int) and not isinstance(x, bool) for x in val):
            return tuple(sorted(int(x) for x in val))
        p.append(f"{where}: expected a drop rate in [0, 1) or a list of frame numbers, got {val!r}")
        return None
    if kind in ("style", "background"):
        choices = MARKER_STYLES if kind == "style" else BACKGROUNDS
        if val not in choices:
            p.append(f"{where}: expected one of {', '.join(choices)}, got {val!r}")
            return None
        return val
    if kind == "bool":
        if not isinstance(val, bool):
            p.append(f"{where}: expected true or false, got {val!r}")
            return None
        return val
    raise ValueError(kind)


_CAMERA_KEYS = {"seed": "count", "noise_dn": "number", "static_reflections": "count", "drop_frames": "drop",
                "marker_style": "style", "background": "background", "spot_gain": "number"}


def _resolve_camera(cfg: CameraConfig, rig_index: int, index: int, options: Mapping[str, Any], colour_all: bool,
                    problems: list[str]) -> SynthCamera | None:
    """One camera's settings: keyword options > its ``source:`` > the rig-wide defaults."""
    if not cfg.calibrated:
        problems.append(f"cameras[{cfg.id}]: the synthetic cage needs a calibrated camera (K, dist, rvec, tvec)")
        return None
    # default seeds follow the rig order, so that a take of a camera subset renders those cameras the same
    vals: dict[str, Any] = {"seed": 1000 + rig_index, "noise_dn": 2.0, "static_reflections": 0, "drop_frames": (),
                            "marker_style": "colour" if colour_all else "ir",
                            "background": "cluttered" if colour_all else "none", "spot_gain": 1.0}
    for key, kind in _CAMERA_KEYS.items():
        for where, src in ((f"cameras[{cfg.id}].source.{key}", cfg.source), (key, options)):
            if key in src:
                val = _opt(problems, where, src[key], kind)
                if val is not None:
                    vals[key] = val
    if vals["marker_style"] == "colour" and "background" not in cfg.source and "background" not in options:
        vals["background"] = "cluttered"
    threshold = float((cfg.detector or {}).get("threshold", DetectorConfig.threshold))
    return SynthCamera(id=cfg.id, index=index, model=cfg.calibration,  # type: ignore[arg-type]
                       width=cfg.resolution[0], height=cfg.resolution[1], threshold_dn=threshold, **vals)


class SyntheticTake:
    """The virtual actor in a rig: truth (3D markers, joints), projections, visibility, blobs, frames."""

    def __init__(self, rig: Rig, motion: str | None = None, n_frames: int = 1000, seed: int | None = None,
                 start_frame: int | None = None, **options: Any):
        unknown = sorted(set(options) - set(TAKE_OPTIONS))
        if unknown:
            raise ConfigError(f"SyntheticTake: unknown option(s) {', '.join(unknown)} "
                              f"(allowed: {', '.join(TAKE_OPTIONS)})")
        syn: Mapping[str, Any] = rig.synthetic or {}
        problems: list[str] = []
        self.rig = rig
        self.motion = str(motion if motion is not None else syn.get("motion", "walk"))
        if self.motion not in MOTIONS:
            problems.append(f"synthetic.motion: expected one of {', '.join(MOTIONS)}, got {self.motion!r}")
        self.seed = _opt(problems, "synthetic.seed", seed if seed is not None else syn.get("seed", 0), "count") or 0
        self.start_frame = _opt(problems, "synthetic.start_frame",
                                start_frame if start_frame is not None else syn.get("start_frame", 0), "count") or 0
        self.n_frames = int(n_frames)
        if self.n_frames < 1:
            problems.append(f"n_frames: expected >= 1, got {n_frames}")
        colour_all = bool(_opt(problems, "synthetic.colour_markers",
                               options.get("colour_markers", syn.get("colour_markers", False)), "bool"))
        actor = options.get("actor")
        if actor is None:
            height = _opt(problems, "synthetic.actor_height_mm",
                          options.get("actor_height_mm", syn.get("actor_height_mm", 1770.0)), "number")
            default_r = COLOUR_MARKER_RADIUS_MM if colour_all else 7.0
            radius = _opt(problems, "synthetic.marker_radius_mm",
                          options.get("marker_radius_mm", syn.get("marker_radius_mm", default_r)), "number")
            if height is not None and not 500 <= height <= 2500:
                problems.append(f"synthetic.actor_height_mm: expected 500..2500 mm, got {height}")
            elif not problems:
                actor = default_actor(height, radius)
        self.black_level_dn = float(options.get("black_level_dn", 4.0))
        self.facing_limit_deg = float(options.get("facing_limit_deg", 90.0))
        cam_ids = options.get("cameras")
        cams_cfg = [c for c in rig.cameras if cam_ids is None or c.id in cam_ids]
        if cam_ids is not None and len(cams_cfg) != len(cam_ids):
            problems.append(f"cameras: unknown camera id in {list(cam_ids)!r} (rig has {', '.join(rig.camera_ids)})")
        rig_index = {c.id: i for i, c in enumerate(rig.cameras)}
        self.cameras: list[SynthCamera] = []
        for cfg in cams_cfg:
            cam = _resolve_camera(cfg, rig_index[cfg.id], len(self.cameras), options, colour_all, problems)
            if cam is not None:
                self.cameras.append(cam)
        if problems:
            raise ConfigError(problems, rig.source_path)
        self.actor: Actor = actor  # type: ignore[assignment]
        vol = rig.volume_mm
        if vol is not None:
            centre = ((vol[0][0] + vol[1][0]) / 2, (vol[0][1] + vol[1][1]) / 2)
            room = min(vol[1][0] - vol[0][0], vol[1][1] - vol[0][1]) / 2
        else:
            centre, room = (0.0, 0.0), 1500.0
        ex_s = options.get("gym_exercise_s")
        self._ctx = MotionContext(self.actor, self.n_frames, float(rig.fps), self.seed, centre, room,
                                  None if ex_s is None else float(ex_s))
        self._chunks: OrderedDict[int, dict[str, np.ndarray]] = OrderedDict()
        self._cam_chunks: OrderedDict[tuple[int, int], dict[str, np.ndarray]] = OrderedDict()
        self._renderers: dict[int, FrameRenderer] = {}
        self._reflections: dict[int, np.ndarray] = {}

    # ------------------------------------------------------------------ names and frames
    @property
    def labels(self) -> list[str]:
        """The actor's markers, then every prop's (in ``actor.props`` order)."""
        return list(self.actor.labels) + [lab for p in self.actor.props for lab in p.labels]

    @property
    def prop_names(self) -> list[str]:
        return [p.name for p in self.actor.props]

    @property
    def joint_names(self) -> list[str]:
        return list(self.actor.skeleton.joint_names)

    @property
    def camera_ids(self) -> list[str]:
        return [c.id for c in self.cameras]

    @property
    def fps(self) -> float:
        return float(self.rig.fps)

    @property
    def frames(self) -> np.ndarray:
        """(F,) int64 frame numbers of the take."""
        return np.arange(self.start_frame, self.start_frame + self.n_frames, dtype=np.int64)

    def timestamp_ns(self, frame: int) -> int:
        """Trigger time of ``frame``: a fixed origin + frame / fps (identical on every camera)."""
        return TIME_ORIGIN_NS + int(round(frame * 1e9 / self.fps))

    def camera(self, cam: int | str) -> SynthCamera:
        if isinstance(cam, str):
            for c in self.cameras:
                if c.id == cam:
                    return c
            raise ConfigError(f"synthetic take: no camera {cam!r} (have: {', '.join(self.camera_ids)})")
        if not 0 <= int(cam) < len(self.cameras):
            raise ConfigError(f"synthetic take: camera index {cam} out of range (0..{len(self.cameras) - 1})")
        return self.cameras[int(cam)]

    def is_dropped(self, cam: int | str, frame: int) -> bool:
        """Whether ``frame`` is missing for this camera (absent from its frames.csv)."""
        c = self.camera(cam)
        if isinstance(c.drop_frames, float):
            return c.drop_frames > 0 and unit_hash(self.seed, c.seed, frame, 0xD209) < c.drop_frames
        return int(frame) in c.drop_frames

    def dropped_frames(self, cam: int | str) -> np.ndarray:
        """(D,) int64: the take's frames this camera drops."""
        return np.array([f for f in self.frames if self.is_dropped(cam, int(f))], dtype=np.int64)

    # ------------------------------------------------------------------ 3D truth
    def _index(self, frame: int) -> int:
        i = int(frame) - self.start_frame
        if not 0 <= i < self.n_frames:
            raise AcquisitionError(f"synthetic take: frame {frame} is outside the take "
                                   f"[{self.start_frame}, {self.start_frame + self.n_frames})")
        return i

    def _chunk(self, c: int) -> dict[str, np.ndarray]:
        if c in self._chunks:
            self._chunks.move_to_end(c)
            return self._chunks[c]
        a = self.actor
        skel = a.skeleton
        idx = np.arange(c * CHUNK, min((c + 1) * CHUNK, self.n_frames))
        params = motion_params(self.motion, self._ctx, idx)
        G = skel.forward(params)
        Gm = G[:, a.marker_joint, :3, :3]
        markers = skel.points(params, a.marker_joint, a.marker_offset, transforms=G)
        normals = np.einsum("fmij,mj->fmi", Gm, a.marker_normal)
        prop_R = np.zeros((idx.size, len(a.props), 3, 3))
        prop_t = np.zeros((idx.size, len(a.props), 3))
        for k, prop in enumerate(a.props):  # props move on their own (attached to nothing)
            R, t = prop_pose(k, self.seed, idx, self._ctx.fps, self._ctx.centre_xy, self._ctx.room_radius_mm)
            prop_R[:, k], prop_t[:, k] = R, t
            markers = np.concatenate([markers, np.einsum("fij,kj->fki", R, prop.offset) + t[:, None]], axis=1)
            normals = np.concatenate([normals, np.einsum("fij,kj->fki", R, prop.normal)], axis=1)
        data = {
            "params": params,
            "joints": G[..., :3, 3].copy(),
            "markers": markers,
            "normals": normals,
            "prop_R": prop_R,
            "prop_t": prop_t,
            "cap_a": skel.points(params, a.capsule_joint, a.capsule_a, transforms=G),
            "cap_b": skel.points(params, a.capsule_joint, a.capsule_b, transforms=G),
            "sph_c": skel.points(params, a.sphere_joint, a.sphere_centre, transforms=G),
        }
        self._chunks[c] = data
        while len(self._chunks) > _CACHE_CHUNKS:
            self._chunks.popitem(last=False)
        return data

    def _get(self, key: str, frame: int) -> np.ndarray:
        i = self._index(frame)
        return self._chunk(i // CHUNK)[key][i % CHUNK]

    def markers(self, frame: int) -> np.ndarray:
        """-> (M, 3) mm world marker centres (truth), in ``labels`` order."""
        return self._get("markers", frame).copy()

    def joints(self, frame: int) -> np.ndarray:
        """-> (J, 3) mm world joint positions, in ``joint_names`` order."""
        return self._get("joints", frame).copy()

    def prop_poses(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """-> R (K, 3, 3), t (K, 3) mm: each prop's pose (prop frame -> world) in ``prop_names`` order."""
        return self._get("prop_R", frame).copy(), self._get("prop_t", frame).copy()

    def params(self, frame: int) -> np.ndarray:
        """-> (P,) the skeleton pose (rad, mm) in ``actor.skeleton.param_names`` order."""
        return self._get("params", frame).copy()

    def range_arrays(self, key: str, first: int, count: int) -> np.ndarray:
        """``key`` (markers|joints|params|normals|prop_R|prop_t) for ``count`` frames from ``first``
        -> stacked (F, ...)."""
        out = [self._get(key, f) for f in range(first, first + count)]
        return np.stack(out) if out else np.zeros((0,) + self._chunk(0)[key].shape[1:])

    # ------------------------------------------------------------------ per camera
    def _cam_chunk(self, cam: SynthCamera, c: int) -> dict[str, np.ndarray]:
        key = (cam.index, c)
        if key in self._cam_chunks:
            self._cam_chunks.move_to_end(key)
            return self._cam_chunks[key]
        d = self._chunk(c)
        X = d["markers"]
        F, M = X.shape[:2]
        m = cam.model
        Xc = m.world_to_camera(X.reshape(-1, 3)).reshape(F, M, 3)
        depth = Xc[..., 2]
        uv = m.project(X.reshape(-1, 3)).reshape(F, M, 2)
        ok = (depth > 1.0) & m.in_image(uv.reshape(-1, 2)).reshape(F, M)
        # beyond the field of view a distortion polynomial can fold points back into the image
        with np.errstate(divide="ignore", invalid="ignore"):
            r2 = (Xc[..., 0] ** 2 + Xc[..., 1] ** 2) / depth ** 2
        ok &= r2 <= self._fov_r2(cam)
        ok &= facing(X, d["normals"], m.center, self.facing_limit_deg)
        a = self.actor
        ok &= ~occluded(X, m.center, d["cap_a"], d["cap_b"], a.capsule_radius, d["sph_c"], a.sphere_radius)
        out = {"uv": uv, "depth": depth, "visible": ok}
        self._cam_chunks[key] = out
        while len(self._cam_chunks) > _CACHE_CHUNKS * max(1, len(self.cameras)):
            self._cam_chunks.popitem(last=False)
        return out

    def _fov_r2(self, cam: SynthCamera) -> float:
        """Squared normalised radius just beyond the image corners (undistorted), with 10 % margin."""
        w, h = cam.width, cam.height
        corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5]])
        r2 = float(np.max(np.sum(cam.model.pixels_to_normalised(corners) ** 2, axis=1))) * 1.21
        return r2 if np.isfinite(r2) else np.inf  # undistortion diverged: no extra limit

    def _cam_get(self, cam: int | str, key: str, frame: int) -> np.ndarray:
        c = self.camera(cam)
        i = self._index(frame)
        return self._cam_chunk(c, i // CHUNK)[key][i % CHUNK]

    def projections(self, cam: int | str, frame: int) -> np.ndarray:
        """-> (M, 2) px raw (distorted) image coordinates of every marker (NaN behind the camera)."""
        return self._cam_get(cam, "uv", frame).copy()

    def visible(self, cam: int | str, frame: int) -> np.ndarray:
        """-> (M,) bool: in the image, in front, facing the camera and not hidden by the body."""
        return self._cam_get(cam, "visible", frame).copy()

    def spot_radius_px(self, cam: int | str, frame: int) -> np.ndarray:
        """-> (M,) px: the marker's apparent radius f * r / Z."""
        c = self.camera(cam)
        f = 0.5 * (c.model.K[0, 0] + c.model.K[1, 1])
        with np.errstate(divide="ignore", invalid="ignore"):
            return f * self.actor.marker_radius_mm / self._cam_get(c.index, "depth", frame)

    def static_reflections(self, cam: int | str) -> np.ndarray:
        """-> (K, 4): x px, y px, radius px, peak DN of the camera's fixed reflections."""
        c = self.camera(cam)
        if c.index not in self._reflections:
            rng = np.random.default_rng([self.seed, c.seed, 0x0EF1])
            k = c.static_reflections
            refl = np.column_stack([rng.uniform(10, c.width - 11, k), rng.uniform(10, c.height - 11, k),
                                    rng.uniform(1.0, 3.5, k), rng.uniform(170, 255, k)])
            self._reflections[c.index] = refl.reshape(-1, 4)
        return self._reflections[c.index]

    def _spots(self, c: SynthCamera, frame: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """-> centres (N, 2) px, radius (N,) px, peak (N,) DN, marker index (N,) (-1 = reflection)."""
        vis = self._cam_get(c.index, "visible", frame)
        idx = np.flatnonzero(vis)
        uv = self._cam_get(c.index, "uv", frame)[idx]
        rad = self.spot_radius_px(c.index, frame)[idx]
        peak = np.full(idx.size, IR_PEAK_DN * c.spot_gain)
        refl = self.static_reflections(c.index)
        if refl.shape[0]:
            uv = np.vstack([uv, refl[:, :2]])
            rad = np.concatenate([rad, refl[:, 2]])
            peak = np.concatenate([peak, refl[:, 3] * c.spot_gain])
            idx = np.concatenate([idx, np.full(refl.shape[0], -1)])
        return uv, rad, peak, idx

    def renderer(self, cam: int | str) -> FrameRenderer:
        c = self.camera(cam)
        if c.index not in self._renderers:
            self._renderers[c.index] = FrameRenderer(RenderOptions(
                width=c.width, height=c.height, noise_dn=c.noise_dn, black_level_dn=self.black_level_dn,
                colour=c.marker_style == "colour", background=c.background,
                seed=splitmix64(self.seed, c.seed) & 0x7FFFFFFF))
        return self._renderers[c.index]

    def render(self, cam: int | str, frame: int) -> np.ndarray:
        """-> the camera's frame: (H, W) uint8 IR-style, or (H, W, 3) uint8 BGR with colour markers."""
        c = self.camera(cam)
        r = self.renderer(c.index)
        uv, rad, peak, idx = self._spots(c, frame)
        if c.marker_style == "colour":
            balls = idx >= 0
            img = r.render_colour(frame, uv[balls], rad[balls])
            # reflections stay specular white spots
            sig = np.maximum(rad[~balls] * SPOT_SIGMA_PER_RADIUS, MIN_SIGMA_PX)
            return add_spots(img, uv[~balls], sig, peak[~balls])
        sigma = np.maximum(rad * SPOT_SIGMA_PER_RADIUS, MIN_SIGMA_PX)
        return r.render_ir(frame, uv, sigma, peak)

    def blobs(self, cam: int | str, frame: int, noise_px: float = 0.0) -> np.ndarray:
        """-> BLOB_DTYPE (N,): the ideal detections of the rendered frame, raster order.

        One blob per visible marker (and static reflection) at its true projection (+ Gaussian
        noise of ``noise_px`` px per axis, seeded per camera and frame); spots whose discs touch
        are merged into one blob at their flux-weighted centroid, as a detector would see them.
        area/radius/peak/mean are those of the spot above the camera's detector threshold.
        """
        c = self.camera(cam)
        uv, rad, peak, _ = self._spots(c, frame)
        if uv.shape[0] == 0:
            return empty_blobs()
        if c.marker_style == "colour":
            sigma = rad / 2.0
            r_thr = rad
            area = np.pi * rad ** 2
            flux = area
            mean = np.full(rad.size, 160.0)
        else:
            sigma = np.maximum(rad * SPOT_SIGMA_PER_RADIUS, MIN_SIGMA_PX)
            ratio = np.maximum(np.minimum(peak, 255.0) / max(c.threshold_dn, 1.0), 1.0)
            r_thr = np.maximum(sigma * np.sqrt(2 * np.log(ratio)), 0.5)
            area = np.maximum(np.pi * r_thr ** 2, 1.0)
            flux = peak * 2 * np.pi * sigma ** 2
            # mean of the profile over the above-threshold disc; peak = the centre pixel's value
            mean = peak * (1 - np.exp(-r_thr ** 2 / (2 * sigma ** 2))) * 2 * sigma ** 2 / r_thr ** 2
            peak = flux * erf(1 / (2 * np.sqrt(2) * sigma)) ** 2
        groups = _touching_groups(uv, r_thr)
        n = int(groups.max()) + 1
        wsum = np.bincount(groups, flux, n)
        out = np.zeros(n, dtype=BLOB_DTYPE)
        out["x"] = np.bincount(groups, flux * uv[:, 0], n) / wsum
        out["y"] = np.bincount(groups, flux * uv[:, 1], n) / wsum
        out["area"] = np.bincount(groups, area, n)
        gpeak = np.zeros(n)
        np.maximum.at(gpeak, groups, np.minimum(peak, 255.0))
        out["peak"] = gpeak
        out["mean"] = np.bincount(groups, mean * area, n) / out["area"]
        counts = np.bincount(groups, minlength=n)
        out["roundness"] = 1.0
        for g in np.flatnonzero(counts > 1):  # merged spots: minor/major axis ratio of the union's moments
            sel = groups == g
            w = flux[sel] / flux[sel].sum()
            d = uv[sel] - (out["x"][g], out["y"][g])
            cov = np.einsum("k,ki,kj->ij", w, d, d) + np.eye(2) * np.sum(w * sigma[sel] ** 2)
            ev = np.linalg.eigvalsh(cov)
            out["roundness"][g] = np.sqrt(max(ev[0], 0.0) / ev[1])
        out["radius"] = np.sqrt(out["area"] / np.pi)
        if noise_px > 0:
            rng = np.random.default_rng([self.seed, c.seed, int(frame), 0xB10B])
            out["x"] += rng.normal(0, noise_px, n)
            out["y"] += rng.normal(0, noise_px, n)
        return out[np.lexsort((out["x"], out["y"]))]


def _touching_groups(uv: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """(N, 2) px, (N,) px -> (N,) group id: spots whose discs overlap are one group (ids in order)."""
    n = uv.shape[0]
    d = np.linalg.norm(uv[:, None] - uv[None], axis=2)
    adj = d < radius[:, None] + radius[None, :]
    if not np.any(adj[~np.eye(n, dtype=bool)]):
        return np.arange(n)
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components

    _, labels = connected_components(csr_matrix(adj), directed=False)
    return np.asarray(labels, dtype=np.int64)
