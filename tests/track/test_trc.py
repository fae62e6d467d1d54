"""markers.trc: read back by OpenSim's TRC reader (when the opensim package is installed) and by a
parser written here against the TRC layout; `cagecap export trc` for an existing result."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from cagecap.core.errors import SessionError
from cagecap.track.trc import export_trc, write_trc

from tests.track.markers_truth import read_csv, record


def parse_trc(path):
    """The TRC layout, read strictly: 5 header lines, an empty line, then one row per frame."""
    lines = path.read_text().split("\n")
    first = lines[0].split("\t")
    assert first[:3] == ["PathFileType", "4", "(X/Y/Z)"]
    keys = lines[1].split("\t")
    assert keys == ["DataRate", "CameraRate", "NumFrames", "NumMarkers", "Units", "OrigDataRate",
                    "OrigDataStartFrame", "OrigNumFrames"]
    meta = dict(zip(keys, lines[2].split("\t")))
    M = int(meta["NumMarkers"])
    lab = lines[3].split("\t")
    assert lab[:2] == ["Frame#", "Time"]
    names = lab[2::3][:M]
    assert all(x == "" for k, x in enumerate(lab[2:2 + 3 * M]) if k % 3)
    sub = lines[4].split("\t")
    assert sub[:2] == ["", ""] and sub[2:2 + 3 * M] == [f"{a}{i}" for i in range(1, M + 1) for a in "XYZ"]
    assert lines[5] == ""
    rows = {}
    for line in lines[6:]:
        if not line:
            continue
        cells = line.split("\t")
        assert len(cells) == 2 + 3 * M + 1 and cells[-1] == ""  # every cell ends with a tab
        vals = np.array([np.nan if c == "" else float(c) for c in cells[2:2 + 3 * M]]).reshape(M, 3)
        rows[int(cells[0])] = (float(cells[1]), vals)
    return meta, names, rows


@pytest.mark.parametrize("seed", range(4))
def test_trc_matches_markers_csv(tmp_path, seed):
    truth = record(tmp_path, 100 + seed, n_frames=30)
    csv_rows = read_csv(tmp_path / "markers.csv")
    meta, names, rows = parse_trc(tmp_path / "markers.trc")
    F = truth.last - truth.first + 1
    assert meta["Units"] == "mm" and float(meta["DataRate"]) == truth.fps == float(meta["CameraRate"])
    assert int(meta["NumFrames"]) == F == len(rows) and int(meta["OrigNumFrames"]) == F
    assert int(meta["OrigDataStartFrame"]) == truth.first + 1
    assert sorted(names) == sorted({lab for _, lab in csv_rows})
    for n, (t, vals) in rows.items():
        f = n - 1
        assert t == pytest.approx((f - truth.first) / truth.fps, abs=1e-6)
        for m, lab in enumerate(names):
            if (f, lab) in csv_rows:
                np.testing.assert_allclose(vals[m], csv_rows[(f, lab)][0], atol=1e-3)
            else:
                assert np.all(np.isnan(vals[m]))  # a gap is left empty


@pytest.mark.parametrize("seed", range(3))
def test_trc_from_memory_is_the_one_from_markers_csv(tmp_path, seed):
    """A recording writes markers.trc from the rows it holds; byte for byte what `cagecap export trc`
    makes from its markers.csv (the same rounded doubles), gaps and missing frames included."""
    from cagecap.track.trc import trc_from_csv

    truth = record(tmp_path, 200 + seed, n_frames=40)
    trc_from_csv(tmp_path / "markers.csv", tmp_path / "again.trc", truth.fps, truth.first, truth.last)
    a, b = (tmp_path / "markers.trc").read_text(), (tmp_path / "again.trc").read_text()
    assert a.replace("markers.trc", "again.trc", 1) == b and "\t\t\t" in a  # a gap: empty cells


def test_opensim_reads_trc(tmp_path):
    opensim = pytest.importorskip("opensim")
    truth = record(tmp_path, 7, n_frames=25)
    csv_rows = read_csv(tmp_path / "markers.csv")
    table = opensim.TimeSeriesTableVec3(str(tmp_path / "markers.trc"))
    labels = list(table.getColumnLabels())
    assert table.getNumRows() == truth.last - truth.first + 1
    assert table.getTableMetaDataAsString("Units") == "mm"
    assert float(table.getTableMetaDataAsString("DataRate")) == truth.fps
    times = table.getIndependentColumn()
    n_checked = n_gaps = 0
    for r in range(table.getNumRows()):
        f = truth.first + r
        assert times[r] == pytest.approx(r / truth.fps, abs=1e-9)
        row = table.getRowAtIndex(r)
        for c, lab in enumerate(labels):
            v = np.array([row[c].get(0), row[c].get(1), row[c].get(2)])
            if (f, lab) in csv_rows:
                np.testing.assert_allclose(v, csv_rows[(f, lab)][0], atol=1e-3)
                n_checked += 1
            else:
                assert np.all(np.isnan(v))
                n_gaps += 1
    assert n_checked == len(csv_rows) and n_gaps > 0


def test_export_trc_cli(tmp_path):
    record(tmp_path, 3, n_frames=15, fps=120.0)
    (tmp_path / "markers.trc").unlink()
    (tmp_path / "report.json").write_text(json.dumps({"fps": 120.0, "frames": {"first": None, "last": None}}))
    res = subprocess.run([sys.executable, "-m", "cagecap.server.cli", "export", "trc", str(tmp_path)],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    meta, names, rows = parse_trc(tmp_path / "markers.trc")
    assert float(meta["DataRate"]) == 120.0 and len(rows) == 15
    bad = subprocess.run([sys.executable, "-m", "cagecap.server.cli", "export", "trc", str(tmp_path / "nope")],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "no markers.csv" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1


def test_export_needs_a_rate(tmp_path):
    record(tmp_path, 4, n_frames=5)
    with pytest.raises(SessionError, match="frame rate"):
        export_trc(tmp_path)
    assert export_trc(tmp_path, fps=100.0).is_file()


def _trc_rows_by_value(table: np.ndarray) -> list[str]:
    """The marker cells of each row, value by value (the formatting write_trc must reproduce)."""
    out = []
    for row in table.reshape(table.shape[0], -1).tolist():
        out.append("".join(["\t" if v != v or v in (np.inf, -np.inf) else f"{v:.5f}\t" for v in row]))
    return out


@pytest.mark.parametrize("seed", [1801, 1802, 1803])
def test_trc_cells_are_those_formatted_value_by_value(tmp_path, seed):
    """Generated rows with missing markers in changing patterns, -0.0, large and tiny values: each row
    of markers.trc has the cells of a value-by-value formatting (and the frame and time columns)."""
    rng = np.random.default_rng(seed)
    F, M = 60, 7
    labels_all = [f"M{i:04d}" for i in range(M)]
    frames, labels, xyz = [], [], []
    for f in range(F):
        for m in range(M):
            if rng.random() < 0.6:
                frames.append(100 + f)
                labels.append(labels_all[m])
                v = np.round(rng.choice([rng.uniform(-3000, 3000), -0.0, 0.0, 1e-4, -4e-4, 123456.789]), 3)
                xyz.append([v, np.round(rng.uniform(-1, 1), 3), np.round(rng.uniform(-5000, 5000), 3)])
    path = tmp_path / "m.trc"
    write_trc(path, 100.0, 100, 100 + F - 1, np.array(frames), labels, np.array(xyz))
    body = path.read_text().split("\n")[6:-1]
    names = list(dict.fromkeys(labels))
    table = np.full((F, len(names), 3), np.nan)
    for fr, lab, p in zip(frames, labels, xyz):
        table[fr - 100, names.index(lab)] = p
    want = _trc_rows_by_value(table)
    assert len(body) == F
    for k, line in enumerate(body):
        assert line == f"{101 + k}\t{k / 100.0:.6f}\t{want[k]}", k


@pytest.mark.parametrize("seed", [1811, 1812, 1813, 1814])
def test_trc_by_the_compiled_cells_is_the_python_one(tmp_path, seed, monkeypatch):
    """markers.trc written with the tracker's kernels loaded (the compiled cells) and without (Python's
    formatting): the same bytes, for 3-decimal values with gaps, -0.0, halves at the last digit and
    large values, and for values that are not their own 5-decimal rounding or too large (which the
    compiled path hands back to Python)."""
    from cagecap.track import kernels

    if not kernels.load():
        pytest.skip("numba kernels unavailable")
    rng = np.random.default_rng(seed)
    F, M = 80, 9
    frames, labels, xyz = [], [], []
    for f in range(F):
        for m in range(M):
            if rng.random() < 0.7:
                frames.append(f)
                labels.append(f"M{m:04d}")
                xyz.append(rng.choice([rng.uniform(-3000, 3000), -0.0, -0.0004, 0.0005, 1e11 + 0.5, 2.5e-3], 3))
    xyz_a = np.round(np.array(xyz), 3)
    if seed % 2:  # odd seeds: the 3-decimal values of markers.csv, which the compiled path must take
        cases = [xyz_a]
    else:  # even: one value off the 5-decimal grid, one of 10^12 mm: Python's formatting throughout
        off, big = xyz_a.copy(), xyz_a.copy()
        off[3, 1] += 1e-7
        big[5, 2] = 2e12
        cases = [off, big]
    for k, vals in enumerate(cases):
        fast, slow = tmp_path / f"fast{k}.trc", tmp_path / f"slow{k}.trc"
        write_trc(fast, 100.0, 0, F - 1, np.array(frames), labels, vals)
        with monkeypatch.context() as mp:
            mp.setattr(kernels, "ready", lambda: False)
            write_trc(slow, 100.0, 0, F - 1, np.array(frames), labels, vals)
        assert fast.read_text().replace("fast", "") == slow.read_text().replace("slow", ""), k


def test_trc_compiled_cells_serve_markers_csv_values():
    from cagecap.track import kernels, trc

    if not kernels.load():
        pytest.skip("numba kernels unavailable")
    flat = np.round(np.random.default_rng(5).uniform(-2000, 2000, (4, 6)), 3)
    flat[1, 2] = np.nan
    assert trc._compiled_cells(flat, np.isfinite(flat)) is not None
