"""A NatNet server (OptiTrack's streaming protocol) fed by cagecap's 3D frames.

NatNet clients (Motive's SDK, the Unity/Unreal/MotionBuilder/ROS plug-ins, the ``natnet`` PyPI
client) connect to the **command port** (UDP, default 1510) and receive **frames of data** on the
**data port** (default 1511): by multicast (group 239.255.42.99, sent on the bound interface) and
by unicast to every client that sends ``NAT_KEEPALIVE`` (as unicast clients do), and without a
multicast group also to every client that sent ``NAT_CONNECT`` (to the address it sent from).
Every packet is ``uint16 message id, uint16 payload bytes, payload``, little endian.

Answered requests: ``NAT_CONNECT`` (0) -> ``NAT_SERVERINFO`` (1); ``NAT_REQUEST_MODELDEF`` (4) ->
``NAT_MODELDEF`` (5); ``NAT_REQUEST_FRAMEOFDATA`` (6) -> the latest ``NAT_FRAMEOFDATA`` (7);
``NAT_REQUEST`` (2) -> ``NAT_RESPONSE`` (3) (``Bitstream,X.Y`` switches the layout to 3.1, 4.0 or 4.1
for every client, other commands answer 0 = done); ``NAT_KEEPALIVE`` (10) registers a unicast
client; ``NAT_DISCONNECT`` (9) removes it; anything else -> ``NAT_UNRECOGNIZED_REQUEST`` (100).

Layouts (``version``): 3.x and 4.0 write sections without sizes; 4.1 writes a byte count after
every section count and every description type, the asset section, and the precision timestamp.
Units are metres (NatNet's), quaternions ``(qx, qy, qz, qw)``.  What cagecap sends:

- marker set ``all`` (every marker of the frame) and, with an actor model, one marker set named as
  the skeleton with the model's labels in model order (missing markers as NaN);
- labelled markers: every marker, id = ``model_id << 16 | marker_id``.  A marker the model named is
  ``model_id = 1`` (the skeleton), ``marker_id`` = its index in the model's labels + 1; any other
  marker is unlabelled: ``model_id = 0``, ``marker_id`` = tracker id modulo 65536, parameter bit
  0x10 set, and also listed in the legacy "other markers" section.  ``size`` = 0.014 m, residual m;
- rigid bodies: the model's rigid bodies (SceneDescription.models) with the tracker's poses
  (wire.RigidBody), or posed here from their labelled markers (track.rigid.solve_poses) when the
  tracker publishes none; tracking-valid bit 0x01 only when posed;
- skeletons: the model's skeleton, one bone per joint (id ``1 << 16 | joint + 1``) at the joint's
  **world** position with identity orientation (cagecap publishes joint positions, not rotations).

Not here: the ZeroMQ side (track.streams feeds this).  Packing is array code (numpy records).
"""

from __future__ import annotations

import socket
import struct
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from cagecap.core.errors import ConfigError

NAT_CONNECT, NAT_SERVERINFO, NAT_REQUEST, NAT_RESPONSE = 0, 1, 2, 3
NAT_REQUEST_MODELDEF, NAT_MODELDEF, NAT_REQUEST_FRAMEOFDATA, NAT_FRAMEOFDATA = 4, 5, 6, 7
NAT_MESSAGESTRING, NAT_DISCONNECT, NAT_KEEPALIVE, NAT_UNRECOGNIZED_REQUEST = 8, 9, 10, 100
DESC_MARKERSET, DESC_RIGIDBODY, DESC_SKELETON = 0, 1, 2

VERSIONS = ((3, 1), (4, 0), (4, 1))
SKELETON_ID = 1
MARKER_SIZE_M = 0.014
PARAM_UNLABELED = 0x10
PARAM_MODEL_SOLVED = 0x04
PARAM_HAS_MODEL = 0x08
SERVER_VERSION = (1, 0, 0, 0)

_LABELED = np.dtype([("id", "<u4"), ("pos", "<f4", (3,)), ("size", "<f4"), ("param", "<u2"), ("res", "<f4")])
_RIGID = np.dtype([("id", "<u4"), ("pos", "<f4", (3,)), ("rot", "<f4", (4,)), ("err", "<f4"), ("param", "<u2")])


