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


def test_one_packet_per_host_dead_camera_and_drops_per_camera_inside_a_set(rig8, tmp_path):
    """Two hosts of four cameras, each sending one BlobSet per frame; cam7 dies (its host goes on
    without it); a set carrying a late packet, a duplicate and an unknown camera is counted camera by
    camera while its other cameras' packets are used."""
    take = walking_take(n_frames=80, n_markers=30, seed=5)
    cams = rig8.camera_ids
    hosts = (cams[:4], cams[4:])
    spec = TrackerSpec(rig_path=str(RIG8), blobs_endpoint="tcp://127.0.0.1:*",
                       frames_endpoint="tcp://127.0.0.1:*", out=str(tmp_path / "out"), max_frames=80,
                       overrides={"deadline_periods": 2.0, "dead_after_frames": 5})
    with live_tracker(spec) as lt:
        for f in range(80):
            pkts = {p.camera_id: p for p in _packets(take, f, cams, time.time_ns(), skip=("cam7",) if f > 20 else ())}
            for host in hosts:
                here = [pkts[c] for c in host if c in pkts]
                if f == 40 and host is hosts[1]:  # cam5's packet of frame 10 again (late), and a stranger
                    here[1] = _packets(take, 10, cams, time.time_ns())[5]
                    stranger = _packets(take, f, cams, time.time_ns())[0]
                    here.append(wire.BlobPacket(**{**{k: getattr(stranger, k) for k in stranger.__dataclass_fields__},
                                                   "camera_id": "cam99"}))
                lt.push.send_multipart(wire.encode(wire.BlobSet.of(here, sent_ns=time.time_ns())))
                if f == 30 and host is hosts[0]:  # cam1 of frame 30 again in a set of its own: the frame waits
                    lt.push.send_multipart(wire.encode(wire.BlobSet.of([pkts["cam1"]])))  # for host 2 still
            time.sleep(0.01)
            lt.drain(0)
        lt.thread.join(10)
        lt.drain(200)
        report = lt.svc.report()
    frames = [m for m in lt.got if isinstance(m, wire.Frame3D)]
    assert len(frames) >= 75
    last = frames[-1]
    d = np.linalg.norm(last.xyz[:, None] - take.X[last.frame][None], axis=2)
    assert np.all(d.min(axis=1) < 2.0) and last.xyz.shape[0] >= 0.9 * np.sum(take.vis[last.frame].sum(axis=0) >= 3)
    assert not last.camera_mask()[:, 7].any()
    cam = report["cameras"]
    assert cam["cam7"]["dead"] and cam["cam7"]["dropped"]["missing"] >= 55
    assert cam["cam5"]["dropped"]["late"] == 1 and cam["cam5"]["frames_received"] == 79  # frame 40's came late
    assert cam["cam1"]["duplicates"] == 1 and cam["cam1"]["frames_received"] == 80
    assert cam["cam4"]["frames_received"] == 80 and cam["cam6"]["frames_received"] == 80
    assert report["messages_rejected"]["unknown_camera"] == 1 and report["messages_rejected"]["malformed"] == 0


def test_live_tracker_readies_for_the_next_frame_before_it_is_due(rig8, tmp_path):
    """Live, the tracker readies itself (predictions, the first stage warmed on the last frame's packets)
    shortly before the next frame is due instead of right after publishing; the tracking is the same
    either way: markers.csv byte-identical to a run that readies at once."""
    take = walking_take(n_frames=60, n_markers=30, seed=7)
    cams = rig8.camera_ids
    texts, warm_ups = [], []
    for ahead in (True, False):
        out = tmp_path / f"out-{ahead}"
        spec = TrackerSpec(rig_path=str(RIG8), blobs_endpoint="tcp://127.0.0.1:*", frames_endpoint="tcp://127.0.0.1:*",
                           out=str(out), max_frames=60, overrides={"deadline_periods": 50.0})
        with live_tracker(spec) as lt:
            lt.svc.ready_ahead = ahead
            built: list[int] = []
            fb = lt.svc.pipeline.frame_blobs
            lt.svc.pipeline.frame_blobs = lambda packets, fb=fb, built=built: built.append(1) or fb(packets)  # type: ignore
            for f in range(60):
                for p in _packets(take, f, cams, time.time_ns()):
                    lt.push.send_multipart(wire.encode(p))
                time.sleep(0.01)
            lt.thread.join(10)
            assert not lt.thread.is_alive()
        texts.append((out / "markers.csv").read_bytes())
        warm_ups.append(len(built) - 60)  # frame_blobs beyond one per frame: the warm-ups
    assert texts[0] == texts[1] and texts[0].count(b"\n") > 60 * 20
    assert warm_ups[1] == 0 and warm_ups[0] >= 15  # most frames readied ahead (a loaded machine may miss some)
