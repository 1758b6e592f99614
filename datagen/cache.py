"""A least-recently-used cache bounded by the bytes its values hold (decoded depth maps, encoded images).

    depths = ByteLRU(1 << 30, size_of=lambda d: d.nbytes)
    depth = depths.get_or_compute(i, lambda: view.load_depth())

Values are never copied: the caller gets the cached object itself.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Generic, TypeVar

V = TypeVar("V")


class ByteLRU(Generic[V]):
    """Keeps the most recently used values whose sizes sum to at most ``max_bytes``.

    After each :meth:`put` the least recently used values are dropped while the sizes sum to more
    than ``max_bytes`` and more than ``min_items`` values are held. ``min_items`` (default 2) keeps
    the values of the pair being worked on however large they are: a pair whose two values exceed
    the budget must not read its first value again for every use of the second.

    Args:
        max_bytes: the budget, in bytes.
        size_of: bytes a value holds, e.g. ``len`` for ``bytes``, ``lambda a: a.nbytes`` for arrays;
            called once per value, when it is put.
        min_items: values never dropped for the budget.
    """

    def __init__(self, max_bytes: int, size_of: Callable[[V], int], min_items: int = 2):
        if max_bytes < 0 or min_items < 0:
            raise ValueError(f"max_bytes and min_items must be >= 0, got {max_bytes} and {min_items}")
        self.max_bytes, self.size_of, self.min_items = max_bytes, size_of, min_items
        self._entries: OrderedDict[Hashable, tuple[V, int]] = OrderedDict()  # oldest first
        self._bytes = 0

    @property
    def nbytes(self) -> int:
        """Bytes held now (the sum of ``size_of`` of the values)."""
        return self._bytes

    def __len__(self) -> int:
        return len(self._entries)

    def __contains__(self, key: Hashable) -> bool:
        """Whether ``key`` is cached (does not count as a use)."""
        return key in self._entries

    def get(self, key: Hashable, default: V | None = None) -> V | None:
        """The value of ``key``, now the most recently used; ``default`` when it is not cached."""
        if key not in self._entries:
            return default
        self._entries.move_to_end(key)
        return self._entries[key][0]

    def put(self, key: Hashable, value: V) -> None:
        """Cache ``value`` under ``key`` (replacing any value there) as the most recently used, then
        drop the least recently used values beyond the budget (see the class docstring)."""
        if key in self._entries:
            self._bytes -= self._entries.pop(key)[1]
        size = self.size_of(value)
        self._entries[key] = (value, size)
        self._bytes += size
        while self._bytes > self.max_bytes and len(self._entries) > self.min_items:
            self._bytes -= self._entries.popitem(last=False)[1][1]

    def get_or_compute(self, key: Hashable, compute: Callable[[], V]) -> V:
        """The cached value of ``key``, or ``compute()`` put under it. An exception from ``compute``
        propagates and caches nothing."""
        if key in self._entries:
            return self.get(key)
        value = compute()
        self.put(key, value)
        return value