@dataclass(frozen=True)
class NatNetConfig:
    """Where and how the server streams (rig file or CLI: ``--natnet``)."""

    host: str = "127.0.0.1"          # command socket and the multicast interface
    command_port: int = 1510
    data_port: int = 1511
    multicast_group: str = "239.255.42.99"   # "" = unicast only
    version: tuple[int, int] = (4, 1)
    client_timeout_s: float = 10.0   # a unicast client that sent nothing for this long is dropped
    app_name: str = "cagecap"

    def __post_init__(self) -> None:
        if tuple(self.version) not in VERSIONS:
            raise ConfigError(f"natnet version {self.version}: expected one of "
                              f"{', '.join(f'{a}.{b}' for a, b in VERSIONS)}")


@dataclass
class Scene:
    """What the frames refer to, from the latest SceneDescription: the skeleton and rigid bodies."""

    labels: tuple[str, ...] = ()            # the model's marker labels (model order)
    skeleton: str = ""
    joints: tuple[str, ...] = ()
    parents: tuple[int, ...] = ()
    offsets_mm: tuple[tuple[float, ...], ...] = ()   # (J, 3) rest offsets from the parent joint
    bodies: tuple[Mapping[str, Any], ...] = ()

    @classmethod
    def from_models(cls, models: Sequence[Mapping[str, Any]]) -> Scene:
        sk = next((m for m in models if m.get("kind") == "skeleton"), None)
        bodies = tuple(m for m in models if m.get("kind") == "rigid_body")
        if sk is None:
            return cls(bodies=bodies)
        return cls(labels=tuple(sk.get("labels", ())), skeleton=str(sk.get("name", "skeleton")),
                   joints=tuple(sk.get("joints", ())), parents=tuple(int(p) for p in sk.get("parents", ())),
                   offsets_mm=tuple(tuple(float(x) for x in row) for row in sk.get("offsets_mm", ())),
                   bodies=bodies)


def _s(text: str) -> bytes:
    return text.encode("utf-8", "replace") + b"\0"


def packet(message_id: int, payload: bytes) -> bytes:
    if len(payload) > 0xFFFF:
        raise ValueError(f"NatNet packet of {len(payload)} bytes exceeds 65535")
    return struct.pack("<HH", message_id, len(payload)) + payload


def server_info(cfg: NatNetConfig, version: tuple[int, int]) -> bytes:
    """NAT_SERVERINFO: app name (256 bytes), server version, NatNet version, connection info."""
    name = cfg.app_name.encode("ascii", "replace")[:255].ljust(256, b"\0")
    group = socket.inet_aton(cfg.multicast_group) if cfg.multicast_group else b"\0\0\0\0"
    payload = (name + bytes(SERVER_VERSION) + bytes((version[0], version[1], 0, 0))
               + struct.pack("<BHB", 1, cfg.data_port, 1 if cfg.multicast_group else 0) + group)
    return packet(NAT_SERVERINFO, payload)


def _sized(version: tuple[int, int], count: int, body: bytes) -> bytes:
    """A section: its count, (4.1+) its byte size, its body."""
    return struct.pack("<I", count) + (struct.pack("<I", len(body)) if version >= (4, 1) else b"") + body


def model_def(scene: Scene, version: tuple[int, int]) -> bytes:
    """NAT_MODELDEF: marker sets ``all`` (+ the model's), the rigid bodies, the skeleton."""
    descs: list[tuple[int, bytes]] = [(DESC_MARKERSET, _s("all") + struct.pack("<I", 0))]
    if scene.labels:
        descs.append((DESC_MARKERSET, _s(scene.skeleton) + struct.pack("<I", len(scene.labels))
                      + b"".join(_s(lab) for lab in scene.labels)))
    for k, b in enumerate(scene.bodies):
        ref = np.asarray(b.get("reference_mm", []), float).reshape(-1, 3) / 1000.0
        labels = list(b.get("labels", []))
        descs.append((DESC_RIGIDBODY, _rigid_desc(str(b.get("name", f"body{k}")), 100 + k, -1,
                                                  np.zeros(3), ref - ref.mean(axis=0) if ref.size else ref,
                                                  labels, version)))
    if scene.joints:
        off = np.zeros((len(scene.joints), 3))
        off[: len(scene.offsets_mm)] = np.asarray(scene.offsets_mm, float).reshape(-1, 3)[: len(scene.joints)]
        bones = b"".join(_rigid_desc(j, i + 1, (p + 1) if p >= 0 else 0, off[i] / 1000.0, np.zeros((0, 3)), [],
                                     version)
                         for i, (j, p) in enumerate(zip(scene.joints, scene.parents)))
        descs.append((DESC_SKELETON, _s(scene.skeleton) + struct.pack("<II", SKELETON_ID, len(scene.joints)) + bones))
    body = b"".join(struct.pack("<I", t) + (struct.pack("<I", len(d)) if version >= (4, 1) else b"") + d
                    for t, d in descs)
    return packet(NAT_MODELDEF, struct.pack("<I", len(descs)) + body)


