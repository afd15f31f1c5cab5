"""A least-recently-used cache bounded by count and/or bytes (decoded frames, depth maps, crops,
descriptor maps).

No imports of other cyclecorr modules (layer 0, docs/architecture.md).
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable
from typing import Any


class LRUCache:
    """Least-recently-used cache bounded by a count (``max_items``) and/or a size in bytes
    (``max_bytes``, each value's size given by ``sizeof``). A single value larger than
    ``max_bytes`` is not kept."""

    def __init__(self, max_items: int | None = None, max_bytes: int | None = None,
                 sizeof: Callable[[Any], int] | None = None) -> None:
        if max_bytes is not None and sizeof is None:
            raise ValueError("LRUCache: max_bytes needs sizeof")
        self.max_items, self.max_bytes, self.sizeof = max_items, max_bytes, sizeof
        self.items: OrderedDict[Any, tuple[Any, int]] = OrderedDict()
        self.bytes = 0

    def __contains__(self, key: Any) -> bool:
        return key in self.items

    def __len__(self) -> int:
        return len(self.items)

    def get(self, key: Any, default: Any = None) -> Any:
        if key not in self.items:
            return default
        self.items.move_to_end(key)
        return self.items[key][0]

    def get_or_load(self, key: Any, load: Callable[[], Any]) -> Any:
        """The cached value of ``key``, or ``load()`` (then cached)."""
        if key in self.items:
            return self.get(key)
        value = load()
        self.put(key, value)
        return value

    def put(self, key: Any, value: Any) -> None:
        size = int(self.sizeof(value)) if self.sizeof is not None else 0
        self.discard(key)
        self.items[key] = (value, size)
        self.bytes += size
        while len(self.items) > 1 and (
            (self.max_items is not None and len(self.items) > self.max_items)
            or (self.max_bytes is not None and self.bytes > self.max_bytes)
        ):
            _, (_, freed) = self.items.popitem(last=False)
            self.bytes -= freed
        if (self.max_bytes is not None and self.bytes > self.max_bytes) or self.max_items == 0:
            self.items.clear()
            self.bytes = 0

    def discard(self, key: Any) -> None:
        if key in self.items:
            self.bytes -= self.items.pop(key)[1]
