"""markers.csv and markers.c3d, read back with ezc3d and the `c3d` package; report helpers."""

from __future__ import annotations

import struct
import warnings

import c3d
import ezc3d
import numpy as np
import pytest
from cagecap.track.c3d import camera_mask_bits, choose_scale
from cagecap.track.outputs import CSV_HEADER, MarkerRecording, timing_summary

from tests.track.markers_truth import read_csv, record

# The `c3d` package says this of every file without analog channels (also of the files it writes).
C3D_NO_ANALOG = "No analog data found in file."


def _read_c3d_package(path):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with open(path, "rb") as fh:
            reader = c3d.Reader(fh)
            frames = [(n, p.copy()) for n, p, _ in reader.read_frames()]
    others = [str(w.message) for w in caught if str(w.message) != C3D_NO_ANALOG]
    return reader, frames, others


@pytest.mark.parametrize("seed", range(6))
def test_c3d_matches_markers_csv_in_both_readers(tmp_path, capfd, seed):
    truth = record(tmp_path, seed)
    rows = read_csv(tmp_path / "markers.csv")
    labels = [f"M{i:04d}" for i in truth.ids]
    path = tmp_path / "markers.c3d"

    # header == parameters, as the specification requires
    raw = path.read_bytes()
    _, key, n_pts, n_an, first, last, _gap, hscale, data_start, _, hrate = struct.unpack_from("<BBHHHHHfHHf", raw)
    assert key == 0x50 and n_pts == len(labels) and n_an == 0
    assert first == truth.first + 1 and last == truth.last + 1

    reader, frames, others = _read_c3d_package(path)
    assert others == []
    scale = reader.point_scale
    assert hscale == scale < 0 and hrate == reader.point_rate == truth.fps
    assert reader.get_uint16("POINT:DATA_START") == data_start == reader.header.data_block
    assert [s.strip() for s in reader.point_labels] == labels
    assert reader.get("POINT:UNITS").string_value.strip() == "mm"
    assert reader.first_frame == truth.first + 1 and reader.last_frame == truth.last + 1
    step = abs(scale)
    assert len(frames) == truth.last - truth.first + 1
    n_interp = 0
    for n, pts in frames:
        f = n - 1
        for col, (i, lab) in enumerate(zip(truth.ids, labels)):
            if (f, lab) not in rows:
                assert pts[col, 3] == -1  # invalid: the marker is missing in this frame
                continue
            xyz, res, count = rows[(f, lab)]
            _, _, cams, interp = truth.rows[(f, i)]
            np.testing.assert_allclose(pts[col, :3], xyz, atol=1e-3 + 1e-6 * np.abs(xyz).max())
            mask = int(pts[col, 4])
            assert mask == int(camera_mask_bits(cams[None])[0])
            assert bin(mask).count("1") == count  # 7 cameras: every one fits the mask
            if interp:
                assert pts[col, 3] == 0  # processed, not measured
                n_interp += 1
            elif res >= step / 2:
                assert abs(pts[col, 3] - res) <= step / 2 + 1e-4 + 1e-6
            else:  # a measured point has at least one step (0 would say "interpolated")
                assert pts[col, 3] == pytest.approx(step, rel=1e-6)
    assert n_interp > 0

    # ezc3d: the same coordinates, labels, rate, first frame; missing markers NaN
    c = ezc3d.c3d(str(path))
    pp = c["parameters"]["POINT"]
    assert list(pp["LABELS"]["value"]) == labels
    assert float(pp["RATE"]["value"][0]) == truth.fps
    assert pp["UNITS"]["value"][0] == "mm"
    assert float(pp["SCALE"]["value"][0]) == pytest.approx(scale, rel=1e-7)
    assert c["header"]["points"]["first_frame"] == truth.first
    pts = c["data"]["points"]
    assert pts.shape == (4, len(labels), truth.last - truth.first + 1)
    for k in range(pts.shape[2]):
        f = truth.first + k
        for col, lab in enumerate(labels):
            if (f, lab) in rows:
                np.testing.assert_allclose(pts[:3, col, k], rows[(f, lab)][0], atol=1e-3 + 1e-6 * 6000)
            else:
                assert np.all(np.isnan(pts[:3, col, k]))
    out, err = capfd.readouterr()
    assert "warn" not in (out + err).lower() and "error" not in (out + err).lower()


