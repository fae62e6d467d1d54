"""The field's live streams (NatNet, LSL) fed by the tracker's PUB socket, off the tracker's path.

``StreamBridge(frames_endpoint, natnet=NatNetConfig(...), lsl=LslConfig(...))`` is a context
manager running one thread: a ZeroMQ SUB on the tracker's ``frames`` endpoint (topics ``frame3d``,
``scene``, ``pose``, ``rigid``), the NatNet command socket, and for every Frame3D one NatNet frame
of data and one LSL sample per outlet.  With an actor model the frame waits for its ``pose`` and
``rigid`` messages (sent right after it, same ``seq``) so that the skeleton and the rigid bodies
ride in the same NatNet frame; the next ``frame3d`` flushes a frame whose pose never came.  The
tracker publishes exactly as without the bridge: the bridge is one more subscriber (in the server
process for ``serve``/``demo``, a thread of the tracker process for ``cagecap tracker``).

Not here: the packet layouts (track.natnet, track.lsl_stream).
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
import zmq
from cagecap.core import wire
from cagecap.core.errors import ConfigError
from cagecap.track.lsl_stream import LslConfig, LslOutlets
from cagecap.track.natnet import VERSIONS, FrameData, NatNetConfig, NatNetServer, Scene

_TOPICS = (b"frame3d", b"scene", b"pose", b"rigid")


class StreamBridge:
    """One thread: SUB (3D frames) -> NatNet server and LSL outlets.  ``close()`` stops it."""

    def __init__(self, frames_endpoint: str, natnet: NatNetConfig | None = None, lsl: LslConfig | None = None,
                 ctx: zmq.Context | None = None, keys: Any = None):
        self.ctx = ctx or zmq.Context.instance()
        self.natnet = NatNetServer(natnet) if natnet is not None else None
        self.lsl_cfg = lsl
        self.lsl: LslOutlets | None = None
        self.sub = self.ctx.socket(zmq.SUB)
        self.sub.setsockopt(zmq.LINGER, 0)
        self.sub.setsockopt(zmq.RCVHWM, 10000)
        for t in _TOPICS:
            self.sub.setsockopt(zmq.SUBSCRIBE, t)
        if keys is not None:  # a CURVE tracker (core.curve): subscribe as the key folder's client
            keys.client_socket(self.sub)
        self.sub.connect(frames_endpoint.replace("tcp://*:", "tcp://127.0.0.1:").replace("tcp://0.0.0.0:",
                                                                                           "tcp://127.0.0.1:"))
        self.decoder = wire.SafeDecoder()
        self.scene = Scene()
        self.fps = 0.0
        self.frames_in = 0
        self.frames_out = 0
        self.lag_ns: list[int] = []     # published_ns -> handed to the streams' sockets
        self.errors = 0
        self.last_error = ""
        self._pending: wire.Frame3D | None = None   # a frame waiting for its pose and rigid bodies
        self._pose: wire.Pose | None = None
        self._bodies: dict[str, tuple] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="cagecap-streams", daemon=True)
        self._thread.start()

    @property
    def natnet_command_port(self) -> int:
        return self.natnet.command_port if self.natnet is not None else 0

    def _run(self) -> None:
        poller = zmq.Poller()
        poller.register(self.sub, zmq.POLLIN)
        if self.natnet is not None:
            poller.register(self.natnet.fileno(), zmq.POLLIN)
        while not self._stop.is_set():
            events = dict(poller.poll(100))
            if self.natnet is not None and self.natnet.fileno() in events:
                self.natnet.serve_commands()
            if self.sub in events:
                while True:
                    try:
                        frames = self.sub.recv_multipart(zmq.NOBLOCK, copy=False)
                    except zmq.Again:
                        break
                    try:
                        self._message(self.decoder(frames))
                    except Exception as exc:  # noqa: BLE001 - a stream must outlive one bad frame
                        self.errors += 1
                        self.last_error = f"{type(exc).__name__}: {exc}"

    def _message(self, msg: wire.Message | None) -> None:
        if isinstance(msg, wire.Frame3D):
            self.frames_in += 1
            self._flush()
            self._pending = msg
            self._pose = None
            self._bodies = {}
            if not (self.scene.joints or self.scene.bodies):
                self._flush()
        elif isinstance(msg, wire.Pose):
            if self._pending is not None and self._pending.seq == msg.seq:
                self._pose = msg
                self._maybe_flush()
        elif isinstance(msg, wire.RigidBody):
            if self._pending is not None and self._pending.seq == msg.seq:
                self._bodies[msg.name] = (tuple(msg.position), tuple(msg.quaternion), float(msg.residual),
                                          bool(msg.tracked))
                self._maybe_flush()
        elif isinstance(msg, wire.SceneDescription):
            scene = Scene.from_models(msg.models)
            self.fps = msg.fps
            if scene != self.scene:
                self.scene = scene
            if self.natnet is not None:
                self.natnet.set_scene(scene)
            if self.lsl is None and self.lsl_cfg is not None:
                self.lsl = LslOutlets(self.lsl_cfg, scene, msg.fps, msg.rig)

    def _maybe_flush(self) -> None:
        """The pending frame goes out once its pose and every rigid body's pose came (they follow it at once)."""
        if (self.scene.joints and self._pose is None) or len(self._bodies) < len(self.scene.bodies):
            return
        self._flush()

    def _flush(self) -> None:
        if self._pending is not None:
            self._emit(self._pending, self._pose, self._bodies or None)
            self._pending = None

    def _emit(self, f: wire.Frame3D, pose: wire.Pose | None, bodies: dict | None) -> None:
        fd = FrameData(frame=f.frame, ids=f.ids, xyz_mm=f.xyz, residual_mm=f.residual, labels=f.labels,
                       timestamp_s=f.published_ns / 1e9, exposure_ns=f.exposure_ns, received_ns=f.received_ns,
                       published_ns=f.published_ns, joints_mm=None if pose is None else np.asarray(pose.joints),
                       bodies=bodies)
        # LSL first: its transport (liblsl's TCP threads) is the slower of the two
        if self.lsl is not None:
            self.lsl.push(fd)
        if self.natnet is not None:
            self.natnet.send_frame(fd)
        self.frames_out += 1
        self.lag_ns.append(time.time_ns() - f.published_ns)

    def report(self) -> dict[str, Any]:
        lag = np.array(self.lag_ns[-10000:], float) / 1e6
        return {"frames_in": self.frames_in, "frames_out": self.frames_out,
                "malformed": self.decoder.rejected, "errors": self.errors, "last_error": self.last_error,
                "natnet_clients": len(self.natnet.clients) if self.natnet is not None else 0,
                "lag_ms_p50": float(np.percentile(lag, 50)) if lag.size else 0.0}

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        self.sub.close(linger=0)
        if self.natnet is not None:
            self.natnet.close()
        if self.lsl is not None:
            self.lsl.close()

    def __enter__(self) -> StreamBridge:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ------------------------------------------------------------------------------------------ CLI
