"""Segmentation: what makes a pixel a marker pixel, as a cheap full-frame pass plus a window score.

Each segmenter turns a checked frame into a ``Prepared`` frame: an (H, W) ``plane`` and a
threshold ``thr`` such that marker pixels are exactly those with plane > thr (the pre-scan reads
only this), plus whatever the window score needs.  ``score(win, prep)`` then gives, for the few
candidate windows only, the ``strength`` (> 0 inside a marker; the centroid weight) and the
``value`` (brightness, 8-bit DN) of each pixel.

- intensity: plane = intensity (luma for colour, raw mosaic or demosaiced luma for Bayer),
  inverted for dark markers, or |frame - background| with background subtraction;
  strength = plane - threshold.
- colour rgb: plane = cv2.inRange(target +- tolerance) (per-channel tolerance, the thesis's
  choice); strength = tolerance + 0.5 - max channel deviation, as a ramp to 1 (see score).
- colour hsv: plane = hue within hue_tolerance of the target hue, saturation and value above
  their minimums; strength = hue_tolerance + 0.5 - hue distance (hue units of 256 per turn).
Background subtraction and chroma keying add a foreground mask ANDed into the plane.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
from cagecap.core.errors import ConfigError
from cagecap.detect.config import DetectorConfig
from cagecap.detect.formats import PixelFormat, demosaic_code, target_in_order, to_gray
from cagecap.detect.prescan import Buffers, Windows

_LUMA = np.array([0.299, 0.587, 0.114])  # R, G, B


@dataclass(frozen=True, eq=False)
class ColourBounds:
    """Per-channel inclusive integer ranges, (C,) uint8 each, of the colour test: a pixel is lit when every
    channel c has lo[c] <= value <= hi[c] -- exactly the pixels cv2.inRange marks with the float bounds
    they come from (:func:`exact_bounds`)."""

    lo: np.ndarray
    hi: np.ndarray


class Prepared:
    """A frame made ready for the blob search: ``plane`` (H, W) uint8/uint16, marker pixels are plane > thr;
    ``colour`` (H, W, C) the colour image the score reads (frame order or BGR); ``hsv``; ``bounds`` for
    RGB colour segmentation, whose mask plane is then made only if something asks for it (the compiled
    lit-pixel path tests the colour frame directly and never does)."""

    def __init__(self, plane: np.ndarray | None, thr: float, colour: np.ndarray | None, hsv: np.ndarray | None = None,
                 bounds: ColourBounds | None = None, make_plane: Callable[[], np.ndarray] | None = None):
        self._plane, self.thr, self.colour, self.hsv, self.bounds = plane, thr, colour, hsv, bounds
        self._make_plane = make_plane

    @property
    def plane(self) -> np.ndarray:
        if self._plane is None:
            if self._make_plane is None:
                raise ConfigError("a prepared frame without its plane")
            self._plane = self._make_plane()
        return self._plane


# cv2.COLOR_BGR2GRAY on 8-bit pixels in fixed point: (B, G, R) weights of a sum shifted right by 15 bits
# (found equal to OpenCV 5 on every pixel tried; detect.pixels checks it against cv2 once per process)
LUMA_BGR = (3735, 19235, 9798)


@dataclass(frozen=True)
class RgbScore:
    """RGB colour score of a pixel: strength = min((top - max_c |pixel_c - target_c|) * ramp, 1) in float32,
    value = OpenCV's 8-bit luma ((sum luma_c pixel_c + 2^14) >> 15, :data:`LUMA_BGR`); target and luma (3,)
    int64 in the colour image's channel order."""

    target: np.ndarray
    luma: np.ndarray
    top: np.float32
    ramp: np.float32


def exact_bounds(lo: np.ndarray, hi: np.ndarray) -> ColourBounds:
    """Float per-channel bounds -> the integer ranges cv2.inRange accepts with them on 8-bit data (found by
    running it over every value, so the rounding is OpenCV's own); an empty range is lo 255, hi 0."""
    ramp = np.arange(256, dtype=np.uint8).reshape(256, 1)
    out_lo, out_hi = np.full(lo.size, 255, np.uint8), np.zeros(lo.size, np.uint8)
    for c in range(lo.size):
        ok = np.flatnonzero(cv2.inRange(ramp, float(lo[c]), float(hi[c])))  # type: ignore[call-overload]
        if ok.size:
            out_lo[c], out_hi[c] = ok[0], ok[-1]
    return ColourBounds(out_lo, out_hi)


