"""Wand calibration on a synthetic wand dance of the synthetic 8-camera cage (0.2 px noise)."""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from cagecap.core.geometry import CameraModel
from cagecap.core.rig import load_rig
from cagecap.server.cli import main
from cagecap.synth.wand import observe, wand_motion, write_lframe_session, write_wand_session
from cagecap.track.calib.origin import kabsch
from cagecap.track.calib.projection import block_sparsity, project_obs, rodrigues_batch
from cagecap.track.calib.wand import WandFinder, WandSpec, find_wand

N_FRAMES = 400  # the bench runs 3000 frames x 12 cameras; tests keep to a few seconds


@pytest.fixture(scope="module")
def wand_run(tmp_path_factory, rig8):
    base = tmp_path_factory.mktemp("wand")
    session, X = write_wand_session(base / "dance", rig8, n_frames=N_FRAMES, seed=0, clutter_per_frame=0.3)
    lframe = write_lframe_session(base / "lframe", rig8)
    out = base / "rig.yaml"
    rc = main(["calibrate", "wand", str(session), "--wand-mm", "500", "--middle-mm", "200", "--out", str(out),
               "--lframe", str(lframe), "--quiet"])
    return rc, out, base


def _centres(rig) -> np.ndarray:
    return np.array([c.calibration.center for c in rig.cameras])


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def test_session_holds_intrinsics_only(wand_run) -> None:
    _, _, base = wand_run
    raw = yaml.safe_load((base / "dance" / "rig.yaml").read_text())
    for cam in raw["cameras"]:
        assert set(cam["calibration"]) == {"K", "dist"}
    assert (base / "dance" / "cam0" / "blobs.csv").is_file() and not (base / "dance" / "cam0" / "frames").exists()


def test_camera_centres_and_scale_after_rigid_alignment(wand_run, rig8) -> None:
    rc, out, _ = wand_run
    assert rc == 0
    rig = load_rig(out)
    est, ref = _centres(rig), _centres(rig8)
    # rigid (not similarity) alignment: the recovered scale must be right by itself
    R, t, _ = kabsch(est, ref)
    err = np.linalg.norm(est @ R.T + t - ref, axis=1)
    assert err.max() < 2.0, err
    for c_est, c_ref in zip(rig.cameras, rig8.cameras):
        assert _angle_deg(c_est.calibration.R @ R.T @ c_ref.calibration.R.T) < 0.05
        np.testing.assert_allclose(c_est.calibration.K, c_ref.calibration.K)  # intrinsics kept


def test_lframe_sets_origin_and_floor(wand_run, rig8) -> None:
    rig = load_rig(wand_run[1])
    # the L-frame (0.8 m x 0.6 m, 0.2 px noise) fixes the world to about 0.05 deg, i.e. a few mm at 4-5 m
    err = np.linalg.norm(_centres(rig) - _centres(rig8), axis=1)
    assert err.max() < 10.0, err
    for c_est, c_ref in zip(rig.cameras, rig8.cameras):
        assert _angle_deg(c_est.calibration.R @ c_ref.calibration.R.T) < 0.15


def test_wand_length_error_and_report(wand_run, capsys) -> None:
    _, out, _ = wand_run
    text = out.read_text()
    assert text.startswith("# cagecap rig (wand calibration)") and "world: L-frame" in text
    rows = [ln for ln in text.splitlines() if ln.startswith("# cam")]
    assert len(rows) == 8
    for ln in rows:
        mean = float(ln.split("wand ")[1].split(" +-")[0])
        assert abs(mean) < 0.5  # mm: freely triangulated wand length minus 500 mm
        rms = float(ln.split("RMS ")[1].split(" px")[0])
        assert 0.2 < rms < 0.35  # 0.2 px per axis -> about 0.28 px per point
    assert (out.parent / "rig.report.png").is_file()


def test_default_world_without_lframe(tmp_path, rig8) -> None:
    session, _ = write_wand_session(tmp_path / "dance", rig8, n_frames=150, seed=4)
    out = tmp_path / "rig.yaml"
    assert main(["calibrate", "wand", str(session), "--wand-mm", "500", "--middle-mm", "200", "--out", str(out),
                 "--quiet", "--no-report", "--first-camera-height-mm", "2250"]) == 0
    rig = load_rig(out)
    C = _centres(rig)
    assert C[0, 2] == pytest.approx(2250.0, abs=1e-6)
    # the synthetic cameras alternate 2250 / 2550 mm high, level ring: heights come out the same
    assert np.ptp(C[0::2, 2]) < 5.0 and np.ptp(C[1::2, 2]) < 5.0
    assert np.mean(C[1::2, 2]) - np.mean(C[0::2, 2]) == pytest.approx(300.0, abs=5.0)


