"""The tracker process: blob packets in (ZeroMQ PULL), 3D frames out (ZeroMQ PUB) and recorded.

``run_tracker(spec)`` is the process entry point (``cagecap tracker`` and replay use it);
:class:`TrackerService` is the same loop with its parts reachable for tests.  The loop polls the
PULL socket until the oldest pending frame's deadline, feeds packets to the
:class:`~track.assembly.FrameAssembler`, runs each closed frame through the :class:`~track.pipeline.FramePipeline`
(undistort -> track.tracking), publishes a ``Frame3D`` (and a ``SceneDescription`` when the set
of markers changes, and every second for late joiners), and optionally records markers.csv /
markers.c3d / report.json.  Worker heartbeats (``WorkerStats``) are read when a stats endpoint is
bound, so the report can give drops by the workers' causes next to the tracker's own (late,
missing).

Not here: the algorithms (track.tracking, track.reconstruct), the CLI (track.cli).
"""

from __future__ import annotations

import gc
import math
import signal
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zmq
from cagecap.core import wire
from cagecap.core.curve import ZapHandler, require_keys, rig_keys, user_id
from cagecap.core.errors import CagecapError, ConfigError
from cagecap.core.rig import Rig, load_rig
from cagecap.track.assembly import AssembledFrame, FrameAssembler
from cagecap.track.config import TrackerConfig
from cagecap.track.identity import identity_report
from cagecap.track.outputs import MarkerRecording, timing_summary, write_report
from cagecap.track.pipeline import FramePipeline
from cagecap.track.scene import scene_models
from cagecap.track.tracking import TrackFrame

DEFAULT_BLOBS_ENDPOINT = "tcp://127.0.0.1:5555"
DEFAULT_FRAMES_ENDPOINT = "tcp://127.0.0.1:5557"
_DESCRIPTION_EVERY_NS = 1_000_000_000
# the thread-CPU timings of the report are taken on every 4th frame: reading a thread's CPU clock is a
# system call (about 5 us on a VM, against 0.5 us for the wall clock), four per frame otherwise
_CPU_EVERY = 4
# live: the tracker readies itself for the next frame (its predictions, and the first stage run once on
# the last frame's packets to bring its code and data back into the caches) this long before the next
# frame's first packet is due, not right after publishing: while it slept in its poll for a period the
# other processes took the caches, and a frame run cold cost 1.5-1.7x a frame run warm (bench/e2e_latency.py
# --cold)
_READY_AHEAD_NS = 1_500_000
# the next frame's first packet is expected a period after this one's, or earlier as the frames before
# said: the earliest phase seen, let slip by this much a frame (arrivals jitter by milliseconds on a
# busy host; a clock that drifts later is followed at 2 ms a second at 100 Hz)
_PHASE_SLIP_NS = 20_000


@dataclass(frozen=True)
class TrackerSpec:
    """Everything one tracker process needs (picklable)."""

    rig_path: str
    blobs_endpoint: str | None = None      # PULL binds here (workers connect); default rig network / 5555
    frames_endpoint: str | None = None     # PUB binds here; default rig network / 5557; "" = no PUB
    stats_endpoint: str | None = None      # SUB binds here for worker heartbeats (replay; live: the server)
    out: str | None = None                 # record markers.csv / markers.c3d / report.json here
    seconds: float | None = None
    max_frames: int | None = None
    overrides: Mapping[str, Any] = field(default_factory=dict)  # tracker settings over the rig's
    session: str | None = None             # replay: wait for exactly the frames each camera recorded
    idle_exit_s: float | None = None       # stop when no packet came for this long (after the first)
    rcv_hwm: int = 10000
    model: str | None = None               # actor.yaml: model-aided tracking + skeleton (track.fitting.hook)
    keys: str | None = None                # CURVE key folder (default: the rig's network.keys)


