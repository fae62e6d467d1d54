"""Recording frames at rate: the session's frame stores against their floors, then 8 cameras at 30 Hz.

Part 1 (one core, this process): per 1280x1024 frame (1.3 MP; Mono8 and BGR8), interleaved on the same
frames in one run:
- floors: ``memcpy`` (np.copyto into a reused array) and ``write`` (one os.write of the raw pixels,
  appended to a file: the page-cache write every lossless store pays at least);
- ``video``: core.video_store.VideoStore.write (the default store: one writev per frame);
- ``video+rows``: a whole CameraRecorder.write with the video store (frame, blobs.csv, frames.csv rows);
- ``png``: a whole CameraRecorder.write with the PNG store (level 1, Z_RLE: the previous default).
Frames are the synthetic cage's own renders (noise + markers); the bar is <= 3 ms per frame.

Part 2 (real processes): ``cagecap record`` of synthetic-8cam at 30 Hz (software sync), 8 worker
processes on this machine, for ``--seconds``: frames off (blobs only), video store, PNG store.
Printed per configuration: the delivered rate per camera (recorded frames / seconds; mean, min)
and drops by cause; frames off is the floor of the same run.
Usage: python bench/frame_store.py [--frames 200] [--seconds 6] [--dir /tmp] [--skip-record]
Exit 1 if the video store misses its bar.  The machine may be shared: compare ratios, not ms.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import shutil
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import numpy as np  # noqa: E402
from cagecap.acquire.record import RecordJob, run_record  # noqa: E402
from cagecap.acquire.worker import RECORD_COLUMNS  # noqa: E402
from cagecap.core.blobs import make_blobs  # noqa: E402
from cagecap.core.rig import load_rig, save_rig  # noqa: E402
from cagecap.core.session import CameraRecorder  # noqa: E402
from cagecap.core.video_store import VideoStore  # noqa: E402
from cagecap.synth.backend import make_source  # noqa: E402

RIG = Path(__file__).resolve().parents[1] / "rig_configs" / "synthetic-8cam.yaml"
BAR_MS = 3.0


def rendered_frames(n: int) -> list[np.ndarray]:
    """``n`` distinct 1280x1024 Mono8 renders of synthetic-8cam's cam0."""
    rig = load_rig(RIG)
    src = make_source(rig, rig.cameras[0], rig.fps)
    take = src.take
    return [take.render("cam0", take.start_frame + 7 * i) for i in range(n)]


