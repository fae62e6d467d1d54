"""CURVE keys and the ZAP handler: who may talk to the cage's ZeroMQ sockets, and as whom.

Every ZeroMQ socket that listens beyond loopback is encrypted and authenticated with ZeroMQ's
CURVE (libsodium, shipped with pyzmq).  One folder holds the keys (``cagecap keys``):

- on the server host, ``DIR/server.key`` + ``DIR/server.key_secret`` (the server's pair, also used
  by the tracker, trigger and local workers it starts) and ``DIR/clients/NAME.key``: the public
  keys the server admits, each with the cameras it may speak for (``cameras = "cam0,cam1"``);
- on a remote camera host, the folder ``DIR/workers/NAME/`` copied there: ``server.key`` (the
  server's public key only) and ``worker.key`` + ``worker.key_secret`` (that worker's pair).

The binding side of every data socket is the CURVE server (:meth:`CurveKeys.server_socket`); the
connecting side is the client (:meth:`CurveKeys.client_socket`).  A :class:`ZapHandler` runs on
the binding process's context and admits only known public keys; it names each connection by its
key's NAME, which a receiver reads per message as the ZAP ``User-Id`` (:func:`user_id`) and checks
with :meth:`CurveKeys.may_speak_for`: identity comes from the socket, never from the message.

Loopback-only pipelines may stay plain: :func:`require_keys` refuses a non-loopback bind without
keys, saying how to make them.
"""

from __future__ import annotations

import ipaddress
import re
import threading
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zmq
import zmq.auth
from cagecap.core.errors import ConfigError
from zmq.auth.thread import ThreadAuthenticator
from zmq.utils import z85

SERVER = "server"              # the User-Id of the server's own key (its tracker, trigger, local workers)
ZAP_DOMAIN = b"cagecap"
SERVER_PUBLIC = "server.key"
SERVER_SECRET = "server.key_secret"
WORKER_PUBLIC = "worker.key"
WORKER_SECRET = "worker.key_secret"
CLIENTS_DIR = "clients"        # public keys the server admits
WORKERS_DIR = "workers"        # one folder per worker, to copy to its host
KEYS_HINT = ("make keys with `cagecap keys init DIR` (and `cagecap keys add-worker NAME --keys DIR` for each "
             "remote worker), then pass --keys DIR or set network.keys in the rig")
KEYS_HELP = ("CURVE key folder (cagecap keys init / add-worker; default: the rig's network.keys); "
             "required when a socket is not loopback-only")
_NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
_META_RE = re.compile(r'^\s+([A-Za-z0-9_-]+)\s*=\s*"?([^"]*)"?\s*$')


@dataclass(frozen=True)
class Peer:
    """A public key the ZAP handler admits, the name it is known by and the cameras it may speak for."""

    name: str
    public: bytes                  # z85, 40 bytes
    cameras: tuple[str, ...] = ()  # empty: no camera (e.g. a third-party 3D-frame subscriber)


@dataclass(frozen=True)
class CurveKeys:
    """This process's CURVE pair, the server's public key, and the keys it admits (by name)."""

    path: Path
    name: str                      # SERVER, or the worker's NAME
    public: bytes
    secret: bytes
    server_public: bytes
    peers: Mapping[str, Peer] = field(default_factory=dict)

    @classmethod
    def load(cls, path: str | Path) -> CurveKeys:
        """A server key folder (server pair + clients/) or a worker's folder (worker pair + server.key)."""
        d = Path(path)
        if not (d / SERVER_PUBLIC).is_file():
            raise ConfigError(f"--keys {d}: no {SERVER_PUBLIC} there; {KEYS_HINT}")
        server_public, _ = _load_cert(d / SERVER_PUBLIC)
        if (d / SERVER_SECRET).is_file():
            public, secret = _load_cert(d / SERVER_SECRET)
            if secret is None or public != server_public:
                raise ConfigError(f"--keys {d}: {SERVER_SECRET} does not match {SERVER_PUBLIC}")
            peers = {SERVER: Peer(SERVER, public, ("*",))}
            for cert in sorted((d / CLIENTS_DIR).glob("*.key")):
                key, _ = _load_cert(cert)
                meta = _metadata(cert)
                cams = tuple(c for c in meta.get("cameras", "").split(",") if c)
                peers[cert.stem] = Peer(cert.stem, key, cams)
            return cls(d, SERVER, public, secret, server_public, peers)
        if (d / WORKER_SECRET).is_file():
            public, secret = _load_cert(d / WORKER_SECRET)
            if secret is None:
                raise ConfigError(f"--keys {d}: {WORKER_SECRET} holds no secret key")
            name = _metadata(d / WORKER_SECRET).get("name", "worker")
            # a worker admits only the server (on its control socket)
            return cls(d, name, public, secret, server_public, {SERVER: Peer(SERVER, server_public)})
        raise ConfigError(f"--keys {d}: neither {SERVER_SECRET} (server) nor {WORKER_SECRET} (worker) is there; "
                          f"{KEYS_HINT}")

    # -- sockets ------------------------------------------------------------------------------------
    def server_socket(self, sock: zmq.Socket) -> zmq.Socket:
        """Make ``sock`` (before bind) a CURVE server with this process's pair; ZAP admits the peers."""
        sock.setsockopt(zmq.ZAP_DOMAIN, ZAP_DOMAIN)
        sock.setsockopt(zmq.CURVE_SECRETKEY, self.secret)
        sock.setsockopt(zmq.CURVE_PUBLICKEY, self.public)
        sock.setsockopt(zmq.CURVE_SERVER, 1)
        return sock

    def client_socket(self, sock: zmq.Socket, server_key: bytes | None = None) -> zmq.Socket:
        """Make ``sock`` (before connect) a CURVE client of ``server_key`` (default: the server's)."""
        sock.setsockopt(zmq.CURVE_SECRETKEY, self.secret)
        sock.setsockopt(zmq.CURVE_PUBLICKEY, self.public)
        sock.setsockopt(zmq.CURVE_SERVERKEY, server_key or self.server_public)
        return sock

    # -- identity -----------------------------------------------------------------------------------
    def may_speak_for(self, user: str | None, camera: str) -> bool:
        """Whether the connection authenticated as ``user`` may send ``camera``'s packets/heartbeats."""
        peer = self.peers.get(user or "")
        return peer is not None and ("*" in peer.cameras or camera in peer.cameras)

    def peer_key(self, user: str | None) -> bytes | None:
        """The public key of an authenticated peer (to reach its own CURVE server, e.g. a worker's REP)."""
        peer = self.peers.get(user or "")
        return None if peer is None else peer.public

    def zap(self, ctx: zmq.Context, only: Iterable[str] | None = None) -> ZapHandler:
        """Start (or share) the ZAP handler of ``ctx`` admitting these peers (default: all); close() it."""
        names = set(self.peers) if only is None else set(only)
        return ZapHandler.acquire(ctx, {p.public: p.name for n, p in self.peers.items() if n in names})