def test_c3d_scale_keeps_residuals_and_coordinates():
    xyz = np.array([[5000.0, -12000.0, 3.0]])
    assert choose_scale(xyz, np.array([0.2])) == pytest.approx(-12000.0 / 32000.0, rel=1e-6)
    # a large residual widens the step so that it still fits the low byte
    s = choose_scale(np.array([[10.0, 0, 0]]), np.array([50.0]))
    assert 50.0 / abs(s) <= 255


def test_more_than_seven_cameras_mask_the_first_seven(tmp_path):
    cams = np.zeros((1, 10), bool)
    cams[0, [0, 6, 7, 9]] = True
    assert int(camera_mask_bits(cams)[0]) == 0b1000001
    with MarkerRecording(tmp_path, fps=50.0, first_frame=3) as rec:
        rec.add(3, np.array([1]), np.array([[1.0, 2.0, 3.0]]), np.array([0.5]), np.array([4]), cameras=cams)
    _, frames, others = _read_c3d_package(tmp_path / "markers.c3d")
    assert others == [] and int(frames[0][1][0, 4]) == 0b1000001


def test_more_than_255_markers_continue_in_labels2(tmp_path):
    P, F = 600, 3
    with MarkerRecording(tmp_path, fps=100.0, first_frame=0) as rec:
        rng = np.random.default_rng(5)
        X = rng.uniform(-500, 500, (F, P, 3))
        for f in range(F):
            rec.add(f, np.arange(1, P + 1), X[f], np.full(P, 0.3), np.full(P, 2))
    reader, frames, others = _read_c3d_package(tmp_path / "markers.c3d")
    assert others == [] and reader.point_used == P
    labels = [s.strip() for k in ("LABELS", "LABELS2", "LABELS3")
              for s in reader.get(f"POINT:{k}").string_array]
    assert labels == [f"M{i:04d}" for i in range(1, P + 1)]
    np.testing.assert_allclose(frames[2][1][:, :3], X[2], atol=1e-3)
    c = ezc3d.c3d(str(tmp_path / "markers.c3d"))
    pp = c["parameters"]["POINT"]
    assert len(pp["LABELS"]["value"]) == 255 and len(pp["LABELS3"]["value"]) == P - 510
    assert c["data"]["points"].shape == (4, P, F)


def test_a_frame_without_markers(tmp_path):
    with MarkerRecording(tmp_path, fps=50.0, first_frame=0) as rec:
        rec.add(0, np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.int64),
                cameras=np.zeros((0, 8), bool), interpolated=np.zeros(0, bool))
        rec.add(1, np.array([4]), np.array([[1.0, 2.0, 3.0]]), np.array([0.2]), np.array([2]),
                cameras=np.eye(8, dtype=bool)[:1] | np.eye(8, dtype=bool)[1:2])
    _, frames, others = _read_c3d_package(tmp_path / "markers.c3d")
    assert others == [] and frames[0][1][0, 3] == -1 and int(frames[1][1][0, 4]) == 0b11


def test_csv_rows(tmp_path):
    truth = record(tmp_path, 11, n_frames=12)
    lines = (tmp_path / "markers.csv").read_text().splitlines()
    assert lines[0] == CSV_HEADER
    assert len(lines) == 1 + len(truth.rows)
    frames = [int(line.split(",")[0]) for line in lines[1:]]
    assert frames == sorted(frames)


def test_empty_recording_writes_valid_files(tmp_path, capfd):
    rec = MarkerRecording(tmp_path, fps=50.0, first_frame=0)
    rec.close()
    assert (tmp_path / "markers.csv").read_text() == CSV_HEADER + "\n"
    reader, frames, others = _read_c3d_package(tmp_path / "markers.c3d")
    assert frames == [] and reader.point_used == 0
    assert [o for o in others if "No point data" not in o] == []
    c = ezc3d.c3d(str(tmp_path / "markers.c3d"))
    assert c["data"]["points"].shape[1] == 0
    assert (tmp_path / "markers.trc").is_file()


