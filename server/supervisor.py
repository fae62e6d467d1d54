"""Starts the pipeline's processes (capture workers, tracker) and keeps them running.

Each process is described by a :class:`ProcessSpec` (an argv, usually ``python -m cagecap.server.cli
worker ...``).  A monitor thread polls them; one that exits while it should run is restarted
after a back-off (0.5 s doubling to 10 s, reset once it has run 30 s), and every crash is kept
as an event with its exit code and the tail of its log, which /api/status reports.  One that keeps
crashing (``crash_loop_after`` exits in a row, each within 30 s of its start) is not restarted
again: it shows as ``failed`` with its last error line.  Output goes to one log file per process
(never a pipe that could fill up and block the child).

Children die with the supervisor (core/orphans.py): every child is forked from one long-lived
thread with a parent-death signal, and is told the supervisor's pid for its own watchdog.

Not here: what to run (pipeline.py builds the specs) or when a session needs new processes
(controller.py).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from cagecap.core.errors import CagecapError
from cagecap.core.orphans import child_preexec, supervised_env

BACKOFF_FIRST_S = 0.5
BACKOFF_MAX_S = 10.0
STABLE_AFTER_S = 30.0
STOP_TIMEOUT_S = 5.0
CRASH_LOOP_AFTER = 5


@dataclass(frozen=True)
class ProcessSpec:
    """One supervised child: a unique name, its argv and extra environment, and whether to restart it."""

    name: str                      # unique, e.g. "worker-cam0" or "tracker"
    argv: tuple[str, ...]
    env: tuple[tuple[str, str], ...] = ()
    restart: bool = True


def cagecap_argv(*args: str) -> tuple[str, ...]:
    """argv running a cagecap subcommand with this interpreter (works without the console script)."""
    return (sys.executable, "-m", "cagecap.server.cli", *args)


@dataclass
class ProcessEvent:
    """Something that happened to a child (started, exited, restarted, gave-up), as /api/status lists it."""

    time_ns: int
    name: str
    kind: str                 # "started" | "exited" | "restarted" | "gave-up"
    returncode: int | None = None
    log_tail: str = ""

    def to_dict(self) -> dict:
        """The event as JSON: time_ns, process, event, returncode, log_tail."""
        return {"time_ns": self.time_ns, "process": self.name, "event": self.kind,
                "returncode": self.returncode, "log_tail": self.log_tail}


@dataclass
class _Proc:
    spec: ProcessSpec
    log_path: Path
    popen: subprocess.Popen | None = None
    started_mono: float = 0.0
    restarts: int = 0
    backoff_s: float = BACKOFF_FIRST_S
    restart_at: float | None = None
    last_returncode: int | None = None
    wanted: bool = True
    quick_exits: int = 0      # exits in a row, each soon after its start
    failed: bool = False      # crash loop: not restarted any more
    last_error: str = ""


def last_error_line(log_tail: str) -> str:
    """The last line of a child's log that says something (not our own "--- start" marker)."""
    for line in reversed(log_tail.splitlines()):
        line = line.strip()
        if line and not line.startswith("--- "):
            return line[:300]
    return ""


def _tail(path: Path, n_bytes: int = 2000) -> str:
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - n_bytes))
            return f.read().decode("utf-8", "replace")
    except OSError:
        return ""


