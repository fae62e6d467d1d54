"""core.jit.KernelLoader with a real numba cache: a missing or stale cache (an edited or upgraded source)
is compiled in a child process, never in the loading process."""

from __future__ import annotations

import os
import uuid
from pathlib import Path

import pytest
from cagecap.core.jit import IN_CHILD_ENV, KernelLoader

_MODULE = '''
import os
from pathlib import Path
from cagecap.core.jit import KernelLoader


def _add(a, b):
    return a + b


add = None


def _build(numba):
    global add
    fn = numba.njit(cache=True)(_add)
    with open(os.environ["PROBE_LOG"], "a") as log:  # who compiled or read the cache: this pid, in a child?
        log.write(str(os.getpid()) + " " + os.environ.get("IN_CHILD_ENV", "-") + "\\n")
    assert fn(1, 2) == 3
    add = fn


LOADER = KernelLoader("probe", "PROBE_KERNELS", _build, module=__name__, cached_sources=[Path(__file__).resolve()])
'''.replace("IN_CHILD_ENV", IN_CHILD_ENV)


def test_a_missing_or_stale_cache_is_compiled_in_a_child(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("numba")
    import importlib

    name = f"jitprobe_{uuid.uuid4().hex[:10]}"
    src = tmp_path / f"{name}.py"
    src.write_text(_MODULE)
    log = tmp_path / "log"
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")]))
    monkeypatch.setenv("PROBE_LOG", str(log))
    mod = importlib.import_module(name)

    def builders() -> list[tuple[int, bool]]:
        rows = [line.split() for line in log.read_text().splitlines()] if log.exists() else []
        return [(int(r[0]), len(r) > 1 and r[1] == "1") for r in rows]

    assert not mod.LOADER.cached()  # no cache yet
    assert mod.LOADER.load() and mod.add(2, 3) == 5
    first = builders()
    assert [child for _, child in first] == [True, False]  # compiled in a child, then read here
    assert first[0][0] != os.getpid() and first[1][0] == os.getpid()
    assert mod.LOADER.cached()

    src.write_text(_MODULE + "\n# an edit (an upgrade): numba's stamp of the file changes\n")
    again = KernelLoader("probe", "PROBE_KERNELS", mod._build, module=name, cached_sources=[src])
    assert not again.cached()  # the index's stamp is the old source's
    assert again.load()
    second = builders()[len(first):]
    assert [child for _, child in second] == [True, False] and second[1][0] == os.getpid()
    assert again.cached()


_BLAS_PROBE = '''
import sys
from cagecap.track import kernels
assert "scipy.linalg" not in sys.modules
assert kernels.load()
import numba.np.arraymath
seen = ("scipy.linalg" in sys.modules, "scipy.linalg.cython_blas" in sys.modules, numba.np.arraymath._HAVE_BLAS)
import numpy as np
import scipy.linalg.cython_blas
blas = scipy.linalg.cython_blas  # the package's attribute, as after a plain import
assert "dgemm" in blas.__pyx_capi__
dot = numba.njit(lambda a, b: np.dot(a, b))  # a BLAS-using kernel compiled afterwards
a = np.arange(9.0).reshape(3, 3)
assert np.array_equal(dot(a, a), a @ a) and np.allclose(scipy.linalg.solve(a + np.eye(3) * 9, a[0]),
                                                        np.linalg.solve(a + np.eye(3) * 9, a[0]))
print(seen)
'''


def test_the_kernels_load_finds_blas_without_scipy_linalg() -> None:
    """numba's BLAS check at its registries' import finds scipy.linalg.cython_blas loaded alone (the load
    does not import the scipy.linalg package, a third of its CPU), with the same answer; afterwards the
    package imports as usual and a BLAS-using kernel compiles and runs."""
    pytest.importorskip("numba")
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "CAGECAP_TRACK_KERNELS"}
    out = subprocess.run([sys.executable, "-c", _BLAS_PROBE], capture_output=True, text=True, timeout=600, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.split("\n")[-2] == "(False, False, True)"


_BLAS_MEANWHILE = '''
import sys
from cagecap.core.jit import _blas_without_linalg
with _blas_without_linalg():
    blas = sys.modules["scipy.linalg.cython_blas"]
    import scipy.linalg  # another thread's import while a loader builds
import scipy.linalg.cython_blas
assert scipy.linalg.cython_blas is blas and sys.modules["scipy.linalg.cython_blas"] is blas
print("ok")
'''


def test_scipy_linalg_imported_during_a_build_gets_the_same_blas_module() -> None:
    """scipy.linalg imported while the loader's cython_blas entry is in place: the entry stays, and the
    package has it as its attribute, as a plain import would give."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", _BLAS_MEANWHILE], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-3000:]
