"""Requests to one capture worker's control socket (REQ -> the worker's REP), with a timeout.

A fresh REQ socket per request: REQ is a strict send/recv state machine, and after a timeout the
only safe thing is to close it; on loopback a connect costs well under a millisecond.  With CURVE
keys, a worker's REP is a CURVE server with that worker's own key: ``key_for(endpoint)`` gives it
(from the authenticated heartbeat that named the endpoint); an endpoint without a key is plain
(the server's own loopback sockets, e.g. the tracker's status REP).

Not here: which worker listens where (the aggregator reads it from the heartbeats) or what a
command does (acquire/worker.py).
"""

from __future__ import annotations

import itertools
import threading
from collections.abc import Callable

import zmq
from cagecap.core import wire
from cagecap.core.curve import CurveKeys
from cagecap.core.errors import AcquisitionError

DEFAULT_TIMEOUT_MS = 1500


class WorkerUnreachable(AcquisitionError):
    """The worker did not answer in time (HTTP 503/504)."""


class ControlClient:
    """Sends :class:`wire.Control` requests to workers' REP sockets; thread-safe, one REQ socket per request."""

    def __init__(self, context: zmq.Context | None = None, timeout_ms: int = DEFAULT_TIMEOUT_MS, *,
                 keys: CurveKeys | None = None, key_for: Callable[[str], bytes | None] | None = None):
        self._ctx = context or zmq.Context.instance()
        self.keys = keys
        self.key_for = key_for
        self.timeout_ms = timeout_ms
        self._ids = itertools.count(1)
        self._lock = threading.Lock()

    def request(self, endpoint: str, msg: wire.Control, timeout_ms: int | None = None) -> wire.Message:
        """Send ``msg`` to ``endpoint`` with a fresh request id and return the decoded reply.

        Raises :class:`WorkerUnreachable` when no answer comes within ``timeout_ms`` (default: the client's) and
        MessageError for a malformed reply.
        """
        with self._lock:
            rid = next(self._ids)
        msg = wire.Control(command=msg.command, request_id=rid, camera_id=msg.camera_id, params=msg.params)
        sock = self._ctx.socket(zmq.REQ)
        sock.setsockopt(zmq.LINGER, 0)
        t = self.timeout_ms if timeout_ms is None else timeout_ms
        sock.setsockopt(zmq.RCVTIMEO, t)
        sock.setsockopt(zmq.SNDTIMEO, t)
        server_key = self.key_for(endpoint) if self.keys is not None and self.key_for is not None else None
        if self.keys is not None and server_key is not None:
            self.keys.client_socket(sock, server_key)
        try:
            sock.connect(endpoint)
            sock.send_multipart(wire.encode(msg))
            frames = sock.recv_multipart()
        except zmq.Again as exc:
            raise WorkerUnreachable(f"worker at {endpoint} did not answer {msg.command!r} within {t} ms") from exc
        except zmq.ZMQError as exc:
            raise WorkerUnreachable(f"worker at {endpoint}: {exc}") from exc
        finally:
            sock.close(0)
        return wire.decode(frames)
