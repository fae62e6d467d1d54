"""Registries that upper layers fill, so that the core never imports them.

Two kinds of plug-in are looked up by name through Python entry points (declared in
pyproject.toml, so an installed third-party package can add its own):

- ``cagecap.rig_sections``: validators of the rig-file sections that upper packages own
  (``detector`` per camera, owned by cagecap.detect; ``tracker``, owned by cagecap.track).
  A validator is ``f(problems, mapping, path) -> None``; it adds every problem with its path.
- ``cagecap.backends``: camera backends outside cagecap.acquire (``synthetic``, owned by
  cagecap.synth). A factory is ``f(rig, camera, fps, base_dir) -> CameraSource``.

Not here: the validation helpers themselves (cagecap.core.validation).
"""

from __future__ import annotations

from functools import cache
from importlib.metadata import entry_points
from typing import Any

from cagecap.core.errors import ConfigError

RIG_SECTIONS = "cagecap.rig_sections"
BACKENDS = "cagecap.backends"


@cache
def _registered(group: str) -> dict[str, Any]:
    return {ep.name: ep for ep in entry_points(group=group)}


def names(group: str) -> tuple[str, ...]:
    """The names registered in ``group``, sorted."""
    return tuple(sorted(_registered(group)))


def lookup(group: str, name: str) -> Any:
    """The object registered as ``name`` in ``group``; ConfigError when nothing is."""
    ep = _registered(group).get(name)
    if ep is None:
        raise ConfigError(f"nothing is registered as {name!r} in the entry-point group {group!r} "
                          f"(registered: {', '.join(names(group)) or 'none'}); is cagecap installed "
                          f"(pip install .)?")
    return ep.load()
