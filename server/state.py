"""The session lifecycle: a state enum and the transitions the operator may ask for.

The machine is pure logic (no I/O, no clock of its own) so that the server can hold it under a
lock and the tests can drive it directly.  An illegal request raises :class:`TransitionError`,
which the HTTP layer answers with 409 and the error's reason.

Not here: what a transition does to the processes (controller.py).
"""

from __future__ import annotations

import enum
import threading
from dataclasses import dataclass, field

from cagecap.core.errors import CagecapError


class SessionState(enum.StrEnum):
    """The session lifecycle's states; the value is the string /api/status reports."""

    IDLE = "idle"            # pipeline up (cameras streaming), no session
    STARTING = "starting"    # session requested; workers (re)configuring
    LIVE = "live"            # session running, not recording
    RECORDING = "recording"  # session running and written to the sessions folder
    STOPPING = "stopping"    # stop requested; waiting for workers to flush
    ERROR = "error"          # the last start or stop failed; ``reason`` says why


class TransitionError(CagecapError):
    """A lifecycle request that is not allowed in the current state (HTTP 409)."""


# Which state each request may start from.
_ALLOWED: dict[str, tuple[SessionState, ...]] = {
    "start": (SessionState.IDLE, SessionState.ERROR),
    "started": (SessionState.STARTING,),
    "stop": (SessionState.LIVE, SessionState.RECORDING),
    "stopped": (SessionState.STOPPING,),
}


@dataclass
class SessionInfo:
    """One session: its name, whether it records, start and stop times (ns since the epoch), its folder."""

    name: str
    record: bool
    started_ns: int
    path: str | None = None
    stopped_ns: int | None = None
    problems: list[str] = field(default_factory=list)  # e.g. "camera cam0: disk full on ... at frame N"


@dataclass
class SessionMachine:
    """Holds the state and the current session; every method is thread-safe."""

    state: SessionState = SessionState.IDLE
    session: SessionInfo | None = None
    last_session: SessionInfo | None = None
    reason: str | None = None  # why the machine is in ERROR
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def _check(self, request: str) -> None:
        if self.state in _ALLOWED[request]:
            return
        if request == "start" and self.session is not None:
            raise TransitionError(f"session {self.session.name!r} is already {self.state.value}; "
                                  "stop it first (POST /api/session/stop)")
        if request == "stop" and self.state is SessionState.IDLE:
            raise TransitionError("no session is running (state idle); start one first (POST /api/session/start)")
        raise TransitionError(f"cannot {request} while the session is {self.state.value}")

    def begin_start(self, info: SessionInfo) -> None:
        """idle or error -> starting, with session ``info`` (TransitionError otherwise)."""
        with self._lock:
            self._check("start")
            self.state, self.session, self.reason = SessionState.STARTING, info, None

    def finish_start(self) -> SessionState:
        """starting -> recording or live; returns the new state."""
        with self._lock:
            self._check("started")
            if self.session is None:
                raise TransitionError("no session is starting")
            self.state = SessionState.RECORDING if self.session.record else SessionState.LIVE
            return self.state

    def begin_stop(self) -> SessionInfo:
        """live or recording -> stopping; returns the session being stopped."""
        with self._lock:
            self._check("stop")
            if self.session is None:
                raise TransitionError("no session is running")
            self.state = SessionState.STOPPING
            return self.session

    def finish_stop(self, stopped_ns: int) -> SessionInfo | None:
        """stopping -> idle; the session gets ``stopped_ns`` and becomes ``last_session``."""
        with self._lock:
            self._check("stopped")
            done = self.session
            if done is not None:
                done.stopped_ns = stopped_ns
            self.state, self.session, self.last_session = SessionState.IDLE, None, done
            return done

    def problem(self, reason: str) -> None:
        """The running session lost part of its recording (e.g. a full disk): it goes on, and ``reason``
        and the session's ``problems`` say what happened."""
        with self._lock:
            if self.session is not None:
                self.session.problems.append(reason)
            self.reason = reason if self.reason is None else self.reason

    def fail(self, reason: str) -> None:
        """A start or stop went wrong: drop the session, keep the reason for /api/status."""
        with self._lock:
            if self.session is not None:
                self.last_session = self.session
            self.state, self.session, self.reason = SessionState.ERROR, None, reason
