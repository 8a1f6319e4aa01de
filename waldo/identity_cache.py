"""``IdentityCache``: a bounded LRU of values derived from a numpy array, keyed by the array's identity.

Per-object work (an object's FPFH histograms, its voxel grid, its normalised cloud) is derived
from arrays that live as long as the object model and are never mutated, so the array's ``id``
is a free key. The cache holds each array it keys, so that ``id`` cannot be reused by another
array while the entry lives, and checks identity on a hit.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Generic, TypeVar

import numpy as np

__all__ = ["IdentityCache"]

V = TypeVar("V")


class IdentityCache(Generic[V]):
    """At most ``size`` values, each computed once per (array, tag) and evicted least recently used."""

    def __init__(self, size: int) -> None:
        if size < 1:
            raise ValueError(f"IdentityCache size={size} must be >= 1")
        self.size = size
        self._entries: OrderedDict[tuple[int, Hashable], tuple[np.ndarray, V]] = OrderedDict()

    def get(self, array: np.ndarray, compute: Callable[[], V], tag: Hashable = None) -> V:
        """The value for (``array``, ``tag``), from ``compute()`` on a miss."""
        key = (id(array), tag)
        hit = self._entries.get(key)
        if hit is not None and hit[0] is array:
            self._entries.move_to_end(key)
            return hit[1]
        value = compute()
        self._entries[key] = (array, value)
        while len(self._entries) > self.size:
            self._entries.popitem(last=False)
        return value

    def __len__(self) -> int:
        return len(self._entries)
