"""The package docstring of cagecap.track names modules and names that exist, and importing the
package imports none of them (the CLI and the workers must not pay for the tracker)."""

from __future__ import annotations

import importlib
import re
import subprocess
import sys

import cagecap.track


def _listed() -> list[tuple[str, list[str]]]:
    doc = cagecap.track.__doc__ or ""
    rows = []
    for line in doc.splitlines():
        m = re.match(r"- ((?:``\w+``(?:, )?)+) -- (.*)", line)
        if m:
            mods = re.findall(r"``(\w+)``", m.group(1))
            names = re.findall(r"``(\w+)``", m.group(2))
            rows.append((", ".join(mods), names if len(mods) == 1 else []))
    return rows


def test_docstring_lists_real_modules_and_names() -> None:
    rows = _listed()
    assert len(rows) >= 15
    for mods, names in rows:
        for mod in mods.split(", "):
            module = importlib.import_module(f"cagecap.track.{mod}")
            for name in names:
                assert hasattr(module, name), f"cagecap.track.{mod} has no {name} (fix the package docstring)"


def test_importing_the_package_imports_no_submodule() -> None:
    code = ("import sys, cagecap.track; "
            "print(sorted(m for m in sys.modules if m.startswith('cagecap.track.')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
