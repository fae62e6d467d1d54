"""Extrinsics from board views: the real stereo pair against cv2.stereoCalibrate, and graph chaining."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from cagecap.core.errors import CalibrationError
from cagecap.core.geometry import CameraModel, rodrigues
from cagecap.core.rig import load_rig
from cagecap.server.cli import main
from cagecap.track.calib.boards import BoardView, parse_board
from cagecap.track.calib.extrinsics import CameraViews, calibrate_extrinsics, view_key
from cagecap.track.calib.intrinsics import IntrinsicsOptions, calibrate_intrinsics, detect_views
from cagecap.track.calib.sources import iter_images

STEREO = Path(__file__).resolve().parents[2] / "data" / "opencv-stereo"
CHESS = "chessboard:9x6:25"


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def test_view_keys() -> None:
    assert view_key("data/left07.jpg") == view_key("data/right07.jpg") == "07"
    assert view_key("S/cam0#000042") == "000042"
    assert view_key("board.png") == "board"


def test_real_stereo_pair_matches_stereo_calibrate(tmp_path) -> None:
    board = parse_board(CHESS)
    cams = []
    for side in ("left", "right"):
        views, _, size = detect_views(board, iter_images([str(STEREO / f"{side}*.jpg")]), progress=False)
        intr = calibrate_intrinsics(views, size, IntrinsicsOptions()).camera
        cams.append(CameraViews(side, intr, {view_key(n): (n, v) for n, v in views}))
    res = calibrate_extrinsics(cams)
    assert not res.chained and res.world_view == "01"
    L, R = res.cameras[0].camera, res.cameras[1].camera
    R_rel = R.R @ L.R.T
    t_rel = R.t - R_rel @ L.t
    keys = sorted(set(cams[0].views) & set(cams[1].views))
    obj = [cams[0].views[k][1].obj.astype(np.float32) for k in keys]
    ip = [[c.views[k][1].img.astype(np.float32) for k in keys] for c in cams]
    out = cv2.stereoCalibrate(obj, ip[0], ip[1], cams[0].intrinsics.K, cams[0].intrinsics.dist,
                              cams[1].intrinsics.K, cams[1].intrinsics.dist, (640, 480), flags=cv2.CALIB_FIX_INTRINSIC)
    R_cv, T_cv = out[5], out[6].reshape(3)
    # Same data, same intrinsics, same objective (the Huber loss only touches the few corners above 1 px), so
    # the two solvers should agree far below the pair's own uncertainty (~0.3 mm, ~0.05 deg from 0.2 px noise).
    assert np.linalg.norm(t_rel) == pytest.approx(np.linalg.norm(T_cv), abs=0.05)   # mm, baseline ~83 mm
    assert np.linalg.norm(t_rel - T_cv) < 0.1
    assert _angle_deg(R_rel @ R_cv.T) < 0.02
    assert res.rms_px < 0.3 and res.rms_px == pytest.approx(out[0], abs=0.01)
    # the world is the first shared board pose with Z toward the cameras: both cameras sit at Z > 0
    assert L.center[2] > 0 and R.center[2] > 0


def _synthetic_views(seed: int = 0, noise_px: float = 0.1):
    """3 cameras in a row; 6 board poses, none seen by all three (0-1, 1-2 only)."""
    rng = np.random.default_rng(seed)
    board = parse_board("chessboard:9x6:60")
    K = np.array([[900.0, 0, 639.5], [0, 900.0, 479.5], [0, 0, 1]])
    cams = [CameraModel.look_at(K, (x, -1800.0, 1000.0), (x * 0.3, 0, 0), dist=(-0.05, 0.01, 0, 0, 0),
                                image_size=(1280, 960)) for x in (-900.0, 0.0, 900.0)]
    visible = {"1": (0, 1), "2": (1, 2), "3": (0, 1), "4": (1, 2), "5": (0, 1), "6": (1, 2)}
    views: list[dict] = [{}, {}, {}]
    for k, who in visible.items():
        Rb = rodrigues(rng.normal(0, 0.25, 3)) @ rodrigues(np.array([np.pi / 2, 0, 0]))
        tb = np.array([rng.uniform(-450, 150), rng.uniform(-200, 200), rng.uniform(300, 600)])
        Xw = board.points @ Rb.T + tb
        for ci in who:
            uv = cams[ci].project(Xw) + rng.normal(0, noise_px, (Xw.shape[0], 2))
            assert cams[ci].in_image(uv).all()
            views[ci][k] = (f"cam{ci}/{k}.png", BoardView(board.points, uv, np.arange(len(uv))))
    return cams, views


@pytest.mark.parametrize("noise_px, tol_deg, tol_mm", [(0.0, 1e-4, 1e-3), (0.1, 0.1, 2.0)])
def test_chaining_when_no_view_is_shared_by_all(noise_px, tol_deg, tol_mm) -> None:
    # Without noise the chain + refinement must be exact; with 0.1 px the relative poses of cameras 0.9-1.8 m
    # apart, linked only through board poses, scatter by about 0.05 deg (measured over seeds), hence 0.1 deg.
    truth, views = _synthetic_views(noise_px=noise_px)
    cams = [CameraViews(f"cam{i}", CameraModel(K=c.K, dist=c.dist, image_size=c.image_size), views[i])
            for i, c in enumerate(truth)]
    res = calibrate_extrinsics(cams)
    assert res.chained and any("chained" in w for w in res.warnings)
    assert res.rms_px < max(1.5 * noise_px, 1e-6)
    # compare poses relative to camera 0 (the world board differs from the truth's world)
    est = [f.camera for f in res.cameras]
    for i in (1, 2):
        R_t = truth[i].R @ truth[0].R.T
        R_e = est[i].R @ est[0].R.T
        C_t = truth[0].R @ (truth[i].center - truth[0].center)
        C_e = est[0].R @ (est[i].center - est[0].center)
        assert _angle_deg(R_e @ R_t.T) < tol_deg
        assert np.linalg.norm(C_e - C_t) < tol_mm


def test_sparse_refinement_path_agrees(monkeypatch) -> None:
    import cagecap.track.calib.extrinsics as ext

    truth, views = _synthetic_views(noise_px=0.1)
    cams = [CameraViews(f"cam{i}", CameraModel(K=c.K, dist=c.dist, image_size=c.image_size), views[i])
            for i, c in enumerate(truth)]
    dense = calibrate_extrinsics(cams)
    monkeypatch.setattr(ext, "DENSE_MAX_PARAMS", 0)  # what a big rig with many board poses uses
    sparse = calibrate_extrinsics(cams)
    for a, b in zip(dense.cameras, sparse.cameras):
        assert np.linalg.norm(a.camera.center - b.camera.center) < 0.05
        assert _angle_deg(a.camera.R @ b.camera.R.T) < 0.002


def test_camera_without_shared_view_is_named() -> None:
    truth, views = _synthetic_views(noise_px=0.0)
    views[2] = {f"9{k}": v for k, v in views[2].items()}  # cam2's views now match nobody's
    cams = [CameraViews(f"cam{i}", CameraModel(K=c.K, dist=c.dist), views[i]) for i, c in enumerate(truth)]
    with pytest.raises(CalibrationError, match="cam2"):
        calibrate_extrinsics(cams)


def test_cli_extrinsics_writes_loadable_rig(tmp_path, capsys) -> None:
    left = tmp_path / "left.yaml"
    assert main(["calibrate", "intrinsics", str(STEREO / "left*.jpg"), "--board", CHESS, "--out", str(left),
                 "--quiet", "--no-report"]) == 0
    out = tmp_path / "stereo.yaml"
    rc = main(["calibrate", "extrinsics", "--board", CHESS, "--camera", f"left={STEREO}/left*.jpg",
               "--camera", f"right={STEREO}/right*.jpg", "--intrinsics", f"left={left}", "--out", str(out),
               "--quiet"])
    assert rc == 0
    rig = load_rig(out)
    assert rig.camera_ids == ["left", "right"] and all(c.calibrated for c in rig.cameras)
    baseline = np.linalg.norm(rig.cameras[0].calibration.center - rig.cameras[1].calibration.center)
    assert baseline == pytest.approx(83.2, abs=0.5)
    assert out.read_text().startswith("# cagecap rig (extrinsics")
    assert (tmp_path / "stereo.report.png").is_file()
    assert "intrinsics calibrated from its" in capsys.readouterr().out  # right had no --intrinsics
