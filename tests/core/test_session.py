"""The session folder contract: write, read back, survive a killed writer."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest
from cagecap.core.blobs import make_blobs
from cagecap.core.errors import SessionError
from cagecap.core.session import SessionReader, SessionWriter


def test_write_read_round_trip(tmp_path, rig8) -> None:
    out = tmp_path / "s"
    rng = np.random.default_rng(0)
    imgs = {}
    with SessionWriter(out, rig8, ["cam0", "cam1"]) as w:
        for f in (10, 11, 13):  # frame 12 dropped
            for c in ("cam0", "cam1"):
                img = rng.integers(0, 255, (64, 80), dtype=np.uint8)
                imgs[c, f] = img
                b = make_blobs(rng.uniform(0, 80, 3), rng.uniform(0, 64, 3), area=np.full(3, 7.0))
                w.write(c, f, 1_700_000_000_000_000_000 + f * 10_000_000, img, b)
    meta = json.loads((out / "session.json").read_text())
    assert meta == {"format": "cagecap.session", "version": 1, "fps": 100.0, "cameras": ["cam0", "cam1"],
                    "rig": "rig.yaml"}
    assert (out / "cam0" / "frames.csv").read_text().splitlines()[0] == "frame,timestamp_ns"
    assert (out / "cam0" / "blobs.csv").read_text().startswith("frame,x,y,")
    assert sorted(p.name for p in (out / "cam1" / "frames").iterdir()) == ["000010.png", "000011.png", "000013.png"]
    s = SessionReader(out)
    assert s.rig.camera_ids == rig8.camera_ids and s.frame_range() == (10, 13)
    take = s.camera("cam1")
    assert take.frames.tolist() == [10, 11, 13]
    assert take.timestamps_ns[0] == 1_700_000_000_000_000_000 + 100_000_000  # exact int64
    np.testing.assert_array_equal(take.image(13), imgs["cam1", 13])
    blobs = take.blobs()
    assert sorted(blobs) == [10, 11, 13] and all(b.size == 3 for b in blobs.values())


def test_truncated_last_line_is_ignored(tmp_path, rig8) -> None:
    with SessionWriter(tmp_path / "s", rig8, ["cam0"], write_images=False) as w:
        for f in range(5):
            w.write("cam0", f, f * 10, blobs=make_blobs([1.0], [2.0]))
    p = tmp_path / "s" / "cam0" / "frames.csv"
    p.write_text(p.read_text() + "5,5")  # a row cut by a crash
    take = SessionReader(tmp_path / "s").camera("cam0")
    assert take.frames.tolist() == [0, 1, 2, 3, 4]


def test_killed_writer_leaves_readable_session(tmp_path) -> None:
    code = (
        "import sys, numpy as np\n"
        "from cagecap.core.rig import load_rig\nfrom cagecap.core.session import SessionWriter\n"
        "w = SessionWriter(sys.argv[1], load_rig('synthetic-8cam'), ['cam0'])\n"
        "img = np.zeros((256, 320), np.uint8)\n"
        "for f in range(100000):\n"
        "    w.write('cam0', f, f, img)\n"
        "    if f == 20: print('go', flush=True)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code, str(tmp_path / "s")], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "go"
    time.sleep(0.2)
    proc.kill()
    proc.wait()
    proc.stdout.close()
    take = SessionReader(tmp_path / "s").camera("cam0")
    assert take.frames.size > 20
    assert take.frames.tolist() == list(range(take.frames.size))
    for f in take.frames[-3:]:  # every listed frame has its image
        assert take.image(int(f)).shape == (256, 320)


def test_reader_errors(tmp_path) -> None:
    with pytest.raises(SessionError, match="no session.json"):
        SessionReader(tmp_path)
    (tmp_path / "session.json").write_text('{"format": "other"}')
    with pytest.raises(SessionError, match="expected 'cagecap.session'"):
        SessionReader(tmp_path)


def test_refuses_to_overwrite(tmp_path, rig8) -> None:
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "x").write_text("keep me")
    with pytest.raises(SessionError, match="not empty"):
        SessionWriter(tmp_path / "s", rig8)
