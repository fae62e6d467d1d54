"""Small helpers for strict config validation that name the path of every problem.

A :class:`Problems` collector is passed down the tree; each check appends ``path: message``
and returns a usable default so that validation continues and reports every problem at once.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from cagecap.core.errors import ConfigError

_MISSING = object()


class Problems:
    def __init__(self) -> None:
        self.items: list[str] = []

    def add(self, path: str, msg: str) -> None:
        self.items.append(f"{path}: {msg}" if path else msg)

    def raise_if_any(self, source: str | None = None) -> None:
        if self.items:
            raise ConfigError(self.items, source)


def join(path: str, key: str | int) -> str:
    if isinstance(key, int):
        return f"{path}[{key}]"
    return f"{path}.{key}" if path else key


def mapping(p: Problems, raw: Any, path: str, allowed: Iterable[str] | None,
            required: Iterable[str] = ()) -> dict:
    """Check that ``raw`` is a mapping with only ``allowed`` keys (None: any) and all ``required`` keys."""
    if raw is None:
        raw = {}
    if not isinstance(raw, Mapping):
        p.add(path, f"expected a mapping, got {type(raw).__name__}")
        return {}
    if allowed is not None:
        allowed = list(allowed)
        for k in raw:
            if k not in allowed:
                p.add(join(path, str(k)), f"unknown key (allowed: {', '.join(allowed) or 'none'})")
    for k in required:
        if k not in raw:
            p.add(join(path, k), "required key is missing")
    return dict(raw)


def number(p: Problems, raw: Mapping, key: str, path: str, default: Any = _MISSING, *,
           minimum: float | None = None, maximum: float | None = None, integer: bool = False,
           exclusive_min: bool = False) -> Any:
    sub = join(path, key)
    if key not in raw:
        if default is _MISSING:
            p.add(sub, "required key is missing")
            return 0
        return default
    v = raw[key]
    if isinstance(v, bool) or not isinstance(v, int | float):
        p.add(sub, f"expected a number, got {v!r}")
        return default if default is not _MISSING else 0
    if integer and not float(v).is_integer():
        p.add(sub, f"expected an integer, got {v!r}")
    if not math.isfinite(float(v)):
        p.add(sub, f"expected a finite number, got {v!r}")
    if minimum is not None and (v <= minimum if exclusive_min else v < minimum):
        p.add(sub, f"must be {'>' if exclusive_min else '>='} {minimum}, got {v!r}")
    if maximum is not None and v > maximum:
        p.add(sub, f"must be <= {maximum}, got {v!r}")
    return int(v) if integer else float(v)


def boolean(p: Problems, raw: Mapping, key: str, path: str, default: bool) -> bool:
    if key not in raw:
        return default
    v = raw[key]
    if not isinstance(v, bool):
        p.add(join(path, key), f"expected true or false, got {v!r}")
        return default
    return v


def string(p: Problems, raw: Mapping, key: str, path: str, default: Any = _MISSING, *,
           choices: Iterable[str] | None = None, pattern: str | None = None) -> Any:
    sub = join(path, key)
    if key not in raw:
        if default is _MISSING:
            p.add(sub, "required key is missing")
            return ""
        return default
    v = raw[key]
    if not isinstance(v, str):
        p.add(sub, f"expected a string, got {v!r}")
        return default if default is not _MISSING else ""
    if choices is not None:
        choices = list(choices)
        if v not in choices:
            p.add(sub, f"expected one of {', '.join(choices)}, got {v!r}")
    if pattern is not None and not re.fullmatch(pattern, v):
        p.add(sub, f"{v!r} does not match {pattern}")
    return v


def array(p: Problems, raw: Mapping, key: str, path: str, shape: tuple[int | None, ...],
          default: Any = _MISSING, what: str | None = None) -> Any:
    """A numeric array of the given shape (``None`` = any length); returns float64 ndarray."""
    sub = join(path, key)
    if key not in raw:
        if default is _MISSING:
            p.add(sub, "required key is missing")
            return None
        return default
    v = raw[key]
    desc = what or "x".join("N" if s is None else str(s) for s in shape)
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        p.add(sub, f"expected {desc} numbers")
        return default if default is not _MISSING else None
    if a.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, a.shape)):
        p.add(sub, f"expected {desc}, got shape {'x'.join(map(str, a.shape)) or 'scalar'}")
        return default if default is not _MISSING else None
    if not np.all(np.isfinite(a)):
        p.add(sub, "contains a non-finite value")
    return a


def read_text(path: str | Path, error: type[Exception] = ConfigError) -> str:
    """A UTF-8 text file's content; ``error`` naming the file and the byte offset of the first byte that
    is not UTF-8 (a binary or otherwise encoded file), or an OSError as it is."""
    path = Path(path)
    data = path.read_bytes()
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise error(f"{path}: not a UTF-8 text file (byte 0x{data[exc.start]:02x} at offset {exc.start}); "
                    "is it the right file?") from exc


# libyaml's parser (the same safe loader, in C) where PyYAML was built with it: a rig parses in about
# 20 ms instead of 135 (a replay reads its rig once per worker)
_YAML_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def read_yaml(path: str | Path, what: str = "file") -> Any:
    """Parse a YAML file; ConfigError naming the file (and the line of a syntax error) otherwise."""
    path = Path(path)
    try:
        return yaml.load(read_text(path), Loader=_YAML_LOADER)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise ConfigError(f"not valid YAML{where}: {getattr(exc, 'problem', exc)}", str(path)) from exc
    except OSError as exc:
        raise ConfigError(f"cannot read {what}: {exc.strerror or exc}", str(path)) from exc


def plain(obj: Any, float_digits: int | None = None, nonfinite_as_none: bool = False) -> Any:
    """Arrays, numpy scalars, tuples and mappings -> plain lists, dicts and Python scalars (what YAML
    and JSON writers take).  ``float_digits``: floats rounded to that many significant digits;
    ``nonfinite_as_none``: NaN and inf become None (JSON has no NaN)."""
    if isinstance(obj, np.ndarray):
        return plain(obj.tolist(), float_digits, nonfinite_as_none)
    if isinstance(obj, Mapping):
        return {str(k): plain(x, float_digits, nonfinite_as_none) for k, x in obj.items()}
    if isinstance(obj, list | tuple):
        return [plain(x, float_digits, nonfinite_as_none) for x in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float):
        if nonfinite_as_none and not np.isfinite(obj):
            return None
        if float_digits is not None:
            return float(f"{obj:.{float_digits}g}")
    return obj

