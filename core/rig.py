"""The rig file: cameras, sync, detector and tracker settings, strictly validated.

``load_rig(path)`` reads YAML, checks every key (unknown keys are errors) and raises one
:class:`ConfigError` listing every problem with its path, e.g.
``cameras[2].calibration.K: expected 3x3``.  ``Rig.to_dict()`` / ``save_rig`` write it back so
that load -> save -> load round-trips.  The schema is documented in docs/rig.md.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from cagecap.core import plugins
from cagecap.core import validation as v
from cagecap.core.errors import ConfigError
from cagecap.core.geometry import CameraModel

BACKENDS = ("synthetic", "file", "genicam", "v4l2")
SYNC_MODES = ("software", "hardware", "freerun")
PIXEL_FORMATS = ("Mono8", "Mono10", "Mono12", "Mono16", "BayerRG8", "BayerGR8", "BayerBG8", "BayerGB8",
                 "RGB8", "BGR8", "RGBa8", "BGRa8")

# Backend-specific keys of a camera's ``source:`` mapping (see docs/rig.md).
BACKEND_OPTIONS: dict[str, tuple[str, ...]] = {
    "synthetic": ("seed", "noise_dn", "static_reflections", "drop_frames", "marker_style", "background",
                  "spot_gain"),
    "file": ("session", "camera", "pace"),
    "genicam": ("cti", "serial", "user_id", "model", "vendor", "trigger_source", "trigger_activation",
                "num_buffers", "buffer_mode", "chunk_data", "fetch_timeout_ms", "acquisition_frame_rate",
                "device_id", "offset_x", "offset_y"),
    "v4l2": ("device", "fourcc", "buffer_count", "api"),
}


@dataclass(frozen=True)
class SyncConfig:
    mode: str = "software"
    trigger_endpoint: str = "tcp://127.0.0.1:5560"  # software trigger master PUB
    trigger_line: str = "Line0"  # hardware trigger input line
    frame_group_tolerance: float = 0.5  # free run: group within this fraction of a period

    def to_dict(self) -> dict:
        return {"mode": self.mode, "trigger_endpoint": self.trigger_endpoint,
                "trigger_line": self.trigger_line, "frame_group_tolerance": self.frame_group_tolerance}


@dataclass(frozen=True)
class CameraConfig:
    id: str
    backend: str
    resolution: tuple[int, int]  # width, height
    pixel_format: str = "Mono8"
    fps: float | None = None  # None: the rig's fps
    exposure_us: float | None = None
    gain_db: float | None = None
    source: Mapping[str, Any] = field(default_factory=dict)
    calibration: CameraModel | None = None
    detector: Mapping[str, Any] = field(default_factory=dict)  # validated by detect.config
    host: str | None = None  # informational: which host runs this camera's worker

    @property
    def calibrated(self) -> bool:
        return self.calibration is not None and self.calibration.has_extrinsics

    def to_dict(self) -> dict:
        d: dict[str, Any] = {"id": self.id, "backend": self.backend, "resolution": list(self.resolution)}
        if self.pixel_format != "Mono8":
            d["pixel_format"] = self.pixel_format
        for k in ("fps", "exposure_us", "gain_db", "host"):
            val = getattr(self, k)
            if val is not None:
                d[k] = val
        if self.source:
            d["source"] = copy.deepcopy(dict(self.source))
        if self.calibration is not None:
            d["calibration"] = self.calibration.to_dict()
        if self.detector:
            d["detector"] = copy.deepcopy(dict(self.detector))
        return d


@dataclass(frozen=True)
class Rig:
    name: str
    fps: float
    cameras: tuple[CameraConfig, ...]
    sync: SyncConfig = SyncConfig()
    volume_mm: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    tracker: Mapping[str, Any] = field(default_factory=dict)  # validated by track.config
    synthetic: Mapping[str, Any] = field(default_factory=dict)  # the virtual actor (synth)
    network: Mapping[str, Any] = field(default_factory=dict)
    source_path: str | None = None

    def camera(self, cam_id: str) -> CameraConfig:
        for c in self.cameras:
            if c.id == cam_id:
                return c
        raise ConfigError(f"cameras: no camera with id {cam_id!r} (have: {', '.join(self.camera_ids)})",
                          self.source_path)

    @property
    def camera_ids(self) -> list[str]:
        return [c.id for c in self.cameras]

    def models(self) -> list[CameraModel]:
        """The calibrated camera models in rig order; raises ConfigError when one is missing."""
        missing = [c.id for c in self.cameras if not c.calibrated]
        if missing:
            raise ConfigError(f"cameras {', '.join(missing)} have no full calibration (K, dist, rvec, tvec); "
                              "calibrate first (cagecap calibrate)", self.source_path)
        return [c.calibration for c in self.cameras]  # type: ignore[misc]

    def with_cameras(self, cameras: list[CameraConfig]) -> Rig:
        return replace(self, cameras=tuple(cameras))

    def to_dict(self) -> dict:
        d: dict[str, Any] = {"name": self.name, "fps": self.fps, "sync": self.sync.to_dict()}
        if self.volume_mm is not None:
            d["volume"] = {"min_mm": list(self.volume_mm[0]), "max_mm": list(self.volume_mm[1])}
        if self.network:
            d["network"] = copy.deepcopy(dict(self.network))
        if self.tracker:
            d["tracker"] = copy.deepcopy(dict(self.tracker))
        if self.synthetic:
            d["synthetic"] = copy.deepcopy(dict(self.synthetic))
        d["cameras"] = [c.to_dict() for c in self.cameras]
        return d


NETWORK_KEYS = ("blobs_endpoint", "frames_endpoint", "stats_endpoint", "control_endpoint", "keys")
SYNTHETIC_KEYS = ("motion", "seed", "actor_height_mm", "marker_radius_mm", "colour_markers", "start_frame")


def _calibration(p: v.Problems, raw: Any, path: str, resolution: tuple[int, int]) -> CameraModel | None:
    m = v.mapping(p, raw, path, ("K", "dist", "rvec", "tvec"), required=("K",))
    if not m:
        return None
    K = v.array(p, m, "K", path, (3, 3))
    dist = v.array(p, m, "dist", path, (None,), default=np.zeros(5), what="a list of 4, 5, 8, 12 or 14")
    if dist is not None and dist.size not in (0, 4, 5, 8, 12, 14):
        p.add(v.join(path, "dist"), f"expected 4, 5, 8, 12 or 14 coefficients, got {dist.size}")
    rvec = v.array(p, m, "rvec", path, (3,), default=None)
    tvec = v.array(p, m, "tvec", path, (3,), default=None)
    if (rvec is None) != (tvec is None):
        if ("rvec" in m) != ("tvec" in m):
            p.add(path, "rvec and tvec must be given together")
        rvec = tvec = None
    if K is None:
        return None
    if K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1 or K[1, 0] != 0 or K[0, 0] <= 0 or K[1, 1] <= 0:
        p.add(v.join(path, "K"), "expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
    if dist is None or (dist.size not in (0, 4, 5, 8, 12, 14)):
        dist = np.zeros(5)
    return CameraModel(K=K, dist=dist, rvec=rvec, tvec=tvec, image_size=resolution)


def _camera(p: v.Problems, raw: Any, path: str, recorded: bool = False) -> CameraConfig | None:
    keys = ("id", "backend", "resolution", "pixel_format", "fps", "exposure_us", "gain_db", "source",
            "calibration", "detector", "host")
    m = v.mapping(p, raw, path, keys, required=("id", "backend", "resolution"))
    if not m:
        return None
    cid = v.string(p, m, "id", path, pattern=r"[A-Za-z0-9_-]+")
    # a recorded session's rig names the backend that recorded it, maybe another program's: it is
    # informational there (replay and calibration read the session itself), so any name passes
    backend = v.string(p, m, "backend", path, choices=None if recorded else BACKENDS)
    res = v.array(p, m, "resolution", path, (2,), what="[width, height]")
    resolution = (640, 480)
    if res is not None:
        if np.any(res < 1) or np.any(res != np.round(res)):
            p.add(v.join(path, "resolution"), f"expected two positive integers, got {m['resolution']!r}")
        else:
            resolution = (int(res[0]), int(res[1]))
    pixel_format = v.string(p, m, "pixel_format", path, "Mono8", choices=PIXEL_FORMATS)
    fps = v.number(p, m, "fps", path, None, minimum=0, exclusive_min=True)
    exposure = v.number(p, m, "exposure_us", path, None, minimum=0, exclusive_min=True)
    gain = v.number(p, m, "gain_db", path, None)
    host = v.string(p, m, "host", path, None)
    source: dict = {}
    if "source" in m:
        allowed = None if recorded else BACKEND_OPTIONS.get(backend, ())
        source = v.mapping(p, m["source"], v.join(path, "source"), allowed)
    if backend == "file" and "session" not in source and not recorded:
        p.add(v.join(path, "source.session"), "a file camera needs the recorded session folder")
    calib = None
    if m.get("calibration") is not None:
        calib = _calibration(p, m["calibration"], v.join(path, "calibration"), resolution)
    detector: dict = {}
    if "detector" in m:
        detector = v.mapping(p, m["detector"], v.join(path, "detector"), None)
        plugins.lookup(plugins.RIG_SECTIONS, "detector")(p, detector, v.join(path, "detector"))
    return CameraConfig(id=cid, backend=backend, resolution=resolution, pixel_format=pixel_format, fps=fps,
                        exposure_us=exposure, gain_db=gain, source=source, calibration=calib,
                        detector=detector, host=host)


def rig_from_dict(raw: Any, source: str | None = None, recorded: bool = False) -> Rig:
    """Validate a parsed rig mapping; raises ConfigError naming every problem.

    ``recorded``: the rig.yaml of a recorded session (docs/formats.md), as any program may write it:
    the cameras' ``backend`` and ``source`` say how it was recorded and are not checked against the
    backends of this cagecap (a ``file`` camera needs no ``source``: the session is its source).
    """
    p = v.Problems()
    keys = ("name", "fps", "sync", "volume", "network", "tracker", "synthetic", "cameras")
    m = v.mapping(p, raw, "", keys, required=("name", "fps", "cameras"))
    if not m:
        p.raise_if_any(source)
        raise ConfigError("the rig file is empty", source)
    name = v.string(p, m, "name", "")
    fps = v.number(p, m, "fps", "", minimum=0, exclusive_min=True)
    sync = SyncConfig()
    if "sync" in m:
        s = v.mapping(p, m["sync"], "sync", ("mode", "trigger_endpoint", "trigger_line", "frame_group_tolerance"))
        sync = SyncConfig(
            mode=v.string(p, s, "mode", "sync", "software", choices=SYNC_MODES),
            trigger_endpoint=v.string(p, s, "trigger_endpoint", "sync", SyncConfig.trigger_endpoint),
            trigger_line=v.string(p, s, "trigger_line", "sync", SyncConfig.trigger_line),
            frame_group_tolerance=v.number(p, s, "frame_group_tolerance", "sync", 0.5, minimum=0, maximum=1),
        )
    volume = None
    if "volume" in m:
        vol = v.mapping(p, m["volume"], "volume", ("min_mm", "max_mm"), required=("min_mm", "max_mm"))
        lo = v.array(p, vol, "min_mm", "volume", (3,))
        hi = v.array(p, vol, "max_mm", "volume", (3,))
        if lo is not None and hi is not None:
            if np.any(hi <= lo):
                p.add("volume", "max_mm must exceed min_mm on every axis")
            volume = (tuple(float(x) for x in lo), tuple(float(x) for x in hi))
    network = v.mapping(p, m.get("network"), "network", NETWORK_KEYS) if "network" in m else {}
    for k, val in network.items():
        if k == "keys":  # the CURVE key folder (cagecap keys), relative to the rig file
            if not isinstance(val, str) or not val:
                p.add("network.keys", f"expected a folder made by `cagecap keys init`, got {val!r}")
        elif not isinstance(val, str) or "://" not in val:
            p.add(f"network.{k}", f"expected a ZeroMQ endpoint such as tcp://127.0.0.1:5555, got {val!r}")
    tracker: dict = {}
    if "tracker" in m:
        tracker = v.mapping(p, m["tracker"], "tracker", None)
        plugins.lookup(plugins.RIG_SECTIONS, "tracker")(p, tracker, "tracker")
    synthetic = v.mapping(p, m.get("synthetic"), "synthetic", SYNTHETIC_KEYS) if "synthetic" in m else {}
    cams_raw = m.get("cameras")
    cameras: list[CameraConfig] = []
    if not isinstance(cams_raw, list) or not cams_raw:
        if "cameras" in m:
            p.add("cameras", "expected a non-empty list of cameras")
    else:
        for i, c in enumerate(cams_raw):
            cam = _camera(p, c, f"cameras[{i}]", recorded)
            if cam is not None:
                cameras.append(cam)
        seen: dict[str, int] = {}
        for i, cam in enumerate(cameras):
            if cam.id in seen:
                p.add(f"cameras[{i}].id", f"duplicate camera id {cam.id!r} (also cameras[{seen[cam.id]}])")
            seen.setdefault(cam.id, i)
    p.raise_if_any(source)
    return Rig(name=name, fps=fps, cameras=tuple(cameras), sync=sync, volume_mm=volume,  # type: ignore[arg-type]
               tracker=tracker, synthetic=synthetic, network=network, source_path=source)


def bundled_rig_path(name: str) -> Path | None:
    """``synthetic-8cam`` -> the rig file shipped in rig_configs/, if it exists."""
    from cagecap import rig_configs

    base = Path(rig_configs.__file__).parent
    for cand in (base / name, base / f"{name}.yaml"):
        if cand.is_file():
            return cand
    return None


def resolve_rig_path(path_or_name: str | Path) -> Path:
    p = Path(path_or_name)
    if p.is_file():
        return p
    bundled = bundled_rig_path(str(path_or_name))
    if bundled is not None:
        return bundled
    raise ConfigError(f"rig file {str(path_or_name)!r} not found (neither a file nor a bundled rig: "
                      f"{', '.join(list_bundled_rigs())})")


def list_bundled_rigs() -> list[str]:
    from cagecap import rig_configs

    return sorted(p.stem for p in Path(rig_configs.__file__).parent.glob("*.yaml"))


def load_rig(path: str | Path, recorded: bool = False) -> Rig:
    """Load and validate a rig YAML file (a path, or the name of a bundled rig); ``recorded``: a
    session's rig.yaml (see :func:`rig_from_dict`)."""
    path = resolve_rig_path(path)
    raw = v.read_yaml(path, "rig file")
    return rig_from_dict(raw, str(path), recorded)


def dump_rig(rig: Rig) -> str:
    return yaml.safe_dump(v.plain(rig.to_dict()), sort_keys=False, default_flow_style=None, width=120)


def save_rig(rig: Rig, path: str | Path, header: str | None = None) -> None:
    text = dump_rig(rig)
    if header:
        text = "".join(f"# {line}\n" for line in header.splitlines()) + text
    Path(path).write_text(text)
