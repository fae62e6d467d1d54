"""Replay errors are errors: missing or corrupt images are skipped, counted and named; bad files get one line."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from cagecap.core.errors import ConfigError, SessionError
from cagecap.core.rig import load_rig
from cagecap.core.session import SessionReader, SessionWriter, frame_name
from cagecap.server.cli import main as cagecap
from cagecap.synth.small_rig import small_synthetic_rig, write_small_synthetic_rig


def _session(tmp_path: Path, n: int = 12) -> Path:
    rig = small_synthetic_rig(2, fps=20.0)
    out = tmp_path / "s"
    rng = np.random.default_rng(3)
    with SessionWriter(out, rig) as w:
        for f in range(n):
            for cam in rig.camera_ids:
                w.write(cam, f, 1_000_000 * f, rng.integers(0, 20, (256, 320), dtype=np.uint8))
    return out


@pytest.mark.timeout(180)
def test_damaged_images_are_counted_named_and_fail_the_replay(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = _session(tmp_path)
    (out / "cam0" / "frames" / frame_name(4)).write_bytes(b"\x89PNG\r\n\x1a\n garbage")  # corrupt
    (out / "cam1" / "frames" / frame_name(7)).unlink()                                   # missing
    code = cagecap(["replay", str(out), "--out", str(tmp_path / "r1"), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 4 and "2 damaged frame(s)" in err and "--allow-damaged" in err
    report = json.loads((tmp_path / "r1" / "report.json").read_text())
    assert report["unreadable"] == {"cam0": 1, "cam1": 1}
    dmg = report["damaged"]
    assert [r["frame"] for r in dmg["cam0"]] == [4] and "000004.png" in dmg["cam0"][0]["error"]
    assert [r["frame"] for r in dmg["cam1"]] == [7] and "000007.png" in dmg["cam1"][0]["error"]
    assert report["frames"]["assembled"] == 12  # the other camera's frame and every other frame went through
    assert cagecap(["replay", str(out), "--out", str(tmp_path / "r2"), "--no-progress", "--allow-damaged"]) == 0


def test_binary_files_get_one_line_errors(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    bad_rig = tmp_path / "rig.yaml"
    bad_rig.write_bytes(b"name: x\n\x00\xff\xfe binary")
    with pytest.raises(ConfigError, match=r"rig.yaml: not a UTF-8 text file \(byte 0xff at offset 9\)"):
        load_rig(bad_rig)
    assert cagecap(["rig", "check", str(bad_rig)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "offset 9" in err
    out = _session(tmp_path, 3)
    (out / "cam0" / "blobs.csv").write_bytes(b"frame,x,y\n1,\x00\xff,2\n")
    with pytest.raises(SessionError, match=r"blobs.csv: not a UTF-8 text file \(byte 0xff at offset 13\)"):
        SessionReader(out).camera("cam0").blobs()
    (out / "session.json").write_bytes(b"\xff\xfe{}")
    with pytest.raises(SessionError, match=r"session.json: not a UTF-8 text file \(byte 0xff at offset 0\)"):
        SessionReader(out)
    write_small_synthetic_rig(tmp_path / "ok.yaml")  # the helper itself writes a loadable rig
    assert load_rig(tmp_path / "ok.yaml").camera_ids == ["cam0", "cam1"]
