"""Per-camera frame rendering: bright spots (IR) or shaded orange balls (colour) on a background.

Only the spots are computed, in small windows; the frame itself is a copy of a pre-generated
noise tile at a per-frame pseudo-random offset (no whole-frame float maths, no per-frame RNG over
the frame).  Spot model (IR): a Gaussian of standard deviation ``sigma`` px and peak ``amp`` DN,
integrated exactly over each pixel (separable erf differences), so the intensity-weighted
centroid of an isolated spot equals its centre to well below 0.01 px for sigma >= 0.5 px.
Colour balls: a disc of radius ``r`` px with anti-aliased edge (pixel coverage), lit from above
(the top of the ball is lighter), blended over a cluttered, unevenly lit BGR background.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.special import erf

TILE_MARGIN = 256  # noise tile = frame + margin in each axis: 65536 distinct offsets
ORANGE_BGR = np.array([20.0, 115.0, 245.0])
IR_CLUTTER_GAIN = 0.15  # a cluttered room in an IR frame: at most about 35 DN


def splitmix64(*keys: int) -> int:
    """Deterministic 64-bit hash of integers (random access per frame, no RNG state)."""
    x = 0x9E3779B97F4A7C15
    for k in keys:
        x = (x ^ (int(k) & 0xFFFFFFFFFFFFFFFF)) & 0xFFFFFFFFFFFFFFFF
        x = (x + 0x9E3779B97F4A7C15) & 0xFFFFFFFFFFFFFFFF
        z = x
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & 0xFFFFFFFFFFFFFFFF
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & 0xFFFFFFFFFFFFFFFF
        x = z ^ (z >> 31)
    return x


def unit_hash(*keys: int) -> float:
    """-> a uniform number in [0, 1) from integer keys."""
    return (splitmix64(*keys) >> 11) / float(1 << 53)


@dataclass(frozen=True)
class RenderOptions:
    width: int
    height: int
    noise_dn: float = 2.0
    black_level_dn: float = 4.0
    colour: bool = False
    background: str = "none"  # none | cluttered (colour frames default to cluttered)
    seed: int = 0


def gaussian_spot_windows(uv: np.ndarray, sigma: np.ndarray, amp: np.ndarray,
                          half: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 2) px centres, (N,) px sigma, (N,) DN peak -> x0 (N,), y0 (N,) int window origins and
    (N, 2h+1, 2h+1) float32 pixel-integrated intensities (DN)."""
    n = uv.shape[0]
    w = 2 * half + 1
    x0 = np.rint(uv[:, 0]).astype(np.int64) - half
    y0 = np.rint(uv[:, 1]).astype(np.int64) - half
    edges = np.arange(w + 1, dtype=np.float64) - 0.5  # pixel boundaries relative to the window origin
    k = 1.0 / (np.sqrt(2.0) * sigma[:, None])
    ex = erf((x0[:, None] + edges[None, :] - uv[:, 0:1]) * k)
    ey = erf((y0[:, None] + edges[None, :] - uv[:, 1:2]) * k)
    gx = 0.5 * np.diff(ex, axis=1)  # (N, w): the 1D pixel integrals of a unit normal
    gy = 0.5 * np.diff(ey, axis=1)
    scale = (amp * 2.0 * np.pi * sigma * sigma)[:, None, None]
    win = (scale * gy[:, :, None] * gx[:, None, :]).astype(np.float32)
    return x0, y0, win.reshape(n, w, w)


def _paste_add(img: np.ndarray, x0: np.ndarray, y0: np.ndarray, wins: np.ndarray) -> None:
    """Add windows (N, w, w) DN into the uint8 image (H, W) with saturation, clipping at the border."""
    H, W = img.shape[:2]
    w = wins.shape[1]
    for i in range(wins.shape[0]):
        xa, ya = int(x0[i]), int(y0[i])
        xb, yb = xa + w, ya + w
        cx0, cy0 = max(xa, 0), max(ya, 0)
        cx1, cy1 = min(xb, W), min(yb, H)
        if cx0 >= cx1 or cy0 >= cy1:
            continue
        region = img[cy0:cy1, cx0:cx1]
        patch = wins[i, cy0 - ya:cy1 - ya, cx0 - xa:cx1 - xa]
        region[...] = np.minimum(region + np.rint(patch), 255.0).astype(np.uint8)