def _rigid_desc(name: str, rid: int, parent: int, pos_m: np.ndarray, markers_m: np.ndarray, labels: list[str],
                version: tuple[int, int]) -> bytes:
    out = _s(name) + struct.pack("<ii3f", rid, parent, *[float(x) for x in pos_m])
    n = markers_m.shape[0]
    out += struct.pack("<I", n) + np.asarray(markers_m, "<f4").tobytes() + struct.pack(f"<{n}I", *range(1, n + 1))
    if version >= (4, 0):
        out += b"".join(_s(lab) for lab in labels[:n]) + b"".join(_s("") for _ in range(n - len(labels[:n])))
    return out


@dataclass(frozen=True)
class FrameData:
    """One frame as NatNet needs it: the Frame3D's arrays and, when there is one, the pose."""

    frame: int
    ids: np.ndarray          # (K,) int
    xyz_mm: np.ndarray       # (K, 3)
    residual_mm: np.ndarray  # (K,)
    labels: tuple[str, ...]
    timestamp_s: float
    exposure_ns: int = 0
    received_ns: int = 0
    published_ns: int = 0
    joints_mm: np.ndarray | None = None   # (J, 3) world, NaN = not fitted
    # the tracker's poses of the model's rigid bodies (wire.RigidBody), by name: position mm,
    # quaternion (w, x, y, z), residual mm, tracked; None = not published (posed here from the labels)
    bodies: Mapping[str, tuple[tuple[float, ...], tuple[float, ...], float, bool]] | None = None


