"""The capture worker: one camera, one process -- capture, number, detect, send, record, report.

Threads inside the process (the camera loop never waits for the network or the disk):

- capture: ``source.read`` -> numbering (acquire/trigger.py) -> a bounded frame queue; when the
  queue is full the frame is dropped as a ``detect`` overrun (the worker is too slow);
- trigger listener (software sync only): fires the camera or records trigger arrivals;
- main: detection, one :class:`wire.BlobPacket` per frame on a PUSH socket with NOBLOCK
  (``zmq.Again`` = ``network`` drop), optional recording, previews and control on a REP socket,
  and a :class:`wire.WorkerStats` heartbeat on PUB every ``heartbeat_s``.

:class:`CaptureWorker` is the loop with its parts injected (tests use it directly).  Not here: the
worker as a process -- its spec, building it from the rig and the entry point ``run_worker`` are in
:mod:`cagecap.acquire.worker_process`.
"""

from __future__ import annotations

import math
import os
import queue
import socket
import sys
import threading
import time
from collections.abc import Mapping
from typing import Any, Protocol

import numpy as np
import zmq
from cagecap.acquire.backends.base import CameraSource, CapturedFrame, storable
from cagecap.acquire.drops import DropCounter, Window
from cagecap.acquire.frame_writer import AsyncRecorder
from cagecap.acquire.host_sender import HostSender
from cagecap.acquire.trigger import EmulatedTriggerNumbering, SequenceNumbering, TriggeredNumbering, TriggerListener
from cagecap.core import wire
from cagecap.core.blobs import BLOB_DTYPE, empty_blobs
from cagecap.core.curve import SERVER, CurveKeys, require_keys
from cagecap.core.errors import AcquisitionError, CagecapError
from cagecap.core.lifecycle import Closing
from cagecap.core.rig import CameraConfig
from cagecap.core.session import CameraRecorder

RECORD_COLUMNS = ("device_timestamp_ns", "device_frame", "trigger", "exposure_us")


class DetectorLike(Protocol):
    def detect(self, image: np.ndarray) -> np.ndarray: ...
    def update(self, mapping: Mapping[str, Any]) -> Any: ...


