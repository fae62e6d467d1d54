"""Recording a take: one worker process per camera writing into one session folder.

``run_record(spec)`` writes session.json and rig.yaml (core.session), starts a worker per camera
with recording on (each writes its own ``<cam>/`` folder: its frames, blobs.csv, frames.csv
with extra columns ``device_timestamp_ns,device_frame,trigger,exposure_us``), waits until every
worker is acquiring, then drives the take: in software sync it runs the trigger master for
``seconds * fps`` numbered triggers (frame number = trigger number on every camera); in hardware
sync and free run the workers simply record for ``seconds``.  Then it shuts the workers down over
their control sockets and reports per-camera frames and drops by cause (also in SESSION/capture.json).

Images go to the camera's frame store (``job.store``, core.session): raw frames appended to
``<cam>/video.mkv`` by default (one ``writev`` per frame; a killed worker leaves every frame up to
its last frames.csv row readable, and a restarted one appends to the same file), or one PNG per
frame (``png``: small files for sparse frames, but tens of ms of encoding per 1.3 MP frame).  The
write runs in a recording thread of each worker process (docs/cameras.md for measured figures).

Processes are spawned (not forked): harvesters and ZeroMQ contexts must not cross a fork.
"""

from __future__ import annotations

import multiprocessing as mp
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import zmq
from cagecap.acquire.trigger import TriggerSpec, run_trigger
from cagecap.acquire.worker_process import RecordSpec, WorkerSpec, run_host, run_worker
from cagecap.core import wire
from cagecap.core.errors import AcquisitionError, CagecapError, SessionError
from cagecap.core.orphans import exit_with_supervisor
from cagecap.core.recovery import reserve_capture_report, write_capture_report
from cagecap.core.rig import load_rig, save_rig
from cagecap.core.session import DEFAULT_STORE, SessionWriter


@dataclass(frozen=True)
class RecordJob:
    rig_path: str
    out: str
    seconds: float
    cameras: tuple[str, ...] = ()      # () = every camera of the rig
    images: bool = True
    blobs: bool = True
    blobs_endpoint: str | None = None  # also stream blob packets (e.g. to a live tracker)
    sync_mode: str | None = None       # override the rig's sync.mode
    startup_timeout_s: float = 60.0
    overwrite: bool = False
    store: str = DEFAULT_STORE         # frame store (core.session.STORES): video.mkv or PNGs


@dataclass
class CameraResult:
    camera_id: str
    frames: int = 0
    drops: dict[str, int] = field(default_factory=dict)
    exit_code: int | None = None
    error: str = ""
    account: dict[str, Any] = field(default_factory=dict)  # capture.json's: triggered, recorded, drops by cause


def worker_main(spec: WorkerSpec) -> None:
    """multiprocessing target: run_worker with the CLI's error handling (exit 2 on a user error)."""
    _exit_with(lambda: run_worker(spec), spec.camera_id)


def host_main(specs: list[WorkerSpec]) -> None:
    """multiprocessing target of a worker process serving several cameras (run_host), as worker_main."""
    _exit_with(lambda: run_host(specs), ",".join(s.camera_id for s in specs))


def _exit_with(run: Callable[[], int], cameras: str) -> None:
    exit_with_supervisor()  # under `cagecap serve`: stop with the server, not only after the worker above
    try:
        code = run()
    except CagecapError as exc:
        print(f"cagecap worker {cameras}: error: {exc}", file=sys.stderr, flush=True)
        code = 2
    sys.exit(code)


def spawn_host(specs: list[WorkerSpec]) -> Any:
    """One spawned process serving every camera of ``specs`` (one BlobSet per frame; daemonic)."""
    p = mp.get_context("spawn").Process(target=host_main, args=([replace(s, exit_with_parent=True) for s in specs],),
                                        name="cagecap-worker-host", daemon=True)
    p.start()
    return p


def spawn_workers(specs: list[WorkerSpec]) -> list[Any]:
    """One spawned process per camera (daemonic: they die with the parent)."""
    ctx = mp.get_context("spawn")
    procs = []
    for spec in specs:
        spec = replace(spec, exit_with_parent=True)
        p = ctx.Process(target=worker_main, args=(spec,), name=f"cagecap-worker-{spec.camera_id}", daemon=True)
        p.start()
        procs.append(p)
    return procs


