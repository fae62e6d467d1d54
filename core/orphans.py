"""Children die with their supervisor: a parent-death signal, and a watchdog on the supervisor itself.

Every process the server starts (workers and their camera processes, tracker, trigger) must end
within about 2 s when the server dies for any reason, SIGKILL included; otherwise the cage keeps
running orphaned, holding its ports, and the next server cannot start.  Two mechanisms, because
each alone has a gap:

- ``PR_SET_PDEATHSIG`` (Linux, ``prctl`` through ctypes), set between fork and exec: the kernel
  sends SIGTERM when the parent *thread* that forked the child exits.  So the supervisor forks
  every child from one long-lived thread (server/supervisor.py), never from a request thread.
  It reaches only the direct children.
- a watchdog in every supervised process (:func:`exit_with_supervisor`), grandchildren included:
  the supervisor puts ``PID:START`` (its pid and its start time in clock ticks since boot, so a
  reused pid is not mistaken for it) in ``CAGECAP_SUPERVISOR_PID``; children inherit it, and a
  ``cagecap worker``'s camera processes inherit it from the worker.  Each process checks every
  :data:`WATCH_S` that the supervisor is still alive.  When it is gone, the process sends itself
  SIGTERM (a clean stop: a recording worker flushes and closes its files) and exits hard
  :data:`HARD_EXIT_AFTER_S` later if that did not end it.  Every level stops at once, in parallel,
  rather than each waiting for the one below: a worker no longer waits for its camera process.

A worker started by hand (``cagecap worker`` on a camera host) has no such variable: it keeps
streaming when the server goes away, and its ZeroMQ sockets reconnect when a server comes back.
A hard exit loses at most what was written since the last flush (core/session.py flushes every
frame by default).
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
import time

SUPERVISOR_ENV = "CAGECAP_SUPERVISOR_PID"
PR_SET_PDEATHSIG = 1
WATCH_S = 0.1            # how often a supervised process checks its supervisor
HARD_EXIT_AFTER_S = 1.2  # after the supervisor's death: the clean stop's budget, then os._exit(3)


def set_parent_death_signal(sig: int = signal.SIGTERM) -> bool:
    """Ask the kernel for ``sig`` when our parent thread dies (Linux; False elsewhere or on failure)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return int(libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0)) == 0
    except (OSError, AttributeError):
        return False


def child_preexec() -> None:
    """``subprocess.Popen(preexec_fn=...)``: SIGTERM on the supervisor's death (runs between fork and exec)."""
    set_parent_death_signal(signal.SIGTERM)


def start_time(pid: int) -> int | None:
    """``pid``'s start time in clock ticks since boot (field 22 of /proc/PID/stat); None if no such process."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            stat = f.read().decode("ascii", "replace")
    except OSError:
        return None
    rest = stat[stat.rfind(")") + 2:].split()  # fields from 3 (state) on
    if len(rest) < 20 or rest[0] == "Z":
        return None
    return int(rest[19])


def supervised_env(env: dict[str, str]) -> dict[str, str]:
    """The environment of a supervised child: names this process (pid and start time) as its supervisor."""
    me = os.getpid()
    return {**env, SUPERVISOR_ENV: f"{me}:{start_time(me) or 0}"}


def supervisor_alive(value: str) -> bool:
    """Whether the supervisor named by a ``CAGECAP_SUPERVISOR_PID`` value still runs (the same process)."""
    pid_s, _, start_s = value.partition(":")
    pid = int(pid_s)
    if sys.platform.startswith("linux") and start_s.isdigit() and int(start_s) > 0:
        return start_time(pid) == int(start_s)
    try:  # elsewhere: existence only
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def exit_with_supervisor() -> bool:
    """In a supervised process: start the watchdog (see the module docstring); False when not supervised."""
    raw = os.environ.get(SUPERVISOR_ENV, "")
    if not raw.partition(":")[0].isdigit():
        return False
    if not supervisor_alive(raw):  # already orphaned before we got here
        _stop_self()
        return True

    def watch() -> None:
        while supervisor_alive(raw):
            time.sleep(WATCH_S)
        _stop_self()

    threading.Thread(target=watch, name="supervisor-watchdog", daemon=True).start()
    return True


def _stop_self() -> None:
    timer = threading.Timer(HARD_EXIT_AFTER_S, lambda: os._exit(3))
    timer.daemon = True
    timer.start()
    os.kill(os.getpid(), signal.SIGTERM)


def descendants(pid: int) -> list[int]:
    """Every live process below ``pid`` (Linux /proc; children, grandchildren, ...), zombies left out."""
    parents: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat", "rb") as f:
                stat = f.read().decode("ascii", "replace")
        except OSError:
            continue
        rest = stat[stat.rfind(")") + 2:].split()  # after "pid (comm) ": state ppid ...
        if rest and rest[0] != "Z":
            parents.setdefault(int(rest[1]), []).append(int(entry))
    out, todo = [], [pid]
    while todo:
        for child in parents.get(todo.pop(), []):
            out.append(child)
            todo.append(child)
    return out


def alive(pid: int) -> bool:
    """Whether ``pid`` is a live process (a zombie is dead)."""
    return start_time(pid) is not None
