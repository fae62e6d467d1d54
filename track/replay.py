"""Replay a recorded session through the live pipeline: file-backend workers -> ZeroMQ -> tracker.

``replay(session, out)`` writes a rig for the replay (every camera a ``file`` source of the
session, paced as fast as the pipeline runs, frame numbers as recorded), binds the tracker's
sockets on free loopback ports, starts one worker process per camera (acquire.worker_process: the same
capture loop as live, detecting again unless ``use_blobs``), and tracks until every recorded frame
is assembled (into the output files: a replay publishes nothing).  The frame assembler waits for
exactly the cameras that recorded each frame (no deadline), and no socket drops (unbounded queues),
so the result does not depend on timing:
replaying twice gives identical markers.csv.  With ``use_blobs`` nothing is decoded or detected:
by default one feeder thread (track.feeder) sends every camera's recorded blobs, one BlobSet per
frame, into the same socket; worker threads or processes reading a blobs-only view of the session
(frames.csv + blobs.csv, no images) give the same outputs.

Not here: the tracker loop (track.service), the worker (acquire.worker).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import tempfile
import threading
import time
from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

import zmq
from cagecap.core.errors import ConfigError, SessionError
from cagecap.core.rig import Rig, save_rig
from cagecap.core.session import SessionReader
from cagecap.track.feeder import BlobFeeder
from cagecap.track.service import TrackerService, TrackerSpec

WORKER_MODES = ("auto", "feeder", "threads", "processes")


class _Backpressure:
    """Wraps a file source so that a replay never drops a frame (live workers must, replay must not).

    ``read`` waits while the worker's frame queue is full instead of letting the capture thread
    overrun it, and ``finished`` turns true only a moment after the last frame was handed over,
    once it is surely queued.
    """

    _SETTLE_S = 0.1

    def __init__(self, inner: Any, frames_q: Any):
        self._inner = inner
        self._q = frames_q
        self._last = time.monotonic()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    def read(self, timeout_s: float) -> Any:
        t_end = time.monotonic() + timeout_s
        while self._q.full():
            if time.monotonic() >= t_end:
                return None
            time.sleep(0.001)
        f = self._inner.read(timeout_s)
        if f is not None:
            self._last = time.monotonic()
        return f

    @property
    def finished(self) -> bool:
        return bool(self._inner.finished) and time.monotonic() - self._last > self._SETTLE_S


def _run_worker(spec: Any, ctx: zmq.Context, use_blobs: bool, stop: threading.Event | None = None,
                damaged_path: str = "") -> int:
    """The live CaptureWorker on a file source, never dropping a frame; flushes before it returns.
    ``damaged_path``: where to write the frames whose image could not be read (JSON list)."""
    from cagecap.acquire.worker_process import build_worker, make_detector

    worker = build_worker(spec, ctx, detector_factory=(lambda cam: None) if use_blobs else make_detector)
    source = worker.source
    worker.source = _Backpressure(source, worker.frames_q)  # type: ignore[assignment]
    try:
        code = worker.run(stop)
        if worker.push is not None:
            worker.push.close(linger=30_000)  # deliver every packet before the worker ends
        if damaged_path:
            Path(damaged_path).write_text(json.dumps(getattr(source, "unreadable", [])))
        return code
    finally:
        worker.close()
        source.close()


def _worker_main(spec: Any, use_blobs: bool, damaged_path: str = "") -> int:
    """One replay worker process (images to decode and detect: a core each is worth its start-up)."""
    ctx = zmq.Context()
    try:
        return _run_worker(spec, ctx, use_blobs, damaged_path=damaged_path)
    finally:
        ctx.term()


class _ThreadWorker:
    """A replay worker as a thread of the replaying process, for ``--blobs``: nothing to decode or
    detect, so the seconds a spawned interpreter takes to import numpy, OpenCV and cagecap would be
    most of the replay.  The same worker, socket and wire as a process; the interface of
    multiprocessing.Process that replay uses."""

    def __init__(self, spec: Any, ctx: zmq.Context, name: str, damaged_path: str = ""):
        self.exitcode: int | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._main, args=(spec, ctx, damaged_path), name=name, daemon=True)

    def _main(self, spec: Any, ctx: zmq.Context, damaged_path: str) -> None:
        self.exitcode = 1  # until it returns
        self.exitcode = _run_worker(spec, ctx, True, self._stop, damaged_path)

    def start(self) -> None:
        self._thread.start()

    def is_alive(self) -> bool:
        return self._thread.is_alive()

    def join(self, timeout: float | None = None) -> None:
        self._thread.join(timeout)

    def terminate(self) -> None:
        self._stop.set()


def _blobs_view(reader: SessionReader, folder: Path) -> Path:
    """A session folder with frames.csv + blobs.csv of every camera (symlinks) and no images."""
    folder.mkdir(parents=True)
    for name in ("session.json", reader.meta.get("rig", "rig.yaml")):
        shutil.copy(reader.path / name, folder / name)
    for cam in reader.camera_ids:
        src = reader.path / cam
        if not (src / "blobs.csv").is_file():
            raise SessionError(f"{src}: no blobs.csv; replay without --blobs to detect from the images")
        (folder / cam).mkdir()
        for name in ("frames.csv", "blobs.csv"):
            os.symlink((src / name).resolve(), folder / cam / name)
    return folder


def replay_rig(reader: SessionReader, source_session: Path) -> Rig:
    """The session's rig with every camera a fast file source of ``source_session``."""
    rig = reader.rig
    cams = []
    for cam in rig.cameras:
        if cam.id not in reader.camera_ids:
            continue
        cams.append(replace(cam, backend="file",
                            source={"session": str(source_session.resolve()), "camera": cam.id, "pace": "fast"}))
    # hardware sync: a worker numbers frames as recorded (a software trigger master is not involved)
    return replace(rig.with_cameras(cams), sync=replace(rig.sync, mode="hardware"), network={})


