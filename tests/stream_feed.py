"""A running tracker fed with a synthetic take's blob packets at a frame rate (stream and client tests)."""

from __future__ import annotations

import time
from typing import Any

from cagecap.core import wire
from cagecap.core.rig import Rig, save_rig
from cagecap.synth import SyntheticTake
from cagecap.track.service import TrackerSpec


def tracker_spec(rig: Rig, folder: Any, n_frames: int, **kw: Any) -> TrackerSpec:
    """A TrackerSpec on free loopback ports for ``rig`` (written to ``folder``), stopping after n_frames."""
    path = folder / "rig.yaml"
    save_rig(rig, path)
    return TrackerSpec(rig_path=str(path), blobs_endpoint="tcp://127.0.0.1:*", frames_endpoint="tcp://127.0.0.1:*",
                       max_frames=n_frames, overrides={"deadline_periods": 5.0}, **kw)


def feed(push: Any, take: SyntheticTake, n_frames: int, fps: float, on_frame: Any = None) -> None:
    """Send frames 0..n_frames-1 of ``take`` (every camera's blobs) at ``fps`` through ``push``."""
    period = 1.0 / fps
    t_next = time.monotonic()
    for f in range(n_frames):
        now_ns = time.time_ns()
        for cam in take.cameras:
            push.send_multipart(wire.encode(wire.BlobPacket(
                camera_id=cam.id, frame=f, trigger=f, device_timestamp_ns=-1, host_timestamp_ns=now_ns,
                exposure_us=float("nan"), detect_us=0.0, flags=0, blobs=take.blobs(cam.index, f),
                sent_ns=time.time_ns())))
        if on_frame is not None:
            on_frame(f)
        t_next += period
        time.sleep(max(0.0, t_next - time.monotonic()))


def feed_and_collect(lt: Any, take: SyntheticTake, n_frames: int, fps: float, proc: Any,
                     timeout_s: float = 60.0) -> tuple[str, str]:
    """Feed ``take`` into the live tracker ``lt``, let it finish, drain its SUB and wait for the client
    process ``proc`` (killed if it outlives ``timeout_s``); -> the client's (stdout, stderr)."""
    try:
        feed(lt.push, take, n_frames, fps, on_frame=lambda f: lt.drain(0))
        lt.thread.join(30)
        lt.drain(300)
        return proc.communicate(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            proc.kill()
