"""Lazy package exports: a package's public names imported from their modules on first access.

A package whose ``__init__`` would otherwise import heavy modules (OpenCV, SciPy, the actor model)
lists its names instead and sets ``__getattr__ = lazy_exports(__name__, {name: module}, globals())``
(PEP 562): importing the package stays cheap (`cagecap --help`, worker start-up), and each name is
imported once, when first used.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from typing import Any


def lazy_exports(package: str, names: Mapping[str, str], namespace: dict[str, Any]) -> Callable[[str], Any]:
    """The module ``__getattr__`` of ``package`` for ``names`` (public name -> module that defines it);
    a loaded name is stored in ``namespace`` (the package's globals), so it is looked up only once."""

    def __getattr__(name: str) -> Any:
        module = names.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(module), name)
        namespace[name] = value
        return value

    return __getattr__