class Supervisor:
    """Context manager owning a set of child processes; ``start(spec)`` adds one."""

    def __init__(self, log_dir: str | Path, *, poll_s: float = 0.2,
                 on_event: Callable[[ProcessEvent], None] | None = None, max_restarts: int = 50,
                 crash_loop_after: int = CRASH_LOOP_AFTER):
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.poll_s = poll_s
        self.on_event = on_event
        self.max_restarts = max_restarts
        self.crash_loop_after = crash_loop_after
        # one thread forks every child: a parent-death signal fires when the forking *thread* ends
        self._forker = ThreadPoolExecutor(1, thread_name_prefix="cagecap-fork")
        self._procs: dict[str, _Proc] = {}
        self._lock = threading.RLock()
        self._events: deque[ProcessEvent] = deque(maxlen=200)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._monitor, name="cagecap-supervisor", daemon=True)
        self._thread.start()

    # -- public -----------------------------------------------------------------------------
    def start(self, spec: ProcessSpec) -> None:
        """Spawn ``spec`` and supervise it (CagecapError if the name is supervised already or it cannot start)."""
        with self._lock:
            if spec.name in self._procs and self._procs[spec.name].wanted:
                raise CagecapError(f"process {spec.name!r} is already supervised")
            proc = _Proc(spec, self.log_dir / f"{spec.name}.log")
            self._procs[spec.name] = proc
            self._spawn(proc)

    def stop(self, name: str, timeout_s: float = STOP_TIMEOUT_S, *, interrupted: bool = False) -> int | None:
        """Ask one process to end (SIGINT, then SIGTERM, then SIGKILL); returns its exit code.
        ``interrupted``: SIGINT was sent already (never twice: a second one can land while the child's
        interpreter is finalising, with the default handler back, and kill it mid-cleanup)."""
        with self._lock:
            proc = self._procs.get(name)
            if proc is None:
                return None
            proc.wanted = False
            popen = proc.popen
        rc = _terminate(popen, timeout_s, interrupted) if popen is not None else None
        with self._lock:
            proc.last_returncode = rc
            self._procs.pop(name, None)
        return rc

    def stop_all(self, timeout_s: float = STOP_TIMEOUT_S) -> None:
        """Stop every supervised process, all signalled at once."""
        with self._lock:
            names = list(self._procs)
        self.stop_many(names, timeout_s)

    def stop_many(self, names: Sequence[str], timeout_s: float = STOP_TIMEOUT_S) -> dict[str, int | None]:
        """Stop several processes (all signalled first, so they wind down in parallel); name -> exit code."""
        with self._lock:
            popens = []
            for n in names:
                proc = self._procs.get(n)
                if proc is not None:
                    proc.wanted = False
                    popens.append(proc.popen)
        for p in popens:
            if p is not None and p.poll() is None:
                _signal(p, signal.SIGINT)
        return {n: self.stop(n, timeout_s, interrupted=True) for n in names}

    def events(self) -> list[dict]:
        """The last 200 process events, oldest first, as JSON."""
        with self._lock:
            return [e.to_dict() for e in self._events]

    def status(self) -> list[dict]:
        """One row per process: name, pid, state (running, restarting, exited), restarts, uptime, last exit code,
        log.
        """
        now = time.monotonic()
        with self._lock:
            out = []
            for p in self._procs.values():
                running = p.popen is not None and p.popen.poll() is None
                state = ("running" if running else "failed" if p.failed
                         else "restarting" if p.restart_at else "exited")
                out.append({"name": p.spec.name, "pid": p.popen.pid if p.popen else None, "state": state,
                            "restarts": p.restarts, "uptime_s": round(now - p.started_mono, 3) if running else 0.0,
                            "last_returncode": p.last_returncode, "last_error": p.last_error,
                            "log": str(p.log_path)})
            return out

    def pid(self, name: str) -> int | None:
        """The process's pid while it runs, else None."""
        with self._lock:
            p = self._procs.get(name)
            return p.popen.pid if p and p.popen and p.popen.poll() is None else None

    def close(self) -> None:
        """Stop every process, then the monitor thread."""
        self.stop_all()
        self._stop.set()
        self._thread.join(timeout=2)
        self._forker.shutdown(wait=True)

    def __enter__(self) -> Supervisor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- internals --------------------------------------------------------------------------
    def _emit(self, ev: ProcessEvent) -> None:
        self._events.append(ev)
        if self.on_event is not None:
            self.on_event(ev)

    def _spawn(self, proc: _Proc) -> None:
        env = dict(os.environ)
        env.update(dict(proc.spec.env))
        env.setdefault("PYTHONUNBUFFERED", "1")
        with open(proc.log_path, "ab") as log:
            log.write(f"--- {time.strftime('%Y-%m-%d %H:%M:%S')} start: {' '.join(proc.spec.argv)}\n".encode())
            log.flush()
            try:
                # own process group: a Ctrl-C in the server's terminal does not hit the children twice
                proc.popen = self._forker.submit(
                    subprocess.Popen, proc.spec.argv, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                    env=supervised_env(env), start_new_session=True, preexec_fn=child_preexec).result()
            except (OSError, subprocess.SubprocessError) as exc:
                raise CagecapError(f"cannot start {proc.spec.name}: {exc}") from exc
        proc.started_mono = time.monotonic()
        proc.restart_at = None
        self._emit(ProcessEvent(time.time_ns(), proc.spec.name, "started" if proc.restarts == 0 else "restarted"))

    def _monitor(self) -> None:
        while not self._stop.wait(self.poll_s):
            now = time.monotonic()
            with self._lock:
                for proc in list(self._procs.values()):
                    if not proc.wanted or proc.popen is None:
                        continue
                    if proc.restart_at is not None:
                        if now >= proc.restart_at:
                            proc.restarts += 1
                            self._spawn(proc)
                        continue
                    rc = proc.popen.poll()
                    if rc is None:
                        if now - proc.started_mono > STABLE_AFTER_S:
                            proc.backoff_s = BACKOFF_FIRST_S
                        continue
                    proc.last_returncode = rc
                    tail = _tail(proc.log_path)
                    proc.last_error = last_error_line(tail) or f"exit code {rc}"
                    proc.quick_exits = proc.quick_exits + 1 if now - proc.started_mono < STABLE_AFTER_S else 1
                    self._emit(ProcessEvent(time.time_ns(), proc.spec.name, "exited", rc, tail))
                    looping = proc.quick_exits >= self.crash_loop_after
                    if proc.spec.restart and proc.restarts < self.max_restarts and not looping:
                        proc.restart_at = now + proc.backoff_s
                        proc.backoff_s = min(BACKOFF_MAX_S, proc.backoff_s * 2)
                    else:
                        proc.wanted = False
                        proc.failed = proc.spec.restart
                        self._emit(ProcessEvent(time.time_ns(), proc.spec.name, "gave-up", rc, proc.last_error))


def _signal(p: subprocess.Popen, sig: int) -> None:
    try:
        p.send_signal(sig)
    except ProcessLookupError:
        pass


def _terminate(p: subprocess.Popen, timeout_s: float, interrupted: bool = False) -> int | None:
    if p.poll() is not None:
        return p.returncode
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
        if not (sig == signal.SIGINT and interrupted):
            _signal(p, sig)
        try:
            return p.wait(timeout=timeout_s if sig != signal.SIGKILL else 2.0)
        except subprocess.TimeoutExpired:
            continue
    return p.poll()


