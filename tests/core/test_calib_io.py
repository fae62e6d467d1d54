"""Import/export of OpenCV FileStorage and Anipose calibration.toml."""

from __future__ import annotations

import numpy as np
import pytest
from cagecap.core.calib_io import export_calibration, import_calibration, read_anipose, read_opencv, write_opencv
from cagecap.core.errors import ConfigError
from cagecap.core.rig import rig_from_dict
from cagecap.server.cli import main


def test_anipose_round_trip(rig8, tmp_path) -> None:
    out = tmp_path / "calibration.toml"
    export_calibration(rig8, out)
    models = read_anipose(out)
    assert list(models) == rig8.camera_ids
    for c in rig8.cameras:
        m = models[c.id]
        np.testing.assert_allclose(m.K, c.calibration.K)
        np.testing.assert_allclose(m.dist, c.calibration.dist)
        np.testing.assert_allclose(m.center, c.calibration.center, atol=1e-9)
        assert m.image_size == (1280, 1024)
    # import into an uncalibrated copy of the rig
    bare = rig_from_dict({**rig8.to_dict(), "cameras": [{k: v for k, v in c.to_dict().items() if k != "calibration"}
                                                       for c in rig8.cameras]})
    assert not any(c.calibrated for c in bare.cameras)
    back = import_calibration(bare, out)
    for a, b in zip(back.models(), rig8.models()):
        np.testing.assert_allclose(a.P, b.P, atol=1e-6)


def test_opencv_round_trip(rig8, tmp_path) -> None:
    paths = export_calibration(rig8, tmp_path / "cv")
    assert [p.name for p in paths] == [f"cam{i}.yml" for i in range(8)]
    cam, size = read_opencv(paths[3])
    assert size == (1280, 1024)
    np.testing.assert_allclose(cam.P, rig8.models()[3].P, atol=1e-6)


def test_reads_opencv_published_calibration(tmp_path) -> None:
    # the format OpenCV's calibration sample writes (camera_matrix, distortion_coefficients)
    p = tmp_path / "left.yml"
    p.write_text("%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\n"
                 "camera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n"
                 "   data: [ 5.3591573396163199e+02, 0., 3.4228315473308373e+02, 0.,\n"
                 "       5.3591573396163199e+02, 2.3557082909788173e+02, 0., 0., 1. ]\n"
                 "distortion_coefficients: !!opencv-matrix\n   rows: 5\n   cols: 1\n   dt: d\n"
                 "   data: [ -2.6637260909660682e-01, -3.8588898922304653e-02,\n"
                 "       1.7831947042852964e-03, -2.8122100441115472e-04, 2.3839153080878486e-01 ]\n")
    cam, size = read_opencv(p)
    assert size == (640, 480) and not cam.has_extrinsics
    assert cam.K[0, 0] == pytest.approx(535.9157, abs=1e-3) and cam.dist.size == 5
    write_opencv(tmp_path / "again.yml", cam)
    cam2, _ = read_opencv(tmp_path / "again.yml")
    np.testing.assert_allclose(cam2.K, cam.K)
    np.testing.assert_allclose(cam2.dist, cam.dist)


def test_import_errors_are_clear(rig8, tmp_path) -> None:
    bad = tmp_path / "x.toml"
    bad.write_text('[cam_0]\nname = "camX"\nsize = [1280, 1024]\nmatrix = [[1,0,0],[0,1,0],[0,0,1]]\n'
                   'distortions = [0,0,0,0,0]\nrotation = [0,0,0]\ntranslation = [0,0,0]\n')
    with pytest.raises(ConfigError, match="camX are not in rig"):
        import_calibration(rig8, bad)
    with pytest.raises(ConfigError, match="say which with --camera"):
        import_calibration(rig8, tmp_path / "a.yml")


def test_rig_check_cli(capsys) -> None:
    assert main(["rig", "check", "synthetic-8cam"]) == 0
    out = capsys.readouterr().out
    assert "8 cameras at 100 Hz" in out and out.count("calibrated") == 8


def test_cli_reports_config_error_without_traceback(tmp_path, capsys) -> None:
    p = tmp_path / "r.yaml"
    p.write_text("name: r\nfps: 100\ncameras:\n  - {id: a, backend: synthetic, resolution: [10, 10], lens: 5}\n")
    assert main(["rig", "check", str(p)]) == 2
    err = capsys.readouterr().err
    assert "cameras[0].lens: unknown key" in err and "Traceback" not in err
