"""Camera health and the live 3D scene, gathered in the server from the workers' and tracker's PUBs.

The server binds one SUB socket on the rig's stats endpoint (workers connect their stats PUB to
it, local or remote) and connects a second SUB to the tracker's 3D-frame PUB.  A thread decodes
every message with :class:`core.wire.SafeDecoder` (malformed ones are counted, never fatal) and
keeps the latest state; readers take thread-safe snapshots.  This replaces prometheus
multiprocess mode: the workers are separate processes, possibly on other hosts.

Not here: sending anything to the workers (control.py) or starting processes (supervisor.py); this
module only listens.
"""

from __future__ import annotations

import ipaddress
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zmq
from cagecap.core import wire
from cagecap.core.curve import CurveKeys, endpoint_host, is_loopback_host, peer_address, require_keys, user_id
from cagecap.core.errors import ConfigError

DROP_CAUSES_ALL: tuple[str, ...] = (*wire.DROP_CAUSES, "late")
STALE_AFTER_S = 2.5     # no heartbeat for this long: the camera is "stale"
OFFLINE_AFTER_S = 10.0  # ... and then "offline"
# Histogram buckets of the end-to-end latency (frame at the worker -> 3D frame published), ms.
LATENCY_BUCKETS_MS = (0.5, 1, 2, 3, 5, 7.5, 10, 15, 25, 50, 100, 250, 1000)


@dataclass
class Histogram:
    """Cumulative Prometheus-style histogram over fixed bucket bounds (ms)."""

    bounds: tuple[float, ...] = LATENCY_BUCKETS_MS
    counts: np.ndarray = field(default_factory=lambda: np.zeros(len(LATENCY_BUCKETS_MS) + 1, np.int64))
    total: float = 0.0
    n: int = 0

    def observe(self, values_ms: np.ndarray) -> None:
        """Count (N,) latencies in ms into the buckets; non-finite values are ignored."""
        v = np.asarray(values_ms, dtype=np.float64).reshape(-1)
        v = v[np.isfinite(v)]
        if v.size:
            idx = np.searchsorted(np.asarray(self.bounds), v, side="left")
            np.add.at(self.counts, idx, 1)
            self.total += float(v.sum())
            self.n += int(v.size)

    def buckets(self) -> list[tuple[str, int]]:
        """Cumulative counts as Prometheus reads them: [(upper bound, count), ..., ("+Inf", total)]."""
        cum = np.cumsum(self.counts)
        out = [(f"{b:g}", int(c)) for b, c in zip(self.bounds, cum[:-1])]
        out.append(("+Inf", int(cum[-1])))
        return out


@dataclass
class CameraEntry:
    """What the server knows of one camera: its latest heartbeat and the tracker's late and missing counts for it."""

    id: str
    expected: bool                       # in the rig file
    remote: bool = False                 # its worker runs on another host
    stats: wire.WorkerStats | None = None
    received_mono: float = 0.0
    frames_changed_mono: float = 0.0
    late: int = 0                        # counted by the tracker: packets after their frame closed
    missing: int = 0                     # frames the tracker closed without this camera
    late_window: deque = field(default_factory=lambda: deque(maxlen=64))  # (mono, late, received)
    seq_gaps: int = 0                    # heartbeats lost on PUB
    # what earlier worker / tracker processes had counted: counters are cumulative across restarts,
    # so a Prometheus counter never goes down (a worker's counts after its last heartbeat are lost)
    base_frames: int = 0
    base_drops: dict[str, int] = field(default_factory=dict)
    base_late: int = 0
    base_missing: int = 0

    def total_drops(self, s: wire.WorkerStats) -> dict[str, int]:
        """Drops by cause since the server started (this worker's plus its predecessors')."""
        out = {c: int(s.drops.get(c, 0)) + self.base_drops.get(c, 0) for c in wire.DROP_CAUSES}
        out["late"] = self.late + self.base_late
        return out


@dataclass(frozen=True)
class Sender:
    """Who sent a message, from the socket (never from the message): ZAP User-Id and peer IP address."""

    user: str = ""
    address: str = ""


@dataclass(frozen=True)
class ControlRoute:
    """Where the server may send a camera's control requests, and the CURVE key of that worker's REP."""

    endpoint: str
    server_key: bytes | None = None