class CaptureWorker(Closing):
    """One camera's loop with injected parts; ``run(stop)`` returns an exit code (0 ok, 3 error).

    The worker owns ``source``: ``close()`` (or leaving a ``with`` block) closes the sockets, the
    recording and the source.  ``state`` is a :class:`wire.WorkerState`; heartbeats carry its value.
    """

    def __init__(self, camera: CameraConfig, source: CameraSource, detector: DetectorLike | None, *,
                 sync_mode: str, fps: float, ctx: zmq.Context, blobs_endpoint: str | None = None,
                 stats_endpoint: str | None = None, control_bind: str | None = None,
                 trigger_endpoint: str | None = None, recorder: CameraRecorder | None = None,
                 record_images: bool = True, seconds: float | None = None, max_frames: int | None = None,
                 heartbeat_s: float = 0.5, queue_frames: int = 8, send_hwm: int = 1000,
                 start_acquiring: bool = True, freerun_epoch_ns: int | None = None,
                 keys: CurveKeys | None = None, sender: HostSender | None = None):
        # the arguments kept as attributes: one repeated shape (duplicates lists it), plain assignments
        self.camera = camera
        self.keys = keys
        self.source = source
        self.detector = detector
        self.fps = fps
        self.ctx = ctx
        self.recorder = AsyncRecorder(recorder) if recorder is not None else None
        self.record_images = record_images
        self.seconds = seconds
        self.max_frames = max_frames
        self.heartbeat_s = heartbeat_s
        self.start_acquiring = start_acquiring
        self.sync_mode = sync_mode
        self.base_flags = wire.FLAG_REPLAY if camera.backend in ("file", "synthetic") else 0
        self.drops = DropCounter()
        self.detect_ms = Window()
        self.blob_count = Window()
        self.frames_sent = 0
        self.detect_failures = 0
        self.last_detect_error = ""
        self.frames = 0
        self.last_frame = -1
        self.state: wire.WorkerState = wire.WorkerState.STARTING
        self.error = ""
        self.recording_error = ""
        self.seq = 0
        self.frames_q: queue.Queue[CapturedFrame] = queue.Queue(maxsize=queue_frames)
        self._acquiring = threading.Event()
        self._source_lock = threading.Lock()  # start/stop never run while the capture thread is in read()
        self._detect_overruns = 0  # written by the capture thread only
        self._lost_at: dict[int, dict[str, int]] = {}  # frame -> drops by cause before it (capture thread)
        self._stop = threading.Event()
        self._latest: tuple[CapturedFrame, np.ndarray] | None = None
        self._seen = {"device": 0, "host": 0, "network_trigger": 0, "detect": 0, "network_send": 0}
        self.numbering: SequenceNumbering | TriggeredNumbering | EmulatedTriggerNumbering
        self.listener: TriggerListener | None = None
        if sync_mode == "software" and not source.capabilities.numbered and trigger_endpoint:
            self.numbering = (TriggeredNumbering() if source.capabilities.software_trigger
                              else EmulatedTriggerNumbering(fps))
            self.listener = TriggerListener(trigger_endpoint, source, self.numbering, ctx, armed=self._acquiring,
                                            keys=keys)
        else:
            self.numbering = SequenceNumbering(free_run=sync_mode == "freerun", fps=fps, epoch_ns=freerun_epoch_ns)
        # sender: the process's HostSender (one BlobSet per frame for all its cameras) instead of a PUSH
        self.sender = sender
        self.push = None if sender is not None else self._socket(zmq.PUSH, blobs_endpoint, hwm=send_hwm)
        self.pub = self._socket(zmq.PUB, stats_endpoint, hwm=100)
        self.rep: zmq.Socket | None = None
        self.control_endpoint = ""
        self.zap = None
        if control_bind:
            require_keys(control_bind, keys, f"worker {camera.id}: control socket")
            self.rep = ctx.socket(zmq.REP)
            self.rep.setsockopt(zmq.LINGER, 0)
            if keys is not None:  # only the server may send commands
                self.zap = keys.zap(ctx, only=(SERVER,))
                keys.server_socket(self.rep)
            self.rep.bind(control_bind)
            self.control_endpoint = _advertised(self.rep.getsockopt_string(zmq.LAST_ENDPOINT))

    def _socket(self, kind: int, endpoint: str | None, hwm: int) -> zmq.Socket | None:
        if not endpoint:
            return None
        s = self.ctx.socket(kind)
        s.setsockopt(zmq.LINGER, 0)
        s.setsockopt(zmq.SNDHWM, hwm)
        if self.keys is not None:
            self.keys.client_socket(s)
        s.connect(endpoint)
        return s

    # -- capture thread --------------------------------------------------------------------------
    def _capture(self) -> None:
        while not self._stop.is_set():
            if not self._acquiring.is_set():
                self._acquiring.wait(0.05)
                continue
            try:
                with self._source_lock:
                    f = self.source.read(0.1) if self._acquiring.is_set() else None
            except CagecapError as exc:
                self.error = str(exc)
                self._stop.set()
                return
            except Exception as exc:  # a backend bug must end the worker visibly, not leave it idle
                self.error = f"camera {self.camera.id}: capture failed: {type(exc).__name__}: {exc}"
                self._stop.set()
                return
            if f is None:
                continue
            f = self.numbering.number(f)
            if f is None:
                continue
            # what was lost before this frame, as it is numbered (later losses are not its gap's)
            self._lost_at[f.frame_number] = self._lost_before()
            try:
                self.frames_q.put_nowait(f)
            except queue.Full:
                self._lost_at.pop(f.frame_number, None)
                self._detect_overruns += 1

    # -- main thread -----------------------------------------------------------------------------
    def run(self, stop: threading.Event | None = None) -> int:
        """Acquire until stop/seconds/max_frames/end of source; returns 0, or 3 after an error."""
        external = stop or threading.Event()
        cap = threading.Thread(target=self._capture, name=f"capture-{self.camera.id}", daemon=True)
        if self.listener is not None:
            self.listener.start()
        if self.start_acquiring:
            self._start_acquisition()
        else:
            self.state = wire.WorkerState.STOPPED
        cap.start()
        t_end = None if self.seconds is None else time.monotonic() + self.seconds
        next_beat = 0.0
        try:
            while not (external.is_set() or self._stop.is_set()):
                now = time.monotonic()
                if now >= next_beat:
                    self._heartbeat()
                    next_beat = now + self.heartbeat_s
                if t_end is not None and now >= t_end:
                    break
                if self.max_frames is not None and self.frames >= self.max_frames:
                    break
                if getattr(self.source, "finished", False) and self.frames_q.empty():
                    break
                self._serve_control()
                try:
                    f = self.frames_q.get(timeout=0.02)
                except queue.Empty:
                    self._account()
                    continue
                self._process(f)
        finally:
            self._stop.set()
            cap.join(2.0)
            if self.listener is not None:
                self.listener.stop()
            self._stop_acquisition()
            while not self.frames_q.empty() and (self.max_frames is None or self.frames < self.max_frames):
                self._process(self.frames_q.get_nowait())  # frames already captured are still sent
            self.numbering.flush()
            if self.sender is not None:
                self.sender.retire(self.camera.id)  # the host's other cameras no longer wait for this one
            self._account()
            if self.recorder is not None:
                self.recorder.close()  # writes what is queued
                if self.recorder.error:
                    self._recording_failed()
                self.recorder = None
            if self.state != wire.WorkerState.ERROR:
                self.state = wire.WorkerState.ERROR if self.error else wire.WorkerState.STOPPED
            self._heartbeat()
        return 3 if self.error else 0

    def _start_acquisition(self) -> None:
        with self._source_lock:
            self.source.start()
            self._acquiring.set()
        self.state = wire.WorkerState.RUNNING

    def _stop_acquisition(self) -> None:
        if self._acquiring.is_set():
            self._acquiring.clear()
            # a read() honours its 0.1 s timeout; never hang here if a backend does not
            locked = self._source_lock.acquire(timeout=5.0)
            try:
                self.source.stop()
            finally:
                if locked:
                    self._source_lock.release()

    def _account(self) -> None:
        """Fold counters written by other threads and the source into the drop counter."""
        now = time.monotonic_ns()
        for cause, value in (("device", self.numbering.device_lost), ("host", self.source.host_drops),
                             ("detect", self._detect_overruns),
                             ("network_trigger", self.listener.missed if self.listener else 0),
                             ("network_send", self.sender.dropped[self.camera.id] if self.sender else 0)):
            delta = value - self._seen[cause]
            if delta > 0:
                self._seen[cause] = value
                self.drops.drop("network" if cause.startswith("network") else cause, delta, now)
        if self.sender is not None:
            self.frames_sent = self.sender.sent[self.camera.id]

    def _process(self, f: CapturedFrame) -> None:
        lost = self._lost_at.pop(f.frame_number, None)
        flags = self.base_flags | self.numbering.flags | (wire.FLAG_GAP_BEFORE if f.lost_before else 0)
        t0 = time.perf_counter_ns()
        if f.image.size == 0 or self.detector is None:
            blobs = f.blobs if f.blobs is not None else empty_blobs()
        else:
            try:
                blobs = self.detector.detect(f.image)
            except CagecapError as exc:  # one bad frame is flagged and counted, the worker goes on
                blobs = empty_blobs()
                flags |= wire.FLAG_DETECT_FAILED
                self.detect_failures += 1
                self.last_detect_error = f"frame {f.frame_number}: {exc}"
        detect_us = (time.perf_counter_ns() - t0) / 1000.0
        if getattr(self.detector, "last_tighten_steps", 0):  # more than max_markers were found
            flags |= wire.FLAG_BLOBS_TRUNCATED
        if blobs.dtype != BLOB_DTYPE:
            raise AcquisitionError(f"camera {self.camera.id}: detector returned {blobs.dtype}, not BLOB_DTYPE")
        self.frames += 1
        self.last_frame = f.frame_number
        self.drops.frame()
        self.detect_ms.add(detect_us / 1000.0)
        self.blob_count.add(blobs.size)
        self._account()
        self._latest = (f, blobs)
        if self.sender is not None:  # the host's one set per frame (acquire.host_sender)
            self.sender.submit(wire.BlobPacket(self.camera.id, f.frame_number, f.trigger, f.device_timestamp_ns,
                                               f.host_timestamp_ns, f.exposure_us, detect_us, flags, blobs))
        elif self.push is not None:
            pkt = wire.BlobPacket(camera_id=self.camera.id, frame=f.frame_number, trigger=f.trigger,
                                  device_timestamp_ns=f.device_timestamp_ns, host_timestamp_ns=f.host_timestamp_ns,
                                  exposure_us=f.exposure_us, detect_us=detect_us, flags=flags, blobs=blobs,
                                  sent_ns=time.time_ns())
            try:
                self.push.send_multipart(wire.encode(pkt), flags=zmq.NOBLOCK, copy=False)
                self.frames_sent += 1
            except zmq.Again:
                self.drops.drop("network")
        if self.recorder is not None:
            image = storable(f.image, self.camera.pixel_format) if self.record_images and f.image.size else None
            ok = self.recorder.write(f.frame_number, f.host_timestamp_ns, image, blobs,
                                     (f.device_timestamp_ns, f.device_frame_id, f.trigger, f.exposure_us),
                                     lost or self._lost_before())
            if not ok:
                self._recording_failed()

    def _lost_before(self) -> dict[str, int]:
        """Frames that never reached the recorder, by cause, so far (the recording names its gaps with them)."""
        return {"device": self.numbering.device_lost, "host": self.source.host_drops,
                "detect": self._detect_overruns, "network": self.listener.missed if self.listener else 0}

    def _recording_failed(self) -> None:
        """A full disk (or any write error) ends the recording, not the worker: everything before it
        is kept, blobs stream on, and the heartbeats say why (``recording_error``) -- a restart would
        only meet the same full disk."""
        if self.recorder is not None:
            self.recorder.close()
            self.recording_error = self.recorder.error or "recording stopped"
            self.recorder = None
            print(f"cagecap worker {self.camera.id}: recording stopped: {self.recording_error}; "
                  "streaming goes on", file=sys.stderr, flush=True)

    # -- control and stats -----------------------------------------------------------------------
    def _serve_control(self) -> None:
        if self.rep is None:
            return
        try:
            frames = self.rep.recv_multipart(zmq.NOBLOCK)
        except zmq.Again:
            return
        decoder = wire.SafeDecoder()
        msg = decoder(frames)
        reply: wire.Message
        if not isinstance(msg, wire.Control):
            reply = wire.ControlReply(request_id=-1, ok=False, message=f"not a control message: {decoder.last_error}")
        else:
            try:
                reply = self._handle(msg)
            except CagecapError as exc:
                reply = wire.ControlReply(request_id=msg.request_id, ok=False, message=str(exc))
        self.rep.send_multipart(wire.encode(reply))

    def _handle(self, msg: wire.Control) -> wire.Message:
        rid = msg.request_id
        if msg.camera_id and msg.camera_id != self.camera.id:
            return wire.ControlReply(rid, False, f"this worker runs {self.camera.id}, not {msg.camera_id}")
        if msg.command == "preview":
            return self._preview(rid, msg.params)
        if msg.command == "start":
            if not self._acquiring.is_set():
                self._start_acquisition()
            return wire.ControlReply(rid, True, "running")
        if msg.command == "stop":
            self._stop_acquisition()
            self.state = wire.WorkerState.STOPPED
            return wire.ControlReply(rid, True, "stopped")
        if msg.command == "shutdown":
            self._stop.set()
            return wire.ControlReply(rid, True, "shutting down")
        if msg.command == "configure":
            result = self.source.configure(msg.params)
            return wire.ControlReply(rid, all(v == "ok" for v in result.values()), "configure", dict(result))
        if msg.command == "set_detector":
            if self.detector is None:
                return wire.ControlReply(rid, False, "this worker has no detector")
            self.detector.update(msg.params)
            return wire.ControlReply(rid, True, "detector updated")
        return wire.ControlReply(rid, True, self.state.value, {
            "stats": self.stats()._fields(), "notes": self.source.notes, "device": self.source.describe(),
            "detect_failures": self.detect_failures, "last_detect_error": self.last_detect_error})

    def _preview(self, rid: int, params: Mapping[str, Any]) -> wire.Message:
        import cv2

        if self._latest is None or self._latest[0].image.size == 0:
            return wire.ControlReply(rid, False, "no frame yet (is the camera acquiring?)")
        f, blobs = self._latest
        img = f.image
        max_w = int(params.get("max_width", 640))
        if img.shape[1] > max_w:
            scale = max_w / img.shape[1]
            img = cv2.resize(img, (max_w, max(1, round(img.shape[0] * scale))), interpolation=cv2.INTER_AREA)
        ok, jpg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(params.get("quality", 80))])
        if not ok:
            return wire.ControlReply(rid, False, "JPEG encoding failed")
        return wire.PreviewReply(rid, self.camera.id, f.frame_number, img.shape[1], img.shape[0], jpg.tobytes(),
                                 np.ascontiguousarray(blobs))

    def stats(self) -> wire.WorkerStats:
        temp = self.source.temperature_c()
        return wire.WorkerStats(
            camera_id=self.camera.id, seq=self.seq, time_ns=time.time_ns(), state=self.state.value, frames=self.frames,
            frames_sent=self.frames_sent, last_frame=self.last_frame, fps=self.drops.fps(),
            drops=dict(self.drops.totals), drop_permille=self.drops.permille(), detect_ms=self.detect_ms.mean(),
            detect_ms_p99=self.detect_ms.p99(), blob_count=self.blob_count.mean(),
            queue_depths={"frames": self.frames_q.qsize(),
                          **({"record": self.recorder.depth} if self.recorder is not None else {})},
            temperature_c=None if temp is None or math.isnan(temp) else temp, host=socket.gethostname(),
            pid=os.getpid(), control_endpoint=self.control_endpoint, backend=self.camera.backend,
            error=self.error, notes=tuple(self.source.notes[:8]), recording_error=self.recording_error)

    def _heartbeat(self) -> None:
        self.seq += 1
        if self.pub is not None:
            self.pub.send_multipart(wire.encode(self.stats()), flags=zmq.NOBLOCK)  # PUB never blocks

    def close(self) -> None:
        """Close the sockets, the recording (writing what is queued) and the camera source; idempotent."""
        for s in (self.push, self.pub, self.rep):
            if s is not None:
                s.close(0)
        if self.zap is not None:
            self.zap.close()
            self.zap = None
        if self.recorder is not None:
            self.recorder.close()
        self.source.close()  # the worker owns its source: build_worker opened it for this worker alone


def _advertised(endpoint: str) -> str:
    """tcp://0.0.0.0:PORT (bound to every interface) -> tcp://<this host>:PORT for others to dial."""
    if endpoint.startswith("tcp://0.0.0.0:"):
        return "tcp://" + socket.gethostname() + endpoint[len("tcp://0.0.0.0"):]
    return endpoint
