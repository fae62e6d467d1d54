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

**A first compile happens in a child process.**  numba writes the compiled kernels to its disk cache
(``__pycache__`` next to the source, or its user cache when that folder is read-only); reading it
takes about half a second.  When the cache is missing or stale (a new install, an upgrade, an
edited source: numba stamps its cache with the source file's SHA-256), compiling takes tens of
seconds and holds the interpreter lock for up to hundreds of milliseconds at a time: a tracker
compiling in its own process could not answer SIGTERM in time nor keep its frame rate.  So a loader
that names its cached sources (every file its build compiles) compiles in a child process first
(``python -c`` importing the module and loading it there) and then only reads the cache; while it
waits, its own process runs freely.
"""

from __future__ import annotations

import contextlib
import fcntl
import gc
import hashlib
import importlib
import os
import pickle
import signal
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from cagecap.core.orphans import set_parent_death_signal

IN_CHILD_ENV = "CAGECAP_JIT_IN_CHILD"  # set in the child that compiles: compile there, no grandchild
CHILD_TIMEOUT_S = 600.0


def _die_with_parent() -> None:
    set_parent_death_signal(signal.SIGKILL)


class KernelLoader:
    """Loads one module's kernels once: ``build(numba)`` compiles them, runs each once (so no frame
    compiles a signature) and installs them; states idle -> loading -> ready | unavailable."""

    def __init__(self, name: str, disable_env: str, build: Callable[[Any], None], module: str | None = None,
                 cached_sources: Sequence[Path] = ()) -> None:
        """``module``: the importable name whose ``LOADER`` this is, and ``cached_sources``: every file
        whose jitted functions ``build`` compiles (numba caches each beside it); with both, a missing or
        stale cache is compiled in a child first."""
        self.name = name
        self.disable_env = disable_env  # "0" in the environment: never load
        self._build = build
        self.module = module
        self.cached_sources = tuple(Path(p) for p in cached_sources)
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

    def cached(self) -> bool:
        """Whether numba's cache holds this source's kernels, compiled from the source as it is now, for
        every file of ``cached_sources`` (True when the loader names none: nothing to compile elsewhere).
        A stale cache (an edited or upgraded source) would be compiled again in this process."""
        if not self.cached_sources or self.module is None:
            return True
        return all(_fresh_cache(src) for src in self.cached_sources)

    def _compile_in_child(self) -> None:
        """Compile into numba's cache in a child process (see the module docstring); a failure here
        only means that this process compiles itself.  One process at a time compiles a module (a
        lock file beside the cache: eight camera workers starting on a new install compile once, the
        others wait and then read the cache), and the child dies with this process (SIGKILL as its
        parent-death signal: a stopped worker leaves no compiler behind)."""
        first = self.cached_sources[0]
        lock_path = first.parent / "__pycache__" / f"{first.stem}.compile.lock"
        try:
            lock_path.parent.mkdir(exist_ok=True)
            lock = open(lock_path, "a+b")
        except OSError:  # a read-only install: numba compiles into its user cache, unlocked
            lock = None
        try:
            if lock is not None:
                fcntl.flock(lock, fcntl.LOCK_EX)
                if self.cached():  # another process compiled it while we waited
                    return
            code = f"import importlib; importlib.import_module({self.module!r}).LOADER.load()"
            subprocess.run([sys.executable, "-c", code], check=False, timeout=CHILD_TIMEOUT_S, capture_output=True,
                           env={**os.environ, IN_CHILD_ENV: "1"}, preexec_fn=_die_with_parent)
        except (OSError, subprocess.SubprocessError):
            pass
        finally:
            if lock is not None:
                lock.close()  # releases the lock

    def _run(self) -> None:
        # numba's import and the kernels' load make about 86 000 objects that live as long as the process
        # (its registries, types, the loaded kernels): the collector is off meanwhile (a replay of 1000
        # frames ran two full collections of 55-70 ms each in the middle of the load) and they are frozen
        # after it, so that no later collection walks them again
        collecting = gc.isenabled()
        gc.disable()
        try:
            if os.environ.get(self.disable_env, "1") == "0":
                raise ImportError(f"{self.disable_env}=0")
            importlib.import_module("numba")  # no numba: the numpy path (ImportError below)
            if not os.environ.get(IN_CHILD_ENV) and not self.cached():
                self._compile_in_child()
            import numba

            with _blas_without_linalg():
                self._build(numba)
            gc.freeze()
        except ImportError:  # numba is a declared dependency; without it the numpy path serves
            self.state = "unavailable"
        except Exception:
            self.state = "unavailable"  # a kernel that does not compile: the numpy path, and say why
            raise
        else:
            self.state = "ready"
        finally:
            if collecting:
                gc.enable()
            self._done.set()


_CYTHON_BLAS = "scipy.linalg.cython_blas"


@contextlib.contextmanager
def _blas_without_linalg() -> Iterator[None]:
    """numba's first compile or cache read imports its array registries, and one of them checks that a
    BLAS is there (``numba.np.arraymath._check_blas``: ``import scipy.linalg.cython_blas``), which runs
    the whole of scipy.linalg's package import (0.33 s under cProfile, a third of the tracker kernels'
    load; measured without the profiler the load's CPU falls 0.60 -> 0.46 s; they call no BLAS).
    Meanwhile that extension module is put in ``sys.modules`` alone (loaded from its file, as the
    package would load it), so the check finds the same module and the same answer
    without the package.  Afterwards the entry is taken out again when scipy.linalg is still not
    imported: a later ``import scipy.linalg.cython_blas`` (a BLAS-using kernel's compile, the fitting
    code) then imports the package as usual and gets the same module back (an extension module is
    initialised once per process); when another thread imported the package meanwhile, the module is
    left in place and made the package's attribute, as its import would.  Anything unexpected: nothing
    is put there, and numba imports the package itself, as before."""
    mod = None
    if _CYTHON_BLAS not in sys.modules and "scipy.linalg" not in sys.modules:
        try:
            import importlib.machinery
            import importlib.util

            import scipy  # (numpy's import, which numba has made already)

            folder = Path(scipy.__path__[0]) / "linalg"
            for suffix in importlib.machinery.EXTENSION_SUFFIXES:
                path = folder / f"cython_blas{suffix}"
                if path.is_file():
                    loader = importlib.machinery.ExtensionFileLoader(_CYTHON_BLAS, str(path))
                    spec = importlib.util.spec_from_file_location(_CYTHON_BLAS, path, loader=loader)
                    if spec is not None:
                        mod = importlib.util.module_from_spec(spec)
                        sys.modules[_CYTHON_BLAS] = mod
                        loader.exec_module(mod)
                    break
        except Exception:  # not there, another layout: numba's own import decides
            if mod is not None and sys.modules.get(_CYTHON_BLAS) is mod:
                del sys.modules[_CYTHON_BLAS]
            mod = None
    try:
        yield
    finally:
        if mod is not None and sys.modules.get(_CYTHON_BLAS) is mod:
            package = sys.modules.get("scipy.linalg")
            if package is None:
                del sys.modules[_CYTHON_BLAS]
            elif not hasattr(package, "cython_blas"):  # imported meanwhile (another thread): as an import would
                package.cython_blas = mod  # type: ignore[attr-defined]


def _fresh_cache(source: Path) -> bool:
    """Whether numba's cache beside ``source`` has an index written for the source as it is now.

    numba stamps each function's index (``__pycache__/<stem>.<function>-<line>.pyXY.nbi``: its version,
    then the pickled (stamp, overloads)) with the SHA-256 of the whole source file, and throws an index
    with another stamp away.  One build compiles all of a file's functions, so one index with the
    current stamp means the file was compiled as it is; indexes of functions that moved or were removed
    stay behind with old stamps and are ignored."""
    here = source.parent / "__pycache__"
    if not here.is_dir():
        return False
    try:
        stamp = hashlib.sha256(source.read_bytes()).digest()
        import numba

        for index in here.glob(f"{source.stem}.*.nbi"):
            with open(index, "rb") as f:
                if pickle.load(f) != numba.__version__:  # (numba's own cache files, read as numba reads them)
                    continue
                if pickle.loads(f.read())[0] == stamp:
                    return True
    except Exception:  # unreadable or foreign: not a cache numba would use either
        return False
    return False