def test_two_marker_wand(tmp_path, rig8) -> None:
    session, _ = write_wand_session(tmp_path / "dance", rig8, n_frames=300, offsets_mm=(0.0, 600.0), seed=7)
    out = tmp_path / "rig.yaml"
    assert main(["calibrate", "wand", str(session), "--wand-mm", "600", "--markers", "2", "--out", str(out),
                 "--quiet", "--no-report"]) == 0
    est, ref = _centres(load_rig(out)), _centres(rig8)
    R, t, _ = kabsch(est, ref)
    assert np.linalg.norm(est @ R.T + t - ref, axis=1).max() < 3.0


def test_wand_finder_identifies_markers_among_clutter(rig8) -> None:
    cam = rig8.cameras[0].calibration
    X = wand_motion(200, seed=3)
    uv = observe([cam], X, noise_px=0.2, seed=4)[:, 0]            # (F, 3, 2)
    rng = np.random.default_rng(5)
    frames = []
    for f in range(uv.shape[0]):
        pts = uv[f][~np.isnan(uv[f, :, 0])]
        extra = rng.uniform((0, 0), (1279, 1023), (rng.integers(0, 3), 2))
        frames.append(rng.permutation(np.vstack([pts, extra])))
    found = find_wand(frames, cam, WandSpec((0.0, 200.0, 500.0)), WandFinder())
    ok = ~np.isnan(found[:, 0, 0])
    assert ok.mean() > 0.8
    np.testing.assert_allclose(found[ok], uv[ok], atol=1e-9)       # right markers, right order
    assert find_wand([np.zeros((0, 2))], cam, WandSpec((0.0, 200.0, 500.0))).shape == (1, 3, 2)


def test_sparsity_pattern_covers_the_jacobian() -> None:
    rng = np.random.default_rng(0)
    C, N = 3, 12
    cams = rng.normal(0, 0.1, (C, 6))
    cams[:, 5] += 3000
    pts = rng.normal(0, 300, (4, 3))
    oc, op = rng.integers(0, C, N), rng.integers(0, 4, N)
    K = np.array([[1000.0, 0, 640], [0, 1000.0, 512], [0, 0, 1]])

    def fun(x: np.ndarray) -> np.ndarray:
        cp, pp = x[: 6 * C].reshape(C, 6), x[6 * C:].reshape(4, 3)
        return project_obs(rodrigues_batch(cp[:, :3])[oc], cp[oc, 3:], pp[op], K, np.zeros(5)).ravel()

    x0 = np.concatenate([cams.ravel(), pts.ravel()])
    J = np.zeros((2 * N, x0.size))
    for j in range(x0.size):
        h = np.zeros(x0.size)
        h[j] = 1e-6 * max(1.0, abs(x0[j]))
        J[:, j] = (fun(x0 + h) - fun(x0 - h)) / (2 * h[j])
    sp = block_sparsity(N, x0.size, [(oc, 6, 0), (op, 3, 6 * C)]).toarray()
    assert np.all(sp[np.abs(J) > 1e-9] == 1)      # every non-zero derivative is in the pattern
    assert sp.sum() == 2 * N * 9                    # and nothing else


def test_batched_projection_matches_camera_model(rig8) -> None:
    cam: CameraModel = rig8.cameras[3].calibration
    X = np.random.default_rng(1).uniform(-1000, 1000, (50, 3))
    uv = project_obs(np.broadcast_to(cam.R, (50, 3, 3)), np.broadcast_to(cam.t, (50, 3)), X, cam.K,
                     np.broadcast_to(cam.dist, (50, 5)))
    np.testing.assert_allclose(uv, cam.project(X), atol=1e-9)


