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
    # the feeder (the --blobs default) and worker processes: the same result, byte for byte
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
    assert report["replay"]["use_blobs"] is True and report["replay"]["workers"] == "feeder"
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


def _drop_frames(session, rng, p_drop=0.08):
    """Remove random frames of every camera from its frames.csv and blobs.csv (device drops as
    recorded); camera 0 also loses a run of 12 frames.  -> per camera the frames lost between rows."""
    lost = {}
    for k, cam_dir in enumerate(sorted(p for p in session.iterdir() if (p / "frames.csv").is_file())):
        rows = (cam_dir / "frames.csv").read_text().splitlines()
        frames = [int(r.split(",")[0]) for r in rows[1:]]
        gone = {f for f in frames if rng.random() < p_drop}
        if k == 0:
            gone |= set(frames[40:52])
        keep = [r for r, f in zip(rows[1:], frames) if f not in gone]
        (cam_dir / "frames.csv").write_text("\n".join([rows[0], *keep]) + "\n")
        blob_rows = (cam_dir / "blobs.csv").read_text().splitlines()
        kept_blobs = [r for r in blob_rows[1:] if int(r.split(",")[0]) not in gone]
        (cam_dir / "blobs.csv").write_text("\n".join([blob_rows[0], *kept_blobs]) + "\n")
        left = [f for f in frames if f not in gone]
        lost[cam_dir.name] = sum(b - a - 1 for a, b in zip(left, left[1:]))
    return lost


def test_replay_feeder_gives_the_workers_outputs_byte_for_byte(rig8, tmp_path):
    """The --blobs feeder (one BlobSet per frame, the default) against today's worker threads (one
    packet per camera) on a take with device drops: the same markers.csv and markers.c3d, byte for
    byte; the feeder's per-camera counts are the recorded gaps."""
    import os

    from cagecap.track.replay import replay

    seed = int.from_bytes(os.urandom(4), "little")
    take = SyntheticTake(rig8, motion="walk", n_frames=90, seed=seed % 1000, static_reflections=2, start_frame=500)
    session = write_session(take, tmp_path / "take", images=False, blobs=True, blob_noise_px=0.1)
    lost = _drop_frames(session, np.random.default_rng(seed))
    reports = {mode: replay(session, tmp_path / mode, use_blobs=True, progress=False, workers=mode)
               for mode in ("feeder", "threads")}
    a, b = tmp_path / "feeder", tmp_path / "threads"
    assert _rows(a) == _rows(b), f"seed {seed}"
    assert (a / "markers.c3d").read_bytes() == (b / "markers.c3d").read_bytes(), f"seed {seed}"
    fr, tr = reports["feeder"], reports["threads"]
    assert fr["replay"]["workers"] == "feeder" and tr["replay"]["workers"] == "threads"
    assert fr["frames"] == tr["frames"] and fr["frames"]["assembled"] == 90
    for cam, r in fr["cameras"].items():
        assert r["frames_received"] == tr["cameras"][cam]["frames_received"], (seed, cam)
        assert r["dropped"]["device"] == lost[cam], (seed, cam)
        assert r["worker"]["frames_sent"] == r["frames_received"] and r["worker"]["state"] == "stopped"
    assert all(code == 0 for code in fr["replay"]["worker_exit_codes"].values())


def test_replay_feeder_failure_is_reported(blob_session, tmp_path):
    """A blobs.csv the feeder cannot read: the replay ends, the cameras' worker exit code and the error
    in report.json; the CLI says the workers failed (exit 3)."""
    import shutil

    from cagecap.track.replay import replay

    broken = tmp_path / "broken"
    shutil.copytree(blob_session, broken)
    (broken / "cam3" / "blobs.csv").write_text("frame,x,y\n1000,abc,2\n")
    report = replay(broken, tmp_path / "out", use_blobs=True, progress=False)
    assert report["replay"]["workers"] == "feeder"
    assert set(report["replay"]["worker_exit_codes"].values()) == {3}
    assert "blobs.csv" in report["damaged"]["cam3"][0]["error"]
    assert cagecap(["replay", str(broken), "--out", str(tmp_path / "o2"), "--blobs", "--no-progress"]) == 3


