"""The tracker process over real ZeroMQ sockets: blob packets in, Frame3D / SceneDescription out."""

from __future__ import annotations

import time

import numpy as np
from cagecap.core import wire
from cagecap.core.blobs import make_blobs
from cagecap.track.service import TrackerSpec

from tests.conftest import RIG8, live_tracker

from .conftest import walking_take


def _packets(take, f, cams, t_ns, skip=()):
    out = []
    for c, cid in enumerate(cams):
        if cid in skip:
            continue
        uv = take.blobs[f][c]
        b = make_blobs(uv[:, 0], uv[:, 1], area=np.full(len(uv), 12.0), roundness=np.ones(len(uv)))
        out.append(wire.BlobPacket(camera_id=cid, frame=f, trigger=f, device_timestamp_ns=-1, host_timestamp_ns=t_ns,
                                   exposure_us=float("nan"), detect_us=0.0, flags=0, blobs=b, sent_ns=time.time_ns()))
    return out


def test_live_tracking_over_zeromq_with_a_dead_camera(rig8, tmp_path):
    take = walking_take(n_frames=80, n_markers=30, seed=2)
    cams = rig8.camera_ids
    spec = TrackerSpec(rig_path=str(RIG8), blobs_endpoint="tcp://127.0.0.1:*",
                       frames_endpoint="tcp://127.0.0.1:*", out=str(tmp_path / "out"), max_frames=80,
                       overrides={"deadline_periods": 2.0, "dead_after_frames": 5})
    with live_tracker(spec) as lt:
        t0 = time.monotonic()
        for f in range(80):
            # cam7 dies after frame 20: the tracker must go on without waiting for it
            for p in _packets(take, f, cams, time.time_ns(), skip=("cam7",) if f > 20 else ()):
                lt.push.send_multipart(wire.encode(p))
            time.sleep(0.01)
            lt.drain(0)
        lt.thread.join(10)
        elapsed = time.monotonic() - t0
        lt.drain(200)
        assert not lt.thread.is_alive()
        report = lt.svc.report()
    got = lt.got
    frames = [m for m in got if isinstance(m, wire.Frame3D)]
    scenes = [m for m in got if isinstance(m, wire.SceneDescription)]
    assert len(frames) >= 75 and scenes
    assert elapsed < 80 * 0.01 + 3.0  # a dead camera costs at most a few deadlines, not one per frame
    seqs = [m.seq for m in frames]
    assert seqs == sorted(seqs)
    last = frames[-1]
    f = last.frame
    d = np.linalg.norm(last.xyz[:, None] - take.X[f][None], axis=2)
    assert np.all(d.min(axis=1) < 2.0)  # every published marker is a real one (mm)
    assert last.xyz.shape[0] >= 0.9 * np.sum(take.vis[f].sum(axis=0) >= 3)
    assert last.labels[0].startswith("M") and len(last.labels) == last.ids.size
    mask = last.camera_mask()
    assert mask.shape == (last.ids.size, 8) and not mask[:, 7].any()  # the dead camera contributed nothing
    assert last.published_ns >= last.received_ns >= last.exposure_ns > 0
    assert scenes[-1].cameras == tuple(cams)
    cam7 = report["cameras"]["cam7"]
    assert cam7["dead"] and cam7["dropped"]["missing"] >= 55
    assert report["cameras"]["cam0"]["frames_received"] == 80
    assert (tmp_path / "out" / "markers.csv").is_file() and (tmp_path / "out" / "report.json").is_file()