@pytest.mark.parametrize("refine", [False, True])
def test_analytic_jacobian_matches_finite_differences(rig8, refine) -> None:
    from cagecap.track.calib.wand_problem import N_INTR, WandProblem, frame_basis

    rng = np.random.default_rng(2)
    cams = [c.calibration for c in rig8.cameras[:3]]
    C, G, M = 3, 4, 3
    off = np.array([-233.3, -33.3, 266.7])
    X0 = wand_motion(G, seed=1)
    Q = frame_basis(X0[:, -1] - X0[:, 0] + rng.normal(0, 20, (G, 3)))     # start away from a = b = 0
    of, oc, om = np.repeat(np.arange(G), C * M), np.tile(np.repeat(np.arange(C), M), G), np.tile(np.arange(M), G * C)
    ncam = 6 + (N_INTR if refine else 0)
    cam_x = np.zeros((C, ncam))
    for i, c in enumerate(cams):
        cam_x[i, :3], cam_x[i, 3:6] = c.rvec, c.tvec
    if refine:
        cam_x[:, 6:] = rng.normal(0, 0.01, (C, N_INTR)) * [1, 100, 100, 1, 1]
    wp = np.concatenate([X0.mean(axis=1), rng.normal(0, 0.1, (G, 2))], axis=1)
    x = np.concatenate([cam_x.ravel(), wp.ravel()])
    free = np.ones(x.size, bool)
    free[:6] = False                                                         # the reference camera's pose
    K0 = np.stack([c.K for c in cams])
    dist0 = np.stack([np.r_[c.dist, 0.001, -0.002, 0.0] for c in cams])       # tangential + k3 too
    dist0[:, 2:4] = [0.001, -0.0005]
    p = WandProblem(of, oc, om, np.zeros((of.size, 2)), C, G, off, Q, K0, dist0, refine, free)
    J = p.jacobian(x).toarray()
    idx = np.flatnonzero(free)
    J_fd = np.zeros_like(J)
    for k, j in enumerate(idx):
        h = 1e-6 * max(1.0, abs(x[j]))
        xp, xm = x.copy(), x.copy()
        xp[j] += h
        xm[j] -= h
        J_fd[:, k] = (p.residuals(xp) - p.residuals(xm)) / (2 * h)
    scale = np.abs(J_fd).max(axis=0) + 1e-12
    assert np.max(np.abs(J - J_fd) / scale) < 1e-5


def test_refine_intrinsics_recovers_a_wrong_focal_length(tmp_path, rig8) -> None:
    from dataclasses import replace

    from cagecap.synth.wand import write_observations

    X = wand_motion(250, seed=11)
    uv = observe(rig8.models(), X, noise_px=0.2, seed=12)
    wrong = []
    for i, c in enumerate(rig8.cameras):
        cal = c.calibration
        K = cal.K.copy()
        if i % 3 == 1:  # every third camera starts 1 % off in focal length and 4 px off in cx
            K[0, 0] *= 1.01
            K[1, 1] *= 1.01
            K[0, 2] += 4.0
        wrong.append(replace(c, calibration=CameraModel(K=K, dist=cal.dist, image_size=cal.image_size)))
    session = write_observations(tmp_path / "dance", rig8.with_cameras(wrong), uv)
    out = tmp_path / "rig.yaml"
    assert main(["calibrate", "wand", str(session), "--wand-mm", "500", "--middle-mm", "200", "--out", str(out),
                 "--quiet", "--no-report", "--refine-intrinsics"]) == 0
    rig = load_rig(out)
    for c_est, c_ref in zip(rig.cameras, rig8.cameras):
        K, K_ref = c_est.calibration.K, c_ref.calibration.K
        assert abs(K[0, 0] / K_ref[0, 0] - 1) < 0.002
        assert abs(K[0, 2] - K_ref[0, 2]) < 1.5 and abs(K[1, 2] - K_ref[1, 2]) < 1.5
    est, ref = _centres(rig), _centres(rig8)
    R, t, _ = kabsch(est, ref)
    assert np.linalg.norm(est @ R.T + t - ref, axis=1).max() < 5.0


def _render_floor_board(cam: CameraModel, cols: int = 9, rows: int = 6, sq: float = 120.0, ss: int = 2):
    """An image of a chessboard lying on the floor with its inner corner (0, 0) at the world origin, its
    X along world X and Y along world -Y (so the calibration's "Z toward the cameras" is world Z).
    Rendered by casting each (2x supersampled) pixel's ray onto Z = 0, distortion included."""
    import cv2

    corners = np.array([[-sq, sq, 0], [cols * sq, sq, 0], [cols * sq, -rows * sq, 0], [-sq, -rows * sq, 0]])
    uv = cam.project(corners)
    w, h = cam.image_size
    x0, y0 = np.maximum(np.floor(uv.min(0)).astype(int) - 20, 0)
    x1, y1 = np.minimum(np.ceil(uv.max(0)).astype(int) + 20, (w, h))
    gx, gy = np.meshgrid(np.arange(x0 * ss, x1 * ss) / ss + (1 / ss - 1) / 2,
                         np.arange(y0 * ss, y1 * ss) / ss + (1 / ss - 1) / 2)
    C, d = cam.rays(np.stack([gx.ravel(), gy.ravel()], 1))
    P = C + (-C[2] / d[:, 2])[:, None] * d
    bx, by = P[:, 0] / sq, -P[:, 1] / sq
    inside = (bx >= -1) & (bx < cols) & (by >= -1) & (by < rows)
    # this colour phase makes OpenCV's corner order start at our (0, 0) corner
    val = np.where(inside, ((np.floor(bx) + np.floor(by)) % 2 == 1) * 220.0 + 20, 200.0).astype(np.float32)
    img = np.full((h, w), 200, np.uint8)
    img[y0:y1, x0:x1] = np.clip(cv2.resize(val.reshape(gx.shape), (x1 - x0, y1 - y0),
                                           interpolation=cv2.INTER_AREA), 0, 255).astype(np.uint8)
    return img


