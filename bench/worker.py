"""Worker throughput: the synthetic backend at 1280x1024 through the real capture worker, with detection.

Runs one CaptureWorker (capture thread: SyntheticSource render; main thread: Detector, BlobPacket
encode, PUSH NOBLOCK to a PULL in this process) with the source unpaced, for a few seconds, and
reports frames/s, frames per CPU-second (= frames/s per core) and the detector's own time; the
floors measured in the same run are render-only and detect-only loops on the same frames.
Usage: python bench/worker.py [--seconds 5] [--camera cam0]
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path

# bench/detect.py would shadow the detect package when this file runs as a script
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import numpy as np  # noqa: E402
import zmq  # noqa: E402
from cagecap.acquire.worker import CaptureWorker  # noqa: E402
from cagecap.core import wire  # noqa: E402
from cagecap.core.rig import load_rig  # noqa: E402
from cagecap.detect import Detector  # noqa: E402
from cagecap.synth.backend import SyntheticSource  # noqa: E402

RIG = Path(__file__).resolve().parents[1] / "rig_configs" / "synthetic-8cam.yaml"


class Unpaced(SyntheticSource):
    """Renders the next frame as soon as the worker has room for it: the sustainable rate, no drops."""

    room: threading.Event | None = None
    worker: CaptureWorker | None = None

    def read(self, timeout_s: float):  # type: ignore[no-untyped-def]
        if not self._running:
            time.sleep(0.001)
            return None
        while self.worker is not None and self.worker.frames_q.qsize() >= 2 and not self.worker._stop.is_set():
            time.sleep(0.001)
        self._next_ns = 0
        return super().read(timeout_s)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--camera", default="cam0")
    a = ap.parse_args()
    rig = load_rig(RIG)
    from dataclasses import replace

    rig = replace(rig, sync=replace(rig.sync, mode="freerun"))
    cam = rig.camera(a.camera)
    src = Unpaced(rig, cam, rig.fps)
    src.open()
    det = Detector.from_camera(cam)
    # floors: render only, detect only
    frames = [src.take.render(cam.id, k) for k in range(60)]
    det.detect(frames[0])
    t = time.process_time()  # CPU time: wall time on a shared machine would count other people's work
    for k in range(60, 120):
        src.take.render(cam.id, k)
    render_ms = (time.process_time() - t) / 60 * 1e3
    t = time.process_time()
    n_blobs = [det.detect(f).size for f in frames]
    detect_ms = (time.process_time() - t) / len(frames) * 1e3
    ctx = zmq.Context()
    pull = ctx.socket(zmq.PULL)
    pull.setsockopt(zmq.LINGER, 0)
    port = pull.bind_to_random_port("tcp://127.0.0.1")
    received = [0]
    stop = threading.Event()

    def drain() -> None:
        while not stop.is_set():
            if pull.poll(100):
                wire.decode(pull.recv_multipart())
                received[0] += 1

    drainer = threading.Thread(target=drain, daemon=True)
    drainer.start()
    worker = CaptureWorker(cam, src, det, sync_mode="freerun", fps=rig.fps, ctx=ctx,
                           blobs_endpoint=f"tcp://127.0.0.1:{port}", control_bind=None, seconds=a.seconds)
    src.worker = worker
    cpu0, t0 = time.process_time(), time.perf_counter()
    worker.run()
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - t0
    stop.set()
    drainer.join(2)
    worker.close()
    src.close()
    pull.close(0)
    ctx.term()
    s = worker.stats()
    fps = s.frames / wall
    print(f"synthetic {cam.resolution[0]}x{cam.resolution[1]}, {np.mean(n_blobs):.0f} blobs/frame")
    print(f"floors (CPU time): render {render_ms:.2f} ms/frame, detect {detect_ms:.2f} ms/frame "
          f"-> {1e3 / (render_ms + detect_ms):.0f} frames/s on one core with nothing else")
    print(f"worker: {s.frames} frames in {wall:.1f} s = {fps:.0f} frames/s, "
          f"{s.frames / cpu:.0f} frames per CPU-second (per core), CPU {100 * cpu / wall:.0f} %")
    print(f"  detect in worker: mean {s.detect_ms:.2f} ms, p99 {s.detect_ms_p99:.2f} ms (last second); "
          f"queue-full (detect) drops {s.drops['detect']}, packets received {received[0]}")
    print("  (the camera thread renders only when the worker has room: a sustainable rate, not a burst)")
    print(f"  ratio to the single-core floor: {s.frames / cpu / (1e3 / (render_ms + detect_ms)):.2f}")


if __name__ == "__main__":
    main()
