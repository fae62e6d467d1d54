"""The blob array: the detector's output and the wire's payload.

One structured row per 2D marker, in raw-image pixels (origin at the centre of the top-left
pixel, x right, y down).  "Nothing found" is ``empty_blobs()``: shape (0,), same dtype.
"""

from __future__ import annotations

import numpy as np

BLOB_DTYPE = np.dtype([
    ("x", "<f8"),          # px
    ("y", "<f8"),          # px
    ("area", "<f4"),       # px^2 (pixel count above threshold)
    ("peak", "<f4"),       # DN, 8-bit scale
    ("mean", "<f4"),       # DN, 8-bit scale
    ("roundness", "<f4"),  # 1 = circle; minor/major axis ratio of the second moments
    ("radius", "<f4"),     # px, sqrt(area / pi) or the fitted circle radius
])

BLOB_FIELDS: tuple[str, ...] = tuple(BLOB_DTYPE.names or ())
# blobs.csv of a session: "frame" then the blob fields.
BLOB_CSV_HEADER = "frame," + ",".join(BLOB_FIELDS)


def empty_blobs() -> np.ndarray:
    return np.zeros(0, dtype=BLOB_DTYPE)


def make_blobs(x: np.ndarray, y: np.ndarray, **fields: np.ndarray) -> np.ndarray:
    """Build a blob array from columns; missing optional fields are 0 (radius from area)."""
    x = np.asarray(x, dtype=np.float64).reshape(-1)
    out = np.zeros(x.size, dtype=BLOB_DTYPE)
    out["x"] = x
    out["y"] = np.asarray(y, dtype=np.float64).reshape(-1)
    for k, val in fields.items():
        out[k] = val
    if "radius" not in fields and "area" in fields:
        out["radius"] = np.sqrt(np.asarray(fields["area"], dtype=np.float64) / np.pi)
    return out


def blobs_xy(blobs: np.ndarray) -> np.ndarray:
    """(N,) BLOB_DTYPE -> (N, 2) float64 px."""
    return np.stack([blobs["x"], blobs["y"]], axis=1) if blobs.size else np.zeros((0, 2))