def replay(session: str | Path, out: str | Path, use_blobs: bool = False,
           overrides: Mapping[str, Any] | None = None, progress: bool = True,
           model: str | None = None, workers: str = "auto") -> dict[str, Any]:
    """Replay ``session`` into ``out`` (markers.csv, markers.c3d, report.json); returns the report.

    ``workers``: ``processes`` (one spawned worker process per camera), ``threads`` (worker threads
    in this process), ``feeder`` (``use_blobs`` only: one thread sends every camera's recorded blobs,
    one BlobSet per frame, track.feeder) or ``auto`` (the feeder with ``use_blobs``, where there is no
    per-frame work to spread over cores, else processes).  Every mode gives the same outputs."""
    from cagecap.acquire.worker_process import WorkerSpec

    t_call = time.monotonic_ns()
    reader = SessionReader(session)
    out = Path(out)
    if not use_blobs:
        for cam in reader.camera_ids:
            if not reader.camera(cam).has_images:
                raise SessionError(f"{reader.path / cam}: no images recorded; use --blobs to replay the blobs")
    mode = ("feeder" if use_blobs else "processes") if workers == "auto" else workers
    if mode not in WORKER_MODES or (mode == "feeder" and not use_blobs):
        raise ConfigError(f"replay workers: expected one of {', '.join(WORKER_MODES)} "
                          f"(feeder with --blobs only), got {workers!r}")
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="cagecap-replay-") as tmp:
        feeder = None
        if mode == "feeder":  # first: it imports and parses on the other core while this process sets up
            feeder = BlobFeeder(reader, reader.camera_ids, Path(tmp) / "feeder.json")
            feeder.start()
        source = _blobs_view(reader, Path(tmp) / "session") if use_blobs and mode != "feeder" else reader.path
        rig_path = Path(tmp) / "replay-rig.yaml"
        save_rig(replay_rig(reader, source), rig_path, header="written by cagecap replay")
        # no PUB: its random port is told to no one, so every frame published would be work for nobody
        spec = TrackerSpec(rig_path=str(rig_path), blobs_endpoint="tcp://127.0.0.1:*", frames_endpoint="",
                           stats_endpoint="tcp://127.0.0.1:*", out=str(out), overrides=dict(overrides or {}),
                           session=str(reader.path), rcv_hwm=0, model=model)
        ctx = zmq.Context()
        procs: list[Any] = [] if feeder is None else [feeder] * len(reader.camera_ids)  # every camera's worker
        restore = _interrupt_on_sigterm()
        try:
            with TrackerService(spec, ctx) as svc:
                bar = _progress(svc.n_expected or 0, progress)
                if bar is not None:
                    svc.on_frame = lambda _f: bar.update(1)
                spawn = mp.get_context("spawn")
                in_process = mode == "threads"
                first_frame: list[int] = []  # monotonic ns of the first frame tracked
                svc.on_frame = _chain(svc.on_frame, lambda: None if first_frame else
                                      first_frame.append(time.monotonic_ns()))
                if feeder is not None:
                    svc.on_frame = _chain(svc.on_frame, feeder.consumed)
                    feeder.connect(svc.blobs_endpoint)
                for cam in ([] if feeder is not None else reader.camera_ids):
                    ws = WorkerSpec(rig_path=str(rig_path), camera_id=cam, blobs_endpoint=svc.blobs_endpoint,
                                    stats_endpoint=svc.stats_endpoint, control_bind="", send_hwm=0,
                                    heartbeat_s=0.2, queue_frames=16)
                    name, dpath = f"replay-{cam}", str(Path(tmp) / f"damaged-{cam}.json")
                    p: Any = (_ThreadWorker(ws, ctx, name, dpath) if in_process else
                              spawn.Process(target=_worker_main, args=(ws, use_blobs, dpath), name=name, daemon=True))
                    p.start()
                    procs.append(p)
                t0 = time.monotonic()
                svc.run(done=lambda: all(not p.is_alive() for p in procs))
                wall = time.monotonic() - t0
                if feeder is not None:  # its per-camera counts (its result file) instead of heartbeats
                    feeder.join(10)
                    svc.worker_stats.update(feeder.stats())
                # throughput from the first packet on (worker start-up is not replay speed)
                end_ns = time.monotonic_ns()
                span = (end_ns - svc.first_packet_mono) / 1e9 if svc.first_packet_mono else wall
                for p in procs:
                    p.join(10)
                if bar is not None:
                    bar.close()
                realtime = (svc.frames_done / float(reader.fps)) / max(span, 1e-9)
                # from the first frame tracked on (the kernels' load, which a long take waits for before
                # it, is start-up: first_frame_s): the pipeline's own pace
                tracking = (end_ns - first_frame[0]) / 1e9 if first_frame else None
                startup = (svc.first_packet_mono - t_call) / 1e9 if svc.first_packet_mono else None
                svc.extra_report["replay"] = {"wall_s": round(wall, 3), "streaming_s": round(span, 3),
                                              "startup_s": None if startup is None else round(startup, 3),
                                              # the first frame may wait for the tracker's kernels (>= 500 frames)
                                              "first_frame_s": (round((first_frame[0] - t_call) / 1e9, 3)
                                                                if first_frame else None),
                                              "use_blobs": use_blobs,
                                              "workers": mode,
                                              "realtime_factor": round(realtime, 3),
                                              "tracking_s": None if tracking is None else round(tracking, 3),
                                              "tracking_realtime_factor": (
                                                  None if not tracking or svc.frames_done < 2 else
                                                  round((svc.frames_done - 1) / float(reader.fps) / tracking, 3)),
                                              "worker_exit_codes": {c: p.exitcode for c, p in
                                                                    zip(reader.camera_ids, procs)}}
                svc.extra_report.update(_damage(reader, Path(tmp), procs))
                report = svc.report()
        finally:
            for p in procs:
                if p.is_alive():
                    p.terminate()
                    p.join(5)
            ctx.destroy(linger=0)
            restore()
    return report


