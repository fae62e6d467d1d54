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
