"""Sessions written by other programs (docs/formats.md, the fixed contract) replay and calibrate,
whatever backend their rig names.  The sessions here are written with the csv and json modules
only (rig.yaml as JSON, which is YAML): nothing of cagecap's writer is involved."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from cagecap.core.rig import load_rig
from cagecap.server.cli import main
from cagecap.synth.wand import observe, wand_motion
from cagecap.track.calib.origin import kabsch


def write_foreign_session(path: Path, cameras: list[dict], fps: float, uv: np.ndarray, first_frame: int = 0,
                          drop: float = 0.0, seed: int = 0) -> Path:
    """(F, C, M, 2) px (NaN = unseen) -> SESSION/{session.json, rig.yaml, <cam>/frames.csv, <cam>/blobs.csv}.

    ``cameras``: the rig's camera entries as plain dicts (id, backend, resolution, calibration ...);
    ``drop``: the fraction of frames each camera loses (rows left out of frames.csv).
    """
    rng = np.random.default_rng(seed)
    path.mkdir(parents=True)
    ids = [c["id"] for c in cameras]
    (path / "session.json").write_text(json.dumps({"format": "cagecap.session", "version": 1, "fps": fps,
                                                   "cameras": ids, "rig": "rig.yaml"}))
    (path / "rig.yaml").write_text(json.dumps({"name": "lab", "fps": fps, "cameras": cameras}, indent=1))
    period_ns = int(1e9 / fps)
    for ci, cid in enumerate(ids):
        (path / cid).mkdir()
        with open(path / cid / "frames.csv", "w", newline="") as ff, \
                open(path / cid / "blobs.csv", "w", newline="") as fb:
            frames, blobs = csv.writer(ff), csv.writer(fb)
            frames.writerow(["frame", "timestamp_ns"])
            blobs.writerow(["frame", "x", "y"])  # the columns a reader needs; the others are optional
            for f in range(uv.shape[0]):
                if rng.random() < drop:
                    continue
                n = first_frame + f
                frames.writerow([n, 1_700_000_000_000_000_000 + n * period_ns])
                for x, y in uv[f, ci]:
                    if np.isfinite(x):
                        blobs.writerow([n, f"{x:.4f}", f"{y:.4f}"])
    return path


def _camera(c, backend: str, extrinsics: bool) -> dict:
    cal = c.calibration
    d = {"K": cal.K.tolist(), "dist": cal.dist.tolist()}
    if extrinsics:
        d.update(rvec=cal.rvec.tolist(), tvec=cal.tvec.tolist())
    entry = {"id": c.id, "backend": backend, "resolution": list(c.resolution), "calibration": d}
    if backend == "genicam":
        entry["source"] = {"serial": f"SN{c.id}"}
    elif backend == "prime13-export":
        entry["source"] = {"device": "OptiTrack Prime 13", "exported_by": "lab-tool 2.1"}
    return entry


def _markers(n_frames: int, seed: int, n: int = 12) -> np.ndarray:
    """(F, M, 3) mm: markers at random places of the volume, each on a slow loop (at most ~30 mm/frame)."""
    rng = np.random.default_rng(seed)
    base = rng.uniform((-1200, -1200, 300), (1200, 1200, 1900), (n, 3))
    amp = rng.uniform(50, 250, (n, 3))
    w = rng.uniform(0.02, 0.08, (n, 3))
    ph = rng.uniform(0, 2 * np.pi, (n, 3))
    t = np.arange(n_frames)[:, None, None]
    return base + amp * np.sin(w * t + ph)


@pytest.mark.parametrize("backend", ["file", "genicam", "prime13-export"])
def test_foreign_session_replays(rig8, tmp_path, backend):
    X = _markers(60, seed={"file": 1, "genicam": 2, "prime13-export": 3}[backend])
    uv = observe(rig8.models(), X, noise_px=0.15, seed=5)
    session = write_foreign_session(tmp_path / "take", [_camera(c, backend, True) for c in rig8.cameras],
                                    rig8.fps, uv, first_frame=500, drop=0.03)
    out = tmp_path / "out"
    assert main(["replay", str(session), "--out", str(out), "--blobs", "--no-progress"]) == 0
    rows = np.loadtxt(out / "markers.csv", delimiter=",", skiprows=1, usecols=(0, 2, 3, 4), ndmin=2)
    err = np.array([np.min(np.linalg.norm(X[int(f) - 500] - p, axis=1)) for f, *p in rows])
    assert rows.shape[0] > 0.9 * X.shape[0] * X.shape[1]  # nearly every marker in every frame
    assert np.sqrt(np.mean(err ** 2)) < 0.5 and err.max() < 3.0  # mm
    report = json.loads((out / "report.json").read_text())
    assert report["frames"]["assembled"] == X.shape[0] and report["frames"]["first"] == 500


def test_foreign_wand_session_calibrates(rig8, tmp_path):
    X = wand_motion(300, seed=9)
    uv = observe(rig8.models(), X, noise_px=0.2, seed=10)
    session = write_foreign_session(tmp_path / "dance", [_camera(c, "file", False) for c in rig8.cameras],
                                    rig8.fps, uv)
    out = tmp_path / "rig.yaml"
    assert main(["calibrate", "wand", str(session), "--wand-mm", "500", "--middle-mm", "200", "--out", str(out),
                 "--quiet"]) == 0
    got = load_rig(out, recorded=True)
    true_c = np.array([c.calibration.center for c in rig8.cameras])
    got_c = np.array([c.calibration.center for c in got.cameras])
    R, t, _ = kabsch(got_c, true_c)
    assert np.max(np.linalg.norm(got_c @ R.T + t - true_c, axis=1)) < 3.0  # mm, after a rigid alignment
    assert [c.backend for c in got.cameras] == ["file"] * len(rig8.cameras)