class Aggregator:
    """Context manager running the receive thread.  ``stats_bind`` is bound, ``frames_connect`` connected."""

    def __init__(self, camera_ids: Iterable[str], stats_bind: str, frames_connect: str | None = None, *,
                 remote: Iterable[str] = (), context: zmq.Context | None = None,
                 on_new_worker: Callable[[str, str], None] | None = None, keys: CurveKeys | None = None,
                 hosts: Mapping[str, str] | None = None):
        self._ctx = context or zmq.Context.instance()
        self.keys = keys                  # CURVE: heartbeats accepted only from the key authorised for the camera
        self.hosts = dict(hosts or {})    # camera -> host named in the rig (an IP there must match the sender's)
        self.routes: dict[str, ControlRoute] = {}
        self.rejected = {"unauthorised": 0, "unknown_camera": 0, "control_endpoint": 0}
        self._lock = threading.Lock()
        remote_set = set(remote)
        self.cameras: dict[str, CameraEntry] = {c: CameraEntry(c, True, c in remote_set) for c in camera_ids}
        self.decoder = wire.SafeDecoder()
        self.messages = 0
        self.frame3d: Any = None          # the latest 3D frame message from the tracker
        self.frame3d_mono = 0.0
        self.frames3d = 0
        self.description: Any = None      # the tracker's latest scene description (labels, models)
        self.skeleton: Any = None         # the latest fitted skeleton pose, if the tracker sends one
        self.rigid: dict[str, Any] = {}   # the latest pose of each rigid body (wire.RigidBody), by name
        self.tracker_stats: Any = None
        # ms, wall clock: first worker send -> published (end to end), -> frame closed (assembly), closed -> published
        self.latency = {"end_to_end": Histogram(), "assembly": Histogram(), "processing": Histogram()}
        self._stop = threading.Event()
        self.on_new_worker = on_new_worker  # (camera, control endpoint): a worker (re)started
        self.stats_bind = stats_bind
        require_keys(stats_bind, keys, "server: worker heartbeats socket")
        self._zap = keys.zap(self._ctx) if keys is not None else None
        self._stats = self._ctx.socket(zmq.SUB)
        self._stats.setsockopt(zmq.LINGER, 0)
        if keys is not None:
            keys.server_socket(self._stats)
        self._stats.setsockopt(zmq.RCVHWM, 10000)
        self._stats.setsockopt(zmq.SUBSCRIBE, b"")
        try:
            self._stats.bind(stats_bind)
        except zmq.ZMQError as exc:
            self._stats.close(0)
            if self._zap is not None:
                self._zap.close()
            raise ConfigError(f"cannot listen for worker heartbeats on {stats_bind}: {exc.strerror} "
                              "(is another cagecap serve running? set network.stats_endpoint in the rig)") from exc
        self.stats_endpoint = self._stats.getsockopt_string(zmq.LAST_ENDPOINT)
        self._frames: zmq.Socket | None = None
        if frames_connect:
            self._frames = self._ctx.socket(zmq.SUB)
            self._frames.setsockopt(zmq.LINGER, 0)
            self._frames.setsockopt(zmq.RCVHWM, 1000)
            self._frames.setsockopt(zmq.SUBSCRIBE, b"")
            if keys is not None:  # the tracker's PUB is a CURVE server with the server's own key
                keys.client_socket(self._frames)
            self._frames.connect(frames_connect)
        self._thread = threading.Thread(target=self._run, name="cagecap-aggregator", daemon=True)
        self._thread.start()

    # -- receive ------------------------------------------------------------------------------
    def _run(self) -> None:
        poller = zmq.Poller()
        poller.register(self._stats, zmq.POLLIN)
        if self._frames is not None:
            poller.register(self._frames, zmq.POLLIN)
        while not self._stop.is_set():
            try:
                ready = dict(poller.poll(100))
            except zmq.ZMQError:
                break
            for sock in ready:
                for _ in range(1000):  # drain, but let the stop flag be seen
                    try:
                        frames = sock.recv_multipart(zmq.NOBLOCK, copy=False)
                    except zmq.Again:
                        break
                    except zmq.ZMQError:
                        return
                    msg = self.decoder(frames)
                    if msg is not None:
                        sender = None
                        if sock is self._stats and self.keys is not None:
                            sender = Sender(user_id(frames[0]), peer_address(frames[0]))
                        self.handle(msg, sender)

    def handle(self, msg: wire.Message, sender: Sender | None = None) -> None:
        """Apply one decoded message (public so that tests and in-process sources can feed it).

        With keys, a heartbeat counts only when ``sender`` (from the socket) may speak for its camera
        and the camera is in the rig; anything else is counted in ``rejected`` and dropped."""
        now = time.monotonic()
        with self._lock:
            self.messages += 1
            if isinstance(msg, wire.WorkerStats):
                if self.keys is not None and not self._authorised(msg, sender):
                    return
                self._on_stats(msg, now, sender)
            elif msg.KIND in ("frame3d", "frame", "markers3d"):
                self._on_frame3d(msg, now)
            elif msg.KIND in ("description", "scene"):
                self.description = msg
            elif msg.KIND in ("skeleton", "pose", "skeleton3d"):  # the fitted pose, when a model is in use
                self.skeleton = msg
            elif msg.KIND == "rigid":  # a rigid body's pose, one message per body and frame
                self.rigid[str(getattr(msg, "name", ""))] = msg

    def _authorised(self, s: wire.WorkerStats, sender: Sender | None) -> bool:
        assert self.keys is not None
        if sender is None or not self.keys.may_speak_for(sender.user, s.camera_id):
            self.rejected["unauthorised"] += 1
            return False
        if s.camera_id not in self.cameras or not self.cameras[s.camera_id].expected:
            self.rejected["unknown_camera"] += 1
            return False
        return True

    def _route(self, s: wire.WorkerStats, sender: Sender | None) -> ControlRoute | None:
        """The control route of a heartbeat, or None.  The server never dials an address it was told
        over the wire: plain (loopback-only) servers dial only loopback; with keys the host is the
        address the authenticated heartbeat came from (a name is replaced by it, another address is
        refused), and an address the rig names for the camera must match it."""
        ep = s.control_endpoint
        host = endpoint_host(ep)
        port = ep.rsplit(":", 1)[-1]
        if not host or not port.isdigit():
            return None
        if self.keys is None or sender is None:
            return ControlRoute(ep) if self.keys is None and is_loopback_host(host) else None
        peer = sender.address
        rig_host = self.hosts.get(s.camera_id, "")
        if not peer or (_is_ip(rig_host) and rig_host != peer):
            return None
        if _is_ip(host) and host != peer:
            return None
        target = f"[{peer}]" if ":" in peer else peer
        return ControlRoute(f"tcp://{target}:{port}", self.keys.peer_key(sender.user))

    def _on_stats(self, s: wire.WorkerStats, now: float, sender: Sender | None = None) -> None:
        cam = self.cameras.get(s.camera_id)
        if cam is None:  # a worker the rig does not name: show it, flagged
            cam = self.cameras[s.camera_id] = CameraEntry(s.camera_id, expected=False, remote=True)
        prev = cam.stats
        if prev is not None and s.pid != prev.pid:  # a new worker process: its counters start at 0
            cam.base_frames += prev.frames
            for c in wire.DROP_CAUSES:
                cam.base_drops[c] = cam.base_drops.get(c, 0) + int(prev.drops.get(c, 0))
        if prev is not None and s.pid == prev.pid and s.seq > prev.seq + 1:
            cam.seq_gaps += s.seq - prev.seq - 1
        if prev is None or s.frames != prev.frames or s.pid != prev.pid:
            cam.frames_changed_mono = now
        cam.stats, cam.received_mono = s, now
        route = self._route(s, sender) if s.control_endpoint else None
        if route is None:  # a refused endpoint never replaces a checked one
            self.rejected["control_endpoint"] += bool(s.control_endpoint)
        else:
            self.routes[s.camera_id] = route
        if (prev is None or s.pid != prev.pid) and self.on_new_worker is not None and route is not None:
            self.on_new_worker(s.camera_id, route.endpoint)

    def tracker_status(self, data: dict) -> None:
        """The tracker host's status reply: per camera {received, late, missing, dead}."""
        now = time.monotonic()
        with self._lock:
            self.tracker_stats = data
            for cam_id, c in dict(data.get("cameras", {})).items():
                cam = self.cameras.get(cam_id)
                if cam is None or not isinstance(c, dict):
                    continue
                if c.get("late", 0) < cam.late:  # the tracker restarted: its counters began again
                    cam.late_window.clear()
                    cam.base_late += cam.late
                    cam.base_missing += cam.missing
                cam.late, cam.missing = int(c.get("late", 0)), int(c.get("missing", 0))
                cam.late_window.append((now, cam.late, int(c.get("received", 0))))

    def _on_frame3d(self, msg: Any, now: float) -> None:
        self.frame3d, self.frame3d_mono = msg, now
        self.frames3d += 1
        # wall clock, both ends: the first worker's send of the frame -> the tracker's publish
        pub, sent = getattr(msg, "published_ns", 0), getattr(msg, "first_sent_ns", 0)
        recv = getattr(msg, "received_ns", 0)
        if pub and sent and 0 <= pub - sent < 60_000_000_000:
            self.latency["end_to_end"].observe(np.array([(pub - sent) / 1e6]))
            if recv and sent <= recv <= pub:
                self.latency["assembly"].observe(np.array([(recv - sent) / 1e6]))
                self.latency["processing"].observe(np.array([(pub - recv) / 1e6]))

    # -- snapshots ------------------------------------------------------------------------------
    def camera_rows(self) -> list[dict]:
        """The per-camera table of GET /api/cameras."""
        now = time.monotonic()
        with self._lock:
            return [_camera_row(c, now) for c in self.cameras.values()]

    def latest(self, cam_id: str) -> tuple[wire.WorkerStats | None, int, int]:
        """(last heartbeat, tracker late count, tracker missing count) of a camera."""
        with self._lock:
            cam = self.cameras.get(cam_id)
            return (None, 0, 0) if cam is None else (cam.stats, cam.late, cam.missing)

    def pids(self) -> dict[str, int]:
        """camera -> pid of the worker that sent its latest heartbeat (cameras that reported)."""
        with self._lock:
            return {c: e.stats.pid for c, e in self.cameras.items() if e.stats is not None}

    def wait_running(self, cams: Iterable[str], not_pids: dict[str, int], timeout_s: float) -> list[str]:
        """Wait until each camera reports ``running`` from a process other than ``not_pids[cam]``;
        returns the cameras that did not within the timeout."""
        deadline = time.monotonic() + timeout_s
        cams = list(cams)
        while True:
            with self._lock:
                missing = [c for c in cams if (e := self.cameras.get(c)) is None or e.stats is None
                           or e.stats.pid == not_pids.get(c) or e.stats.state != wire.WorkerState.RUNNING]
            if not missing or time.monotonic() >= deadline:
                return missing
            time.sleep(0.05)

    def state(self, cam_id: str) -> str:
        """The camera's state as GET /api/cameras reports it."""
        now = time.monotonic()
        with self._lock:
            cam = self.cameras.get(cam_id)
            return "unknown" if cam is None else _camera_row(cam, now)["state"]

    def control_endpoint(self, cam_id: str) -> str | None:
        """Where to send the camera's control requests (checked, see :meth:`_route`), or None."""
        with self._lock:
            route = self.routes.get(cam_id)
            return None if route is None else route.endpoint

    def control_key(self, endpoint: str) -> bytes | None:
        """The CURVE public key of the worker REP at ``endpoint`` (None: plain, loopback)."""
        with self._lock:
            for route in self.routes.values():
                if route.endpoint == endpoint:
                    return route.server_key
            return None

    def scene(self) -> tuple[Any, Any, float, Any]:
        """(latest 3D frame message or None, scene description or None, age s, skeleton pose or None)."""
        with self._lock:
            age = time.monotonic() - self.frame3d_mono if self.frame3d is not None else math.inf
            return self.frame3d, self.description, age, self.skeleton

    def rigid_bodies(self) -> list[Any]:
        """The latest wire.RigidBody of each body the tracker published (a model with props)."""
        with self._lock:
            return list(self.rigid.values())

    def counters(self) -> dict[str, int]:
        """Messages received, malformed and wrong-version ones (dropped), and 3D frames received."""
        with self._lock:
            return {"messages": self.messages, "malformed": self.decoder.malformed,
                    "wrong_version": self.decoder.wrong_version, "frames3d": self.frames3d,
                    **{f"rejected_{k}": v for k, v in self.rejected.items()},
                    "keys_denied": self._zap.denied if self._zap is not None else 0}

    def latency_snapshot(self) -> dict[str, Histogram]:
        """A copy of the latency histograms (end_to_end, assembly, processing), ms."""
        with self._lock:
            return {k: Histogram(h.bounds, h.counts.copy(), h.total, h.n) for k, h in self.latency.items()}

    def close(self) -> None:
        """Stop the receive thread and close both SUB sockets."""
        self._stop.set()
        self._thread.join(timeout=2)
        self._stats.close(0)
        if self._frames is not None:
            self._frames.close(0)
        if self._zap is not None:
            self._zap.close()
            self._zap = None

    def __enter__(self) -> Aggregator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _is_ip(host: str) -> bool:
    try:
        ipaddress.ip_address(host)
    except ValueError:
        return False
    return True


