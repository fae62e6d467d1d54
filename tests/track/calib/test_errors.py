"""Bad input gives one clear message naming the camera or file (exit code 2), never a traceback."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml
from cagecap.core.rig import load_rig
from cagecap.server.cli import main
from cagecap.synth.wand import observe, wand_motion, write_observations

STEREO = Path(__file__).resolve().parents[2] / "data" / "opencv-stereo"
CHESS = "chessboard:9x6:25"


def _run(capsys, argv: list[str]) -> str:
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err
    return err


def test_no_board_found(tmp_path, capsys) -> None:
    blank = tmp_path / "blank.png"
    import cv2

    cv2.imwrite(str(blank), np.full((480, 640), 128, np.uint8))
    err = _run(capsys, ["calibrate", "intrinsics", str(blank), "--board", CHESS, "--out", str(tmp_path / "c.yaml"),
                        "--quiet"])
    assert "blank.png" in err and "found in none" in err


def test_too_few_views(tmp_path, capsys) -> None:
    err = _run(capsys, ["calibrate", "intrinsics", str(STEREO / "left01.jpg"), str(STEREO / "left03.jpg"),
                        "--board", CHESS, "--out", str(tmp_path / "c.yaml"), "--quiet"])
    assert "only 2 view(s)" in err and "at least 5" in err


def test_unreadable_image(tmp_path, capsys) -> None:
    bad = tmp_path / "left99.jpg"
    bad.write_bytes(b"this is not a JPEG")
    err = _run(capsys, ["calibrate", "intrinsics", str(STEREO / "left0*.jpg"), str(bad), "--board", CHESS,
                        "--out", str(tmp_path / "c.yaml"), "--quiet"])
    assert "left99.jpg" in err and "unreadable image" in err


def test_missing_file_and_bad_spec(tmp_path, capsys) -> None:
    err = _run(capsys, ["calibrate", "intrinsics", str(tmp_path / "nothing*.png"), "--board", CHESS,
                        "--out", str(tmp_path / "c.yaml")])
    assert "nothing*.png" in err and "matches no file" in err
    err = _run(capsys, ["calibrate", "intrinsics", str(STEREO / "left01.jpg"), "--board", "chessboard:9x6",
                        "--out", str(tmp_path / "c.yaml")])
    assert "board spec" in err


def test_extrinsics_camera_without_board(tmp_path, capsys) -> None:
    import cv2

    blank_dir = tmp_path / "side"
    blank_dir.mkdir()
    for k in ("01", "02"):
        cv2.imwrite(str(blank_dir / f"side{k}.png"), np.full((480, 640), 200, np.uint8))
    err = _run(capsys, ["calibrate", "extrinsics", "--board", CHESS, "--camera", f"left={STEREO}/left*.jpg",
                        "--camera", f"side={blank_dir}/side*.png", "--out", str(tmp_path / "r.yaml"), "--quiet"])
    assert "camera side" in err and "found in none" in err


@pytest.fixture(scope="module")
def blind_session(rig8, tmp_path_factory):
    """A wand dance in which cam3 never sees the wand (its blobs are only reflections)."""
    uv = observe(rig8.models(), wand_motion(80, seed=2), seed=3)
    uv[:, 3] = np.nan
    uv[::2, 3, 0] = [100.0, 200.0]  # one stray reflection in every other frame
    return write_observations(tmp_path_factory.mktemp("blind") / "dance", rig8, uv)


def test_camera_never_sees_the_wand(blind_session, tmp_path, capsys) -> None:
    err = _run(capsys, ["calibrate", "wand", str(blind_session), "--wand-mm", "500", "--middle-mm", "200",
                        "--out", str(tmp_path / "r.yaml"), "--quiet"])
    assert "cam3" in err and "never saw the wand" in err and "--exclude" in err
    # leaving it out works, and the written rig keeps cam3 with its intrinsics only
    out = tmp_path / "r.yaml"
    assert main(["calibrate", "wand", str(blind_session), "--wand-mm", "500", "--middle-mm", "200",
                 "--out", str(out), "--quiet", "--exclude", "cam3", "--no-report"]) == 0
    rig = load_rig(out)
    assert [c.calibrated for c in rig.cameras] == [True] * 3 + [False] + [True] * 4
    assert "FLAG" in out.read_text()  # 80 frames: every camera is flagged as having seen too little


def test_wand_session_without_intrinsics(blind_session, tmp_path, capsys) -> None:
    copy = tmp_path / "dance"
    shutil.copytree(blind_session, copy)
    raw = yaml.safe_load((copy / "rig.yaml").read_text())
    del raw["cameras"][5]["calibration"]
    (copy / "rig.yaml").write_text(yaml.safe_dump(raw))
    err = _run(capsys, ["calibrate", "wand", str(copy), "--wand-mm", "500", "--out", str(tmp_path / "r.yaml")])
    assert "camera cam5" in err and "no intrinsics" in err


def test_wand_not_a_session(tmp_path, capsys) -> None:
    err = _run(capsys, ["calibrate", "wand", str(tmp_path), "--wand-mm", "500", "--out", str(tmp_path / "r.yaml")])
    assert "not a session folder" in err
    err = _run(capsys, ["calibrate", "wand", str(tmp_path), "--wand-mm", "500", "--middle-mm", "250",
                        "--out", str(tmp_path / "r.yaml")])
    assert "too close to the centre" in err