def test_timing_summary():
    s = timing_summary(np.arange(101, dtype=float))
    assert s["p50"] == 50 and s["max"] == 100 and s["n"] == 101
    assert timing_summary(np.zeros(0))["n"] == 0


@pytest.mark.parametrize("seed", range(4))
def test_compiled_csv_rows_are_pythons_text(monkeypatch, seed):
    """markers.csv rows from track.jit_rows against the Python formatting, value for value: random
    positions and residuals with exact halves, -0.0004 (prints -0.000), large values, long labels."""
    from cagecap.track import kernels
    from cagecap.track.outputs import csv_rows

    if not kernels.load():
        pytest.skip("numba unavailable")
    rng = np.random.default_rng(seed)
    for _ in range(30):
        K = int(rng.integers(1, 80))
        xyz = rng.normal(0, 10 ** rng.uniform(-3, 6), (K, 3))
        halves = rng.random((K, 3)) < 0.2  # ties at the 4th decimal: x.xxx5
        xyz[halves] = (rng.integers(-99999, 99999, int(halves.sum())) + 0.5) / 1000
        xyz[0, 0], xyz[-1, 2] = -0.0004, -1234.5675
        if rng.random() < 0.2:  # beyond what the kernel writes (or not finite): Python's text all the same
            xyz[-1, 1] = float(rng.choice([3e14, np.inf, np.nan]))
        res = np.abs(rng.normal(0, 10 ** rng.uniform(-4, 2), K))
        res[0] = 0.00005
        n = rng.integers(0, 17, K).astype(np.int64)
        fl = rng.integers(0, 128, K).astype(np.int64)
        labels = [f"M{i:04d}" if rng.random() < 0.7 else "LeftShoulder_" + "x" * int(rng.integers(0, 40))
                  for i in rng.integers(0, 20000, K)]
        frame = int(rng.integers(0, 2**40))
        compiled = csv_rows(frame, labels, xyz, res, n, fl)
        monkeypatch.setattr(kernels, "ready", lambda: False)
        python = csv_rows(frame, labels, xyz, res, n, fl)
        monkeypatch.undo()
        assert compiled == python, seed
        assert python.count("\n") == K and "-0.000," in python


@pytest.mark.parametrize("seed", range(3))
def test_compiled_frame_selection_writes_the_same_files(tmp_path, monkeypatch, seed):
    """MarkerRecording.add_frame with the compiled selection (track.jit_rows.select_rows) against the
    numpy path: random frames of measured, predicted and bridged markers, ids out of order, 9 cameras
    (the C3D mask keeps 0-6), empty frames -> byte-identical markers.csv, markers.c3d and markers.trc."""
    from cagecap.core.wire import MARKER_BRIDGED, MARKER_PREDICTED
    from cagecap.track import kernels

    if not kernels.load():
        pytest.skip("numba unavailable")
    rng = np.random.default_rng(seed)
    frames = []
    for f in range(40):
        K = int(rng.integers(0, 30))
        ids = rng.permutation(np.arange(1, 200))[:K].astype(np.int64)
        if rng.random() < 0.7:
            ids.sort()
        flags = rng.choice(np.array([0, MARKER_PREDICTED, MARKER_PREDICTED | MARKER_BRIDGED, 2], np.uint8), K)
        frames.append((100 + f, ids, rng.normal(0, 500, (K, 3)), np.abs(rng.normal(0, 0.5, K)),
                       rng.random((9, K)) < 0.5, flags))
    texts = []
    for compiled in (True, False):
        if not compiled:
            monkeypatch.setattr(kernels, "ready", lambda: False)
        out = tmp_path / str(compiled)
        with MarkerRecording(out, 100.0) as rec:
            for frame in frames:
                rec.add_frame(*frame)
        texts.append([(out / n).read_bytes() for n in ("markers.csv", "markers.c3d", "markers.trc")])
    assert texts[0] == texts[1]
    rows = texts[0][0].decode().splitlines()[1:]
    kept = sum(int((((fl & MARKER_PREDICTED) == 0) | ((fl & MARKER_BRIDGED) != 0)).sum()) for *_, fl in frames)
    assert len(rows) == kept > 0
