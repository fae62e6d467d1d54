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
import os
import shutil
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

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


def report_per_frame(label: str, ms: dict[str, np.ndarray]) -> bool:
    write = float(np.median(ms["write"]))
    print(f"\n{label}: ms per frame (median / p90 / min), ratio = median / write floor median")
    for k, v in ms.items():
        med = float(np.median(v))
        print(f"  {k:11s} {med:8.3f} / {np.percentile(v, 90):8.3f} / {v.min():8.3f}   x{med / write:6.2f}"
              f"   (n={v.size})")
    ok = float(np.median(ms["video+rows"])) <= BAR_MS
    print(f"  bar: video store + rows <= {BAR_MS:g} ms per frame: {'PASS' if ok else 'FAIL'}; "
          f"png / video = {np.median(ms['png']) / np.median(ms['video+rows']):.0f}x")
    return ok


def record_fps(work: Path, seconds: float) -> None:
    rig = load_rig(RIG)
    rig = replace(rig, fps=30.0, cameras=tuple(replace(c, fps=None) for c in rig.cameras))
    rig_path = work / "rig30.yaml"
    save_rig(rig, rig_path)
    print(f"\n8 synthetic cameras (1280x1024) at {rig.fps:g} Hz, software sync, {seconds:g} s per run, "
          f"{os.cpu_count()} cores; load average {os.getloadavg()[0]:.1f} at start")
    for label, images, store in (("frames off (blobs only)", False, "video"), ("video store", True, "video"),
                                 ("png store", True, "png")):
        out = work / f"rec_{store}_{images}"
        t0 = time.monotonic()
        results = run_record(RecordJob(rig_path=str(rig_path), out=str(out), seconds=seconds, images=images,
                                       store=store))
        fps = np.array([r.frames / seconds for r in results.values()])
        drops: dict[str, int] = {}
        for r in results.values():
            for k, v in r.drops.items():
                drops[k] = drops.get(k, 0) + v
        size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file()) / 1e6
        print(f"  {label:24s} delivered {fps.mean():5.1f} fps per camera (min {fps.min():5.1f}) of {rig.fps:g}; "
              f"drops {drops or 'none'}; {size:.0f} MB written; {time.monotonic() - t0:.0f} s wall incl. start-up")
        shutil.rmtree(out, ignore_errors=True)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=200, help="frames per store in part 1")
    ap.add_argument("--seconds", type=float, default=6.0, help="seconds per recording in part 2")
    ap.add_argument("--dir", default=None, help="where to write (default: a temporary folder)")
    ap.add_argument("--skip-record", action="store_true", help="part 1 only")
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
        ok &= report_per_frame("BGR8 1280x1024 (3.9 MB)", per_frame(bgr, work / "c", max(20, a.frames // 2), 10))
        for sub in ("m", "c"):
            shutil.rmtree(work / sub, ignore_errors=True)
        if not a.skip_record:
            record_fps(work, a.seconds)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