def per_frame(frames: list[np.ndarray], work: Path, n: int, png_every: int) -> dict[str, np.ndarray]:
    """ms per frame of each floor and store, interleaved frame by frame (one core)."""
    dst = np.empty_like(frames[0])
    blobs = make_blobs(np.arange(30.0), np.arange(30.0), radius=np.full(30, 2.0))
    raw = os.open(work / "raw.bin", os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    store = VideoStore(work / "store.mkv")
    rec_v = CameraRecorder(work / "cam_video", RECORD_COLUMNS, store="video", resume=False)
    rec_p = CameraRecorder(work / "cam_png", RECORD_COLUMNS, store="png", resume=False)
    times: dict[str, list[float]] = {k: [] for k in ("memcpy", "write", "video", "video+rows", "png")}
    clock = time.perf_counter
    try:
        for i in range(n):
            img = frames[i % len(frames)]
            t0 = clock()
            np.copyto(dst, img)
            t1 = clock()
            os.write(raw, img.data)
            t2 = clock()
            store.write(i, i, img)
            t3 = clock()
            rec_v.write(i, i, img, blobs, (-1, i, i, 100.0))
            t4 = clock()
            times["memcpy"].append(t1 - t0)
            times["write"].append(t2 - t1)
            times["video"].append(t3 - t2)
            times["video+rows"].append(t4 - t3)
            if i % png_every == 0:  # PNG is ~100x slower: a sample of the frames keeps the run short
                t5 = clock()
                rec_p.write(i, i, img, blobs, (-1, i, i, 100.0))
                times["png"].append(clock() - t5)
    finally:
        os.close(raw)
        store.close()
        rec_v.close()
        rec_p.close()
    return {k: np.asarray(v) * 1e3 for k, v in times.items()}


def report_per_frame(label: str, ms: dict[str, np.ndarray], bar: bool = True) -> bool:
    write = float(np.median(ms["write"]))
    print(f"\n{label}: ms per frame (median / p90 / min), ratio = median / write floor median")
    for k, v in ms.items():
        med = float(np.median(v))
        print(f"  {k:11s} {med:8.3f} / {np.percentile(v, 90):8.3f} / {v.min():8.3f}   x{med / write:6.2f}"
              f"   (n={v.size})")
    ok = float(np.median(ms["video+rows"])) <= BAR_MS
    verdict = ('PASS' if ok else 'FAIL') if bar else "not a bar (3x the bytes of a 1.3 MP mono frame)"
    print(f"  video store + rows <= {BAR_MS:g} ms per frame: {verdict}; video store / write floor "
          f"{np.median(ms['video']) / np.median(ms['write']):.2f}x; png / video = "
          f"{np.median(ms['png']) / np.median(ms['video+rows']):.0f}x")
    return ok


def _paced_writer(path: str, fps: float, seconds: float, nbytes: int, out: Any) -> None:
    """One of the disk-floor processes: append ``nbytes`` per frame slot at ``fps`` for ``seconds``; a slot
    whose time passed while the previous write ran is skipped (as a camera drops it)."""
    data = np.random.default_rng(len(path)).integers(0, 256, nbytes, dtype=np.uint8)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    t0, written, slot = time.monotonic(), 0, 0
    n_slots = int(seconds * fps)
    while slot < n_slots:
        wait = t0 + slot / fps - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        os.write(fd, data.data)
        written += 1
        slot = max(slot + 1, int((time.monotonic() - t0) * fps))  # slots that passed meanwhile are lost
    os.close(fd)
    out.put(written)


def disk_floor(work: Path, n: int, fps: float, seconds: float, nbytes: int) -> np.ndarray:
    """Frames per second each of ``n`` processes wrote when writing raw frames at ``fps`` (nothing else):
    what the disk and the kernel's page cache allow a recording, measured in this run."""
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    procs = [ctx.Process(target=_paced_writer, args=(str(work / f"floor{i}.bin"), fps, seconds, nbytes, q))
             for i in range(n)]
    for p in procs:
        p.start()
    got = [q.get(timeout=seconds + 120) for _ in procs]
    for p in procs:
        p.join(10)
    for i in range(n):
        (work / f"floor{i}.bin").unlink(missing_ok=True)
    return np.asarray(got, dtype=np.float64) / seconds


def record_fps(work: Path, seconds: float, rounds: int) -> None:
    rig = load_rig(RIG)
    rig = replace(rig, fps=30.0, cameras=tuple(replace(c, fps=None) for c in rig.cameras))
    rig_path = work / "rig30.yaml"
    save_rig(rig, rig_path)
    print(f"\n8 synthetic cameras (1280x1024) at {rig.fps:g} Hz, software sync, {seconds:g} s per run, "
          f"{os.cpu_count()} cores; load average {os.getloadavg()[0]:.1f} at start")
    nbytes = rig.cameras[0].resolution[0] * rig.cameras[0].resolution[1]
    for r in range(rounds):  # interleaved rounds: the load of the machine drifts between runs
        print(f"  round {r + 1} (load average {os.getloadavg()[0]:.1f})")
        floor = disk_floor(work, len(rig.cameras), rig.fps, seconds, nbytes)
        print(f"    {'disk floor (raw writes)':24s} delivered {floor.mean():5.1f} fps per process (min "
              f"{floor.min():5.1f}) of {rig.fps:g}: {len(rig.cameras)} processes appending {nbytes / 1e6:.2f} MB "
              "per frame, nothing else")
        for label, images, store in (("frames off (blobs only)", False, "video"), ("video store", True, "video"),
                                     ("png store", True, "png")):
            out = work / f"rec_{store}_{images}"
            t0 = time.monotonic()
            results = run_record(RecordJob(rig_path=str(rig_path), out=str(out), seconds=seconds, images=images,
                                           store=store))
            fps = np.array([res.frames / seconds for res in results.values()])
            drops: dict[str, int] = {}
            for res in results.values():
                for k, v in res.drops.items():
                    if v:
                        drops[k] = drops.get(k, 0) + v
            size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file()) / 1e6
            print(f"    {label:24s} delivered {fps.mean():5.1f} fps per camera (min {fps.min():5.1f}) of "
                  f"{rig.fps:g}; drops {drops or 'none'}; {size:.0f} MB; {time.monotonic() - t0:.0f} s wall")
            shutil.rmtree(out, ignore_errors=True)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=200, help="frames per store in part 1")
    ap.add_argument("--seconds", type=float, default=6.0, help="seconds per recording in part 2")
    ap.add_argument("--dir", default=None, help="where to write (default: a temporary folder)")
    ap.add_argument("--skip-record", action="store_true", help="part 1 only")
    ap.add_argument("--rounds", type=int, default=2, help="part 2: rounds of all configurations, interleaved")
    a = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="cagecap-store-", dir=a.dir))
    print(f"writing under {work} (load average {os.getloadavg()[0]:.1f}, {os.cpu_count()} cores; shared machine: "
          "compare each figure with the floors of the same run)")
    try:
        mono = rendered_frames(8)
        for sub in ("m", "c"):
            (work / sub).mkdir()
        ok = report_per_frame("Mono8 1280x1024 (1.3 MB)", per_frame(mono, work / "m", a.frames, 10))
        bgr = [np.dstack([f, np.roll(f, 5, 1), np.roll(f, 9, 0)]) for f in mono]
        report_per_frame("BGR8 1280x1024 (3.9 MB)", per_frame(bgr, work / "c", max(20, a.frames // 2), 10), bar=False)
        for sub in ("m", "c"):
            shutil.rmtree(work / sub, ignore_errors=True)
        if not a.skip_record:
            record_fps(work, a.seconds, a.rounds)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
