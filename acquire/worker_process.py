"""The capture worker as a process: its spec, building it from the rig, and the entry point.

``run_worker(spec)`` is the process entry point (multiprocessing target or ``cagecap worker``):
it builds a :class:`CaptureWorker` from a :class:`WorkerSpec` with ``build_worker`` (the camera
source, the detector, the recorder, the CURVE keys of the rig) and runs it until SIGTERM/SIGINT,
a shutdown command, ``seconds`` or the end of the source.

Not here: the camera loop itself (:mod:`cagecap.acquire.worker`).
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import zmq
from cagecap.acquire.backends import open_source
from cagecap.acquire.host_sender import HostSender
from cagecap.acquire.worker import RECORD_COLUMNS, CaptureWorker, DetectorLike
from cagecap.core.curve import require_keys, rig_keys
from cagecap.core.errors import AcquisitionError
from cagecap.core.rig import CameraConfig, Rig, load_rig
from cagecap.core.session import DEFAULT_STORE, CameraRecorder


@dataclass(frozen=True)
class RecordSpec:
    """Record this camera into ``session/<camera>/`` (the session folder must already exist)."""

    session: str
    images: bool = True
    blobs: bool = True
    flush_every: int = 1
    store: str = DEFAULT_STORE  # core.session.STORES; a resumed camera folder keeps its own


@dataclass(frozen=True)
class WorkerSpec:
    """Everything one worker process needs; picklable, so it can be a multiprocessing argument."""

    rig_path: str
    camera_id: str
    blobs_endpoint: str | None = None      # PUSH connects here (the tracker's PULL binds)
    stats_endpoint: str | None = None      # PUB connects here (the server's SUB binds)
    control_bind: str = "tcp://127.0.0.1:0"  # REP binds here; the bound address is in every heartbeat
    trigger_endpoint: str | None = None    # software sync: the trigger master's PUB (default: rig's)
    record: RecordSpec | None = None
    seconds: float | None = None           # stop after this long (None = until told)
    max_frames: int | None = None
    heartbeat_s: float = 0.5
    queue_frames: int = 8                  # frames between capture and detection
    send_hwm: int = 1000                   # packets ZeroMQ may hold before NOBLOCK sends fail
    start_acquiring: bool = True
    sync_mode: str | None = None           # override the rig's sync.mode
    exit_with_parent: bool = False         # stop when the supervising process dies (even by SIGKILL)
    freerun_epoch_ns: int | None = None    # free run: number frames by host time slot from this instant
    keys: str | None = None                # CURVE key folder (default: the rig's network.keys)


def _watch_parent(stop: threading.Event) -> None:
    parent = os.getppid()

    def watch() -> None:
        while not stop.wait(0.5):
            if os.getppid() != parent:  # re-parented: the supervisor is gone
                stop.set()

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def make_detector(camera: CameraConfig) -> DetectorLike:
    """The detection helper's Detector for this camera (detect/)."""
    try:
        from cagecap.detect import Detector
    except ImportError as exc:
        raise AcquisitionError("detect.Detector is not available in this installation") from exc
    return Detector.from_camera(camera)


