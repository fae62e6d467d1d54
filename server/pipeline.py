"""What the server runs: the tracker and one capture worker per local camera, as `cagecap` children.

Endpoints: the server binds the stats SUB (workers connect their stats PUB), the tracker binds
the blob PULL (workers connect) and its 3D-frame PUB (the server connects).  With a non-loopback
bind the sockets listen on every interface so that workers on other hosts can connect.
"""

from __future__ import annotations

import socket
from dataclasses import dataclass
from pathlib import Path

from acquire.rig import Rig

from .security import is_loopback
from .supervisor import ProcessSpec, Supervisor, cagecap_argv

DEFAULT_PORTS = {"blobs": 5555, "frames": 5556, "stats": 5557}


def free_tcp_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def _port(endpoint: str) -> int:
    return int(endpoint.rsplit(":", 1)[1])


@dataclass(frozen=True)
class PipelineEndpoints:
    blobs: str            # tracker PULL (bound by the tracker), workers connect
    frames: str           # tracker PUB of 3D frames (bound by the tracker)
    stats_bind: str       # server SUB (bound by the server)
    stats_connect: str    # what local workers connect to

    @property
    def frames_connect(self) -> str:
        return self.frames.replace("tcp://*:", "tcp://127.0.0.1:").replace("tcp://0.0.0.0:", "tcp://127.0.0.1:")

    @property
    def blobs_connect(self) -> str:
        return self.blobs.replace("tcp://*:", "tcp://127.0.0.1:").replace("tcp://0.0.0.0:", "tcp://127.0.0.1:")

    @classmethod
    def from_rig(cls, rig: Rig, host: str = "127.0.0.1") -> PipelineEndpoints:
        net = dict(rig.network)
        iface = "127.0.0.1" if is_loopback(host) else "*"
        ports = {k: _port(net[f"{k}_endpoint"]) if f"{k}_endpoint" in net else p for k, p in DEFAULT_PORTS.items()}
        return cls(blobs=f"tcp://{iface}:{ports['blobs']}", frames=f"tcp://{iface}:{ports['frames']}",
                   stats_bind=f"tcp://{iface}:{ports['stats']}", stats_connect=f"tcp://127.0.0.1:{ports['stats']}")

    @classmethod
    def random(cls) -> PipelineEndpoints:
        """Free loopback ports (tests, and the demo when the default ports are taken)."""
        b, f, s = (free_tcp_port() for _ in range(3))
        return cls(blobs=f"tcp://127.0.0.1:{b}", frames=f"tcp://127.0.0.1:{f}",
                   stats_bind=f"tcp://127.0.0.1:{s}", stats_connect=f"tcp://127.0.0.1:{s}")

    def public(self) -> dict:
        """What a remote worker needs (GET /api/status)."""
        return {"blobs": self.blobs, "frames": self.frames, "stats": self.stats_bind}


class Pipeline:
    """Builds and (re)launches the child processes under a :class:`Supervisor`."""

    def __init__(self, rig: Rig, endpoints: PipelineEndpoints, local_cameras: tuple[str, ...],
                 supervisor: Supervisor, *, worker_args: tuple[str, ...] = (), tracker_args: tuple[str, ...] = ()):
        self.rig = rig
        self.rig_path = str(rig.source_path)
        self.endpoints = endpoints
        self.local_cameras = local_cameras
        self.supervisor = supervisor
        self.worker_args = worker_args
        self.tracker_args = tracker_args

    def tracker_spec(self) -> ProcessSpec:
        argv = cagecap_argv("tracker", "--rig", self.rig_path, "--bind", self.endpoints.blobs,
                            "--publish", self.endpoints.frames, "--stats", self.endpoints.stats_connect,
                            *self.tracker_args)
        return ProcessSpec("tracker", argv)

    def worker_spec(self, cam: str, record_to: Path | None) -> ProcessSpec:
        argv = cagecap_argv("worker", "--rig", self.rig_path, "--cameras", cam,
                            "--connect", self.endpoints.blobs_connect, "--stats", self.endpoints.stats_connect,
                            *self.worker_args)
        if record_to is not None:
            argv = (*argv, "--record", str(record_to))
        return ProcessSpec(f"worker-{cam}", argv)

    def launch(self, record_to: Path | None) -> None:
        self.supervisor.start(self.tracker_spec())
        for cam in self.local_cameras:
            self.supervisor.start(self.worker_spec(cam, record_to))

    def relaunch_workers(self, record_to: Path | None) -> None:
        for cam in self.local_cameras:
            self.supervisor.stop(f"worker-{cam}")
        for cam in self.local_cameras:
            self.supervisor.start(self.worker_spec(cam, record_to))

    def finish_recording(self, path: Path) -> None:
        """Nothing to do when each worker finalises its own camera folder on exit."""