class TrackerService:
    """The tracker loop with its sockets; a context manager (sockets closed on exit)."""

    def __init__(self, spec: TrackerSpec, ctx: zmq.Context, rig: Rig | None = None):
        self.spec = spec
        self.rig = rig or load_rig(spec.rig_path)
        self.cfg = TrackerConfig.from_mapping({**dict(self.rig.tracker), **dict(spec.overrides)},
                                              self.rig.source_path)
        self.pipeline = FramePipeline(self.rig, self.cfg, spec.model, realtime=not spec.session)
        self.ctx = ctx
        net = self.rig.network
        expected = None
        first_frame = None
        self.n_expected: int | None = None
        if spec.session:
            from cagecap.core.session import SessionReader

            reader = SessionReader(spec.session)
            expected = {c: set(int(f) for f in reader.camera(c).frames) for c in reader.camera_ids}
            first_frame = reader.frame_range()[0]
            self.n_expected = len(set().union(*expected.values())) if expected else 0
            self.pipeline.plan_replay(self.n_expected)
        deadline = math.inf if spec.session else self.cfg.deadline_periods
        self.assembler = FrameAssembler(self.rig.camera_ids, float(self.rig.fps), deadline,
                                        self.cfg.dead_after_frames, by_timestamp=self.rig.sync.mode == "freerun",
                                        expected=expected)
        # CURVE: every socket here binds, so each is a CURVE server; ZAP names each packet's sender
        self.keys = rig_keys(net, self.rig.source_path, spec.keys)
        self.zap: ZapHandler | None = self.keys.zap(ctx) if self.keys is not None else None
        self.unauthorised = 0  # packets for a camera their sender's key does not speak for
        self.pull = self._socket(zmq.PULL)
        self.pull.setsockopt(zmq.RCVHWM, spec.rcv_hwm)
        self.sockets: list[zmq.Socket] = [self.pull]
        try:
            self.blobs_endpoint = self._bind(self.pull, spec.blobs_endpoint or net.get("blobs_endpoint")
                                             or DEFAULT_BLOBS_ENDPOINT, "blobs")
            self.pub: zmq.Socket | None = None
            self.frames_endpoint = ""
            fe = spec.frames_endpoint if spec.frames_endpoint is not None else (net.get("frames_endpoint")
                                                                               or DEFAULT_FRAMES_ENDPOINT)
            if fe:
                self.pub = self._socket(zmq.PUB)
                self.sockets.append(self.pub)
                self.frames_endpoint = self._bind(self.pub, fe, "frames")
            self.sub: zmq.Socket | None = None
            self.stats_endpoint = ""
            if spec.stats_endpoint:
                self.sub = self._socket(zmq.SUB)
                self.sub.setsockopt(zmq.SUBSCRIBE, b"stats")
                self.sockets.append(self.sub)
                self.stats_endpoint = self._bind(self.sub, spec.stats_endpoint, "stats")
        except BaseException:
            self.close()
            raise
        self.recording = (MarkerRecording(spec.out, self.rig.fps, self.cfg.label_prefix, first_frame)
                          if spec.out else None)
        if self.recording is not None and self.pipeline.model_stage is not None:
            self.recording.names = self.pipeline.model_stage.names
        stage = self.pipeline.model_stage
        # SceneDescription.models: the actor's skeleton and rigid bodies (track.scene), built once
        self.scene_models: tuple[dict[str, Any], ...] = () if stage is None else scene_models(stage.model)
        self.decoder = wire.SafeDecoder()
        self.worker_stats: dict[str, wire.WorkerStats] = {}
        self.seq = 0
        self.revision = 0
        self._known_ids: set[int] = set()
        self._last_description = 0
        self.process_ms: list[float] = []
        self.process_cpu_ms: list[float] = []  # the same, CPU time of this thread (wall - CPU: waiting for a core)
        self.prepare_cpu_ms: list[float] = []  # the next frame's predictions, after publishing (off the latency path)
        self.latency_ms: list[float] = []   # last camera's frame at its host -> published
        self.wait_ms: list[float] = []      # first packet arrival -> frame closed
        self.frames_done = 0
        self.frames_dropped_at_stop = 0
        self.markers_published = 0
        self._last_packet_mono = 0
        self.first_packet_mono = 0
        self.on_frame: Callable[[int], None] | None = None
        self.extra_report: dict[str, Any] = {}
        self._pending_frames: deque[int] = deque()  # frame numbers of the frames not final yet
        # live: ready for the next frame shortly before it is due (replay: at once, frames come back to back)
        self.ready_ahead = self.pipeline.realtime
        self._ready_at: float = math.inf  # monotonic ns: when to ready the tracker for the next frame
        self._last_packets: list[wire.BlobPacket | None] | None = None
        self._next_first_ns = math.inf  # when the next frame's first packet is expected (monotonic ns)

    def _socket(self, kind: int) -> zmq.Socket:
        sock = self.ctx.socket(kind)
        sock.setsockopt(zmq.LINGER, 0)
        if self.keys is not None:
            self.keys.server_socket(sock)
        return sock

    def _bind(self, sock: zmq.Socket, endpoint: str, what: str) -> str:
        require_keys(endpoint, self.keys, f"tracker: {what} socket")
        return _bind(sock, endpoint, what)

    def _sender_may(self, frame: Any, camera: str) -> bool:
        """With keys: whether the packet's connection (ZAP User-Id) may speak for ``camera``."""
        if self.keys is None or self.keys.may_speak_for(user_id(frame), camera):
            return True
        self.unauthorised += 1
        return False

    # ------------------------------------------------------------------ loop
    def run(self, stop: threading.Event | None = None, done: Callable[[], bool] | None = None) -> int:
        """Track until stop / seconds / max_frames / all expected frames / ``done()`` and drained."""
        stop = stop or threading.Event()
        poller = zmq.Poller()
        poller.register(self.pull, zmq.POLLIN)
        if self.sub is not None:
            poller.register(self.sub, zmq.POLLIN)
        t_end = None if self.spec.seconds is None else time.monotonic() + self.spec.seconds
        quiet_since: int | None = None
        while not stop.is_set():
            now = time.monotonic_ns()
            dl = min(self.assembler.next_deadline_ns(), self._ready_at)
            timeout_ms = 50 if not math.isfinite(dl) else max(0, min(50, int(math.ceil((dl - now) / 1e6))))
            events = dict(poller.poll(timeout_ms))
            if self.sub is not None and self.sub in events:
                self._read_stats()
            got = False
            if self.pull in events:
                got = self._read_packets()
            now = time.monotonic_ns()
            if now >= self._ready_at or (self._ready_at < math.inf and self.assembler.pending):
                self._get_ready(warm=not self.assembler.pending)  # the next frame's first packets: no warm-up
            for fr in self.assembler.pop_ready(now):
                if stop.is_set():  # a signal: stop now, not after a backlog of slow frames
                    self.frames_dropped_at_stop += 1
                    continue
                self._handle(fr)
            if self._finished():
                break
            if t_end is not None and time.monotonic() >= t_end:
                break
            if got:
                quiet_since = None
            elif quiet_since is None:
                quiet_since = now
            idle = (now - quiet_since) / 1e9 if quiet_since is not None else 0.0
            if done is not None and done() and idle > 0.3:
                break  # every source finished and nothing is in flight
            if (self.spec.idle_exit_s is not None and self._last_packet_mono
                    and (now - self._last_packet_mono) / 1e9 > self.spec.idle_exit_s):
                break
        for fr in self.assembler.flush(time.monotonic_ns()):
            if stop.is_set():  # stopped by a signal: what is still pending is counted, not processed
                self.frames_dropped_at_stop += 1
                continue
            self._handle(fr)
        return 0

    def _finished(self) -> bool:
        if self.spec.max_frames is not None and self.frames_done >= self.spec.max_frames:
            return True
        return self.n_expected is not None and self.assembler.frames_out >= self.n_expected

    def _read_packets(self) -> bool:
        got = False
        # without keys the frames are copied into bytes: a zmq.Frame per part (zero-copy) costs more than
        # copying a packet of a few kB; with keys each packet's zmq.Frame carries its sender's User-Id
        copy = self.keys is None
        while True:
            try:
                frames = self.pull.recv_multipart(zmq.NOBLOCK, copy=copy)
            except zmq.Again:
                return got
            now = time.monotonic_ns()
            msg = self.decoder(frames)
            pkts = wire.blob_packets(msg)  # a BlobPacket, or a BlobSet's cameras (one packet per host)
            for p in pkts:
                if self._sender_may(frames[0], p.camera_id):
                    self.assembler.add(p, now)
                    self.first_packet_mono = self.first_packet_mono or now
                    self._last_packet_mono = now
                    got = True
            if not pkts and msg is not None:
                self.decoder.malformed += 1
                self.decoder.count("unexpected_kind", f"unexpected {msg.KIND} message on the blobs socket")

    def _read_stats(self) -> None:
        if self.sub is None:
            return
        while True:
            try:
                frames = self.sub.recv_multipart(zmq.NOBLOCK, copy=False)
            except zmq.Again:
                return
            msg = self.decoder(frames)
            if isinstance(msg, wire.WorkerStats) and self._sender_may(frames[0], msg.camera_id):
                self.worker_stats[msg.camera_id] = msg

    def _handle(self, fr: AssembledFrame) -> None:
        cpu = self.frames_done % _CPU_EVERY == 0
        c0 = time.thread_time_ns() if cpu else 0
        t0 = time.perf_counter_ns()
        out = self.pipeline.process(fr)
        t1 = time.perf_counter_ns()
        if cpu:
            self.process_cpu_ms.append((time.thread_time_ns() - c0) / 1e6)
        self.process_ms.append((t1 - t0) / 1e6)
        self.wait_ms.append((fr.closed_ns - fr.first_arrival_ns) / 1e6)
        if self.pub is not None:  # (a replay publishes nothing: no labels to make)
            self._publish(fr, out, self.pipeline.labels(out.ids))
        self._pending_frames.append(fr.frame)
        finals = self.pipeline.tracker.pop_final()
        if self.recording is not None:
            if self.pipeline.model_stage is not None:  # the model's frame (its labels and corrections), now
                self._record(fr.frame, out)
            else:  # the tracker's final frames, ``decision_lag_frames`` later
                for final in finals:
                    self._record(self._pending_frames.popleft(), final)
        if self.recording is None or self.pipeline.model_stage is not None:
            self._pending_frames.clear()
        self.frames_done += 1
        self.markers_published += int(out.ids.size)
        if self.on_frame is not None:
            self.on_frame(fr.frame)
        if self.ready_ahead:  # shortly before the next frame is due (run)
            period = self.assembler.period_ns
            first, expected = fr.first_arrival_ns, self._next_first_ns + _PHASE_SLIP_NS
            # a frame off by a period or more (a pause, frames lost, the start) sets the phase anew
            self._next_first_ns = (min(first, expected) if abs(first - expected) < period else first) + period
            self._ready_at = self._next_first_ns - min(_READY_AHEAD_NS, period // 2)
            self._last_packets = fr.packets
        else:
            self._get_ready(warm=False)

    def _get_ready(self, warm: bool) -> None:
        """The next frame's predictions and search regions (off the latency path: before its packets are
        all in); with ``warm`` the frame's first stage once on the last frame's packets (result unused)."""
        self._ready_at = math.inf
        cpu = self.frames_done % _CPU_EVERY == 0
        c2 = time.thread_time_ns() if cpu else 0
        self.pipeline.tracker.prepare()
        if warm and self._last_packets is not None:
            self.pipeline.frame_blobs(self._last_packets)
        if cpu:
            self.prepare_cpu_ms.append((time.thread_time_ns() - c2) / 1e6)

    def _record(self, frame: int, out: TrackFrame) -> None:
        """Measured and bridged markers of a frame into markers.csv / markers.c3d, with their flags."""
        if self.recording is not None:
            self.recording.add_frame(frame, out.ids, out.X, out.residual_mm, out.cameras, out.flags)

    def _publish(self, fr: AssembledFrame, out: TrackFrame, labels: tuple[str, ...]) -> None:
        if self.pub is None:
            return
        now_wall = time.time_ns()
        ids_now = set(out.ids.tolist())
        new_ids = ids_now - self._known_ids
        if new_ids or now_wall - self._last_description > _DESCRIPTION_EVERY_NS:
            self._known_ids = ids_now
            self.revision += bool(new_ids)
            desc = wire.SceneDescription(revision=self.revision, rig=self.rig.name, fps=float(self.rig.fps),
                                         cameras=tuple(self.rig.camera_ids),
                                         markers={str(int(i)): lab for i, lab in zip(out.ids, labels)},
                                         models=self.scene_models)
            self.pub.send_multipart(wire.encode(desc), copy=False)
            self._last_description = now_wall
        cams = np.packbits(out.cameras.T, axis=1, bitorder="little") if out.ids.size else \
            np.zeros((0, (self.pipeline.cams.n + 7) // 8), np.uint8)
        published = time.time_ns()
        msg = wire.Frame3D(frame=fr.frame, seq=self.seq, exposure_ns=fr.exposure_ns,
                           received_ns=published - (time.monotonic_ns() - fr.closed_ns), published_ns=published,
                           ids=out.ids, xyz=out.X, residual=out.residual_mm, flags=out.flags, cameras=cams,
                           labels=labels, n_cameras=self.pipeline.cams.n, cameras_reported=fr.cameras_reported,
                           description=self.revision, first_sent_ns=fr.first_sent_ns, clock=fr.exposure_clock)
        self.pub.send_multipart(wire.encode(msg), copy=False)
        stage = self.pipeline.model_stage
        if stage is not None:  # the fitted skeleton and rigid bodies of this frame (docs/protocol.md)
            for m in stage.messages(fr.frame, self.seq):
                self.pub.send_multipart(wire.encode(m), copy=False)
        self.seq += 1
        hosts = [p.host_timestamp_ns for p in fr.packets if p is not None and p.host_timestamp_ns > 0]
        if hosts:
            self.latency_ms.append((published - max(hosts)) / 1e6)

    # ------------------------------------------------------------------ report
    def report(self) -> dict[str, Any]:
        cams: dict[str, Any] = {}
        for cid in self.rig.camera_ids:
            c = self.assembler.counters[cid]
            ws = self.worker_stats.get(cid)
            dropped = {k: int(ws.drops.get(k, 0)) if ws else 0 for k in wire.DROP_CAUSES}
            dropped["late"] = c.late
            dropped["missing"] = c.missing
            dropped["out_of_window"] = c.out_of_window
            cams[cid] = {"frames_received": c.received, "dropped": dropped, "duplicates": c.duplicate,
                         "dead": c.dead, "worker": ({"frames": ws.frames, "frames_sent": ws.frames_sent,
                                                     "detect_ms": ws.detect_ms, "state": ws.state}
                                                    if ws else None)}
        return {
            "format": "cagecap.report", "version": 1, "rig": self.rig.name, "fps": float(self.rig.fps),
            "session": self.spec.session,
            "frames": {"assembled": self.assembler.frames_out, "complete": self.assembler.frames_complete,
                       "incomplete": self.assembler.frames_out - self.assembler.frames_complete,
                       "expected": self.n_expected,
                       "first": self.recording.first_frame if self.recording else None,
                       "last": self.recording.last_frame if self.recording else None},
            "markers": {"ids": int(self.pipeline.tracker.next_id - 1),
                        "published_per_frame": self.markers_published / max(1, self.frames_done),
                        **identity_report(self.pipeline.tracker, self.pipeline.labels)},
            "cameras": cams,
            "messages_rejected": {"malformed": self.decoder.malformed, "wrong_version": self.decoder.wrong_version,
                                  "unknown_camera": self.assembler.unknown_camera,
                                  "out_of_window": self.assembler.out_of_window,
                                  "by_reason": dict(sorted(self.decoder.reasons.items())),
                                  "unauthorised": self.unauthorised,
                                  "keys_denied": self.zap.denied if self.zap is not None else 0},
            "timings_ms": {"reconstruct_track": timing_summary(np.array(self.process_ms)),
                           "reconstruct_track_cpu": timing_summary(np.array(self.process_cpu_ms)),
                           "prepare_next_cpu": timing_summary(np.array(self.prepare_cpu_ms)),
                           "assembly_wait": timing_summary(np.array(self.wait_ms)),
                           "frame_at_host_to_published": timing_summary(np.array(self.latency_ms))},
            "tracker": {k: getattr(self.cfg, k) for k in self.cfg.__dataclass_fields__},
            **self.extra_report,
        }

    def close(self) -> None:
        rec = getattr(self, "recording", None)
        if rec is not None and not rec.closed:
            for final in self.pipeline.tracker.flush():  # the frames still within the decision lag
                if self._pending_frames:
                    self._record(self._pending_frames.popleft(), final)
            rec.close()
            stage = self.pipeline.model_stage
            if stage is not None:
                stage.write(self.spec.out or ".")
                self.extra_report.update(stage.report())
            if self.frames_dropped_at_stop:
                self.extra_report["frames_dropped_at_stop"] = self.frames_dropped_at_stop
            write_report(Path(self.spec.out or ".") / "report.json", self.report())
        if self.pipeline.model_stage is not None:
            self.pipeline.model_stage.close()
        for s in self.sockets:
            s.close(linger=0)
        self.sockets = []
        if getattr(self, "zap", None) is not None:
            self.zap.close()  # type: ignore[union-attr]
            self.zap = None

    def __enter__(self) -> TrackerService:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _bind(sock: zmq.Socket, endpoint: str, what: str) -> str:
    try:
        sock.bind(endpoint)
    except zmq.ZMQError as exc:
        raise ConfigError(f"tracker: cannot bind the {what} socket to {endpoint}: {exc} "
                          "(is another tracker running? choose another endpoint)") from exc
    return str(sock.getsockopt_string(zmq.LAST_ENDPOINT))


def run_tracker(spec: TrackerSpec, stop: threading.Event | None = None,
                on_ready: Callable[[TrackerService], None] | None = None) -> int:
    """Process entry point: track until stopped (SIGTERM/SIGINT), seconds, max_frames or end of replay."""
    stop = stop or threading.Event()
    ctx = zmq.Context()
    try:
        with TrackerService(spec, ctx) as svc:
            if threading.current_thread() is threading.main_thread():
                for sig in (signal.SIGTERM, signal.SIGINT):
                    signal.signal(sig, lambda *_: stop.set())
            if on_ready is not None:
                on_ready(svc)
            # this process is the tracker: the objects of start-up (modules, rig, sockets) are never
            # garbage; frozen, a collection no longer walks them (a full one took about 7 ms here)
            gc.collect()
            gc.freeze()
            return svc.run(stop)
    except CagecapError:
        raise
    finally:
        ctx.destroy(linger=0)