def stop_processes(procs: list[Any], timeout_s: float = 10.0) -> None:
    """Wait for exit, then SIGTERM, then SIGKILL, only our own children."""
    deadline = time.monotonic() + timeout_s
    for p in procs:
        p.join(max(0.0, deadline - time.monotonic()))
    for p in procs:
        if p.is_alive():
            p.terminate()
            p.join(3.0)
        if p.is_alive():
            p.kill()
            p.join(1.0)


def run_record(job: RecordJob, on_event: Any = None) -> dict[str, CameraResult]:
    """Record a take into ``job.out``; returns per-camera results; raises on a failed camera."""
    rig = load_rig(job.rig_path)
    if job.sync_mode:
        rig = replace(rig, sync=replace(rig.sync, mode=job.sync_mode))
    cams = list(job.cameras) or rig.camera_ids
    for c in cams:
        rig.camera(c)
    say = on_event or (lambda msg: None)
    out = Path(job.out)
    SessionWriter(out, rig, cams, write_images=job.images, write_blobs=job.blobs, overwrite=job.overwrite,
                  store=job.store).close()
    reserve_capture_report(out, rig.sync.mode, cams, "cagecap record")
    rig_file = out / "rig.yaml"  # the workers read the rig as recorded (with any override applied)
    save_rig(rig, rig_file)
    ctx = zmq.Context()
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    sub.setsockopt(zmq.SUBSCRIBE, b"stats")
    stats_ep = _bind_random(sub)
    trig_ep = ""
    stop, go = threading.Event(), threading.Event()
    trig_thread: threading.Thread | None = None
    n_trig = max(1, int(round(job.seconds * rig.fps)))
    if rig.sync.mode == "software":
        # the master binds a random port now and starts sending once every worker is armed
        bound: list[str] = []
        ready = threading.Event()

        def on_bound(endpoint: str) -> None:
            bound.append(endpoint)
            ready.set()

        trig_thread = threading.Thread(
            target=run_trigger, args=(TriggerSpec("tcp://127.0.0.1:*", rig.fps, count=n_trig, start_delay_s=0.3),
                                      stop),
            kwargs={"on_bound": on_bound, "go": go}, daemon=True)
        trig_thread.start()
        if not ready.wait(5.0):
            raise AcquisitionError("the trigger master could not bind a loopback port")
        trig_ep = bound[0]
    record = RecordSpec(str(out), images=job.images, blobs=job.blobs, store=job.store)
    # free run: frame numbers are host time slots counted from one shared instant (shared across cameras)
    epoch = time.time_ns() if rig.sync.mode == "freerun" else None
    specs = [WorkerSpec(rig_path=str(rig_file), camera_id=c, blobs_endpoint=job.blobs_endpoint,
                        stats_endpoint=stats_ep, trigger_endpoint=trig_ep or None, record=record,
                        freerun_epoch_ns=epoch) for c in cams]
    results = {c: CameraResult(c) for c in cams}
    procs = spawn_workers(specs)
    latest: dict[str, wire.WorkerStats] = {}
    decode = wire.SafeDecoder()
    try:
        say(f"starting {len(cams)} worker(s): {', '.join(cams)}")
        _wait_running(sub, decode, latest, cams, procs, job.startup_timeout_s)
        say(f"recording {job.seconds:g} s at {rig.fps:g} Hz ({rig.sync.mode} sync) into {out}")
        if trig_thread is not None:
            go.set()
            while trig_thread.is_alive():
                _drain(sub, decode, latest, 0.1)
                _check_alive(procs, latest)
            _drain(sub, decode, latest, 3.0 / rig.fps + 0.3)  # let the last frames through
        else:
            if rig.sync.mode == "hardware":
                say("every camera is armed (TriggerMode=On): start the sync generator now")
            t_end = time.monotonic() + job.seconds
            while time.monotonic() < t_end:
                _drain(sub, decode, latest, 0.1)
                _check_alive(procs, latest)
        for c in cams:
            if c in latest and latest[c].control_endpoint:
                _shutdown(ctx, latest[c].control_endpoint)
        deadline = time.monotonic() + 15.0
        while any(p.is_alive() for p in procs) and time.monotonic() < deadline:
            _drain(sub, decode, latest, 0.1)
    finally:
        stop.set()
        stop_processes(procs, 5.0)
        _drain(sub, decode, latest, 0.05)
        sub.close(0)
        ctx.destroy(linger=0)
    for c, p in zip(cams, procs):
        r = results[c]
        r.exit_code = p.exitcode
        if c in latest:
            r.frames, r.drops = latest[c].frames, dict(latest[c].drops)
            r.error = latest[c].error or latest[c].recording_error
            if trig_thread is not None and r.frames + sum(r.drops.values()) < n_trig:
                # triggers the worker never heard of, after its last received one: lost on the network
                r.drops["network"] = r.drops.get("network", 0) + n_trig - r.frames - sum(r.drops.values())
    _write_capture_report(out, rig.sync.mode, n_trig if trig_thread is not None else None, results, latest)
    failed = [r for r in results.values() if r.exit_code not in (0,) or r.error]
    if failed:
        lines = [f"{r.camera_id}: exit {r.exit_code}; {r.error or 'see its messages above'}" for r in failed]
        err = SessionError if any("disk full" in r.error for r in failed) else AcquisitionError
        raise err(f"recording into {out} failed for {len(failed)} camera(s) (what was written is kept):\n  "
                  + "\n  ".join(lines))
    return results