def add_spots(img: np.ndarray, uv: np.ndarray, sigma: np.ndarray, amp: np.ndarray) -> np.ndarray:
    """Add Gaussian spots ((N, 2) px, (N,) px sigma, (N,) DN peak) to a uint8 image in place (white on BGR)."""
    if uv.shape[0] == 0:
        return img
    half = int(np.ceil(3.5 * float(np.max(sigma)))) + 1
    x0, y0, wins = gaussian_spot_windows(uv, sigma, amp, half)
    if img.ndim == 3:
        for c in range(img.shape[2]):
            _paste_add(img[:, :, c], x0, y0, wins)
    else:
        _paste_add(img, x0, y0, wins)
    return img


class FrameRenderer:
    """One camera's renderer; holds the noise tile and (colour mode) the background."""

    def __init__(self, opts: RenderOptions):
        self.opts = opts
        rng = np.random.default_rng([opts.seed, 0x5EED])
        H, W = opts.height, opts.width
        shape = (H + TILE_MARGIN, W + TILE_MARGIN) + ((3,) if opts.colour else ())
        self._offset_dn = 0.0
        self.background: np.ndarray | None = None
        if opts.colour:
            # a lowered background plus a positive noise tile keeps the mean where it was under saturating add
            self._offset_dn = 3.0 * opts.noise_dn
            bg = cluttered_background(W, H, rng) if opts.background != "none" else np.full((H, W, 3), 40, np.uint8)
            self.background = cv2.subtract(bg, np.full_like(bg, int(round(self._offset_dn))))
            mean = self._offset_dn
        else:
            mean = opts.black_level_dn
            if opts.background == "cluttered":  # the room as an IR camera sees it: dim, well below threshold
                grey = cv2.cvtColor(cluttered_background(W, H, rng), cv2.COLOR_BGR2GRAY)
                self.background = np.asarray(cv2.convertScaleAbs(grey, alpha=IR_CLUTTER_GAIN))
        if opts.noise_dn > 0:
            noise = rng.standard_normal(shape, dtype=np.float32) * np.float32(opts.noise_dn) + np.float32(mean)
            self.tile: np.ndarray | None = np.clip(np.rint(noise), 0, 255).astype(np.uint8)
        else:
            self.tile = None
        self._flat = int(round(mean))

    def base(self, frame: int) -> np.ndarray:
        """The frame without spots: noise (and background), (H, W) or (H, W, 3) uint8."""
        o = self.opts
        H, W = o.height, o.width
        if self.tile is not None:
            h = splitmix64(o.seed, frame, 0xF00D)
            oy, ox = int(h % TILE_MARGIN), int((h >> 16) % TILE_MARGIN)
            noise = self.tile[oy:oy + H, ox:ox + W]
            if self.background is not None:
                return cv2.add(self.background, noise)
            return noise.copy()
        if self.background is not None:
            return np.asarray(cv2.add(self.background, np.full_like(self.background, self._flat)))
        return np.full((H, W), self._flat, np.uint8)

    def render_ir(self, frame: int, uv: np.ndarray, sigma: np.ndarray, amp: np.ndarray) -> np.ndarray:
        """(N, 2) px spot centres, (N,) px sigma, (N,) DN peaks -> the frame (H, W) uint8
        (or (H, W, 3) on a colour background: the spots are white)."""
        return add_spots(self.base(frame), uv, sigma, amp)

    def render_colour(self, frame: int, uv: np.ndarray, radius: np.ndarray) -> np.ndarray:
        """(N, 2) px ball centres, (N,) px radii -> the BGR frame (H, W, 3) uint8, far balls first."""
        img = self.base(frame)
        if img.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        if uv.shape[0] == 0:
            return img
        H, W = img.shape[:2]
        order = np.argsort(radius)  # small = far: paint far balls first so near ones cover them
        uv, radius = uv[order], radius[order]
        # all windows at once: coverage (anti-aliased edge) and top-lit orange, (N, w, w)
        h = int(np.ceil(float(radius.max()))) + 1
        x0 = np.floor(uv[:, 0]).astype(np.int64) - h
        y0 = np.floor(uv[:, 1]).astype(np.int64) - h
        offs = np.arange(2 * h + 2, dtype=np.float64)
        xs = x0[:, None] + offs[None, :] - uv[:, 0:1]  # (N, w) pixel centre - ball centre
        ys = y0[:, None] + offs[None, :] - uv[:, 1:2]
        d = np.hypot(xs[:, None, :], ys[:, :, None])
        cov = np.clip(radius[:, None, None] + 0.5 - d, 0.0, 1.0)[..., None]
        shade = np.clip(0.78 - 0.35 * ys / np.maximum(radius, 1.0)[:, None], 0.45, 1.2)[:, :, None, None]
        ball = np.clip(ORANGE_BGR * shade + 25.0 * (shade - 0.78), 0, 255)  # (N, w, 1, 3), constant along x
        w = offs.size
        for i in range(uv.shape[0]):
            xa, ya = int(x0[i]), int(y0[i])
            cx0, cy0, cx1, cy1 = max(xa, 0), max(ya, 0), min(xa + w, W), min(ya + w, H)
            if cx0 >= cx1 or cy0 >= cy1:
                continue
            c = cov[i, cy0 - ya:cy1 - ya, cx0 - xa:cx1 - xa]
            region = img[cy0:cy1, cx0:cx1]
            region[...] = np.rint(region * (1 - c) + ball[i, cy0 - ya:cy1 - ya] * c).astype(np.uint8)
        return img