def test_floor_board_sets_the_world(tmp_path, rig8) -> None:
    import cv2

    session, _ = write_wand_session(tmp_path / "dance", rig8, n_frames=150, seed=21)
    argv = ["calibrate", "wand", str(session), "--wand-mm", "500", "--middle-mm", "200", "--out",
            str(tmp_path / "rig.yaml"), "--quiet", "--no-report", "--floor-board", "chessboard:9x6:120"]
    for i in (0, 3, 6):
        path = tmp_path / f"floor{i}.png"
        cv2.imwrite(str(path), _render_floor_board(rig8.cameras[i].calibration))
        argv += ["--floor-image", f"cam{i}={path}"]
    assert main(argv) == 0
    rig = load_rig(tmp_path / "rig.yaml")
    assert "world: floor board chessboard:9x6:120 seen by 3 camera(s)" in (tmp_path / "rig.yaml").read_text()
    # three single board views (0.01-0.03 deg, ~1 mm each) fix the world: a few mm at 4-5 m
    err = np.linalg.norm(_centres(rig) - _centres(rig8), axis=1)
    assert err.max() < 10.0, err
    for c_est, c_ref in zip(rig.cameras, rig8.cameras):
        assert _angle_deg(c_est.calibration.R @ c_ref.calibration.R.T) < 0.1


def test_blobs_are_detected_when_the_session_has_only_images(tmp_path, rig8) -> None:
    import cv2
    from cagecap.core.session import frame_name
    from cagecap.synth.wand import write_observations

    F = 40
    uv = observe(rig8.models(), wand_motion(F, seed=3), noise_px=0.0, seed=1)
    session = write_observations(tmp_path / "dance", rig8, uv)
    # cam0 keeps only images (Gaussian spots, sigma 1.5 px, at the projections): its blobs must be detected
    (session / "cam0" / "blobs.csv").unlink()
    (session / "cam0" / "frames").mkdir()
    yy, xx = np.mgrid[0:1024, 0:1280]
    for f in range(F):
        img = np.zeros((1024, 1280), np.float32)
        for x, y in uv[f, 0][~np.isnan(uv[f, 0, :, 0])]:
            ys, xs = slice(max(int(y) - 6, 0), int(y) + 7), slice(max(int(x) - 6, 0), int(x) + 7)
            img[ys, xs] += 230 * np.exp(-((xx[ys, xs] - x) ** 2 + (yy[ys, xs] - y) ** 2) / (2 * 1.5 ** 2))
        cv2.imwrite(str(session / "cam0" / "frames" / frame_name(f)), np.clip(img, 0, 255).astype(np.uint8))
    out = tmp_path / "rig.yaml"
    assert main(["calibrate", "wand", str(session), "--wand-mm", "500", "--middle-mm", "200",
                 "--out", str(out), "--quiet", "--no-report"]) == 0
    rows = [ln for ln in out.read_text().splitlines() if ln.startswith("# cam0:")]
    assert float(rows[0].split("RMS ")[1].split(" px")[0]) < 0.1  # detected centroids of noise-free spots
    est, ref = _centres(load_rig(out)), _centres(rig8)
    R, t, _ = kabsch(est, ref)
    assert np.linalg.norm(est @ R.T + t - ref, axis=1).max() < 2.0


def test_camera_that_saw_little_is_flagged(tmp_path, rig8) -> None:
    from cagecap.synth.wand import write_observations

    uv = observe(rig8.models(), wand_motion(250, seed=31), seed=32)
    uv[60:, 5] = np.nan  # cam5 only sees the start of the dance
    session = write_observations(tmp_path / "dance", rig8, uv)
    out = tmp_path / "rig.yaml"
    assert main(["calibrate", "wand", str(session), "--wand-mm", "500", "--middle-mm", "200", "--out", str(out),
                 "--quiet", "--max-frames", "200"]) == 0
    rows = {ln.split(":")[0][2:]: ln for ln in out.read_text().splitlines() if ln.startswith("# cam")}
    import re

    seen = re.search(r"FLAG: saw the whole wand in only (\d+) frames", rows["cam5"])
    assert seen and 40 <= int(seen.group(1)) <= 60  # 60 of 250 frames, thinned to 200 by --max-frames
    assert not any("FLAG" in r for k, r in rows.items() if k != "cam5")
    est, ref = _centres(load_rig(out)), _centres(rig8)
    R, t, _ = kabsch(est, ref)
    assert np.linalg.norm(est @ R.T + t - ref, axis=1).max() < 3.0