def add_stream_options(p: Any) -> None:
    """--natnet / --lsl and their settings (serve, demo, tracker)."""
    g = p.add_argument_group("live streams in the field's protocols (docs/protocol.md)")
    g.add_argument("--natnet", action="store_true",
                   help="serve NatNet (OptiTrack) on UDP: command port 1510, data port 1511, multicast 239.255.42.99")
    g.add_argument("--natnet-ports", default="1510,1511", metavar="CMD,DATA",
                   help="NatNet command and data ports (default 1510,1511; command 0 = any free port)")
    g.add_argument("--natnet-group", default="239.255.42.99",
                   help="NatNet multicast group ('' = unicast only; default 239.255.42.99)")
    g.add_argument("--natnet-version", default="4.1", choices=[f"{a}.{b}" for a, b in VERSIONS],
                   help="NatNet packet layout (default 4.1; clients may switch with 'Bitstream,X.Y')")
    g.add_argument("--lsl", action="store_true", help="LabStreamingLayer outlets (pylsl): markers, rigid bodies")
    g.add_argument("--lsl-slots", type=int, default=64, help="marker slots of the LSL outlet without a model")


def configs_from_args(args: Any, host: str = "127.0.0.1") -> tuple[NatNetConfig | None, LslConfig | None]:
    """The parsed stream options -> the configs (None = that stream is off)."""
    natnet = None
    if getattr(args, "natnet", False):
        try:
            cmd, data = (int(x) for x in str(args.natnet_ports).split(","))
        except ValueError as exc:
            raise ConfigError(f"--natnet-ports {args.natnet_ports!r}: expected CMD,DATA ports") from exc
        if not (0 <= cmd <= 65535 and 1 <= data <= 65535):
            raise ConfigError(f"--natnet-ports {args.natnet_ports!r}: ports are 0..65535 (data 1..65535)")
        major, minor = (int(x) for x in str(args.natnet_version).split("."))
        bind = host if host.startswith("127.") or host == "localhost" else "0.0.0.0"
        natnet = NatNetConfig(host="127.0.0.1" if bind == "localhost" else bind, command_port=cmd, data_port=data,
                              multicast_group=args.natnet_group, version=(major, minor))
    lsl = LslConfig(slots=max(1, int(args.lsl_slots))) if getattr(args, "lsl", False) else None
    return natnet, lsl


def bridge_from_args(args: Any, frames_endpoint: str, host: str = "127.0.0.1", keys: Any = None
                     ) -> StreamBridge | None:
    """The bridge the options ask for (None: no stream); ``keys``: the CURVE keys of the tracker's PUB."""
    natnet, lsl = configs_from_args(args, host)
    if natnet is None and lsl is None:
        return None
    return StreamBridge(frames_endpoint, natnet=natnet, lsl=lsl, keys=keys)


def describe(bridge: StreamBridge | None) -> str:
    """One line for the start-up banner: where the streams are."""
    if bridge is None:
        return ""
    parts = []
    if bridge.natnet is not None:
        c = bridge.natnet.cfg
        parts.append(f"natnet: command udp://{c.host}:{bridge.natnet_command_port} data port {c.data_port}"
                     + (f" multicast {c.multicast_group}" if c.multicast_group else " unicast")
                     + f" (NatNet {bridge.natnet.version[0]}.{bridge.natnet.version[1]})")
    if bridge.lsl_cfg is not None:
        parts.append("lsl: outlets '<rig> markers' (+ 'rigid bodies'), type Mocap")
    return "   ".join(parts)
