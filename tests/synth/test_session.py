"""The written session folder follows docs/architecture.md; truth/ round-trips; output is deterministic."""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from cagecap.core.errors import ConfigError
from cagecap.core.rig import load_rig, rig_from_dict
from cagecap.core.session import SessionReader
from cagecap.synth import SyntheticTake, load_actor, load_truth, truth_of, write_session
from cagecap.track.skeleton import load_skeleton


@pytest.fixture(scope="module")
def small_session(rig8, tmp_path_factory) -> tuple[Path, SyntheticTake]:
    raw = rig8.to_dict()
    raw["cameras"] = raw["cameras"][:3]
    raw["cameras"][1]["source"]["drop_frames"] = [103, 107]
    raw["cameras"][2]["source"]["static_reflections"] = 2
    rig3 = rig_from_dict(raw)
    take = SyntheticTake(rig3, motion="jumps", n_frames=10, seed=9, start_frame=100)
    out = tmp_path_factory.mktemp("synth") / "S"
    write_session(take, out)
    return out, take


def test_session_folder_contract(small_session) -> None:
    out, take = small_session
    meta = json.loads((out / "session.json").read_text())
    assert meta == {"format": "cagecap.session", "version": 1, "fps": 100.0, "cameras": ["cam0", "cam1", "cam2"],
                    "rig": "rig.yaml"}
    rig = load_rig(out / "rig.yaml")
    assert rig.camera_ids == meta["cameras"] and rig.models()[1].image_size == (1280, 1024)
    frame_sets = {}
    for cam in meta["cameras"]:
        lines = (out / cam / "frames.csv").read_text().splitlines()
        assert lines[0].split(",")[:2] == ["frame", "timestamp_ns"]
        frames = [int(ln.split(",")[0]) for ln in lines[1:]]
        stamps = [int(ln.split(",")[1]) for ln in lines[1:]]
        assert frames == sorted(frames) and np.all(np.diff(stamps) > 0)
        pngs = sorted(p.name for p in (out / cam / "frames").iterdir())
        assert all(re.fullmatch(r"\d{6}\.png", p) for p in pngs)
        assert pngs == [f"{f:06d}.png" for f in frames]
        img = cv2.imread(str(out / cam / "frames" / pngs[0]), cv2.IMREAD_UNCHANGED)
        assert img.shape == (1024, 1280) and img.dtype == np.uint8
        assert (out / cam / "blobs.csv").read_text().startswith("frame,x,y")
        frame_sets[cam] = frames
    assert frame_sets["cam0"] == list(range(100, 110)) == frame_sets["cam2"]
    assert frame_sets["cam1"] == [f for f in range(100, 110) if f not in (103, 107)]
    # one trigger = one timestamp on every camera
    ts = {cam: dict(ln.split(",")[:2] for ln in (out / cam / "frames.csv").read_text().splitlines()[1:])
          for cam in meta["cameras"]}
    assert ts["cam0"]["105"] == ts["cam1"]["105"] == ts["cam2"]["105"]


def test_session_reader_and_truth_agree_with_the_take(small_session) -> None:
    out, take = small_session
    reader = SessionReader(out)
    assert reader.frame_range() == (100, 109)
    truth = load_truth(out)
    mem = truth_of(take)
    for key in ("markers", "joints", "proj", "params"):
        np.testing.assert_allclose(getattr(truth, key), getattr(mem, key), atol=1e-4)
    assert np.array_equal(truth.visible, mem.visible) and truth.meta == mem.meta
    assert truth.markers.shape == (10, 59, 3) and truth.joints.shape == (10, 23, 3)
    assert truth.proj.shape == (3, 10, 59, 2) and truth.visible.shape == (3, 10, 59)
    assert list(truth.frames) == list(range(100, 110)) and truth.labels == take.labels
    np.testing.assert_allclose(truth.markers[4], take.markers(104), atol=1e-4)
    np.testing.assert_allclose(truth.joints[9], take.joints(109), atol=1e-4)
    np.testing.assert_allclose(truth.proj[2, 3], take.projections(2, 103), atol=1e-5)
    assert np.array_equal(truth.visible[1, 5], take.visible(1, 105))
    assert truth.dropped["cam1"].tolist() == [103, 107] and truth.dropped["cam0"].size == 0
    assert truth.reflections["cam2"].shape == (2, 4)
    np.testing.assert_allclose(truth.params[2], take.params(102), atol=1e-8)
    assert truth.actor is not None and truth.actor.labels == tuple(take.labels)
    sk = load_skeleton(out / "truth" / "actor.yaml")  # the skeleton template reads an actor file too
    assert sk.param_names == truth.param_names
    again = SyntheticTake(take.rig, motion="jumps", n_frames=10, seed=9, start_frame=100,
                          actor=load_actor(out / "truth" / "actor.yaml"))
    np.testing.assert_allclose(again.markers(104), take.markers(104), atol=1e-3)
    np.testing.assert_allclose(truth.actor.skeleton.positions(truth.params), truth.joints, atol=1e-3)
    # blobs.csv = the take's ideal blobs; every frame of frames.csv has its entry
    cam2 = reader.camera("cam2")
    blobs = cam2.blobs()
    assert sorted(blobs) == list(range(100, 110))
    want = take.blobs(2, 106)
    np.testing.assert_allclose(blobs[106]["x"], want["x"], atol=1e-5)
    assert blobs[106].size == truth.visible[2, 6].sum() + 2 - (truth.visible[2, 6].sum() + 2 - want.size)
    img = cam2.image(106)
    for x, y in zip(want["x"], want["y"]):
        assert img[int(round(y)), int(round(x))] > 60  # each blob is a bright spot in the PNG