def rgb_to_hue256(rgb: tuple[int, int, int]) -> float:
    """RGB 0-255 -> OpenCV's full-range 8-bit hue (0-255 per turn)."""
    px = np.array([[[rgb[2], rgb[1], rgb[0]]]], dtype=np.uint8)
    return float(cv2.cvtColor(px, cv2.COLOR_BGR2HSV_FULL)[0, 0, 0])


class Segmenter:
    """Compiled segmentation of one config, pixel format and background image."""

    def __init__(self, cfg: DetectorConfig, fmt: PixelFormat, background: np.ndarray | None,
                 bufs: Buffers | None = None):
        self._rgb_cache: dict[float, tuple[np.ndarray, np.ndarray, ColourBounds, RgbScore]] = {}
        self.cfg, self.fmt = cfg, fmt
        self.bufs = bufs or Buffers()  # frame-sized outputs reused frame to frame (no page faults)
        self.mode = cfg.segmentation
        self.colour_input = fmt.is_colour or (fmt.order == "bayer" and cfg.bayer == "demosaic")
        if self.mode == "colour" and not self.colour_input:
            why = " (set bayer: demosaic)" if fmt.order == "bayer" else ""
            raise ConfigError(f"detector.segmentation: colour needs a colour pixel format, camera sends "
                              f"{fmt.name}{why}")
        if cfg.background.mode == "chroma" and not self.colour_input:
            raise ConfigError(f"detector.background.mode: chroma needs a colour pixel format, camera sends {fmt.name}")
        # the colour image the score reads: the frame itself, or BGR after demosaicing
        self.corder = fmt.order if fmt.is_colour else "bgr"
        self.nch = fmt.channels if fmt.is_colour else 3
        order_fmt = PixelFormat("x", self.nch, fmt.dtype, 1.0, self.corder, 255)
        self.target = target_in_order(cfg.colour.target, order_fmt)
        self.chroma = target_in_order(cfg.background.colour, order_fmt)
        self.luma = np.array(_LUMA if self.corder in ("rgb", "rgba") else _LUMA[::-1])
        self.hue = rgb_to_hue256(cfg.colour.target)
        self.hue_tol = cfg.colour.hue_tolerance_deg * 256.0 / 360.0
        self.background = None
        if background is not None:
            self.background = self._blur(background)

    # -- full-frame pass -------------------------------------------------------------------------
    def _blur(self, img: np.ndarray) -> np.ndarray:
        k = self.cfg.background.blur_px
        return cv2.blur(img, (k, k)) if k > 1 else img

    def colour_image(self, frame: np.ndarray) -> np.ndarray | None:
        if self.fmt.is_colour:
            return frame
        if self.colour_input:
            h, w = frame.shape
            return cv2.cvtColor(frame, demosaic_code(self.fmt.name), dst=self.bufs.get("demosaic", (h, w, 3), np.uint8))
        return None

    def gray(self, frame: np.ndarray, colour: np.ndarray | None) -> np.ndarray:
        if self.fmt.order == "bayer":
            if colour is None:
                return frame
            return cv2.cvtColor(colour, cv2.COLOR_BGR2GRAY, dst=self.bufs.get("gray", frame.shape, np.uint8))
        if self.fmt.channels == 1:
            return frame
        return to_gray(frame, self.fmt, self.bufs.get("gray", frame.shape[:2], frame.dtype))

    def _bounds(self, centre: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = np.clip(centre - tol, 0, 255), np.clip(centre + tol, 0, 255)
        if self.nch == 4:
            lo, hi = np.r_[lo, 0.0], np.r_[hi, 255.0]
        return lo, hi

    def foreground(self, frame: np.ndarray, colour: np.ndarray | None) -> np.ndarray | None:
        """(H, W) uint8 255 = not background, or None when no background model applies here."""
        bg = self.cfg.background
        if bg.mode == "chroma" and colour is not None:
            lo, hi = self._bounds(self.chroma, bg.tolerance)
            return cv2.bitwise_not(cv2.inRange(colour, lo, hi))
        if bg.mode == "subtract" and self.mode != "intensity" and self.background is not None:
            diff = cv2.absdiff(self._blur(self.gray(frame, colour)), self.background)
            return cv2.threshold(diff, bg.threshold * self.fmt.scale, 255, cv2.THRESH_BINARY)[1].astype(np.uint8)
        return None

    def prepare(self, frame: np.ndarray, tighten: float = 0.0) -> Prepared:
        """Checked frame -> Prepared; ``tighten`` raises the threshold / narrows the tolerance (DN)."""
        colour = self.colour_image(frame)
        cfg = self.cfg
        if self.mode == "colour":
            if colour is None:  # excluded by __init__'s format check
                raise ConfigError("detector.segmentation: colour needs a colour frame")
            hsv = None
            fg = self.foreground(frame, colour)
            if cfg.colour.space == "rgb":
                lo, hi, exact, _ = self._rgb(tighten)
                dst = self.bufs.get("mask", colour.shape[:2], np.uint8)
                if fg is None and self.nch == 3 and colour.dtype == np.uint8:  # the mask only on demand
                    return Prepared(None, 0.0, colour, None, bounds=exact,
                                    make_plane=lambda: cv2.inRange(colour, lo, hi, dst=dst))
                plane = cv2.inRange(colour, lo, hi, dst=dst)
            else:
                hsv = self._hsv(colour)
                plane = self._hue_mask(hsv, max(self.hue_tol - tighten * 256.0 / 360.0, 0.0))
            if fg is not None:
                plane = cv2.bitwise_and(plane, fg)
            return Prepared(plane, 0.0, colour, hsv)
        plane = self.gray(frame, colour)
        if cfg.background.mode == "subtract" and self.background is not None:
            plane = cv2.absdiff(self._blur(plane), self.background, dst=self.bufs.get("diff", plane.shape, plane.dtype))
        elif cfg.polarity == "dark":
            if plane.dtype == np.uint8:
                plane = cv2.bitwise_not(plane, dst=self.bufs.get("inv", plane.shape, np.uint8))
            else:
                plane = (np.uint16(self.fmt.max_value) - plane).astype(np.uint16)
        fg = self.foreground(frame, colour)
        if fg is not None:
            plane = cv2.bitwise_and(plane, plane, mask=fg)
        return Prepared(plane, (cfg.threshold + tighten) * self.fmt.scale, colour)

    def _rgb(self, tighten: float) -> tuple[np.ndarray, np.ndarray, ColourBounds, RgbScore]:
        """RGB colour constants of one tightening level (a few per detector, made once): float bounds
        for cv2.inRange, the same as exact integer ranges, and the score's terms."""
        got = self._rgb_cache.get(tighten)
        if got is None:
            lo, hi = self._bounds(self.target, max(self.cfg.colour.tolerance - tighten, 0.0))
            tgt = np.clip(np.rint(self.target[:3]), 0, 255).astype(np.int64)  # cv2.absdiff rounds the scalar
            luma = {"bgr": LUMA_BGR, "rgb": LUMA_BGR[::-1]}.get(self.corder, (0, 0, 0))
            terms = RgbScore(tgt, np.array(luma, dtype=np.int64),
                             np.float32(max(self.cfg.colour.tolerance - tighten, 0.0) + 0.5),
                             np.float32(1.0 / max(0.25 * self._tol_units(tighten), 1.0)))
            got = self._rgb_cache[tighten] = (lo, hi, exact_bounds(lo, hi), terms)
        return got

    def _hsv(self, colour: np.ndarray) -> np.ndarray:
        if self.nch == 4:
            colour = cv2.cvtColor(colour, cv2.COLOR_RGBA2RGB if self.corder == "rgba" else cv2.COLOR_BGRA2BGR)
        code = cv2.COLOR_RGB2HSV_FULL if self.corder in ("rgb", "rgba") else cv2.COLOR_BGR2HSV_FULL
        return cv2.cvtColor(colour, code, dst=self.bufs.get("hsv", colour.shape[:2] + (3,), np.uint8))

    def _hue_mask(self, hsv: np.ndarray, tol: float) -> np.ndarray:
        c = self.cfg.colour
        lo_h, hi_h = self.hue - tol, self.hue + tol
        sv_lo = (c.min_saturation, c.min_value)
        spans = [(max(lo_h, 0.0), min(hi_h, 255.0))]
        if lo_h < 0:
            spans.append((lo_h + 256.0, 255.0))
        if hi_h > 255:
            spans.append((0.0, hi_h - 256.0))
        mask = None
        for a, b in spans:
            m = cv2.inRange(hsv, (np.ceil(a), sv_lo[0], sv_lo[1]), (np.floor(b), 255, 255))
            mask = m if mask is None else cv2.bitwise_or(mask, m)
        return mask if mask is not None else np.zeros(hsv.shape[:2], np.uint8)

    # -- window score ----------------------------------------------------------------------------
    def rgb_score_terms(self, tighten: float) -> RgbScore:
        """The constants of the RGB colour score (below), for the compiled per-pixel version of it."""
        return self._rgb(tighten)[3]

    def score(self, win: Windows, prep: Prepared, tighten: float = 0.0, all_lit: bool = False
              ) -> tuple[np.ndarray, np.ndarray | None, float, float]:
        """Windows -> (N, sh, sw) strength, value (8-bit DN; None = strength / scale), offset, scale.

        Marker pixels are strength > offset; the centroid weight is strength - offset.  For
        intensity the strength is the plane itself (offset = threshold, no conversion here).
        ``all_lit``: every pixel of ``win`` is known to be lit (colour: the plane is not read).
        """
        if self.mode != "colour":
            return win.gather(prep.plane), None, prep.thr, self.fmt.scale
        if prep.colour is None:
            raise ConfigError("detector.segmentation: colour needs a colour frame")
        n, sh, sw = win.shape
        pix = win.gather(prep.colour).reshape(n * sh, sw, self.nch)  # a small image: OpenCV ops apply
        gray_code = {"rgb": cv2.COLOR_RGB2GRAY, "bgr": cv2.COLOR_BGR2GRAY, "rgba": cv2.COLOR_RGBA2GRAY,
                     "bgra": cv2.COLOR_BGRA2GRAY}[self.corder]
        value = cv2.cvtColor(pix, gray_code).reshape(n, sh, sw)
        inside = None if all_lit else win.gather(prep.plane) > 0
        if self.cfg.colour.space == "rgb":
            tgt = tuple(float(t) for t in self.target) + ((0.0,) if self.nch == 4 else ())
            d = cv2.absdiff(pix, tgt)  # type: ignore[call-overload]  # a scalar per channel
            dev = np.maximum(np.maximum(d[..., 0], d[..., 1]), d[..., 2]).reshape(n, sh, sw)
            strength = np.float32(max(self.cfg.colour.tolerance - tighten, 0.0) + 0.5) - dev
        else:
            if prep.hsv is None:
                raise ConfigError("detector.colour.space: hsv plane missing")
            hue = win.gather(prep.hsv)[..., 0].astype(np.float32)
            d = np.abs(hue - np.float32(self.hue))
            d = np.minimum(d, 256.0 - d)
            strength = np.float32(max(self.hue_tol - tighten * 256.0 / 360.0, 0.0) + 0.5) - d
        # weight 1 inside, a ramp over the outer quarter of the tolerance: the anti-aliased rim gives
        # sub-pixel edges, while shading inside the marker (top of a ball lighter) does not pull the centre
        ramp = np.float32(1.0 / max(0.25 * self._tol_units(tighten), 1.0))
        strength = np.minimum(strength * ramp, np.float32(1.0))
        if inside is not None:
            strength[~inside] = -1.0
        return strength, value, 0.0, 1.0

    def _tol_units(self, tighten: float) -> float:
        if self.cfg.colour.space == "rgb":
            return max(self.cfg.colour.tolerance - tighten, 0.0)
        return max(self.hue_tol - tighten * 256.0 / 360.0, 0.0)
