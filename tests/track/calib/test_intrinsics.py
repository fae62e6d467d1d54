"""Intrinsic calibration on OpenCV's real sample images, board parsing/detection, outlier views."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from cagecap.core.errors import CalibrationError
from cagecap.track.calib.boards import parse_board
from cagecap.track.calib.camfile import read_camera_file
from cagecap.track.calib.intrinsics import IntrinsicsOptions, calibrate_intrinsics, coverage, detect_views
from cagecap.track.calib.sources import iter_images

DATA = Path(__file__).resolve().parents[2] / "data"
STEREO = DATA / "opencv-stereo"
CHESS = "chessboard:9x6:25"


def _reference() -> tuple[np.ndarray, float]:
    fs = cv2.FileStorage(str(STEREO / "left_intrinsics.yml"), cv2.FILE_STORAGE_READ)
    K = fs.getNode("camera_matrix").mat()
    rms = fs.getNode("avg_reprojection_error").real()
    fs.release()
    return K, rms


def test_parse_board_specs() -> None:
    b = parse_board(CHESS)
    assert (b.kind, b.cols, b.rows, b.square_mm) == ("chessboard", 9, 6, 25.0)
    assert b.points.shape == (54, 3)
    np.testing.assert_allclose(b.points[10], [25.0, 25.0, 0.0])  # row 1, column 1
    c = parse_board("charuco:5x7:40:20:DICT_6X6_250")
    assert (c.kind, c.marker_mm, c.dictionary) == ("charuco", 20.0, "DICT_6X6_250")
    assert c.points.shape == (24, 3)  # (5 - 1) x (7 - 1) inner corners
    for bad in ("chessboard:9x6", "chessboard:9:25", "circles:4x11:20", "charuco:5x7:40:50:DICT_6X6_250",
                "charuco:5x7:40:20:DICT_NOPE"):
        with pytest.raises(CalibrationError, match="board spec"):
            parse_board(bad)


def test_charuco_detection_on_real_image() -> None:
    board = parse_board("charuco:5x7:40:20:DICT_6X6_250")
    img = cv2.imread(str(DATA / "opencv-charuco" / "choriginal.jpg"))
    view = board.detect(img)
    assert view is not None and view.count == 24
    # the detected corners are consistent with a plane seen through the tutorial's calibration
    fs = cv2.FileStorage(str(DATA / "opencv-charuco" / "tutorial_camera_charuco.yml"), cv2.FILE_STORAGE_READ)
    K, dist = fs.getNode("camera_matrix").mat(), fs.getNode("distortion_coefficients").mat()
    fs.release()
    ok, rv, tv = cv2.solvePnP(view.obj, view.img, K, dist)
    proj, _ = cv2.projectPoints(view.obj, rv, tv, K, dist)
    assert ok and np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - view.img) ** 2, axis=1))) < 1.0


def test_left_camera_matches_opencv_published_calibration() -> None:
    board = parse_board(CHESS)
    views, missing, size = detect_views(board, iter_images([str(STEREO / "left*.jpg")]), progress=False)
    assert size == (640, 480) and not missing and len(views) == 13
    res = calibrate_intrinsics(views, size, IntrinsicsOptions(), camera="left")
    K_ref, _ = _reference()
    # OpenCV's sample used an 11 px sub-pixel half window, which pulls left02's corners (its per-view error
    # there is 1.18 px); our window adapts to the corner spacing, so left02 fits at 0.17 px and f comes out
    # 0.47 % lower -- inside the 0.5 % this test allows.
    for k in (0, 1):
        assert abs(res.camera.K[k, k] / K_ref[k, k] - 1) < 0.005
    assert abs(res.camera.K[0, 2] - K_ref[0, 2]) < 3.0 and abs(res.camera.K[1, 2] - K_ref[1, 2]) < 3.0
    assert res.rms_px <= 0.45
    assert len(res.used) + len(res.rejected) == 13
    assert res.coverage.corners_missing  # these 13 views never reach the image corners
    assert any("never reached" in w for w in res.warnings)


def test_outlier_view_is_rejected() -> None:
    board = parse_board(CHESS)
    views, _, size = detect_views(board, iter_images([str(STEREO / "left*.jpg")]), progress=False)
    rng = np.random.default_rng(3)
    name, v = views[4]
    bad = type(v)(v.obj, v.img + rng.normal(0, 2.0, v.img.shape), v.ids)  # a view 2 px noisy (blur, motion)
    views[4] = (name + "-noisy", bad)
    res = calibrate_intrinsics(views, size, IntrinsicsOptions())
    assert [r.name for r in res.rejected] == [name + "-noisy"]
    assert res.rms_px < 0.3


def test_coverage_reports_missing_corners() -> None:
    pts = np.array([[10.0, 10.0], [630.0, 470.0], [320.0, 240.0]])
    cov = coverage(pts, (640, 480))
    assert cov.corners_missing == ("top-right", "bottom-left")
    assert cov.cells_fraction == pytest.approx(3 / 64)


def test_cli_writes_cam_yaml(tmp_path, capsys) -> None:
    from cagecap.server.cli import main

    out = tmp_path / "left.yaml"
    rc = main(["calibrate", "intrinsics", str(STEREO / "left*.jpg"), "--board", CHESS, "--out", str(out),
               "--quiet", "--fix-aspect-ratio"])
    assert rc == 0
    text = out.read_text()
    assert text.startswith("# cagecap camera calibration")
    data = yaml.safe_load(text)
    for key in ("K", "dist", "image_size", "rms_px", "views_used", "views_rejected", "coverage", "provenance"):
        assert key in data
    assert data["image_size"] == [640, 480] and len(data["dist"]) == 5
    assert data["K"][0][0] == pytest.approx(data["K"][1][1])  # --fix-aspect-ratio
    assert {"software", "command", "date", "inputs"} <= set(data["provenance"])
    assert len(data["provenance"]["inputs"]) == 13
    cam = read_camera_file(out)
    assert cam.image_size == (640, 480) and not cam.has_extrinsics
    assert (tmp_path / "left.report.png").is_file()
    assert cv2.imread(str(tmp_path / "left.report.png")) is not None
    assert "RMS" in capsys.readouterr().out
    # OpenCV's own file reads as well
    ref = read_camera_file(STEREO / "left_intrinsics.yml")
    assert ref.K[0, 0] == pytest.approx(535.9157, abs=1e-3)


def test_frames_from_a_session_camera_and_a_video(tmp_path) -> None:
    from cagecap.core.rig import CameraConfig, Rig
    from cagecap.core.session import SessionWriter

    images = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in sorted(STEREO.glob("left*.jpg"))]
    rig = Rig(name="bench", fps=10.0, cameras=(CameraConfig(id="left", backend="v4l2", resolution=(640, 480)),))
    with SessionWriter(tmp_path / "session", rig) as w:
        for i, img in enumerate(images):
            w.write("left", i, i * 100_000_000, image=img)
    board = parse_board(CHESS)
    views, missing, size = detect_views(board, iter_images([str(tmp_path / "session" / "left")]), progress=False)
    assert len(views) == 13 and size == (640, 480) and views[0][0].endswith("left#000000")
    video = tmp_path / "left.avi"
    vw = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (640, 480))
    assert vw.isOpened()
    for img in images:
        vw.write(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
    vw.release()
    names = [n for n, _ in iter_images([str(video)], step=2)]
    assert names == [f"{video}#{i}" for i in range(0, 13, 2)]
    views, _, _ = detect_views(board, iter_images([str(video)]), progress=False)
    res = calibrate_intrinsics(views, size, IntrinsicsOptions())
    assert abs(res.camera.K[0, 0] / 533.4 - 1) < 0.01 and res.rms_px < 0.45  # JPEG-in-AVI costs a little


def _charuco_views(n: int = 12, seed: int = 0):
    """ChArUco images through a known camera: a 2x pinhole rendering (warpPerspective of the board
    texture), then the lens distortion applied with one remap map (raw pixel -> ideal pixel)."""
    from cagecap.core.geometry import CameraModel

    K = np.array([[800.0, 0, 319.5], [0, 800.0, 239.5], [0, 0, 1]])
    dist = np.array([-0.2, 0.05, 0.001, -0.001, 0.0])
    board = parse_board("charuco:5x7:40:20:DICT_6X6_250")
    tex = cv2.aruco.CharucoBoard((5, 7), 40.0, 20.0, cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250)
                                 ).generateImage((1000, 1400), marginSize=0, borderBits=1)  # 5 px per mm
    w, h = 640, 480
    gx, gy = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    ideal = CameraModel(K=K, dist=dist).undistort_points(np.stack([gx.ravel(), gy.ravel()], 1))
    S = np.array([[2.0, 0, 0.5], [0, 2.0, 0.5], [0, 0, 1]])  # ideal px -> 2x image px (pixel centres)
    map2 = (ideal @ S[:2, :2].T + S[:2, 2]).astype(np.float32).reshape(h, w, 2)
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        centre = np.array([100.0, 140.0, 0.0]) + rng.uniform(-60, 60, 3) * [1, 1, 0]
        C = centre + np.array([rng.uniform(-150, 150), rng.uniform(-150, 150), -rng.uniform(380, 520)])
        cam = CameraModel.look_at(K, C, centre + rng.uniform(-40, 40, 3), up=(0, -1, 0))
        H = S @ K @ np.column_stack([cam.R[:, 0], cam.R[:, 1], cam.t]) @ np.diag([0.2, 0.2, 1.0])
        pin = cv2.warpPerspective(tex, H, (2 * w, 2 * h), flags=cv2.INTER_AREA, borderValue=255)
        pin = cv2.GaussianBlur(pin, (0, 0), 0.7)  # the 2x -> 1x sampling below must not alias
        out.append((f"view{i:02d}", cv2.remap(pin, map2, None, cv2.INTER_LINEAR, borderValue=255)))
    return board, K, dist, out


def test_charuco_calibration_recovers_a_known_camera() -> None:
    board, K, dist, images = _charuco_views()
    views, missing, size = detect_views(board, images, progress=False)
    assert not missing and all(v.count >= 16 for _, v in views)  # partly seen boards are used too
    res = calibrate_intrinsics(views, size, IntrinsicsOptions())
    assert abs(res.camera.K[0, 0] / K[0, 0] - 1) < 0.002 and abs(res.camera.K[1, 1] / K[1, 1] - 1) < 0.002
    assert np.linalg.norm(res.camera.K[:2, 2] - K[:2, 2]) < 2.0
    # k2 and k3 trade off, so compare the lens model itself: ideal pixels over the image agree
    from cagecap.core.geometry import CameraModel

    gx, gy = np.meshgrid(np.linspace(20, 620, 13), np.linspace(20, 460, 10))
    grid = np.stack([gx.ravel(), gy.ravel()], 1)
    diff = res.camera.undistort_points(grid) - CameraModel(K=K, dist=dist).undistort_points(grid)
    assert np.abs(diff).max() < 0.5
    assert res.rms_px < 0.2


@pytest.mark.parametrize("model, n_free", [("radial", 2), ("radial3", 3), ("rational", 8)])
def test_distortion_models(model, n_free) -> None:
    board = parse_board(CHESS)
    views, _, size = detect_views(board, iter_images([str(STEREO / "left*.jpg")]), progress=False)
    res = calibrate_intrinsics(views, size, IntrinsicsOptions(model=model))
    d = res.camera.dist
    assert d.size == (8 if model == "rational" else 5)
    assert np.count_nonzero(d) == n_free
    assert res.rms_px < 0.45
