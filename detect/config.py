"""Schema of a camera's ``detector:`` section in the rig file, and its frozen form.

``validate_detector(problems, raw, path)`` is what cagecap.core.rig calls (through the
``cagecap.rig_sections`` entry point) while loading a rig: it appends every problem with its path
(``cameras[2].detector.colour.tolerance: must be >= 0``).
``DetectorConfig.from_mapping(raw)`` validates and returns the frozen config (raising one
ConfigError), and ``DetectorConfig.to_dict()`` gives back the rig mapping (only non-default keys),
so ``from_mapping(cfg.to_dict()) == cfg``.  The keys are documented in docs/detection.md.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

from cagecap.core import validation as v
from cagecap.core.errors import ConfigError

SEGMENTATIONS = ("intensity", "colour", "hough")
POLARITIES = ("bright", "dark")
CENTRES = ("weighted", "mean", "circle_fit", "hough")
BAYER_MODES = ("raw", "demosaic")
MORPH_OPS = ("none", "erode", "open")
MORPH_SHAPES = ("ellipse", "rect", "cross")
BACKGROUND_MODES = ("none", "subtract", "chroma")
COLOUR_SPACES = ("rgb", "hsv")


@dataclass(frozen=True)
class MorphologyConfig:
    op: str = "none"            # none | erode | open, applied to the binary blob pixels
    shape: str = "ellipse"      # structuring element: ellipse | rect | cross
    size_px: int = 3            # structuring element side, px (odd)
    iterations: int = 1


@dataclass(frozen=True)
class BackgroundConfig:
    mode: str = "none"          # none | subtract (stored empty-scene image) | chroma (uniform screen)
    image: str | None = None    # subtract: empty-scene image file (relative: to the detector's base_dir)
    blur_px: int = 0            # subtract: box-blur frame and background first (odd side, 0 = off)
    threshold: float = 25.0     # subtract + colour/hough: foreground where |frame - background| > this
    colour: tuple[int, int, int] = (0, 177, 64)  # chroma: the screen colour, RGB
    tolerance: float = 40.0     # chroma: a pixel is screen when no channel deviates more than this


@dataclass(frozen=True)
class ColourConfig:
    space: str = "rgb"          # rgb: per-channel tolerance; hsv: hue distance
    target: tuple[int, int, int] = (255, 128, 0)  # RGB, 0-255 (pick it with detect.pick_colour)
    tolerance: float = 40.0     # rgb: max deviation of any channel, DN
    hue_tolerance_deg: float = 12.0  # hsv: max hue distance, degrees
    min_saturation: float = 60.0     # hsv: 0-255
    min_value: float = 40.0          # hsv: 0-255


@dataclass(frozen=True)
class HoughConfig:
    radius_px: float = 8.0
    radius_tolerance_px: float = 3.0
    min_distance_px: float = 0.0     # 0: 2 * radius
    edge_threshold: float = 100.0    # Canny high threshold (HoughCircles param1)
    accumulator_threshold: float = 12.0  # votes (HoughCircles param2); lower finds more circles
    blur_px: int = 3                 # Gaussian blur before the transform (odd, 0 = off)


@dataclass(frozen=True)
class MaskShape:
    kind: str                        # rect | polygon
    points: tuple[tuple[float, float], ...]  # rect: ((x, y), (w, h)); polygon: vertices, px

    def to_dict(self) -> dict:
        if self.kind == "rect":
            (x, y), (w, h) = self.points
            return {"rect": [x, y, w, h]}
        return {"polygon": [list(p) for p in self.points]}


@dataclass(frozen=True)
class AutomaskConfig:
    frames: int = 30                 # empty-volume frames to learn from
    min_fraction: float = 0.5        # a pixel lit in at least this fraction of them is masked
    dilate_px: int = 2               # grow the learnt mask by this many px
    image: str | None = None         # a saved mask PNG (non-zero = masked) to load at start


@dataclass(frozen=True)
class TemporalConfig:
    enabled: bool = False
    max_distance_px: float = 25.0    # extras farther than this from every previous blob are dropped
    slack: int = 0                   # blobs allowed above the previous frame's count


@dataclass(frozen=True)
class DetectorConfig:
    segmentation: str = "intensity"
    threshold: float = 60.0          # DN on the 8-bit scale (Mono16 compares against threshold * 256)
    polarity: str = "bright"         # dark: markers darker than the background (inverted first)
    bayer: str = "raw"               # Bayer formats: detect on the raw mosaic or demosaic first
    centre: str = "weighted"
    min_area_px: float = 1.0
    max_area_px: float = 0.0         # 0 = no limit
    min_roundness: float = 0.0       # 0-1, minor/major axis ratio
    max_aspect: float = 0.0          # bounding-box long/short side; 0 = no limit
    max_markers: int = 0             # 0 = no limit
    tighten_step: float = 10.0       # DN (or colour tolerance DN) per tightening step
    max_tighten_steps: int = 5
    morphology: MorphologyConfig = MorphologyConfig()
    background: BackgroundConfig = BackgroundConfig()
    colour: ColourConfig = ColourConfig()
    hough: HoughConfig = HoughConfig()
    masks: tuple[MaskShape, ...] = ()
    automask: AutomaskConfig = AutomaskConfig()
    temporal: TemporalConfig = TemporalConfig()

    @classmethod
    def from_mapping(cls, raw: Mapping[str, Any] | None, path: str = "detector") -> DetectorConfig:
        """Validate a rig ``detector:`` mapping; raises ConfigError listing every problem with its path."""
        p = v.Problems()
        cfg = _parse(p, raw or {}, path)
        p.raise_if_any()
        return cfg

    def to_dict(self) -> dict[str, Any]:
        """The rig mapping of this config: only keys that differ from the defaults."""
        out: dict[str, Any] = {}
        default = DetectorConfig()
        for f in fields(self):
            val, dval = getattr(self, f.name), getattr(default, f.name)
            if val == dval:
                continue
            if f.name == "masks":
                out["masks"] = [m.to_dict() for m in val]
            elif hasattr(val, "__dataclass_fields__"):
                sub = {k: (list(x) if isinstance(x, tuple) else x) for k, x in asdict(val).items()
                       if x != getattr(dval, k)}
                out[f.name] = sub
            else:
                out[f.name] = val
        return out

    def merged(self, changes: Mapping[str, Any], path: str = "detector") -> DetectorConfig:
        """A new config with ``changes`` (a partial rig mapping, sections merged key by key) applied."""
        if not isinstance(changes, Mapping):
            raise ConfigError(f"{path}: expected a mapping of detector settings, got {type(changes).__name__}")
        base = self.to_dict()
        for k, val in changes.items():
            if isinstance(val, Mapping) and isinstance(base.get(k), Mapping):
                base[k] = {**base[k], **val}
            else:
                base[k] = val
        return DetectorConfig.from_mapping(base, path)

    def replace(self, **kw: Any) -> DetectorConfig:
        return replace(self, **kw)


TOP_KEYS = tuple(f.name for f in fields(DetectorConfig))


def validate_detector(p: v.Problems, raw: Mapping[str, Any], path: str) -> None:
    """Append every problem of a detector mapping to ``p`` (each with its path)."""
    _parse(p, raw, path)


def _odd(p: v.Problems, m: Mapping, key: str, path: str, default: int, allow_zero: bool) -> int:
    val = v.number(p, m, key, path, default, minimum=0, maximum=99, integer=True)
    if key in m and isinstance(val, int) and val % 2 == 0 and not (allow_zero and val == 0):
        p.add(v.join(path, key), f"must be odd{' or 0' if allow_zero else ''}, got {val}")
    return int(val)


def _rgb(p: v.Problems, m: Mapping, key: str, path: str, default: tuple[int, int, int]) -> tuple[int, int, int]:
    a = v.array(p, m, key, path, (3,), default=None, what="[r, g, b]")
    if a is None:
        return default
    if (a < 0).any() or (a > 255).any():
        p.add(v.join(path, key), f"channels must be within 0-255, got {m[key]!r}")
        return default
    return (int(round(a[0])), int(round(a[1])), int(round(a[2])))


def _section(p: v.Problems, raw: Mapping, key: str, path: str, cls: type) -> tuple[dict, str]:
    sub = v.join(path, key)
    keys = [f.name for f in fields(cls)]
    return (v.mapping(p, raw.get(key), sub, keys) if key in raw else {}), sub


def _parse(p: v.Problems, raw: Any, path: str) -> DetectorConfig:
    m = v.mapping(p, raw, path, TOP_KEYS)
    d = DetectorConfig()
    seg = v.string(p, m, "segmentation", path, d.segmentation, choices=SEGMENTATIONS)
    thr = v.number(p, m, "threshold", path, d.threshold, minimum=0, maximum=255)
    pol = v.string(p, m, "polarity", path, d.polarity, choices=POLARITIES)
    bayer = v.string(p, m, "bayer", path, d.bayer, choices=BAYER_MODES)
    centre = v.string(p, m, "centre", path, d.centre, choices=CENTRES)
    min_a = v.number(p, m, "min_area_px", path, d.min_area_px, minimum=0)
    max_a = v.number(p, m, "max_area_px", path, d.max_area_px, minimum=0)
    if "max_area_px" in m and "min_area_px" in m and max_a and max_a < min_a:
        p.add(v.join(path, "max_area_px"), f"must be >= min_area_px ({min_a}) or 0 (no limit)")
    min_r = v.number(p, m, "min_roundness", path, d.min_roundness, minimum=0, maximum=1)
    max_asp = v.number(p, m, "max_aspect", path, d.max_aspect, minimum=0)
    if "max_aspect" in m and max_asp and max_asp < 1:
        p.add(v.join(path, "max_aspect"), f"must be >= 1 or 0 (no limit), got {max_asp}")
    max_n = v.number(p, m, "max_markers", path, d.max_markers, minimum=0, integer=True)
    step = v.number(p, m, "tighten_step", path, d.tighten_step, minimum=0, exclusive_min=True)
    steps = v.number(p, m, "max_tighten_steps", path, d.max_tighten_steps, minimum=0, maximum=50, integer=True)

    mm, sub = _section(p, m, "morphology", path, MorphologyConfig)
    morph = MorphologyConfig(op=v.string(p, mm, "op", sub, "none", choices=MORPH_OPS),
                             shape=v.string(p, mm, "shape", sub, "ellipse", choices=MORPH_SHAPES),
                             size_px=_odd(p, mm, "size_px", sub, 3, allow_zero=False),
                             iterations=int(v.number(p, mm, "iterations", sub, 1, minimum=1, maximum=10,
                                                     integer=True)))
    if morph.size_px < 1:
        p.add(v.join(sub, "size_px"), "must be >= 1")

    bm, sub = _section(p, m, "background", path, BackgroundConfig)
    bg = BackgroundConfig(mode=v.string(p, bm, "mode", sub, "none", choices=BACKGROUND_MODES),
                          image=v.string(p, bm, "image", sub, None),
                          blur_px=_odd(p, bm, "blur_px", sub, 0, allow_zero=True),
                          threshold=v.number(p, bm, "threshold", sub, 25.0, minimum=0, maximum=255),
                          colour=_rgb(p, bm, "colour", sub, BackgroundConfig.colour),
                          tolerance=v.number(p, bm, "tolerance", sub, 40.0, minimum=0, maximum=255))
    if bg.mode == "subtract" and not bg.image:
        p.add(v.join(sub, "image"), "background subtraction needs the empty-scene image file "
              "(record one with `cagecap detect SESSION --camera CAM --learn-background OUT.png`)")

    cm, sub = _section(p, m, "colour", path, ColourConfig)
    col = ColourConfig(space=v.string(p, cm, "space", sub, "rgb", choices=COLOUR_SPACES),
                       target=_rgb(p, cm, "target", sub, ColourConfig.target),
                       tolerance=v.number(p, cm, "tolerance", sub, 40.0, minimum=0, maximum=255),
                       hue_tolerance_deg=v.number(p, cm, "hue_tolerance_deg", sub, 12.0, minimum=0, maximum=90),
                       min_saturation=v.number(p, cm, "min_saturation", sub, 60.0, minimum=0, maximum=255),
                       min_value=v.number(p, cm, "min_value", sub, 40.0, minimum=0, maximum=255))

    hm, sub = _section(p, m, "hough", path, HoughConfig)
    hough = HoughConfig(radius_px=v.number(p, hm, "radius_px", sub, 8.0, minimum=1),
                        radius_tolerance_px=v.number(p, hm, "radius_tolerance_px", sub, 3.0, minimum=0),
                        min_distance_px=v.number(p, hm, "min_distance_px", sub, 0.0, minimum=0),
                        edge_threshold=v.number(p, hm, "edge_threshold", sub, 100.0, minimum=1),
                        accumulator_threshold=v.number(p, hm, "accumulator_threshold", sub, 12.0, minimum=1),
                        blur_px=_odd(p, hm, "blur_px", sub, 3, allow_zero=True))

    masks = _masks(p, m, path)

    am, sub = _section(p, m, "automask", path, AutomaskConfig)
    auto = AutomaskConfig(frames=int(v.number(p, am, "frames", sub, 30, minimum=1, integer=True)),
                          min_fraction=v.number(p, am, "min_fraction", sub, 0.5, minimum=0, maximum=1,
                                                exclusive_min=True),
                          dilate_px=int(v.number(p, am, "dilate_px", sub, 2, minimum=0, maximum=50, integer=True)),
                          image=v.string(p, am, "image", sub, None))

    tm, sub = _section(p, m, "temporal", path, TemporalConfig)
    temporal = TemporalConfig(enabled=v.boolean(p, tm, "enabled", sub, False),
                              max_distance_px=v.number(p, tm, "max_distance_px", sub, 25.0, minimum=0,
                                                       exclusive_min=True),
                              slack=int(v.number(p, tm, "slack", sub, 0, minimum=0, integer=True)))
    return DetectorConfig(segmentation=seg, threshold=thr, polarity=pol, bayer=bayer, centre=centre,
                          min_area_px=min_a, max_area_px=max_a, min_roundness=min_r, max_aspect=max_asp,
                          max_markers=int(max_n), tighten_step=step, max_tighten_steps=int(steps),
                          morphology=morph, background=bg, colour=col, hough=hough, masks=masks,
                          automask=auto, temporal=temporal)


def _masks(p: v.Problems, m: Mapping, path: str) -> tuple[MaskShape, ...]:
    if "masks" not in m:
        return ()
    raw = m["masks"]
    sub = v.join(path, "masks")
    if not isinstance(raw, list):
        p.add(sub, f"expected a list of {{rect: [x, y, w, h]}} or {{polygon: [[x, y], ...]}}, got {raw!r}")
        return ()
    out: list[MaskShape] = []
    for i, item in enumerate(raw):
        ip = v.join(sub, i)
        mi = v.mapping(p, item, ip, ("rect", "polygon"))
        if len(mi) != 1:
            if isinstance(item, Mapping):
                p.add(ip, "expected exactly one of rect or polygon")
            continue
        if "rect" in mi:
            a = v.array(p, mi, "rect", ip, (4,), what="[x, y, width, height]")
            if a is not None:
                if a[2] <= 0 or a[3] <= 0:
                    p.add(v.join(ip, "rect"), "width and height must be > 0")
                else:
                    out.append(MaskShape("rect", ((float(a[0]), float(a[1])), (float(a[2]), float(a[3])))))
        else:
            a = v.array(p, mi, "polygon", ip, (None, 2), what="a list of [x, y] vertices")
            if a is not None:
                if a.shape[0] < 3:
                    p.add(v.join(ip, "polygon"), f"needs at least 3 vertices, got {a.shape[0]}")
                else:
                    out.append(MaskShape("polygon", tuple((float(x), float(y)) for x, y in a)))
    return tuple(out)


__all__ = ["DetectorConfig", "MorphologyConfig", "BackgroundConfig", "ColourConfig", "HoughConfig",
           "MaskShape", "AutomaskConfig", "TemporalConfig", "validate_detector"]