def cluttered_background(width: int, height: int, rng: np.random.Generator) -> np.ndarray:
    """A BGR room: random boxes and blobs in non-orange colours under uneven light, (H, W, 3) uint8."""
    small_w, small_h = max(width // 4, 8), max(height // 4, 8)
    img = np.zeros((small_h, small_w, 3), np.uint8)
    img[:] = rng.integers(60, 140, size=3)
    for _ in range(70):
        hue = int(rng.choice([rng.integers(40, 170), rng.integers(0, 180)])) if rng.uniform() < 0.8 else 0
        if 3 <= hue <= 22:  # keep clutter out of the orange hues (OpenCV H 0..180)
            hue += 25
        sat = int(rng.integers(0, 200))
        val = int(rng.integers(40, 230))
        hsv = np.array([[[hue, sat, val]]], dtype=np.uint8)
        colour = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0, 0].tolist()
        x, y = int(rng.integers(0, small_w)), int(rng.integers(0, small_h))
        a, b = int(rng.integers(3, small_w // 4)), int(rng.integers(3, small_h // 4))
        if rng.uniform() < 0.6:
            cv2.rectangle(img, (x, y), (x + a, y + b), colour, -1)
        else:
            cv2.ellipse(img, (x, y), (a, b), float(rng.uniform(0, 180)), 0, 360, colour, -1)
    img = np.asarray(cv2.resize(img, (width, height), interpolation=cv2.INTER_LINEAR))
    # uneven light: a broad lamp and a gradient, multiplied in
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    lx, ly = rng.uniform(0, width), rng.uniform(0, height)
    lamp = np.exp(-((xx - lx) ** 2 + (yy - ly) ** 2) / (2 * (0.45 * width) ** 2))
    light = 0.35 + 0.55 * lamp + 0.25 * (xx / width)
    return np.clip(img.astype(np.float32) * light[..., None], 0, 255).astype(np.uint8)
