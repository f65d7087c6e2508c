"""One byte budget for the decoded-shape caches of every belief in the process.

A belief keeps its particles' thresholded decodes (packed bits, V/8 bytes a particle and object) from its first
query until its next update, so that samples, occupancy, likelihood and information gain decode once. That is
32 KiB a particle and object at 64³: 512 MiB for a scene of 1000 particles and 16 objects, and a server holds up to
`max_scenes` scenes. So the caches share one budget: filling one beyond it drops the least recently used others
(they decode again on their next query). A cache is kept while it alone is over the budget, since its query needs
it; then it is the first to go.
"""

from __future__ import annotations

import threading
import weakref
from collections import OrderedDict
from typing import Protocol


class _Cached(Protocol):
    def drop_cache(self) -> None: ...


DEFAULT_LIMIT = 2 * 1024**3


class CacheBudget:
    def __init__(self, limit: int = DEFAULT_LIMIT) -> None:
        self.limit = limit
        self._lock = threading.Lock()
        # id -> (owner, bytes); weak, so a belief dropped (replaced by its update, deleted) leaves without a call,
        # and with no callback that could run from the garbage collector while the lock is held
        self._held: OrderedDict[int, tuple[weakref.ref[_Cached], int]] = OrderedDict()

    def used(self, owner: _Cached, nbytes: int) -> None:
        """`owner` holds a cache of `nbytes` and just used it; drop others', least recently used first, to fit."""
        with self._lock:
            self._purge()
            self._held[id(owner)] = (weakref.ref(owner), nbytes)
            self._held.move_to_end(id(owner))
            total = sum(n for _, n in self._held.values())
            evicted = []
            while total > self.limit and len(self._held) > 1:
                _, (ref, n) = self._held.popitem(last=False)
                total -= n
                evicted.append(ref())
        for other in evicted:
            if other is not None:
                other.drop_cache()

    def released(self, owner: _Cached) -> None:
        """`owner` dropped its cache (an update, or the budget's own eviction)."""
        with self._lock:
            entry = self._held.get(id(owner))
            if entry is not None and entry[0]() is owner:
                del self._held[id(owner)]

    def held_bytes(self) -> int:
        with self._lock:
            self._purge()
            return sum(n for _, n in self._held.values())

    def _purge(self) -> None:
        for key in [k for k, (ref, _) in self._held.items() if ref() is None]:
            del self._held[key]


BUDGET = CacheBudget()
