"""Pixel formats the detector accepts, and the checks a frame must pass first.

A frame is an ndarray: ``(H, W)`` for Mono and Bayer formats, ``(H, W, 3)`` for RGB8/BGR8,
``(H, W, 4)`` for RGBa8/BGRa8 (a flat buffer of exactly that size is accepted and viewed in that
shape, as GenTL buffers arrive).  Mono10/12/16 come as uint16 and are compared against
thresholds scaled from the 8-bit scale.  Anything else raises DetectionError with a message that
names expected and actual, so a worker can count it and carry on.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from cagecap.core.errors import DetectionError

# GenICam Bayer names give the 2x2 tile starting at the top-left pixel (BayerRG8 = R G / G B).
_BAYER_TILES = {"BayerRG8": "RGGB", "BayerGR8": "GRBG", "BayerBG8": "BGGR", "BayerGB8": "GBRG"}
# OpenCV names the same tiles by the second row; newer builds also have the explicit aliases.
_CV_BAYER_FALLBACK = {"RGGB": "BG", "GRBG": "GB", "BGGR": "RG", "GBRG": "GR"}


@dataclass(frozen=True)
class PixelFormat:
    name: str
    channels: int          # channels of the array (1, 3 or 4)
    dtype: np.dtype
    scale: float           # native DN per 8-bit DN (Mono12: 16)
    order: str             # "mono", "bayer", "rgb", "bgr", "rgba", "bgra"
    max_value: int         # native full scale

    @property
    def is_colour(self) -> bool:
        return self.order in ("rgb", "bgr", "rgba", "bgra")


def _fmt(name: str, ch: int, dt: type, scale: float, order: str, bits: int) -> PixelFormat:
    return PixelFormat(name, ch, np.dtype(dt), scale, order, (1 << bits) - 1)


PIXEL_FORMATS: dict[str, PixelFormat] = {
    "Mono8": _fmt("Mono8", 1, np.uint8, 1.0, "mono", 8),
    "Mono10": _fmt("Mono10", 1, np.uint16, 4.0, "mono", 10),
    "Mono12": _fmt("Mono12", 1, np.uint16, 16.0, "mono", 12),
    "Mono16": _fmt("Mono16", 1, np.uint16, 256.0, "mono", 16),
    **{n: _fmt(n, 1, np.uint8, 1.0, "bayer", 8) for n in _BAYER_TILES},
    "RGB8": _fmt("RGB8", 3, np.uint8, 1.0, "rgb", 8),
    "BGR8": _fmt("BGR8", 3, np.uint8, 1.0, "bgr", 8),
    "RGBa8": _fmt("RGBa8", 4, np.uint8, 1.0, "rgba", 8),
    "BGRa8": _fmt("BGRa8", 4, np.uint8, 1.0, "bgra", 8),
}


def pixel_format(name: str) -> PixelFormat:
    try:
        return PIXEL_FORMATS[name]
    except KeyError:
        raise DetectionError(f"unsupported pixel format {name!r} (supported: {', '.join(PIXEL_FORMATS)})") from None


def format_for_image(image: np.ndarray) -> str:
    """The pixel format of an image as OpenCV reads it (a session PNG): Mono8/16, BGR8 or BGRa8."""
    if image.ndim == 2:
        return "Mono16" if image.dtype == np.uint16 else "Mono8"
    if image.ndim == 3 and image.shape[2] in (3, 4) and image.dtype == np.uint8:
        return "BGR8" if image.shape[2] == 3 else "BGRa8"
    raise DetectionError(f"cannot tell the pixel format of an image of shape {image.shape}, dtype {image.dtype}")


def check_frame(frame: object, fmt: PixelFormat, resolution: tuple[int, int]) -> np.ndarray:
    """Any object -> the frame as an (H, W[, C]) array of ``fmt``; raises DetectionError if it is not one."""
    w, h = resolution
    if not isinstance(frame, np.ndarray):
        raise DetectionError(f"expected a numpy array frame, got {type(frame).__name__}")
    want = (h, w) if fmt.channels == 1 else (h, w, fmt.channels)
    if frame.dtype != fmt.dtype:
        raise DetectionError(f"{fmt.name} frame must be {fmt.dtype}, got {frame.dtype} "
                             f"(shape {frame.shape}); check the camera's pixel_format")
    if frame.shape != want:
        if frame.ndim == 1 and frame.size == int(np.prod(want)):
            return frame.reshape(want)
        raise DetectionError(f"{fmt.name} frame must have shape {want} (resolution {w}x{h}), got {frame.shape}")
    return frame


def demosaic_code(name: str) -> int:
    tile = _BAYER_TILES[name]
    code = getattr(cv2, f"COLOR_Bayer{tile}2BGR", None)
    if code is None:
        code = getattr(cv2, f"COLOR_Bayer{_CV_BAYER_FALLBACK[tile]}2BGR")
    return int(code)


def to_gray(frame: np.ndarray, fmt: PixelFormat, dst: np.ndarray | None = None) -> np.ndarray:
    """(H, W[, C]) frame -> (H, W) intensity plane in the native dtype (colour: luma)."""
    if fmt.channels == 1:
        return frame
    code = {"rgb": cv2.COLOR_RGB2GRAY, "bgr": cv2.COLOR_BGR2GRAY,
            "rgba": cv2.COLOR_RGBA2GRAY, "bgra": cv2.COLOR_BGRA2GRAY}[fmt.order]
    return cv2.cvtColor(frame, code, dst=dst)


def target_in_order(rgb: tuple[int, int, int], fmt: PixelFormat) -> np.ndarray:
    """An RGB colour -> the frame's channel order, (C,) float64 (alpha, if any, last)."""
    r, g, b = rgb
    if fmt.order in ("rgb", "rgba"):
        return np.array([r, g, b], dtype=np.float64)
    return np.array([b, g, r], dtype=np.float64)


def to_bgr(frame: np.ndarray, fmt: PixelFormat) -> np.ndarray:
    """(H, W[, C]) frame -> (H, W, 3) uint8 BGR for overlays and colour picking."""
    if fmt.order == "bayer":
        return cv2.cvtColor(frame, demosaic_code(fmt.name))
    if fmt.channels == 1:
        img = frame if frame.dtype == np.uint8 else (frame / fmt.scale).clip(0, 255).astype(np.uint8)
        return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    code = {"rgb": cv2.COLOR_RGB2BGR, "rgba": cv2.COLOR_RGBA2BGR, "bgra": cv2.COLOR_BGRA2BGR}.get(fmt.order)
    return frame.copy() if code is None else cv2.cvtColor(frame, code)