def build_worker(spec: WorkerSpec, ctx: zmq.Context, rig: Rig | None = None,
                 detector_factory: Callable[[CameraConfig], DetectorLike | None] = make_detector,
                 sender: HostSender | None = None) -> CaptureWorker:
    """The spec's camera loop; with ``sender`` (a process serving several cameras) its packets go
    through that HostSender, one BlobSet per frame for all of them, instead of its own PUSH socket."""
    rig = rig or load_rig(spec.rig_path)
    if spec.sync_mode and spec.sync_mode != rig.sync.mode:
        rig = replace(rig, sync=replace(rig.sync, mode=spec.sync_mode))
    cam = rig.camera(spec.camera_id)
    base = Path(spec.rig_path).parent if spec.rig_path else None
    source = open_source(rig, cam, base_dir=base)
    recorder = None
    try:
        detector = detector_factory(cam)
        if spec.record is not None:
            recorder = CameraRecorder(Path(spec.record.session) / cam.id, RECORD_COLUMNS,
                                      write_images=spec.record.images, write_blobs=spec.record.blobs,
                                      flush_every=spec.record.flush_every, store=spec.record.store,
                                      fps=float(cam.fps or rig.fps))
        trig = spec.trigger_endpoint or (rig.sync.trigger_endpoint if rig.sync.mode == "software" else None)
        keys = rig_keys(rig.network, rig.source_path, spec.keys)
        for what, ep in (("blobs", spec.blobs_endpoint), ("stats", spec.stats_endpoint), ("trigger", trig)):
            if ep:
                require_keys(ep, keys, f"worker {cam.id}: {what} socket", "connect to")
        return CaptureWorker(cam, source, detector, sync_mode=rig.sync.mode, fps=float(cam.fps or rig.fps), ctx=ctx,
                             blobs_endpoint=spec.blobs_endpoint, stats_endpoint=spec.stats_endpoint,
                             control_bind=spec.control_bind, trigger_endpoint=trig, recorder=recorder,
                             record_images=spec.record.images if spec.record else False, seconds=spec.seconds,
                             max_frames=spec.max_frames, heartbeat_s=spec.heartbeat_s,
                             queue_frames=spec.queue_frames, send_hwm=spec.send_hwm,
                             start_acquiring=spec.start_acquiring, freerun_epoch_ns=spec.freerun_epoch_ns,
                             keys=keys, sender=sender)
    except BaseException:
        if recorder is not None:
            recorder.close()
        source.close()
        raise


def run_worker(spec: WorkerSpec) -> int:
    """Process entry point: run one camera until told to stop (SIGTERM/SIGINT, shutdown, seconds)."""
    stop = threading.Event()
    ctx = zmq.Context()
    try:
        with build_worker(spec, ctx) as worker:  # closes the sockets, the recording and the source
            for note in worker.source.notes:  # e.g. "the device has no ExposureTime node": say it at start
                print(f"cagecap worker {spec.camera_id}: note: {note}", file=sys.stderr, flush=True)
            if spec.exit_with_parent:
                _watch_parent(stop)
            if threading.current_thread() is threading.main_thread():
                for sig in (signal.SIGTERM, signal.SIGINT):  # after the camera opened: harvesters replaces SIGINT
                    signal.signal(sig, lambda *_: stop.set())
            return worker.run(stop)
    finally:
        ctx.destroy(linger=0)


def run_host(specs: Sequence[WorkerSpec]) -> int:
    """Process entry point of a worker process serving several cameras (``cagecap worker --one-process``):
    one camera loop (thread) per spec, one HostSender, so each frame leaves the host as one BlobSet.
    A camera whose loop ends (an error) is retired and the others go on; returns the worst exit code."""
    stop = threading.Event()
    ctx = zmq.Context()
    first = specs[0]
    rig = load_rig(first.rig_path)
    endpoint = first.blobs_endpoint
    if not endpoint:
        raise AcquisitionError("worker --one-process: a blobs endpoint is needed")
    keys = rig_keys(rig.network, rig.source_path, first.keys)
    require_keys(endpoint, keys, "worker host: blobs socket", "connect to")
    codes: dict[str, int] = {}
    try:
        with HostSender(ctx, endpoint, [s.camera_id for s in specs], float(rig.fps), send_hwm=first.send_hwm,
                        keys=keys) as sender:
            workers: list[CaptureWorker] = []
            try:
                for s in specs:
                    workers.append(build_worker(replace(s, blobs_endpoint=None), ctx, rig, sender=sender))
            except BaseException:
                for w in workers:
                    w.close()
                raise
            if first.exit_with_parent:
                _watch_parent(stop)
            if threading.current_thread() is threading.main_thread():
                for sig in (signal.SIGTERM, signal.SIGINT):
                    signal.signal(sig, lambda *_: stop.set())

            def loop(w: CaptureWorker) -> None:
                codes[w.camera.id] = 3  # until it returns
                try:
                    codes[w.camera.id] = w.run(stop)
                finally:
                    sender.retire(w.camera.id)
                    w.close()

            threads = [threading.Thread(target=loop, args=(w,), name=f"camera-{w.camera.id}") for w in workers]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            sender.close(linger_ms=2000)  # deliver what the cameras sent
    finally:
        ctx.destroy(linger=0)
    return max(codes.values(), default=0)
