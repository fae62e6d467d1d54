"""Which markers a camera sees: in front of it, facing it (docs/algorithms.md §8) and not hidden by the body.

All functions are vectorised over frames and markers; the body is capsules and spheres already
placed in world coordinates for each frame.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-12


def segment_segment_distance(p: np.ndarray, q: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Segments p-q (..., 3) and a-b (..., 3) mm (broadcast) -> (...) mm closest distance.

    Ericson, Real-Time Collision Detection 5.1.9, with both segments assumed non-degenerate
    (a marker is never at the camera centre; capsules have length > 0).
    """
    d1 = q - p
    d2 = b - a
    r = p - a
    aa = np.einsum("...i,...i->...", d1, d1)
    ee = np.einsum("...i,...i->...", d2, d2)
    ff = np.einsum("...i,...i->...", d2, r)
    cc = np.einsum("...i,...i->...", d1, r)
    bb = np.einsum("...i,...i->...", d1, d2)
    denom = aa * ee - bb * bb
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(denom > _EPS * aa * ee, np.clip((bb * ff - cc * ee) / denom, 0.0, 1.0), 0.0)
        t = (bb * s + ff) / np.maximum(ee, _EPS)
        s = np.where(t < 0, np.clip(-cc / aa, 0.0, 1.0), np.where(t > 1, np.clip((bb - cc) / aa, 0.0, 1.0), s))
    t = np.clip(t, 0.0, 1.0)
    c1 = p + d1 * s[..., None]
    c2 = a + d2 * t[..., None]
    return np.linalg.norm(c1 - c2, axis=-1)


def point_segment_distance(c: np.ndarray, p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Points c (..., 3) and segments p-q (..., 3) mm (broadcast) -> (...) mm."""
    d = q - p
    s = np.clip(np.einsum("...i,...i->...", c - p, d) / np.maximum(np.einsum("...i,...i->...", d, d), _EPS),
                0.0, 1.0)
    return np.linalg.norm(p + d * s[..., None] - c, axis=-1)


def occluded(markers: np.ndarray, centre: np.ndarray, cap_a: np.ndarray, cap_b: np.ndarray,
             cap_r: np.ndarray, sph_c: np.ndarray, sph_r: np.ndarray) -> np.ndarray:
    """(F, M, 3) mm markers, (3,) camera centre, (F, S, 3) capsule ends, (S,) radii, (F, H, 3), (H,)
    -> (F, M) bool: the line of sight marker -> camera passes through a body part."""
    p = markers[:, :, None, :]
    q = np.broadcast_to(centre, p.shape)
    hit = np.zeros(markers.shape[:2], dtype=bool)
    if cap_a.shape[1]:
        dist = segment_segment_distance(p, q, cap_a[:, None], cap_b[:, None])  # (F, M, S)
        hit |= np.any(dist < cap_r, axis=2)
    if sph_c.shape[1]:
        dist = point_segment_distance(sph_c[:, None], p, q)  # (F, M, H)
        hit |= np.any(dist < sph_r, axis=2)
    return hit


def facing(markers: np.ndarray, normals: np.ndarray, centre: np.ndarray, limit_deg: float = 90.0) -> np.ndarray:
    """(F, M, 3) mm, (F, M, 3) unit world normals, (3,) camera centre -> (F, M) bool:
    the angle between the marker's normal and the direction to the camera is below ``limit_deg``."""
    to_cam = centre - markers
    cosang = np.einsum("fmi,fmi->fm", normals, to_cam) / np.maximum(np.linalg.norm(to_cam, axis=2), _EPS)
    return cosang > np.cos(np.radians(limit_deg))
