"""End-to-end latency at 100 Hz, 8 synthetic cameras on loopback: frame available at a worker ->
3D frame published by the tracker (issue bars: p50 <= 3 ms, p99 <= 10 ms).

Eight sender processes stand in for the capture workers: each loads its camera's synthetic blobs
(synth, 0.1 px noise, 2 static reflections), waits for a common start time, and at
``T0 + k / fps`` stamps frame k as available (host_timestamp_ns) and PUSHes its BlobPacket.  The
real tracker process (track.service.run_tracker) assembles, reconstructs, tracks and PUBlishes;
a SUB in this process receives every Frame3D.  Printed: "frame available at the last
worker -> published" per frame after the warm-up (the bar), the tracker's own report (all frames),
and "due time -> received by a subscriber" (includes the senders' wake-up lateness).

Run: python bench/e2e_latency.py [--frames 1000]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import socket
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path[0] = str(HERE.parent)  # the repository: bench.floors

import numpy as np  # noqa: E402
import zmq  # noqa: E402


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _dlt_floor_ms() -> float:
    """bench/track.py's floor (bench.floors): how fast this machine is right now."""
    from bench.floors import dlt_floor_ms

    return dlt_floor_ms()


def _sender(cam: str, path: str, endpoint: str, t0_ns: int, fps: float, first: int) -> None:
    from cagecap.core import wire

    data = np.load(path)
    counts, blobs = data["counts"], data["blobs"]
    offs = np.concatenate([[0], np.cumsum(counts)])
    ctx = zmq.Context()
    push = ctx.socket(zmq.PUSH)
    push.setsockopt(zmq.LINGER, 2000)
    push.connect(endpoint)
    period = 1e9 / fps
    avails = np.zeros(counts.size, np.int64)
    for k in range(counts.size):
        due = t0_ns + int(k * period)
        # one sleep until the frame is due, as a worker blocks on its camera (a polling loop of
        # short sleeps would add 8 processes' wake-ups to the tracker's 2 cores); the latency
        # counts from the wake-up, so the sleep's own lateness does not enter it
        now = time.time_ns()
        if now < due:
            time.sleep((due - now) / 1e9)
        avail = time.time_ns()
        avails[k] = avail
        pkt = wire.BlobPacket(camera_id=cam, frame=first + k, trigger=first + k, device_timestamp_ns=-1,
                              host_timestamp_ns=avail, exposure_us=float("nan"), detect_us=0.0, flags=0,
                              blobs=blobs[offs[k]:offs[k + 1]], sent_ns=time.time_ns())
        push.send_multipart(wire.encode(pkt), copy=False)
    np.save(path + ".avail.npy", avails)
    push.close()
    ctx.term()


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--warmup", type=int, default=100)
    args = ap.parse_args()
    from cagecap.core.rig import load_rig, resolve_rig_path
    from cagecap.synth import SyntheticTake
    from cagecap.track.service import TrackerSpec, run_tracker

    floor_ms = _dlt_floor_ms()
    rig_path = str(resolve_rig_path("synthetic-8cam"))
    rig = load_rig(rig_path)
    fps = float(rig.fps)
    take = SyntheticTake(rig, motion="walk", n_frames=args.frames, seed=0, static_reflections=2)
    tmp = Path(tempfile.mkdtemp(prefix="cagecap-e2e-"))
    files = {}
    for c, cam in enumerate(take.camera_ids):
        per = [take.blobs(c, int(f), noise_px=0.1) for f in take.frames]
        files[cam] = str(tmp / f"{cam}.npz")
        np.savez(files[cam], counts=np.array([b.size for b in per]), blobs=np.concatenate(per))
    first = int(take.frames[0])
    blobs_ep, frames_ep = f"tcp://127.0.0.1:{_port()}", f"tcp://127.0.0.1:{_port()}"
    spawn = mp.get_context("spawn")
    spec = TrackerSpec(rig_path=rig_path, blobs_endpoint=blobs_ep, frames_endpoint=frames_ep,
                       out=str(tmp / "out"), seconds=args.frames / fps + 30, idle_exit_s=1.5)
    tracker = spawn.Process(target=run_tracker, args=(spec,), name="tracker")
    tracker.start()
    ctx = zmq.Context()
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    sub.setsockopt(zmq.SUBSCRIBE, b"frame3d")
    sub.connect(frames_ep)
    time.sleep(3.0)  # tracker start-up and the slow joiner
    t0 = time.time_ns() + int(4e9)  # senders start together, after their own start-up
    senders = [spawn.Process(target=_sender, args=(cam, files[cam], blobs_ep, t0, fps, first), name=f"send-{cam}")
               for cam in take.camera_ids]
    for p in senders:
        p.start()
    from cagecap.core import wire

    lat: dict[int, float] = {}
    published: dict[int, int] = {}
    complete = 0
    deadline = time.time() + 4 + args.frames / fps + 20
    while time.time() < deadline and len(lat) < args.frames:
        if not sub.poll(500):
            if all(not p.is_alive() for p in senders) and time.time_ns() > t0 + args.frames * 1e9 / fps + 2e9:
                break
            continue
        recv = time.time_ns()
        msg = wire.decode(sub.recv_multipart())
        if isinstance(msg, wire.Frame3D):
            k = msg.frame - first
            lat[k] = (recv - (t0 + k * 1e9 / fps)) / 1e6
            published[k] = msg.published_ns
            complete += msg.cameras_reported == len(take.camera_ids)
    for p in senders:
        p.join(10)
    tracker.join(60)
    if tracker.is_alive():
        tracker.terminate()
    sub.close()
    ctx.term()
    keep = np.array([v for k, v in lat.items() if k >= args.warmup])
    # frame available at its last worker (the frame cannot be complete before) -> published
    avail = np.max([np.load(files[c] + ".avail.npy") for c in take.camera_ids], axis=0)
    e2e = np.array([(published[k] - avail[k]) / 1e6 for k in sorted(published) if k >= args.warmup])
    report = json.loads((tmp / "out" / "report.json").read_text()) if (tmp / "out" / "report.json").is_file() else {}
    t = report.get("timings_ms", {})
    host = t.get("frame_at_host_to_published", {})
    proc = t.get("reconstruct_track", {})
    cpu = t.get("reconstruct_track_cpu", {})
    print(f"load average: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; {len(lat)} of {args.frames} frames "
          f"published, {complete} with all 8 cameras")
    print(f"tracker report (all frames, start-up included): frame at host -> published p50 "
          f"{host.get('p50', float('nan')):.2f} ms, p99 {host.get('p99', float('nan')):.2f} ms; reconstruct+track p50 "
          f"{proc.get('p50', float('nan')):.2f} ms, p99 {proc.get('p99', float('nan')):.2f} ms wall, "
          f"CPU p50 {cpu.get('p50', float('nan')):.2f} ms")
    print(f"machine speed: batched DLT of 40 points {floor_ms:.3f} ms before the run, {_dlt_floor_ms():.3f} ms after "
          "(0.11 ms on this machine when quiet; the figures scale with it)")
    if e2e.size:
        print(f"frame available at the last worker -> 3D frame published: p50 {np.percentile(e2e, 50):.2f} ms, "
              f"p99 {np.percentile(e2e, 99):.2f} ms, max {e2e.max():.2f} ms over {e2e.size} frames after "
              f"{args.warmup} warm-up frames (bars 3 / 10 ms)")
    if keep.size:
        print(f"subscriber: due time -> received p50 {np.percentile(keep, 50):.2f} ms, "
              f"p99 {np.percentile(keep, 99):.2f} ms, max {keep.max():.2f} ms (after {args.warmup} warm-up frames)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
