"""detect: 2D marker detection in camera frames (the capture host's per-frame work)."""

from .blobs import BLOB_DTYPE, BLOB_FIELDS, blobs_xy, empty_blobs, make_blobs

__all__ = ["BLOB_DTYPE", "BLOB_FIELDS", "blobs_xy", "empty_blobs", "make_blobs"]
