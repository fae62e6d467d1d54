"""`cagecap replay`: recorded session -> file-backend workers -> ZeroMQ -> tracker -> outputs."""

from __future__ import annotations

import json

import ezc3d
import numpy as np
import pytest
from cagecap.server.cli import main as cagecap
from cagecap.synth import SyntheticTake, load_truth, write_session

N_FRAMES = 120


@pytest.fixture(scope="module")
def blob_session(rig8, tmp_path_factory):
    take = SyntheticTake(rig8, motion="walk", n_frames=N_FRAMES, seed=4, static_reflections=2, start_frame=1000)
    return write_session(take, tmp_path_factory.mktemp("sess") / "walk", images=False, blobs=True,
                         blob_noise_px=0.1)


def _rows(path):
    return (path / "markers.csv").read_text()


def _score(session, out):
    truth = load_truth(session)
    rows = np.loadtxt(out / "markers.csv", delimiter=",", skiprows=1, usecols=(0, 2, 3, 4))
    X = np.asarray(truth.markers)
    first = int(np.asarray(truth.frames)[0])
    err = []
    for fr, x, y, z in rows:
        d = np.linalg.norm(X[int(fr) - first] - [x, y, z], axis=1)
        err.append(d.min())
    return np.asarray(err)


def _check_masks(out):
    """markers.c3d camera masks (the `c3d` package) against markers.csv's camera counts: the mask holds
    cameras 0-6 of this 8-camera rig, so it has the count or one less (camera 7 also saw the point)."""
    import warnings

    import c3d

    counts, bridged = {}, set()
    for line in (out / "markers.csv").read_text().splitlines()[1:]:
        f, lab, _x, _y, _z, _r, n, flags = line.split(",")
        counts[(int(f), lab)] = int(n)
        if int(flags) & 64:  # MARKER_BRIDGED: interpolated, C3D residual 0
            bridged.add((int(f), lab))
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="No analog data found in file.")
        with open(out / "markers.c3d", "rb") as fh:
            r = c3d.Reader(fh)
            labels = [s.strip() for s in r.point_labels]
            seen = 0
            for n, pts, _ in r.read_frames():
                for col, lab in enumerate(labels):
                    if (n - 1, lab) in counts:
                        bits = bin(int(pts[col, 4])).count("1")
                        assert counts[(n - 1, lab)] - 1 <= bits <= counts[(n - 1, lab)]
                        assert pts[col, 3] == 0 if (n - 1, lab) in bridged else pts[col, 3] > 0
                        seen += 1
                    else:
                        assert pts[col, 3] == -1
    assert seen == len(counts)


def test_replay_from_blobs_twice_is_identical_and_complete(blob_session, tmp_path, capsys):
    from cagecap.track.replay import replay

    out1, out2 = tmp_path / "a", tmp_path / "b"
    assert cagecap(["replay", str(blob_session), "--out", str(out1), "--blobs", "--no-progress"]) == 0
    assert "real time" in capsys.readouterr().out
    # the workers as threads (the --blobs default) and as processes: the same result, byte for byte
    assert replay(blob_session, out2, use_blobs=True, progress=False, workers="processes")["replay"]["workers"] \
        == "processes"
    text = _rows(out1)
    assert text == _rows(out2)  # deterministic
    assert text.startswith("frame,label,x,y,z,residual,cameras,flags\n")
    err = _score(blob_session, out1)
    assert err.size > 40 * N_FRAMES * 0.9
    assert np.sqrt(np.mean(err ** 2)) < 0.6 and np.max(err) < 10
    c = ezc3d.c3d(str(out1 / "markers.c3d"))
    assert c["header"]["points"]["first_frame"] == 1000
    assert c["data"]["points"].shape[2] == N_FRAMES
    assert float(c["parameters"]["POINT"]["RATE"]["value"][0]) == 100.0
    _check_masks(out1)
    assert (out1 / "markers.trc").read_text().startswith("PathFileType\t4\t(X/Y/Z)\tmarkers.trc\n")
    report = json.loads((out1 / "report.json").read_text())
    assert report["frames"]["assembled"] == N_FRAMES
    for cam, r in report["cameras"].items():
        assert r["frames_received"] + r["dropped"]["missing"] <= N_FRAMES, cam
        assert r["dropped"]["late"] == 0
    assert report["replay"]["use_blobs"] is True and report["replay"]["workers"] == "threads"
    assert report["replay"]["startup_s"] > 0
    assert all(code == 0 for code in report["replay"]["worker_exit_codes"].values())
    assert report["timings_ms"]["reconstruct_track"]["n"] == N_FRAMES


def test_replay_detects_from_rendered_images(rig8, tmp_path):
    take = SyntheticTake(rig8, motion="walk", n_frames=40, seed=6, static_reflections=2)
    session = write_session(take, tmp_path / "img", images=True, blobs=False)
    out = tmp_path / "out"
    assert cagecap(["replay", str(session), "--out", str(out), "--no-progress"]) == 0
    err = _score(session, out)
    assert err.size > 35 * 40
    assert np.sqrt(np.mean(err ** 2)) <= 1.0  # mm, detection from rendered frames


def test_replay_errors_are_clear(tmp_path, blob_session, capsys):
    assert cagecap(["replay", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 2
    assert "not a session folder" in capsys.readouterr().err
    # a blobs-only session cannot be detected again
    assert cagecap(["replay", str(blob_session), "--out", str(tmp_path / "o")]) == 2
    assert "--blobs" in capsys.readouterr().err
