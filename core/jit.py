"""Compiled kernels loaded off the hot path: one :class:`KernelLoader` per module that has them.

Some per-pixel and per-blob stages have compiled twins (numba) of their numpy code:
detect/kernels.py, track/kernels.py, track/fitting/compiled.py.  Importing numba and compiling
(or reading numba's disk cache) costs about a second of CPU, a first compile tens of seconds, so no
frame ever waits for it: :meth:`KernelLoader.start` loads in a background thread, and every caller
asks :meth:`KernelLoader.ready` before each use and takes the numpy path, which gives the same
results, until then.  :meth:`KernelLoader.load` loads in the calling thread (or waits for the load
under way), for a replay that wants one path for all its frames, and for tests.

A module's kernels are *unavailable* (the numpy path for good) when numba cannot be imported, or
when the module's switch (e.g. ``CAGECAP_TRACK_KERNELS=0``) is set in the environment.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from typing import Any


class KernelLoader:
    """Loads one module's kernels once: ``build(numba)`` compiles them, runs each once (so no frame
    compiles a signature) and installs them; states idle -> loading -> ready | unavailable."""

    def __init__(self, name: str, disable_env: str, build: Callable[[Any], None]) -> None:
        self.name = name
        self.disable_env = disable_env  # "0" in the environment: never load
        self._build = build
        self._lock = threading.Lock()
        self._done = threading.Event()
        self.state = "idle"

    def ready(self) -> bool:
        """Whether the compiled kernels may be called now (this call never compiles anything)."""
        return self.state == "ready"

    def start(self) -> None:
        """Load in a background thread (idempotent, never blocks)."""
        if self._claim():
            threading.Thread(target=self._run, name=f"cagecap-{self.name}-kernels", daemon=True).start()

    def load(self) -> bool:
        """Load in this thread, or wait for the load under way -> whether the kernels are ready."""
        if self._claim():
            self._run()
        return self.wait()

    def wait(self, timeout_s: float | None = None) -> bool:
        """Wait for a load under way (none started: return at once) -> whether the kernels are ready."""
        if self.state == "loading":
            self._done.wait(timeout_s)
        return self.ready()

    def _claim(self) -> bool:
        with self._lock:
            if self.state != "idle":
                return False
            self.state = "loading"
            return True

    def _run(self) -> None:
        try:
            if os.environ.get(self.disable_env, "1") == "0":
                raise ImportError(f"{self.disable_env}=0")
            import numba

            self._build(numba)
        except ImportError:  # numba is a declared dependency; without it the numpy path serves
            self.state = "unavailable"
        except Exception:
            self.state = "unavailable"  # a kernel that does not compile: the numpy path, and say why
            raise
        else:
            self.state = "ready"
        finally:
            self._done.set()
