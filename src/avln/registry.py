"""Named choices: agents, tasks, panorama sources, models, corruptions, datasets, cache designs, ...

Every place where a user picks something by name (``--agent duet``, ``--corruption fog``) keeps a
:class:`Registry`: names in registration order (the order ``--help`` lists them in), each with its entry
(a factory, a config, or the name itself where only the name matters), and one error for a name that is
not there, the same everywhere: ``unknown <kind> 'x'; choose from a, b, c``. A registry reads as a
read-only mapping, so ``name in R``, ``R[name]``, ``list(R)`` (argparse ``choices``) work as on a dict.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Mapping
from typing import Generic, TypeVar, overload

from .errors import DataError

T = TypeVar("T")
_MISSING = object()


class Registry(Mapping[str, T], Generic[T]):
    """``kind`` names what is chosen in the error message (``"panorama source"``); ``hint`` is appended to
    the choices (``"or package.module:factory"``)."""

    def __init__(self, kind: str, entries: Mapping[str, T] | None = None, hint: str = ""):
        self.kind, self.hint = kind, hint
        self._entries: dict[str, T] = {}
        for name, entry in (entries or {}).items():
            self.register(name, entry)

    @classmethod
    def of_names(cls, kind: str, names: Iterable[str], hint: str = "") -> "Registry[str]":
        """A registry of bare names (each its own entry): choices that select a branch, not an object."""
        return cls(kind, {n: n for n in names}, hint)

    @overload
    def register(self, name: str) -> Callable[[T], T]: ...

    @overload
    def register(self, name: str, entry: T) -> T: ...

    def register(self, name: str, entry=_MISSING):
        """Add ``entry`` under ``name`` (or, without ``entry``, a decorator that adds what it decorates);
        a name registered twice is a programming error (ValueError)."""
        if entry is _MISSING:
            return lambda e: self.register(name, e)
        if name in self._entries:
            raise ValueError(f"{self.kind} {name!r} is registered twice")
        self._entries[name] = entry
        return entry

    def get(self, name: str, default=_MISSING):  # type: ignore[override]
        """The entry of ``name``; :meth:`unknown`'s DataError when there is none (``default`` instead, if
        given, as ``dict.get``)."""
        try:
            return self._entries[name]
        except (KeyError, TypeError):
            if default is not _MISSING:
                return default
            raise self.unknown(name) from None

    def check(self, name: str) -> str:
        """``name`` itself, if registered (else :meth:`unknown`'s DataError): for validating a choice."""
        self.get(name)
        return name

    def names(self) -> tuple[str, ...]:
        return tuple(self._entries)

    def unknown(self, name: object) -> DataError:
        """The one error for a name that is not registered (returned, for the caller to raise)."""
        hint = f" {self.hint}" if self.hint else ""
        return DataError(f"unknown {self.kind} {name!r}; choose from {', '.join(self._entries)}{hint}")

    def __contains__(self, name: object) -> bool:
        try:
            return name in self._entries
        except TypeError:  # an unhashable value is no name (as ``in`` a tuple of names)
            return False

    def __getitem__(self, name: str) -> T:
        return self._entries[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._entries)

    def __len__(self) -> int:
        return len(self._entries)

    def __repr__(self) -> str:
        return f"Registry({self.kind!r}, {list(self._entries)})"
