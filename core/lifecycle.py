"""``with`` for everything that owns a resource: the :class:`Closing` mixin.

A class that holds sockets, threads, files or devices has an idempotent ``close()``; inheriting
:class:`Closing` adds ``__enter__`` (returns the object itself, already set up by ``__init__``)
and ``__exit__`` (calls ``close()``, also when the block raised).  This module is only that
protocol; what each ``close()`` releases is documented on the class.
"""

from __future__ import annotations

from typing import Self


class Closing:
    """Mixin: ``with Thing(...) as t:`` closes ``t`` on the way out; subclasses define ``close()``."""

    def close(self) -> None:
        raise NotImplementedError(f"{type(self).__name__} must define close()")

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