def _children(pid):
    """(pid, cmdline) of the live processes whose parent is ``pid``."""
    from pathlib import Path

    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            ppid = int(next(ln for ln in (d / "status").read_text().splitlines() if ln.startswith("PPid:")).split()[1])
            if ppid == pid:
                out.append((int(d.name), (d / "cmdline").read_bytes().replace(b"\0", b" ").decode()))
        except (OSError, StopIteration, ValueError):
            continue
    return out


def test_replay_killed_leaves_no_feeder_behind(rig8, tmp_path):
    """SIGKILL of a --blobs replay mid-take: its feeder process dies with it (no orphan left sending)."""
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    take = SyntheticTake(rig8, motion="walk", n_frames=400, seed=8)
    session = write_session(take, tmp_path / "take", images=False, blobs=True, blob_noise_px=0.1)
    repo = Path(__file__).resolve().parents[2]
    proc = subprocess.Popen([sys.executable, "-m", "cagecap.server.cli", "replay", str(session), "--out",
                             str(tmp_path / "out"), "--blobs", "--no-progress"], cwd=repo,
                            env={**os.environ, "PYTHONPATH": str(repo)}, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        t_end = time.monotonic() + 60
        feeders = []
        while not feeders and time.monotonic() < t_end and proc.poll() is None:
            feeders = [p for p, cmd in _children(proc.pid) if "resource_tracker" not in cmd]  # forked or spawned
            time.sleep(0.02)
        assert feeders, "no feeder process seen"
        csv = tmp_path / "out" / "markers.csv"
        while time.monotonic() < t_end and proc.poll() is None and not (csv.is_file() and csv.stat().st_size):
            time.sleep(0.01)  # frames are being tracked: the feeder is sending
        assert proc.poll() is None, "the replay ended before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        t_end = time.monotonic() + 10
        while time.monotonic() < t_end and any(Path(f"/proc/{p}").exists() for p in feeders):
            time.sleep(0.05)
        alive = [p for p in feeders if Path(f"/proc/{p}").exists()
                 and "Z" not in (Path(f"/proc/{p}/stat").read_text().split()[2:3] or ["Z"])]
        assert not alive, f"feeder {alive} outlived the replay"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)


def _sets(plans):
    """Per frame and camera of feeder plans: (frame, camera, timestamp, exposure, flags, blob bytes)."""
    out = []
    for p in plans:
        for f, ks, rs in zip(p.frames.tolist(), p.cams, p.rows):
            for k, i in zip(ks, rs):
                b = p.blobs[k][p.offsets[k][i]:p.offsets[k][i + 1]]
                out.append((f, p.camera_ids[k], p.timestamps_ns[k][i], p.exposure_us[k][i], p.flags[k][i],
                            b.tobytes()))
    return out


def test_feeder_chunks_are_the_whole_take(rig8, tmp_path):
    """The feeder parses blobs.csv chunk by chunk (its first frames go out before the files are read):
    small chunks give what one chunk gives, also for a blobs.csv not in frame order; the packets are
    the recorded blobs of exactly the cameras that recorded each frame."""
    import os
    import random

    from cagecap.core.session import SessionReader
    from cagecap.track.feeder import plan_chunks

    seed = int.from_bytes(os.urandom(4), "little")
    take = SyntheticTake(rig8, motion="walk", n_frames=50, seed=seed % 997, start_frame=20)
    session = write_session(take, tmp_path / "take", images=False, blobs=True, blob_noise_px=0.1)
    lost = _drop_frames(session, np.random.default_rng(seed))
    shuffled = session / "cam3" / "blobs.csv"  # rows in any order: parsed whole, sorted stably by frame
    head, *rows = shuffled.read_text().splitlines()
    random.Random(seed).shuffle(rows)
    shuffled.write_text("\n".join([head, *rows]) + "\n")
    reader = SessionReader(session)
    gaps, frames, chunks = plan_chunks(reader, reader.camera_ids, first=3, per_chunk=7)
    small = list(chunks)
    _, _, whole = plan_chunks(reader, reader.camera_ids, first=10**6)
    assert len(small) == 1 + -(-(frames.size - 3) // 7) and dict(zip(reader.camera_ids, gaps)) == lost
    got = _sets(small)
    assert got == _sets(list(whole)), seed
    for cam in reader.camera_ids:  # every recorded frame of every camera, with exactly its recorded blobs
        per = reader.camera(cam).blobs()
        mine = {f: b for f, c, _t, _e, _g, b in got if c == cam}
        assert sorted(mine) == sorted(per) and all(mine[f] == per[f].tobytes() for f in per), (seed, cam)
