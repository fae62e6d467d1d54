"""What the server runs: the tracker and one capture worker per local camera, as `cagecap` children.

Endpoints: the server binds the stats SUB (workers connect their stats PUB), the tracker binds
the blob PULL (workers connect) and its 3D-frame PUB (the server connects).  With a non-loopback
bind the sockets listen on every interface so that workers on other hosts can connect.

Not here: keeping the processes alive (supervisor.py) or deciding when to relaunch them
(controller.py).
"""

from __future__ import annotations

import importlib.util
import socket
import sys
from dataclasses import dataclass, replace
from pathlib import Path

from cagecap.core.errors import ConfigError
from cagecap.core.rig import Rig
from cagecap.server.security import is_loopback
from cagecap.server.supervisor import ProcessSpec, Supervisor, cagecap_argv

DEFAULT_PORTS = {"blobs": 5555, "stats": 5556, "frames": 5557}  # as track.service and docs/protocol.md
DEFAULT_TRIGGER_PORT = 5560
DEFAULT_STATUS_PORT = 5558


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port the kernel reported free on ``host`` a moment ago (it may be taken before it is bound)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def free_tcp_ports(n: int, host: str = "127.0.0.1") -> list[int]:
    """``n`` distinct free TCP ports on ``host``: all held open at once, so no two are the same port
    (each may still be taken by another process before its owner binds it)."""
    socks = [socket.socket(socket.AF_INET, socket.SOCK_STREAM) for _ in range(n)]
    try:
        for s in socks:
            s.bind((host, 0))
        return [int(s.getsockname()[1]) for s in socks]
    finally:
        for s in socks:
            s.close()


def _port(endpoint: str) -> int:
    return int(endpoint.rsplit(":", 1)[1])


@dataclass(frozen=True)
class PipelineEndpoints:
    """The ZeroMQ addresses of one pipeline, with who binds and who connects each."""

    blobs: str            # tracker PULL (bound by the tracker), workers connect
    frames: str           # tracker PUB of 3D frames (bound by the tracker)
    stats_bind: str       # server SUB (bound by the server)
    stats_connect: str    # what local workers connect to
    trigger: str = f"tcp://127.0.0.1:{DEFAULT_TRIGGER_PORT}"  # software trigger master PUB (bound by it)
    tracker_status: str = f"tcp://127.0.0.1:{DEFAULT_STATUS_PORT}"  # tracker host REP (loopback only)

    # The three *_connect properties share one shape (a bind address -> what a local client dials); they
    # stay three named properties so that callers read them like the fields above.
    @property
    def frames_connect(self) -> str:
        """The tracker's 3D-frame PUB as the server dials it (a wildcard bind -> 127.0.0.1)."""
        return _local(self.frames)

    @property
    def blobs_connect(self) -> str:
        """The tracker's blob PULL as a local worker dials it."""
        return _local(self.blobs)

    @property
    def trigger_connect(self) -> str:
        """The trigger master's PUB as a local worker dials it."""
        return _local(self.trigger)

    @classmethod
    def from_rig(cls, rig: Rig, host: str = "127.0.0.1") -> PipelineEndpoints:
        """Endpoints from the rig's ``network`` section (default ports otherwise); a non-loopback ``host`` binds
        every interface.
        """
        net = dict(rig.network)
        iface = "127.0.0.1" if is_loopback(host) else "*"
        ports = {k: _port(net[f"{k}_endpoint"]) if f"{k}_endpoint" in net else p for k, p in DEFAULT_PORTS.items()}
        trig = _port(rig.sync.trigger_endpoint) if rig.sync.trigger_endpoint.startswith("tcp://") \
            else DEFAULT_TRIGGER_PORT
        return cls(blobs=f"tcp://{iface}:{ports['blobs']}", frames=f"tcp://{iface}:{ports['frames']}",
                   stats_bind=f"tcp://{iface}:{ports['stats']}", stats_connect=f"tcp://127.0.0.1:{ports['stats']}",
                   trigger=f"tcp://{iface}:{trig}")

    @classmethod
    def random(cls) -> PipelineEndpoints:
        """Free loopback ports (tests, and the demo when the default ports are taken)."""
        b, f, s, t, q = free_tcp_ports(5)
        return cls(blobs=f"tcp://127.0.0.1:{b}", frames=f"tcp://127.0.0.1:{f}",
                   stats_bind=f"tcp://127.0.0.1:{s}", stats_connect=f"tcp://127.0.0.1:{s}",
                   trigger=f"tcp://127.0.0.1:{t}", tracker_status=f"tcp://127.0.0.1:{q}")

    def public(self) -> dict:
        """What a remote worker or a client needs (GET /api/status ``endpoints``, docs/protocol.md)."""
        return {"blobs": self.blobs, "frames": self.frames, "stats": self.stats_bind, "trigger": self.trigger}

    def with_ports(self, ports: dict[str, int]) -> PipelineEndpoints:
        """These endpoints with some ports pinned (``--ports``): keys of PORT_NAMES."""
        unknown = sorted(set(ports) - set(PORT_NAMES))
        if unknown:
            raise ConfigError(f"--ports: unknown name {', '.join(unknown)} (one of {', '.join(PORT_NAMES)})")
        new = {}
        for name, attrs in PORT_NAMES.items():
            if name in ports:
                for attr in attrs:
                    new[attr] = f"{getattr(self, attr).rsplit(':', 1)[0]}:{int(ports[name])}"
        return replace(self, **new)