def _damage(reader: SessionReader, tmp: Path, procs: list[Any]) -> dict[str, Any]:
    """report.json ``damaged`` (per camera the frames skipped as unreadable: frame, file and error, or a
    worker that failed) and ``unreadable`` (per camera the count, a drop cause of the replay)."""
    damaged: dict[str, list[dict]] = {}
    for cam, p in zip(reader.camera_ids, procs):
        path = tmp / f"damaged-{cam}.json"
        rows = json.loads(path.read_text()) if path.is_file() else []
        if p.exitcode not in (0, None) and not rows:
            why = f": {p.error}" if getattr(p, "error", "") else ""
            rows = [{"frame": None, "error": f"replay worker exited with code {p.exitcode}{why}"}]
        if rows:
            damaged[cam] = rows
    return {"damaged": damaged,
            "unreadable": {c: sum(r["frame"] is not None for r in damaged.get(c, [])) for c in reader.camera_ids}}


def _chain(first: Any, then: Any) -> Any:
    """A per-frame callback calling ``first`` (when there is one) and then ``then``."""
    if first is None:
        return lambda _f: then()
    return lambda f: (first(f), then())


def _interrupt_on_sigterm() -> Any:
    """SIGTERM (e.g. the server cancelling a replay job) ends the replay like Ctrl-C: workers are stopped."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def handler(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, handler)
    return lambda: signal.signal(signal.SIGTERM, old)


def _progress(total: int, enabled: bool) -> Any:
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, unit="frame", desc="replay", leave=False)