class ZapHandler:
    """The one ZAP handler of a context (ZeroMQ allows one), shared and reference-counted.

    ``denied`` counts the CURVE handshakes refused for an unknown key (a client without CURVE at
    all never gets this far: its handshake fails on the mechanism).
    """

    _lock = threading.Lock()
    _by_ctx: dict[int, ZapHandler] = {}

    def __init__(self, ctx: zmq.Context):
        self.ctx = ctx
        self.users: dict[bytes, str] = {}
        self.denied = 0
        self.refs = 0
        self._auth = _Authenticator(ctx, self)
        self._auth.start()
        self._auth.configure_curve_callback(ZAP_DOMAIN.decode(), credentials_provider=self)

    @classmethod
    def acquire(cls, ctx: zmq.Context, users: Mapping[bytes, str]) -> ZapHandler:
        with cls._lock:
            h = cls._by_ctx.get(id(ctx))
            if h is None or h.ctx is not ctx:
                h = cls._by_ctx[id(ctx)] = ZapHandler(ctx)
            h.users.update(users)
            h.refs += 1
            return h

    def callback(self, domain: str, key: bytes) -> bool:  # pyzmq's credentials-provider protocol
        ok = key in self.users
        if not ok:
            self.denied += 1
        return ok

    def close(self) -> None:
        with self._lock:
            self.refs -= 1
            if self.refs > 0:
                return
            if self._by_ctx.get(id(self.ctx)) is self:
                del self._by_ctx[id(self.ctx)]
        self._auth.stop()

    def __enter__(self) -> ZapHandler:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _Authenticator(ThreadAuthenticator):
    """pyzmq's ZAP thread, naming each connection by its key's NAME (the User-Id receivers read)."""

    def __init__(self, ctx: zmq.Context, handler: ZapHandler):
        super().__init__(ctx)
        self._handler = handler

    def curve_user_id(self, client_public_key: bytes) -> str:
        return self._handler.users.get(z85.encode(client_public_key), "")


def user_id(frame: Any) -> str:
    """The ZAP User-Id of a message frame received with ``copy=False`` ("" when there is none)."""
    try:
        return str(frame.get("User-Id"))
    except (zmq.ZMQError, AttributeError):
        return ""


def peer_address(frame: Any) -> str:
    """The IP address the message's connection comes from ("" when unknown)."""
    try:
        return str(frame.get("Peer-Address"))
    except (zmq.ZMQError, AttributeError):
        return ""


def endpoint_host(endpoint: str) -> str:
    """tcp://HOST:PORT -> HOST (no brackets); '' for non-tcp transports (ipc://, inproc://)."""
    if not endpoint.startswith("tcp://"):
        return ""
    rest = endpoint[len("tcp://"):]
    rest = rest.split(";", 1)[-1]  # "source;destination"
    host = rest.rsplit(":", 1)[0]
    return host.strip("[]")


def is_loopback_host(host: str) -> bool:
    if host in ("localhost", "ip6-localhost"):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def is_loopback_endpoint(endpoint: str) -> bool:
    """Whether a bind or connect endpoint stays on this machine (ipc/inproc, or a loopback address)."""
    if endpoint.startswith(("ipc://", "inproc://")):
        return True
    return is_loopback_host(endpoint_host(endpoint))


