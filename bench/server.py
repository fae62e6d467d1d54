"""Control-server figures: API and /metrics latency with 8 cameras reporting, /ws/live decimation.

Runs the real app under uvicorn on a random port, fed by 8 fake workers (real ZeroMQ heartbeats at
10 Hz) and a fake tracker publishing Frame3D at 100 Hz; prints p50/p99 of GET /api/cameras, GET
/api/status and GET /metrics, the WebSocket's 3D-frame rate against the tracker's, and the cost of
one preview round trip (REQ to the worker, JPEG decode, blobs drawn, JPEG encode).
Usage: PYTHONPATH=. python bench/server.py
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import websockets.sync.client

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cagecap.server.controller import ServerConfig  # noqa: E402
from cagecap.server.pipeline import PipelineEndpoints  # noqa: E402

from tests.server.fakes import FakeTracker, FakeWorker  # noqa: E402
from tests.server.harness import client, running_server, wait_for  # noqa: E402


def timed(c, path: str, n: int) -> np.ndarray:
    out = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        r = c.get(path)
        out[i] = (time.perf_counter() - t0) * 1e3
        r.raise_for_status()
    return out


def main() -> None:
    ep = PipelineEndpoints.random()
    with tempfile.TemporaryDirectory() as tmp:
        cfg = ServerConfig(rig="synthetic-8cam", sessions_dir=Path(tmp) / "s", run_dir=Path(tmp) / "r",
                           launch=False, endpoints=ep)
        with running_server(cfg) as (base, _), client(base) as c:
            workers = [FakeWorker(f"cam{i}", ep.stats_connect) for i in range(8)]
            tracker = FakeTracker(ep.frames, fps=100.0)
            try:
                wait_for(lambda: all(r["state"] == "running" for r in c.get("/api/cameras").json()), what="cams")
                timed(c, "/api/status", 20)  # warm up
                floor = timed(c, "/docs", 200)  # a static page through the same stack: the floor
                for path in ("/api/cameras", "/api/status", "/metrics", "/api/cameras/cam0/preview.jpg"):
                    t = timed(c, path, 200 if "preview" not in path else 50)
                    print(f"GET {path:<32} p50 {np.percentile(t, 50):6.2f} ms  p99 {np.percentile(t, 99):6.2f} ms"
                          f"  ({np.percentile(t, 50) / np.percentile(floor, 50):4.1f}x the /docs floor "
                          f"{np.percentile(floor, 50):.2f} ms)")
                url = base.replace("http://", "ws://") + "/ws/live"
                frames = stats = 0
                p0 = tracker.published
                with websockets.sync.client.connect(url) as ws:
                    t_end = time.monotonic() + 3.0
                    while time.monotonic() < t_end:
                        msg = json.loads(ws.recv(timeout=2))
                        frames += msg["type"] == "frame"
                        stats += msg["type"] == "stats"
                published = tracker.published - p0
                print(f"/ws/live over 3 s: {frames / 3:.1f} 3D frames/s sent of {published / 3:.1f}/s published "
                      f"(decimated to <= 30 Hz), {stats / 3:.1f} stats/s")
            finally:
                tracker.close()
                for w in workers:
                    w.close()


if __name__ == "__main__":
    main()
