"""The ``Registry`` class: names -> entries with one behaviour for every table of names (backbones,
evaluation methods, dataset formats, losses, training data kinds), and its :class:`UnknownNameError`.

Not to be confused with :mod:`cyclecorr.registry`, which is a higher layer gathering the
registered names and their descriptions for ``cyclecorr list``; this module only holds the class.
No imports of other cyclecorr modules (layer 0, docs/architecture.md).
"""

from __future__ import annotations

from typing import Any


class UnknownNameError(KeyError, ValueError):
    """A name no registry entry has: both a ``KeyError`` and a ``ValueError`` (the look-ups this
    replaced raised one or the other); ``str()`` is the plain message."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


class Registry:
    """Names -> entries (constructors, factories, loader specs), with one behaviour everywhere.

    ``register(name, entry)`` (or ``@register(name)``) refuses a name that is already taken
    (``ValueError``), ``get(name)`` names every registered entry when it does not know ``name``
    (:class:`UnknownNameError`), ``list()`` gives the sorted names. ``name in registry``,
    ``registry[name]``, iteration (registration order) and ``items()`` work as on a dict.

    Args:
        kind: what the entries are, for messages (``"backbone"``, ``"dataset format"``).
        hint: appended to the unknown-name message (e.g. other accepted forms).
    """

    def __init__(self, kind: str, hint: str = "") -> None:
        self.kind = kind
        self.hint = hint
        self._entries: dict[str, Any] = {}

    def register(self, name: str, entry: Any = None) -> Any:
        """Add ``entry`` under ``name`` and return it; without ``entry``, a decorator that does."""
        if entry is None:
            return lambda obj: self.register(name, obj)
        if not isinstance(name, str) or not name:
            raise ValueError(f"{self.kind} names must be non-empty strings, got {name!r}")
        if name in self._entries:
            raise ValueError(f"{self.kind} {name!r} is already registered")
        self._entries[name] = entry
        return entry

    def get(self, name: str) -> Any:
        """The entry of ``name``; :class:`UnknownNameError` listing the registered names otherwise."""
        try:
            return self._entries[name]
        except (KeyError, TypeError):
            hint = f" {self.hint}" if self.hint else ""
            raise UnknownNameError(
                f"unknown {self.kind} {name!r}; registered: {', '.join(self.list())}{hint}"
            ) from None

    def list(self) -> list[str]:
        """The registered names, sorted."""
        return sorted(self._entries)

    def copy(self) -> Registry:
        """An independent registry with the same entries (e.g. for tests that register more)."""
        out = Registry(self.kind, self.hint)
        out._entries = dict(self._entries)
        return out

    def items(self):
        return self._entries.items()

    def __getitem__(self, name: str) -> Any:
        return self.get(name)

    def __contains__(self, name: object) -> bool:
        return name in self._entries

    def __iter__(self):
        return iter(self._entries)

    def __len__(self) -> int:
        return len(self._entries)

    def __repr__(self) -> str:
        return f"Registry({self.kind!r}: {', '.join(self._entries)})"