def require_keys(endpoint: str, keys: CurveKeys | None, what: str, verb: str = "listen on") -> None:
    """Refuse to listen on (or connect to) a non-loopback endpoint without keys (ConfigError saying how
    to make them): off loopback every cagecap socket speaks CURVE."""
    if keys is None and not is_loopback_endpoint(endpoint):
        raise ConfigError(f"{what}: refusing to {verb} {endpoint} without CURVE keys (anyone on the network "
                          f"could read and inject data); {KEYS_HINT}")


def load_keys(path: str | Path | None) -> CurveKeys | None:
    """A key folder -> CurveKeys, or None without one."""
    return CurveKeys.load(path) if path else None


def rig_keys_dir(network: Mapping[str, Any], rig_source: str | None, override: str | None = None) -> str | None:
    """The key folder a process of this rig uses: ``--keys`` over the rig's ``network.keys`` (relative to
    the rig file), or None (plain, loopback only)."""
    if override:
        return str(override)
    path = network.get("keys")
    if not path:
        return None
    p = Path(path)
    if not p.is_absolute() and rig_source:
        p = Path(rig_source).parent / p
    return str(p)


def rig_keys(network: Mapping[str, Any], rig_source: str | None, override: str | None = None) -> CurveKeys | None:
    """The keys of :func:`rig_keys_dir`, loaded."""
    return load_keys(rig_keys_dir(network, rig_source, override))


# -- key files (cagecap keys) ------------------------------------------------------------------------
def check_name(name: str) -> str:
    if not _NAME_RE.fullmatch(name) or name == SERVER:
        raise ConfigError(f"worker name {name!r}: expected [A-Za-z0-9][A-Za-z0-9_.-]{{0,63}}, not {SERVER!r}")
    return name


def init_keys(path: str | Path, overwrite: bool = False) -> CurveKeys:
    """Make the server key pair in ``path`` (refuses to replace one unless ``overwrite``)."""
    d = Path(path)
    if (d / SERVER_SECRET).exists() and not overwrite:
        raise ConfigError(f"{d / SERVER_SECRET} exists already (every worker would need the new key; "
                          "pass --force to replace it)")
    d.mkdir(parents=True, exist_ok=True)
    (d / CLIENTS_DIR).mkdir(exist_ok=True)
    zmq.auth.create_certificates(str(d), "server", metadata={"name": SERVER})
    (d / SERVER_SECRET).chmod(0o600)
    return CurveKeys.load(d)


def add_worker(path: str | Path, name: str, cameras: Iterable[str] = (), overwrite: bool = False) -> Path:
    """Make worker NAME's pair in ``path/workers/NAME/`` (with the server's public key: copy that folder
    to the worker's host) and admit its public key for ``cameras`` (default: the camera named NAME)."""
    d = Path(path)
    check_name(name)
    keys = CurveKeys.load(d)
    if keys.name != SERVER:
        raise ConfigError(f"--keys {d}: not a server key folder (no {SERVER_SECRET}); run cagecap keys init there")
    cams = tuple(cameras) or (name,)
    wdir = d / WORKERS_DIR / name
    if (d / CLIENTS_DIR / f"{name}.key").exists() and not overwrite:
        raise ConfigError(f"worker {name!r} has a key already ({d / CLIENTS_DIR / f'{name}.key'}); pass --force "
                          "to make a new one (the old one stops working)")
    wdir.mkdir(parents=True, exist_ok=True)
    meta = {"name": name, "cameras": ",".join(cams)}
    pub, sec = zmq.auth.create_certificates(str(wdir), "worker", metadata=meta)
    Path(sec).chmod(0o600)
    (wdir / SERVER_PUBLIC).write_bytes((d / SERVER_PUBLIC).read_bytes())
    (d / CLIENTS_DIR).mkdir(exist_ok=True)
    public, _ = _load_cert(Path(pub))
    # pyzmq writes no metadata into the public certificate: the cameras this key may speak for go here
    (d / CLIENTS_DIR / f"{name}.key").write_text(
        f"#   cagecap: the public key of worker {name}, admitted by this server\n"
        f"metadata\n    name = \"{name}\"\n    cameras = \"{','.join(cams)}\"\n"
        f"curve\n    public-key = \"{public.decode('ascii')}\"\n")
    return wdir


def _load_cert(path: Path) -> tuple[bytes, bytes | None]:
    try:
        public, secret = zmq.auth.load_certificate(str(path))
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: not a ZeroMQ certificate ({exc})") from exc
    if public is None or len(public) != 40:
        raise ConfigError(f"{path}: no public key")
    return public, secret


def _metadata(path: Path) -> dict[str, str]:
    """The ``metadata`` section of a ZeroMQ certificate file (key = "value" lines)."""
    out: dict[str, str] = {}
    section = ""
    for line in path.read_text().splitlines():
        if line and not line[0].isspace():
            section = line.strip()
            continue
        m = _META_RE.match(line)
        if m and section == "metadata":
            out[m.group(1)] = m.group(2)
    return out
