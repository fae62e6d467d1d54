"""`cagecap detect` end to end on a small recorded session written with SessionWriter."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from cagecap.core.rig import rig_from_dict
from cagecap.core.session import SessionReader, SessionWriter
from cagecap.server.cli import main

W, H = 160, 128
REPO = Path(__file__).resolve().parents[2]


def _truth(frame: int) -> np.ndarray:
    """(3, 2) px marker centres of a frame: moving about 5 px per frame, sub-pixel."""
    base = np.array([[30.3, 40.6], [100.8, 30.2], [70.45, 90.15]])
    return base + np.array([4.1, 2.35]) * frame


@pytest.fixture
def session(tmp_path, draw):
    rig = rig_from_dict({"name": "t", "fps": 50, "cameras": [
        {"id": "ir", "backend": "synthetic", "resolution": [W, H],
         "detector": {"threshold": 50, "masks": [{"rect": [140, 100, 20, 28]}]}},
        {"id": "rgb", "backend": "synthetic", "resolution": [W, H], "pixel_format": "RGBa8",
         "detector": {"segmentation": "colour", "colour": {"target": [250, 120, 20], "tolerance": 50}}}]})
    path = tmp_path / "sess"
    rng = np.random.default_rng(40)
    with SessionWriter(path, rig) as w:
        for f in range(6):
            img = draw.gaussian_image(W, H, np.r_[_truth(f), [[150.2, 115.1]]], 1.5, 200.0)  # + masked glint
            w.write("ir", f, 1_000_000 * f, draw.to_format(img, "Mono8", rng, 2.0))
            cov = draw.disc_coverage(W, H, _truth(f), 5.0)[..., None]
            bgr = (np.full((H, W, 3), 90.0) * (1 - cov) + np.array([20.0, 120.0, 250.0]) * cov)
            w.write("rgb", f, 1_000_000 * f, np.clip(bgr + rng.normal(0, 2, bgr.shape), 0, 255).astype(np.uint8))
    return path


def _read_csv(path: Path) -> np.ndarray:
    lines = path.read_text().splitlines()
    assert lines[0] == "frame,x,y,area,peak,mean,roundness,radius"
    return np.loadtxt(lines[1:], delimiter=",", ndmin=2)


@pytest.mark.parametrize("cam", ["ir", "rgb"])
def test_detect_writes_csv_and_numbered_overlays(session, tmp_path, cam, capsys):
    out, ov = tmp_path / f"{cam}.csv", tmp_path / f"ov_{cam}"
    assert main(["detect", str(session), "--camera", cam, "--frames", "1:5", "--csv", str(out),
                 "--overlay", str(ov)]) == 0
    assert "4 frames, 12 blobs" in capsys.readouterr().out
    rows = _read_csv(out)
    assert sorted(set(rows[:, 0].astype(int))) == [1, 2, 3, 4]
    for f in range(1, 5):
        got = rows[rows[:, 0] == f][:, 1:3]
        truth = _truth(f)
        d = np.hypot(*(got[:, None] - truth[None]).transpose(2, 0, 1)).min(axis=0)
        assert got.shape == (3, 2) and d.max() < (0.06 if cam == "ir" else 0.25)  # colour: near-binary rim
    pngs = sorted(p.name for p in ov.iterdir())
    assert pngs == ["000001.png", "000002.png", "000003.png", "000004.png"]
    img = cv2.imread(str(ov / "000001.png"))
    assert img.shape == (H, W, 3)
    ring = img[:, :, 1].astype(int) - img[:, :, 2].astype(int)
    assert (ring > 150).sum() > 30  # green rings were drawn
    # the read-back through the session reader works (same format as recorded blobs)
    assert rows.shape[1] == 8


def test_default_csv_is_refused_when_recorded_blobs_exist_then_forced(session, capsys):
    assert (session / "ir" / "blobs.csv").exists()
    assert main(["detect", str(session), "--camera", "ir"]) == 2
    assert "exists" in capsys.readouterr().err
    assert main(["detect", str(session), "--camera", "ir", "--force", "--set", "threshold=250"]) == 0
    blobs = SessionReader(session).camera("ir").blobs()
    assert all(b.size == 0 for b in blobs.values())  # threshold 250 finds nothing


def test_pick_colour_learn_automask_and_bad_arguments(session, tmp_path, capsys):
    x, y = np.round(_truth(0)[0]).astype(int)
    assert main(["detect", str(session), "--camera", "rgb", "--pick-colour", f"{x - 2},{y - 2},5,5"]) == 0
    out = capsys.readouterr().out
    assert "segmentation: colour" in out and "target: [25" in out
    mask = tmp_path / "mask.png"
    assert main(["detect", str(session), "--camera", "ir", "--learn-automask", str(mask)]) == 0
    m = cv2.imread(str(mask), cv2.IMREAD_GRAYSCALE)
    assert m[115, 150] > 0  # the glint stays put: learnt
    tx, ty = np.round(_truth(3)).astype(int).T
    assert not (m[ty, tx] > 0).any() and (m > 0).sum() < 200  # the moving markers are not
    assert main(["detect", str(session), "--camera", "ir", "--frames", "x:y"]) == 2
    assert main(["detect", str(session), "--camera", "nope"]) == 2
    assert main(["detect", str(session), "--camera", "ir", "--set", "threshold=lots", "--csv",
                 str(tmp_path / "x.csv")]) == 2
    assert "threshold" in capsys.readouterr().err


def test_cagecap_detect_as_a_real_process(session, tmp_path):
    out = tmp_path / "p.csv"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    res = subprocess.run([sys.executable, "-m", "cagecap.server.cli", "detect", str(session), "--camera", "ir",
                          "--csv", str(out)], capture_output=True, text=True, env=env, cwd=REPO, timeout=120)
    assert res.returncode == 0, res.stderr
    assert _read_csv(out).shape == (18, 8)