# --ports names -> the fields that carry that port (stats: the bound SUB and what local workers connect to)
PORT_NAMES: dict[str, tuple[str, ...]] = {"blobs": ("blobs",), "frames": ("frames",),
                                          "stats": ("stats_bind", "stats_connect"), "trigger": ("trigger",),
                                          "status": ("tracker_status",)}


def parse_ports(text: str) -> dict[str, int]:
    """``"frames=5557,blobs=5555"`` -> {"frames": 5557, "blobs": 5555}; ConfigError naming the bad item."""
    out: dict[str, int] = {}
    for item in (t.strip() for t in text.split(",")):
        if not item:
            continue
        name, _, val = item.partition("=")
        try:
            port = int(val)
        except ValueError:
            port = -1
        if not 1 <= port <= 65535:
            raise ConfigError(f"--ports {item!r}: expected NAME=PORT with a port 1..65535 "
                              f"(names: {', '.join(PORT_NAMES)})")
        out[name.strip()] = port
    return out


def _local(endpoint: str) -> str:
    """A bind address as a local client connects to it."""
    return endpoint.replace("tcp://*:", "tcp://127.0.0.1:").replace("tcp://0.0.0.0:", "tcp://127.0.0.1:")


def tracker_available() -> bool:
    """True when the tracker service (cagecap.track.service) is installed."""
    try:
        return importlib.util.find_spec("cagecap.track.service") is not None
    except ModuleNotFoundError:
        return False


class Pipeline:
    """Builds and (re)launches the child processes under a :class:`Supervisor`."""

    def __init__(self, rig: Rig, endpoints: PipelineEndpoints, local_cameras: tuple[str, ...],
                 supervisor: Supervisor, *, worker_args: tuple[str, ...] = (), tracker_args: tuple[str, ...] = (),
                 model: str | None = None, keys: str | None = None):
        self.rig = rig
        self.keys_args: tuple[str, ...] = ("--keys", str(Path(keys).resolve())) if keys else ()  # CURVE folder
        self.rig_path = str(rig.source_path)
        self.endpoints = endpoints
        self.local_cameras = local_cameras
        self.supervisor = supervisor
        self.worker_args = worker_args
        self.tracker_args = tracker_args
        self.notes: list[str] = []  # what was not launched, and why (GET /api/status)
        self.model = model

    def tracker_spec(self) -> ProcessSpec:
        """The tracker host process: the tracker loop plus its status socket."""
        argv = (sys.executable, "-m", "cagecap.server.tracker_host", "--rig", self.rig_path,
                "--blobs", self.endpoints.blobs,
                "--frames", self.endpoints.frames, "--status", self.endpoints.tracker_status,
                *(("--model", self.model) if self.model else ()), *self.keys_args, *self.tracker_args)
        return ProcessSpec("tracker", argv)

    @property
    def software_sync(self) -> bool:
        """True when the rig's sync mode is software (a trigger master runs)."""
        return self.rig.sync.mode == "software"

    def trigger_spec(self) -> ProcessSpec:
        """The software trigger master (`cagecap trigger`)."""
        return ProcessSpec("trigger", cagecap_argv("trigger", "--rig", self.rig_path, "--bind", self.endpoints.trigger,
                                                   *self.keys_args))

    def worker_spec(self, cam: str, record_to: Path | None) -> ProcessSpec:
        """The capture worker of camera ``cam``; with ``record_to`` it records into that session folder."""
        argv = cagecap_argv("worker", "--rig", self.rig_path, "--cameras", cam,
                            "--connect", self.endpoints.blobs_connect, "--stats", self.endpoints.stats_connect,
                            *(("--trigger", self.endpoints.trigger_connect) if self.software_sync else ()),
                            *self.keys_args, *self.worker_args)
        if record_to is not None:
            argv = (*argv, "--record", str(record_to))
        return ProcessSpec(f"worker-{cam}", argv)

    def launch(self, record_to: Path | None) -> None:
        """Start the tracker (if installed and every camera is calibrated, else a note says why not), the trigger
        master (software sync) and one worker per local camera.
        """
        if not tracker_available():
            self.notes.append("tracker not started: track.service is not installed")
        elif not all(c.calibrated for c in self.rig.cameras):
            missing = ", ".join(c.id for c in self.rig.cameras if not c.calibrated)
            self.notes.append(f"tracker not started: cameras {missing} have no calibration (K, dist, rvec, tvec); "
                              "camera health and recording work without it (cagecap calibrate)")
        else:
            self.supervisor.start(self.tracker_spec())
        if self.software_sync:
            self.supervisor.start(self.trigger_spec())
        for cam in self.local_cameras:
            self.supervisor.start(self.worker_spec(cam, record_to))

    def stop_workers(self) -> dict[str, int | None]:
        """Stop every local worker (a recording worker closes its files on the way); camera -> exit code."""
        codes = self.supervisor.stop_many([f"worker-{cam}" for cam in self.local_cameras])
        return {name.removeprefix("worker-"): rc for name, rc in codes.items()}

    def start_workers(self, record_to: Path | None) -> None:
        """Start one worker per local camera, recording into ``record_to`` when given."""
        for cam in self.local_cameras:
            self.supervisor.start(self.worker_spec(cam, record_to))