def test_same_seed_same_output_other_seed_differs(rig8) -> None:
    kw = dict(motion="walk", n_frames=30, static_reflections=2, drop_frames=0.2, noise_dn=2.0)
    a, b = SyntheticTake(rig8, seed=3, **kw), SyntheticTake(rig8, seed=3, **kw)
    c = SyntheticTake(rig8, seed=4, **kw)
    keys = [(cam, f) for f in (0, 17, 29) for cam in (0, 5)]
    ra = {k: (a.render(*k), a.blobs(*k, noise_px=0.1)) for k in keys}
    rb = {k: (b.render(*k), b.blobs(*k, noise_px=0.1)) for k in reversed(keys)}  # random access, other order
    for k in keys:
        assert np.array_equal(ra[k][0], rb[k][0]) and np.array_equal(ra[k][1], rb[k][1])
    assert np.array_equal(a.markers(17), b.markers(17)) and not np.allclose(a.markers(17), c.markers(17))
    assert not np.array_equal(a.render(0, 5), c.render(0, 5))
    assert [a.dropped_frames(k).tolist() for k in range(8)] == [b.dropped_frames(k).tolist() for k in range(8)]
    assert 0 < sum(a.dropped_frames(k).size for k in range(8)) < 8 * 30 * 0.4
    # a one-camera take (the live backend's) renders that camera exactly as the full take does
    solo = SyntheticTake(rig8, seed=3, cameras=["cam5"], **kw)
    assert np.array_equal(solo.render(0, 17), a.render(5, 17))


def test_options_from_rig_and_errors(make_rig) -> None:
    rig = make_rig([[3000, 0, 1000]], [[0, 0, 1000]], source={"noise_dn": 0.0, "marker_style": "colour",
                                                              "spot_gain": 0.5},
                   synthetic={"motion": "jumps", "seed": 12, "start_frame": 50, "actor_height_mm": 1600.0})
    take = SyntheticTake(rig, n_frames=5)
    assert take.motion == "jumps" and take.seed == 12 and list(take.frames) == [50, 51, 52, 53, 54]
    assert take.cameras[0].marker_style == "colour" and take.cameras[0].background == "cluttered"
    assert take.actor.height_mm == 1600.0 and take.render(0, 52).ndim == 3
    assert SyntheticTake(rig, n_frames=5, noise_dn=1.5).cameras[0].noise_dn == 1.5  # keyword wins
    with pytest.raises(ConfigError, match="unknown option"):
        SyntheticTake(rig, n_frames=5, noise=1)
    with pytest.raises(ConfigError, match="drop_frames"):
        SyntheticTake(rig, n_frames=5, drop_frames="often")
    with pytest.raises(ConfigError, match="motion"):
        SyntheticTake(rig, motion="dance", n_frames=5)
    with pytest.raises(Exception, match="outside the take"):
        take.markers(49)


def cagecap(argv: list[str]) -> int:
    """`cagecap synth ...` through the dispatcher's error handling, with only this subcommand registered
    (so that another package's half-written command cannot break this test)."""
    import argparse

    from cagecap.core.errors import CagecapError
    from cagecap.synth import cli

    parser = argparse.ArgumentParser(prog="cagecap")
    cli.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except CagecapError:
        return 2


def test_cli_synth(tmp_path, capsys) -> None:
    out = tmp_path / "cli"
    rc = cagecap(["synth", "--rig", "synthetic-8cam", "--motion", "gym", "--frames", "6", "--out", str(out),
                  "--seed", "2", "--no-images", "--noise-dn", "0", "--static-reflections", "1", "--quiet"])
    assert rc == 0 and "6 frames x 8 cameras" in capsys.readouterr().out
    assert not (out / "cam0" / "frames").exists() and (out / "cam7" / "blobs.csv").is_file()
    truth = load_truth(out)
    assert truth.meta["motion"] == "gym" and truth.meta["seed"] == 2 and truth.markers.shape[0] == 6
    assert len(SessionReader(out).camera("cam3").frames) == 6
    # a custom actor from a previous session's truth
    rc = cagecap(["synth", "--rig", "synthetic-8cam", "--frames", "2", "--out", str(tmp_path / "again"), "--quiet",
                  "--no-images", "--actor", str(out / "truth" / "actor.yaml"), "--motion", "walk"])
    assert rc == 0 and load_truth(tmp_path / "again").actor.labels == truth.actor.labels
    # the folder is not overwritten by accident
    assert cagecap(["synth", "--rig", "synthetic-8cam", "--frames", "2", "--out", str(out), "--quiet"]) == 2


def test_colour_session_pngs_are_the_rendered_frames(rig8, tmp_path) -> None:
    take = SyntheticTake(rig8, motion="walk", n_frames=2, seed=1, colour_markers=True, cameras=["cam2", "cam6"],
                         noise_dn=0.0)
    write_session(take, tmp_path / "C")
    reader = SessionReader(tmp_path / "C")
    assert reader.camera_ids == ["cam2", "cam6"]
    assert load_rig(tmp_path / "C" / "rig.yaml").camera_ids == ["cam2", "cam6"]
    for k, cam in enumerate(reader.camera_ids):
        img = reader.camera(cam).image(1)
        assert img.shape == (1024, 1280, 3)
        assert np.array_equal(img, take.render(k, 1))  # PNG is lossless: exactly the rendered frame
