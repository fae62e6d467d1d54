"""Children die with their supervisor: a parent-death signal, and a watchdog where that cannot work.

Every process the server starts (workers, tracker, trigger) must end within about 2 s when the
server dies for any reason, SIGKILL included; otherwise the cage keeps running orphaned, holding its
ports, and the next server cannot start.  Two mechanisms, because each alone has a gap:

- ``PR_SET_PDEATHSIG`` (Linux, ``prctl`` through ctypes), set between fork and exec: the kernel
  sends SIGTERM when the parent *thread* that forked the child exits.  So the supervisor forks
  every child from one long-lived thread (server/supervisor.py), never from a request thread.
- a watchdog in the child (:func:`exit_with_supervisor`): the supervisor puts its pid in
  ``CAGECAP_SUPERVISOR_PID``; the child pops it (its own children must not inherit it) and, when
  its parent is no longer that pid (re-parented: the supervisor is gone), sends itself SIGTERM
  (a clean stop: a recording worker closes its files) and exits hard if that did not end it.

A worker started by hand (``cagecap worker`` on a camera host) has no such variable: it keeps
streaming when the server goes away, and its ZeroMQ sockets reconnect when a server comes back.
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
WATCH_S = 0.25
HARD_EXIT_AFTER_S = 5.0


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


def supervised_env(env: dict[str, str]) -> dict[str, str]:
    """The environment of a supervised child: names this process as its supervisor."""
    return {**env, SUPERVISOR_ENV: str(os.getpid())}


def exit_with_supervisor() -> bool:
    """In a supervised child: start the watchdog (see the module docstring); False when not supervised."""
    raw = os.environ.pop(SUPERVISOR_ENV, "")
    if not raw.isdigit():
        return False
    supervisor = int(raw)
    if os.getppid() != supervisor:  # already orphaned between fork and here
        _stop_self()
        return True

    def watch() -> None:
        while os.getppid() == supervisor:
            time.sleep(WATCH_S)
        _stop_self()

    threading.Thread(target=watch, name="supervisor-watchdog", daemon=True).start()
    return True


def _stop_self() -> None:
    os.kill(os.getpid(), signal.SIGTERM)
    timer = threading.Timer(HARD_EXIT_AFTER_S, lambda: os._exit(3))
    timer.daemon = True
    timer.start()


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
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            stat = f.read().decode("ascii", "replace")
    except OSError:
        return False
    return stat[stat.rfind(")") + 2:].split()[0] != "Z"
