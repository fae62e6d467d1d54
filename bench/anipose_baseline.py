"""aniposelib's triangulation of the same points, for bench/track.py (run in aniposelib's own venv).

aniposelib (https://github.com/lambdaloop/aniposelib) pulls in jax and numba, which cagecap does not
depend on, so it runs in a separate venv: ``python3 -m venv /tmp/anipose && /tmp/anipose/bin/pip install
aniposelib``, then ``python bench/track.py --anipose-python /tmp/anipose/bin/python``.

Input (argv[1]): an .npz from bench/track.py with K (C, 3, 3), dist (C, 5), R (C, 3, 3), t (C, 3) mm,
size (C, 2) and pts (F, C, N, 2) raw px (NaN where a camera does not see the point).  Prints one JSON
line: the median and p99 ms per frame of ``CameraGroup.triangulate(pts[f], undistort=True)`` after a
warm-up (its first calls compile), and the RMS mm against the truth in the file when given.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np


def main() -> int:
    import cv2
    from aniposelib.cameras import Camera, CameraGroup

    d = np.load(sys.argv[1])
    cams = []
    for k in range(d["K"].shape[0]):
        rvec = cv2.Rodrigues(d["R"][k])[0].ravel()
        cams.append(Camera(name=f"cam{k}", size=tuple(int(v) for v in d["size"][k]), matrix=d["K"][k],
                           dist=d["dist"][k], rvec=rvec, tvec=d["t"][k]))
    group = CameraGroup(cams)
    pts = d["pts"]
    for f in range(min(5, pts.shape[0])):  # warm-up: jax compiles on the first calls
        group.triangulate(pts[f], undistort=True)
    ts, err = [], []
    for f in range(pts.shape[0]):
        t0 = time.perf_counter()
        X = group.triangulate(pts[f], undistort=True)
        ts.append(time.perf_counter() - t0)
        if "X" in d:
            e = np.linalg.norm(X - d["X"][f], axis=1)
            err.append(e[np.isfinite(e)])
    out = {"p50_ms": 1e3 * float(np.median(ts)), "p99_ms": 1e3 * float(np.percentile(ts, 99)),
           "frames": int(pts.shape[0]), "points": int(pts.shape[2])}
    if err:
        e = np.concatenate(err)
        out["rms_mm"] = float(np.sqrt(np.mean(e * e)))
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