def _write_capture_report(out: Path, sync_mode: str, triggers: int | None, results: dict[str, CameraResult],
                          latest: dict[str, wire.WorkerStats]) -> None:
    """SESSION/capture.json (core.recovery): per camera triggered, recorded, drops by cause from the
    session folder itself, next to what each worker said (frames, drops, exit code, error).

    Not part of the fixed session format (readers ignore it); written also when a camera failed.
    """
    workers = {c: {"frames": r.frames, "stream_drops": r.drops, "exit_code": r.exit_code, "error": r.error}
               for c, r in results.items()}
    problems = {c: s.recording_error for c, s in latest.items() if s.recording_error}
    try:
        report = write_capture_report(out, sync_mode, list(results), workers, problems, "cagecap record",
                                      first=0 if triggers else None, last=triggers - 1 if triggers else None)
    except (OSError, CagecapError) as exc:  # a full disk must not hide the recording's own error
        print(f"cagecap record: cannot write {out / 'capture.json'}: {exc}", file=sys.stderr)
        return
    for c, r in results.items():
        r.account = dict(report["cameras"][c])


def _bind_random(sock: zmq.Socket) -> str:
    port = sock.bind_to_random_port("tcp://127.0.0.1")
    return f"tcp://127.0.0.1:{port}"


def _drain(sub: zmq.Socket, decode: wire.SafeDecoder, latest: dict[str, wire.WorkerStats], wait_s: float) -> None:
    deadline = time.monotonic() + wait_s
    while True:
        left = deadline - time.monotonic()
        if left <= 0 or not sub.poll(max(1, int(left * 1000))):
            return
        msg = decode(sub.recv_multipart())
        if isinstance(msg, wire.WorkerStats):
            prev = latest.get(msg.camera_id)
            if prev is None or msg.seq > prev.seq or msg.pid != prev.pid:
                latest[msg.camera_id] = msg


def _check_alive(procs: list[Any], latest: dict[str, wire.WorkerStats]) -> None:
    for p in procs:
        if not p.is_alive() and p.exitcode != 0:
            cam = p.name.removeprefix("cagecap-worker-")
            err = latest[cam].error if cam in latest else ""
            raise AcquisitionError(f"worker for camera {cam} exited with code {p.exitcode}: {err or 'see above'}")


def _wait_running(sub: zmq.Socket, decode: wire.SafeDecoder, latest: dict[str, wire.WorkerStats],
                  cams: list[str], procs: list[Any], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        _drain(sub, decode, latest, 0.1)
        _check_alive(procs, latest)
        if all(c in latest and latest[c].state == wire.WorkerState.RUNNING for c in cams):
            return
    missing = [c for c in cams if c not in latest or latest[c].state != wire.WorkerState.RUNNING]
    raise AcquisitionError(f"camera(s) {', '.join(missing)} did not start within {timeout_s:g} s")


def _shutdown(ctx: zmq.Context, endpoint: str, timeout_ms: int = 2000) -> bool:
    req = ctx.socket(zmq.REQ)
    req.setsockopt(zmq.LINGER, 0)
    try:
        req.connect(endpoint)
        req.send_multipart(wire.encode(wire.Control("shutdown", request_id=1)))
        if req.poll(timeout_ms):
            req.recv_multipart()
            return True
        return False
    finally:
        req.close(0)


def summary(results: dict[str, CameraResult]) -> str:
    """One line per camera: frames and drops by cause."""
    lines = []
    for r in results.values():
        drops = ", ".join(f"{k} {v}" for k, v in r.drops.items() if v) or "none"
        lines.append(f"  {r.camera_id}: {r.frames} frames, drops: {drops}")
    return "\n".join(lines)
