"""An in-memory twin of a capture worker for the server's logic tests: real ZeroMQ, no camera.

It publishes :class:`core.wire.WorkerStats` heartbeats to the server's stats SUB (connect, as a
real worker does), answers control requests on its own REP (preview: a drawn JPEG with known blob
positions; set_detector: ok), and lets a test inject drops by cause.
"""

from __future__ import annotations

import os
import socket
import threading
import time
from collections import deque

import cv2
import numpy as np
import zmq
from cagecap.core import wire
from cagecap.core.blobs import make_blobs


class FakeWorker:
    def __init__(self, camera_id: str, stats_connect: str, *, fps: float = 100.0, heartbeat_s: float = 0.1,
                 resolution: tuple[int, int] = (1280, 1024), context: zmq.Context | None = None):
        self.camera_id = camera_id
        self.fps = fps
        self.heartbeat_s = heartbeat_s
        self.resolution = resolution
        self.drops = dict.fromkeys(wire.DROP_CAUSES, 0)
        self.detector: dict = {}
        self._window: deque = deque()  # (t, cause, n) of the last second
        self._ctx = context or zmq.Context.instance()
        self._pub = self._ctx.socket(zmq.PUB)
        self._pub.setsockopt(zmq.LINGER, 0)
        self._pub.connect(stats_connect)
        self._rep = self._ctx.socket(zmq.REP)
        self._rep.setsockopt(zmq.LINGER, 0)
        port = self._rep.bind_to_random_port("tcp://127.0.0.1")
        self.control_endpoint = f"tcp://127.0.0.1:{port}"
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._t0 = time.monotonic()
        self.blobs = make_blobs(np.array([100.0, 640.0, 1000.0]), np.array([200.0, 512.0, 900.0]),
                                area=np.array([20.0, 30.0, 25.0]))
        self._threads = [threading.Thread(target=self._beat, daemon=True),
                         threading.Thread(target=self._serve, daemon=True)]
        for t in self._threads:
            t.start()

    def inject(self, cause: str, n: int) -> None:
        with self._lock:
            self.drops[cause] += n
            self._window.append((time.monotonic(), cause, n))

    def keep_dropping(self, cause: str, every_s: float) -> None:
        """Drop one frame of ``cause`` every ``every_s`` from now on (the per-mille stays above 0)."""
        def run() -> None:
            while not self._stop.wait(every_s):
                self.inject(cause, 1)

        t = threading.Thread(target=run, daemon=True)
        t.start()
        self._threads.append(t)

    def frames(self) -> int:
        return int((time.monotonic() - self._t0) * self.fps)

    def _beat(self) -> None:
        seq = 0
        while not self._stop.wait(self.heartbeat_s):
            now = time.monotonic()
            with self._lock:
                while self._window and now - self._window[0][0] > 1.0:
                    self._window.popleft()
                permille = dict.fromkeys(wire.DROP_CAUSES, 0.0)
                for _, cause, n in self._window:
                    permille[cause] += 1000.0 * n / (self.fps + n)
                drops = dict(self.drops)
            frames = self.frames()
            msg = wire.WorkerStats(camera_id=self.camera_id, seq=seq, time_ns=time.time_ns(), state="running",
                                   frames=frames, frames_sent=frames, last_frame=frames - 1, fps=self.fps,
                                   drops=drops, drop_permille=permille, detect_ms=0.8, detect_ms_p99=1.4,
                                   blob_count=float(self.blobs.size), queue_depths={"frames": 0, "send": 1},
                                   temperature_c=41.5, host=socket.gethostname(), pid=os.getpid(),
                                   control_endpoint=self.control_endpoint, backend="fake")
            self._pub.send_multipart(wire.encode(msg))
            seq += 1

    def _serve(self) -> None:
        poller = zmq.Poller()
        poller.register(self._rep, zmq.POLLIN)
        while not self._stop.is_set():
            if not poller.poll(50):
                continue
            req = wire.decode(self._rep.recv_multipart())
            if not isinstance(req, wire.Control):
                continue
            if req.command == "preview":
                w = int(req.params.get("max_width", 640))
                scale = w / self.resolution[0]
                h = int(round(self.resolution[1] * scale))
                img = np.full((h, w), 10, np.uint8)
                for x, y in zip(self.blobs["x"], self.blobs["y"]):
                    cv2.circle(img, (int(round(x * scale)), int(round(y * scale))), 2, 255, -1)
                ok, jpg = cv2.imencode(".jpg", img)
                reply: wire.Message = wire.PreviewReply(req.request_id, self.camera_id, self.frames(), w, h,
                                                        jpg.tobytes(), self.blobs)
            elif req.command == "set_detector":
                self.detector.update(req.params)
                reply = wire.ControlReply(req.request_id, True, "detector updated")
            else:
                reply = wire.ControlReply(req.request_id, False, f"{req.command} not supported by the fake")
            self._rep.send_multipart(wire.encode(reply))

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2)
        self._pub.close(0)
        self._rep.close(0)

    def __enter__(self) -> FakeWorker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class FakeTracker:
    """Publishes :class:`core.wire.Frame3D` on a bound PUB like the tracker: ``n`` markers circling."""

    def __init__(self, frames_bind: str, *, n: int = 12, fps: float = 100.0, context: zmq.Context | None = None):
        self._ctx = context or zmq.Context.instance()
        self._pub = self._ctx.socket(zmq.PUB)
        self._pub.setsockopt(zmq.LINGER, 0)
        self._pub.bind(frames_bind)
        self.n, self.fps = n, fps
        self.published = 0
        rng = np.random.default_rng(3)
        self.base = rng.uniform([-800, -800, 200], [800, 800, 1800], size=(n, 3))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        k = 0
        labels = tuple(f"M{i:02d}" for i in range(self.n))
        while not self._stop.wait(1.0 / self.fps):
            t = k / self.fps
            xyz = self.base + np.array([300 * np.cos(t), 300 * np.sin(t), 0.0])
            now = time.time_ns()
            msg = wire.Frame3D(frame=k, seq=k, exposure_ns=now - 3_000_000, received_ns=now - 1_000_000,
                               published_ns=now, ids=np.arange(self.n), xyz=xyz,
                               residual=np.full(self.n, 0.2), flags=np.zeros(self.n, np.uint8),
                               cameras=np.full((self.n, 1), 0xFF, np.uint8), labels=labels, n_cameras=8,
                               cameras_reported=8, first_sent_ns=now - 4_000_000)
            self._pub.send_multipart(wire.encode(msg))
            self.published += 1
            k += 1

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self._pub.close(0)

    def __enter__(self) -> FakeTracker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
