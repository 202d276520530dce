"""One bounded, thread-safe cache for everything the library keeps between runs.

Runs in threads (Dask, the HTTP service's workers, a local sweep) share the
process's caches: the wrapped plants of a table, the closed loops of equal
scenarios, a sweep's base loop, the exact stepper's propagators. Each is a
:class:`BoundedCache`: least recently used entries go first once ``max_entries``
is reached, and every read and write holds the cache's lock, so that no
thread sees a half-updated cache.

Values are built outside the lock (a closed loop takes milliseconds to
seconds); when two threads build the same key at once, :meth:`BoundedCache.setdefault`
keeps the first value stored and hands it to both, so that equal inputs share
one object.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Generic, TypeVar

__all__ = ["BoundedCache"]

V = TypeVar("V")


class BoundedCache(Generic[V]):
    """A least-recently-used mapping of at most ``max_entries`` entries, safe under threads.

    Parameters
    ----------
    max_entries : int
        How many entries are kept; the least recently used is dropped past it.
        At least 1.
    name : str, default ""
        What the cache holds, for its ``repr``.

    Examples
    --------
    >>> cache = BoundedCache(2, name="squares")
    >>> cache.setdefault(3, 9)
    9
    >>> cache.get_or_create(4, lambda: 16)
    16
    >>> cache.get(3)  # 3 is now the most recently used
    9
    >>> cache.setdefault(5, 25)
    25
    >>> sorted(cache.keys())  # 4 went first
    [3, 5]
    >>> cache.setdefault(5, -1)  # the first value stored stays
    25
    >>> len(cache), 4 in cache
    (2, False)
    """

    def __init__(self, max_entries: int, name: str = ""):
        if int(max_entries) < 1:
            raise ValueError(f"max_entries must be at least 1, got {max_entries!r}")
        self.max_entries = int(max_entries)
        self.name = name
        self._data: OrderedDict[Hashable, V] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: Hashable, default: V | None = None) -> V | None:
        """The value stored under ``key`` (now the most recently used), else ``default``.

        Parameters
        ----------
        key : hashable
            The entry's key.
        default : object, optional
            Returned when nothing is stored under ``key``.

        Examples
        --------
        >>> cache = BoundedCache(1)
        >>> cache.get("a") is None, cache.get("a", 0)
        (True, 0)
        """
        with self._lock:
            try:
                value = self._data[key]
            except KeyError:
                return default
            self._data.move_to_end(key)
            return value

    def setdefault(self, key: Hashable, value: V) -> V:
        """Store ``value`` under ``key`` unless a value is there; return the stored one.

        Parameters
        ----------
        key : hashable
            The entry's key.
        value : object
            Stored when nothing is under ``key`` yet (the oldest entry may go).

        Examples
        --------
        >>> cache = BoundedCache(1)
        >>> cache.setdefault("a", 1), cache.setdefault("a", 2)
        (1, 1)
        """
        with self._lock:
            if key in self._data:
                self._data.move_to_end(key)
                return self._data[key]
            self._data[key] = value
            while len(self._data) > self.max_entries:
                self._data.popitem(last=False)
            return value

    def get_or_create(self, key: Hashable, make: Callable[[], V]) -> V:
        """The value under ``key``, else ``make()`` stored (built outside the lock).

        Two threads that miss the same key at once both call ``make``; both get
        the value stored first.

        Parameters
        ----------
        key : hashable
            The entry's key.
        make : callable
            ``make() -> value``, called on a miss.

        Examples
        --------
        >>> cache = BoundedCache(4)
        >>> calls = []
        >>> def make():
        ...     calls.append(1)
        ...     return "built"
        >>> cache.get_or_create("k", make), cache.get_or_create("k", make), len(calls)
        ('built', 'built', 1)
        """
        with self._lock:
            if key in self._data:
                self._data.move_to_end(key)
                return self._data[key]
        return self.setdefault(key, make())

    def clear(self) -> None:
        """Drop every entry.

        Examples
        --------
        >>> cache = BoundedCache(2)
        >>> _ = cache.setdefault(1, 1)
        >>> cache.clear()
        >>> len(cache)
        0
        """
        with self._lock:
            self._data.clear()

    def keys(self) -> list[Hashable]:
        """The keys, least recently used first (a copy).

        Examples
        --------
        >>> cache = BoundedCache(2)
        >>> _ = cache.setdefault("a", 1)
        >>> cache.keys()
        ['a']
        """
        with self._lock:
            return list(self._data)

    def __contains__(self, key: Hashable) -> bool:
        with self._lock:
            return key in self._data

    def __len__(self) -> int:
        with self._lock:
            return len(self._data)

    def __repr__(self) -> str:
        return f"BoundedCache({self.name or 'unnamed'}: {len(self)} of {self.max_entries})"
