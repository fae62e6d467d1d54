"""markers.csv and markers.c3d (read back with ezc3d), report helpers."""

from __future__ import annotations

import ezc3d
import numpy as np
from cagecap.track.outputs import CSV_HEADER, MarkerRecording, timing_summary


def test_csv_and_c3d_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    first = 120
    truth = {}
    with MarkerRecording(tmp_path, fps=100.0, first_frame=first) as rec:
        for f in range(first, first + 20):
            ids = np.array([3, 1] if f % 5 else [1])  # marker 3 is missing every 5th frame
            xyz = rng.uniform(-2000, 2000, (ids.size, 3))
            res = rng.uniform(0.05, 0.5, ids.size)
            rec.add(f, ids, xyz, res, np.full(ids.size, 4))
            for i, p, r in zip(ids, xyz, res):
                truth[(f, int(i))] = (p, r)
    lines = (tmp_path / "markers.csv").read_text().splitlines()
    assert lines[0] == CSV_HEADER
    row = lines[1].split(",")
    assert row[0] == str(first) and row[1] == "M0001" and row[6] == "4"
    assert len(lines) == 1 + len(truth)
    c = ezc3d.c3d(str(tmp_path / "markers.c3d"))
    pp = c["parameters"]["POINT"]
    assert list(pp["LABELS"]["value"]) == ["M0001", "M0003"]
    assert float(pp["RATE"]["value"][0]) == 100.0
    assert pp["UNITS"]["value"][0] == "mm"
    scale = float(pp["SCALE"]["value"][0])
    assert -0.1 < scale < 0
    assert c["header"]["points"]["first_frame"] == first
    pts = c["data"]["points"]
    res = c["data"]["meta_points"]["residuals"]
    assert pts.shape == (4, 2, 20)
    for (f, i), (p, r) in truth.items():
        col = 0 if i == 1 else 1
        np.testing.assert_allclose(pts[:3, col, f - first], p, atol=1e-2)
        assert abs(res[0, col, f - first] - r) <= abs(scale) + 1e-6  # sub-0.1 mm residuals survive
    missing = [f - first for f in range(first, first + 20) if f % 5 == 0]
    assert np.all(res[0, 1, missing] < 0)


def test_empty_recording_writes_valid_files(tmp_path):
    rec = MarkerRecording(tmp_path, fps=50.0, first_frame=0)
    rec.close()
    assert (tmp_path / "markers.csv").read_text() == CSV_HEADER + "\n"
    assert (tmp_path / "markers.c3d").is_file()


def test_timing_summary():
    s = timing_summary(np.arange(101, dtype=float))
    assert s["p50"] == 50 and s["max"] == 100 and s["n"] == 101
    assert timing_summary(np.zeros(0))["n"] == 0
