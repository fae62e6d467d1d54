"""Scoring replay outputs against a synthetic session's truth (skeleton tests and bench)."""

from __future__ import annotations

import numpy as np
from cagecap.track.model_cli import load_trajectories


def score(result_dir, truth, tol_mm: float = 15.0, first_frame: int | None = None) -> dict[str, float]:
    """markers.csv of a replay vs truth -> missed marker-frames (no output point within tol of the
    truth marker), and for rows carrying a truth label: how many sit on that marker.  With
    ``first_frame``, only the frames from it on count."""
    frames, labels, X = load_trajectories(result_dir)
    if first_frame is not None:
        truth = _from(truth, first_frame)
        keep = frames >= first_frame
        frames, X = frames[keep], X[keep]
    fi = np.searchsorted(truth.frames, frames)
    T = truth.markers[fi]                                   # (F, M, 3)
    F, M = T.shape[:2]
    found = np.zeros((truth.frames.size, M), bool)
    D = np.linalg.norm(X[:, :, None, :] - T[:, None, :, :], axis=3)   # (F, K, M)
    D = np.where(np.isfinite(D), D, np.inf)
    near = np.argmin(D, axis=2)
    dmin = np.take_along_axis(D, near[..., None], axis=2)[..., 0]
    ok = dmin <= tol_mm
    for f in range(F):
        found[fi[f], near[f, ok[f]]] = True
    known = [k for k, lab in enumerate(labels) if lab in truth.labels]
    rows = correct = 0
    for k in known:
        m = truth.labels.index(labels[k])
        have = np.all(np.isfinite(X[:, k]), axis=1)
        rows += int(have.sum())
        correct += int(np.sum(have & (near[:, k] == m) & ok[:, k]))
    return {"missed": int((~found).sum()), "marker_frames": int(found.size), "labelled_rows": rows,
            "labelled_correct": correct}


def _from(truth, first_frame: int):
    """The truth's frames from ``first_frame`` on (frames, markers)."""
    from dataclasses import replace

    k = truth.frames >= first_frame
    return replace(truth, frames=truth.frames[k], markers=truth.markers[k])