def frame_of_data(fd: FrameData, scene: Scene, version: tuple[int, int], models_changed: bool = False) -> bytes:
    """NAT_FRAMEOFDATA for one frame (layout of ``version``)."""
    K = int(fd.ids.size)
    xyz_m = np.asarray(fd.xyz_mm, np.float64).reshape(K, 3) / 1000.0
    index = {lab: i for i, lab in enumerate(scene.labels)}
    model_idx = np.array([index.get(lab, -1) for lab in fd.labels] if len(fd.labels) == K else [-1] * K, np.int64)
    named = model_idx >= 0
    # marker sets: "all", then the model's in model order
    sets = _s("all") + struct.pack("<I", K) + xyz_m.astype("<f4").tobytes()
    n_sets = 1
    if scene.labels:
        mpos = np.full((len(scene.labels), 3), np.nan, "<f4")
        mpos[model_idx[named]] = xyz_m[named]
        sets += _s(scene.skeleton) + struct.pack("<I", len(scene.labels)) + mpos.tobytes()
        n_sets += 1
    out = struct.pack("<I", int(fd.frame) & 0xFFFFFFFF)
    out += _sized(version, n_sets, sets)
    other = xyz_m[~named].astype("<f4")
    out += _sized(version, other.shape[0], other.tobytes())
    out += _sized(version, *_rigid_bodies(fd, scene))
    out += _sized(version, *_skeleton(fd, scene))
    if version >= (4, 1):
        out += _sized(version, 0, b"")  # assets
    lab = np.zeros(K, _LABELED)
    lab["id"] = np.where(named, (SKELETON_ID << 16) | (model_idx + 1), np.asarray(fd.ids, np.int64) & 0xFFFF)
    lab["pos"] = xyz_m
    lab["size"] = MARKER_SIZE_M
    lab["param"] = np.where(named, PARAM_HAS_MODEL | PARAM_MODEL_SOLVED, PARAM_UNLABELED)
    lab["res"] = np.asarray(fd.residual_mm, np.float64) / 1000.0
    out += _sized(version, K, lab.tobytes())
    out += _sized(version, 0, b"")  # force plates
    out += _sized(version, 0, b"")  # devices
    # suffix: timecode, subframe, timestamp (s), camera mid-exposure / data received / transmit stamps
    out += struct.pack("<IId3Q", 0, 0, float(fd.timestamp_s), max(0, fd.exposure_ns), max(0, fd.received_ns),
                       max(0, fd.published_ns))
    if version >= (4, 1):
        out += struct.pack("<II", fd.published_ns // 1_000_000_000, fd.published_ns % 1_000_000_000)
    out += struct.pack("<H", 0x02 if models_changed else 0)
    return packet(NAT_FRAMEOFDATA, out)


def body_poses(fd: FrameData, bodies: Sequence[Mapping[str, Any]]
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The rigid bodies' poses -> (B, 3) mm centre of their reference markers, (B, 4) unit quaternion
    (w, x, y, z), (B,) RMS residual mm, (B,) ok.  The tracker's poses (``fd.bodies``) when it sent
    them, else posed here from the frame's labelled markers."""
    from cagecap.track.rigid import quaternion_matrix, quaternions, solve_poses

    by_label = {lab: i for i, lab in enumerate(fd.labels)}
    B = len(bodies)
    t_all, q_all = np.full((B, 3), np.nan), np.tile([1.0, 0.0, 0.0, 0.0], (B, 1))
    res_all, ok_all = np.full(B, np.nan), np.zeros(B, bool)
    for k, b in enumerate(bodies):
        labels = list(b.get("labels", []))
        ref = np.asarray(b.get("reference_mm", []), float).reshape(-1, 3)
        pub = fd.bodies.get(str(b.get("name"))) if fd.bodies is not None else None
        if pub is not None:  # the tracker's own pose (continuity over frames, completion)
            pos, quat, resid_mm, tracked = pub
            if tracked and ref.size:
                # its origin is that of reference_mm; the streams' bodies are centred on their markers
                R = quaternion_matrix(np.asarray(quat, float))[0]
                t_all[k] = np.asarray(pos, float) + R @ ref.mean(axis=0)
                q_all[k], res_all[k], ok_all[k] = quat, resid_mm, True
            continue
        obs = np.full((len(labels), 3), np.nan)
        for j, lab in enumerate(labels):
            if lab in by_label:
                obs[j] = fd.xyz_mm[by_label[lab]]
        # the reference centred: the pose's translation is the body's centre
        R, t, resid, ok = solve_poses(ref - ref.mean(axis=0), obs)
        t_all[k], q_all[k], res_all[k], ok_all[k] = t[0], quaternions(R)[0], resid[0], ok[0]
    return t_all, q_all, res_all, ok_all


def _rigid_bodies(fd: FrameData, scene: Scene) -> tuple[int, bytes]:
    if not scene.bodies:
        return 0, b""
    t, q, resid, ok = body_poses(fd, scene.bodies)
    rec = np.zeros(len(scene.bodies), _RIGID)
    rec["id"] = 100 + np.arange(len(scene.bodies))
    rec["pos"] = np.nan_to_num(t / 1000.0)
    rec["rot"] = q[:, [1, 2, 3, 0]]                              # NatNet: qx, qy, qz, qw
    rec["err"] = np.where(ok, np.nan_to_num(resid) / 1000.0, 0.0)
    rec["param"] = ok.astype(np.uint16)
    return len(scene.bodies), rec.tobytes()


def _skeleton(fd: FrameData, scene: Scene) -> tuple[int, bytes]:
    if not scene.joints:
        return 0, b""
    J = len(scene.joints)
    bones = np.zeros(J, _RIGID)
    bones["id"] = (SKELETON_ID << 16) | np.arange(1, J + 1)
    bones["rot"] = (0.0, 0.0, 0.0, 1.0)
    if fd.joints_mm is not None and fd.joints_mm.shape == (J, 3):
        ok = np.all(np.isfinite(fd.joints_mm), axis=1)
        bones["pos"][ok] = fd.joints_mm[ok] / 1000.0
        bones["param"] = ok.astype(np.uint16)
    return 1, struct.pack("<II", SKELETON_ID, J) + bones.tobytes()


class NatNetServer:
    """The UDP sockets: commands answered by :meth:`serve_commands`, frames sent by :meth:`send_frame`."""

    def __init__(self, cfg: NatNetConfig):
        self.cfg = cfg
        self.version = tuple(cfg.version)
        self.scene = Scene()
        self.clients: dict[tuple[str, int], float] = {}  # unicast address -> last heard (monotonic)
        self.known: set[tuple[str, int]] = set()          # every address that sent a request
        self._models_changed = False
        self.last_frame: bytes | None = None
        self.frames_sent = 0
        self.bad_requests = 0
        self.cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
        self.data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
        try:
            self.cmd.bind((cfg.host, cfg.command_port))
            self.cmd.setblocking(False)
            self.data.bind((cfg.host, 0))
            if cfg.multicast_group:
                self.data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(cfg.host))
                self.data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
                # a loopback bind keeps the group on this host; otherwise one router hop at most
                self.data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL,
                                     0 if cfg.host.startswith("127.") else 1)
        except OSError as exc:
            self.close()
            raise ConfigError(f"natnet: cannot bind {cfg.host}:{cfg.command_port}: {exc.strerror} "
                              "(is Motive or another cagecap streaming? choose --natnet-port)") from exc
        self.command_port = int(self.cmd.getsockname()[1])

    def fileno(self) -> int:
        return self.cmd.fileno()

    def set_scene(self, scene: Scene) -> None:
        """A new scene: every client that ever asked gets the new model definitions at once, and the
        next frame says "tracked models changed" (suffix bit 0x02), as Motive does."""
        if scene == self.scene:
            return
        self.scene = scene
        self._models_changed = True
        pkt = model_def(scene, self.version)  # type: ignore[arg-type]
        for addr in list(self.known):
            self._reply(pkt, addr)

    def serve_commands(self) -> int:
        """Answer every request waiting on the command socket; returns how many were read."""
        n = 0
        while True:
            try:
                data, addr = self.cmd.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return n
            except OSError:
                return n
            n += 1
            self._request(data, addr)

    def _request(self, data: bytes, addr: tuple[str, int]) -> None:
        if len(data) < 4:
            self.bad_requests += 1
            return
        mid, size = struct.unpack_from("<HH", data)
        text = data[4:4 + size].split(b"\0", 1)[0].decode("utf-8", "replace")
        now = time.monotonic()
        if mid != NAT_DISCONNECT:
            self.known.add(addr)
        if mid == NAT_CONNECT:
            if not self.cfg.multicast_group:
                self.clients[addr] = now  # unicast only: every client that connects gets frames
            self._reply(server_info(self.cfg, self.version), addr)  # type: ignore[arg-type]
        elif mid == NAT_KEEPALIVE:
            self.clients[addr] = now
        elif mid == NAT_DISCONNECT:
            self.clients.pop(addr, None)
            self.known.discard(addr)
        elif mid == NAT_REQUEST_MODELDEF:
            self._reply(model_def(self.scene, self.version), addr)  # type: ignore[arg-type]
        elif mid == NAT_REQUEST_FRAMEOFDATA:
            if self.last_frame is not None:
                self._reply(self.last_frame, addr)
        elif mid == NAT_REQUEST:
            self._reply(packet(NAT_RESPONSE, struct.pack("<i", self._command(text))), addr)
        else:
            self.bad_requests += 1
            self._reply(packet(NAT_UNRECOGNIZED_REQUEST, b""), addr)

    def _command(self, text: str) -> int:
        """A NAT_REQUEST string -> the response code (0 = done, -1 = refused)."""
        if text.startswith("Bitstream,"):
            try:
                major, minor = (int(x) for x in text.split(",", 1)[1].split(".")[:2])
            except ValueError:
                return -1
            if (major, minor) not in VERSIONS:
                return -1
            self.version = (major, minor)
        return 0

    def _reply(self, pkt: bytes, addr: tuple[str, int]) -> None:
        try:
            self.cmd.sendto(pkt, addr)
        except OSError:
            self.clients.pop(addr, None)
            self.known.discard(addr)

    def send_frame(self, fd: FrameData) -> bytes:
        """Pack and send one frame to the multicast group and every live unicast client."""
        pkt = frame_of_data(fd, self.scene, self.version, self._models_changed)  # type: ignore[arg-type]
        self._models_changed = False
        self.last_frame = pkt
        if self.cfg.multicast_group:
            try:
                self.data.sendto(pkt, (self.cfg.multicast_group, self.cfg.data_port))
            except OSError:
                pass  # no multicast route: unicast clients still get the frame
        now = time.monotonic()
        for addr, seen in list(self.clients.items()):
            if now - seen > self.cfg.client_timeout_s:
                del self.clients[addr]
                continue
            try:
                self.cmd.sendto(pkt, addr)  # from the command port, where the client's requests went
            except OSError:
                del self.clients[addr]
        self.frames_sent += 1
        return pkt

    def close(self) -> None:
        for s in (self.cmd, self.data):
            try:
                s.close()
            except OSError:
                pass

    def __enter__(self) -> NatNetServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