def _late_permille(cam: CameraEntry, now: float) -> float:
    """Late packets per mille of this camera's packets over about the last second."""
    win = [w for w in cam.late_window if now - w[0] <= 1.2]
    if len(win) < 2:
        return 0.0
    d_late = win[-1][1] - win[0][1]
    d_recv = win[-1][2] - win[0][2]
    total = d_late + max(d_recv, 0)
    return 1000.0 * d_late / total if total > 0 else 0.0


def _camera_row(cam: CameraEntry, now: float) -> dict:
    s = cam.stats
    row: dict[str, Any] = {"id": cam.id, "in_rig": cam.expected, "remote": cam.remote,
                           "tracker_missing": cam.missing}
    if s is None:
        row.update({"state": "waiting", "fps": 0.0, "frames": 0, "frames_total": cam.base_frames, "last_frame": None,
                    "last_frame_age_s": None,
                    "dropped": ({c: cam.base_drops.get(c, 0) for c in DROP_CAUSES_ALL}
                                | {"late": cam.late + cam.base_late}),
                    "dropped_permille": {c: 0.0 for c in DROP_CAUSES_ALL}, "dropped_total": cam.late,
                    "detect_ms": None, "detect_ms_p99": None, "blob_count": None, "temperature_c": None,
                    "host": None, "pid": None, "backend": None, "queues": {}, "heartbeat_age_s": None,
                    "error": ""})
        return row
    hb_age = now - cam.received_mono
    state = s.state
    if hb_age > OFFLINE_AFTER_S:
        state = "offline"
    elif hb_age > STALE_AFTER_S:
        state = "stale"
    dropped = cam.total_drops(s)
    permille = {c: float(s.drop_permille.get(c, 0.0)) for c in wire.DROP_CAUSES}
    permille["late"] = _late_permille(cam, now)
    last_ns = getattr(s, "last_frame_ns", 0)
    age: float | None
    if last_ns:
        age = max(0.0, (time.time_ns() - last_ns) / 1e9)
    else:  # heartbeats carry no frame time: the last frame came by the heartbeat that saw the counter move
        age = now - cam.frames_changed_mono if s.frames else None
    row.update({"state": state, "fps": round(s.fps, 2) if hb_age <= STALE_AFTER_S else 0.0,
                "frames": s.frames, "frames_total": s.frames + cam.base_frames, "frames_sent": s.frames_sent,
                "last_frame": s.last_frame,
                "last_frame_age_s": None if age is None else round(age, 3),
                "dropped": dropped, "dropped_permille": {k: round(v, 2) for k, v in permille.items()},
                "dropped_total": sum(dropped.values()),
                "detect_ms": round(s.detect_ms, 3), "detect_ms_p99": round(s.detect_ms_p99, 3),
                "blob_count": round(s.blob_count, 2), "temperature_c": s.temperature_c, "host": s.host,
                "pid": s.pid, "backend": s.backend, "queues": dict(s.queue_depths),
                "heartbeat_age_s": round(hb_age, 3), "heartbeat_gaps": cam.seq_gaps, "error": s.error})
    return row
