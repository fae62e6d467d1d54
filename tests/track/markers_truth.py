"""A generated recording (random gaps, residuals, camera masks, interpolated rows) and markers.csv back.

Used by the C3D and TRC tests: every written file is compared with the markers.csv of the same
recording, value by value.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from cagecap.track.outputs import MarkerRecording


@dataclass(frozen=True)
class Recorded:
    first: int
    last: int
    fps: float
    ids: tuple[int, ...]
    rows: dict[tuple[int, int], tuple[np.ndarray, float, np.ndarray, bool]]  # (frame, id) -> xyz, res, cams, interp


def record(out: Path, seed: int, n_frames: int = 40, n_cams: int = 7, fps: float = 100.0) -> Recorded:
    """A random take: 3-9 markers, each missing in random frames, 2..n_cams cameras per point."""
    rng = np.random.default_rng(seed)
    first = int(rng.integers(0, 5000))
    ids = sorted(int(i) for i in rng.choice(np.arange(1, 400), size=int(rng.integers(3, 10)), replace=False))
    span = float(rng.choice([300.0, 2500.0, 6000.0]))
    rows: dict[tuple[int, int], tuple[np.ndarray, float, np.ndarray, bool]] = {}
    with MarkerRecording(out, fps=fps, first_frame=first) as rec:
        for f in range(first, first + n_frames):
            present = [i for i in ids if rng.random() > 0.2]
            if f == first + n_frames - 1:
                present = present or ids[:1]  # the recording's last frame has a row
            k = len(present)
            xyz = rng.uniform(-span, span, (k, 3))
            res = rng.uniform(0.02, 3.0, k)
            cams = np.zeros((k, n_cams), bool)
            for j in range(k):
                cams[j, rng.choice(n_cams, size=int(rng.integers(2, n_cams + 1)), replace=False)] = True
            interp = rng.random(k) < 0.1
            order = rng.permutation(k)  # rows in any order: the recording sorts them by id
            arr = np.array(present, np.int64)[order]
            rec.add(f, arr, xyz[order], res[order], cams[order].sum(axis=1), cameras=cams[order],
                    interpolated=interp[order])
            for j, i in enumerate(present):
                rows[(f, i)] = (xyz[j], float(res[j]), cams[j], bool(interp[j]))
    return Recorded(first, first + n_frames - 1, fps, tuple(ids), rows)


def read_csv(path: Path) -> dict[tuple[int, str], tuple[np.ndarray, float, int]]:
    out = {}
    with open(path, newline="") as fh:
        for r in csv.DictReader(fh):
            out[(int(r["frame"]), r["label"])] = (np.array([float(r["x"]), float(r["y"]), float(r["z"])]),
                                                 float(r["residual"]), int(r["cameras"]))
    return out
