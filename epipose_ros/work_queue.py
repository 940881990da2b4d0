"""Bounded drop-oldest queues between subscription callbacks and a worker thread.

A slow model must never back up DDS: the callback only appends, and when the worker falls
behind the oldest waiting item is dropped (and counted), so what the worker processes is always
the freshest data. :class:`FairQueues` gives each source (camera) a queue of its own and serves
them in turn, so that one fast camera cannot evict the frames of the others.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Hashable, Sequence
from typing import Generic, TypeVar

__all__ = ["DropOldestQueue", "FairQueues"]

Item = TypeVar("Item")
Key = TypeVar("Key", bound=Hashable)


class FairQueues(Generic[Key, Item]):
    """One bounded drop-oldest queue per key, served round robin by :meth:`get`.

    Each key holds at most ``capacity`` items; a full key drops its own oldest item, never
    another key's. :meth:`get` takes the oldest item of the next key in turn that has one, so
    a key that sends four times as fast as the others gets the same share of the worker, not
    four times as much. Thread-safe: any thread may put, one or more workers may get.

    Args:
        keys: the sources, in the order they are served.
        capacity: items kept per key, >= 1.
    """

    def __init__(self, keys: Sequence[Key], capacity: int):
        if capacity < 1:
            raise ValueError(f"queue capacity must be at least 1, got {capacity}")
        keys = list(keys)
        if not keys or len(set(keys)) != len(keys):
            raise ValueError(f"keys must be unique and at least one, got {keys}")
        self._queues: dict[Key, deque[Item]] = {key: deque() for key in keys}
        self._order = keys
        self._next = 0  # index in _order of the key served first by the next get
        self._capacity = capacity
        self._condition = threading.Condition()
        self._closed = False
        self.accepted: dict[Key, int] = dict.fromkeys(keys, 0)
        self.dropped: dict[Key, int] = dict.fromkeys(keys, 0)

    def __len__(self) -> int:
        with self._condition:
            return sum(len(queue) for queue in self._queues.values())

    def put(self, key: Key, item: Item) -> bool:
        """Append an item for ``key``; False when that key's oldest item was dropped for it.

        Raises:
            KeyError: for a key that was not given at construction.
        """
        with self._condition:
            queue = self._queues[key]
            dropped = len(queue) >= self._capacity
            if dropped:
                queue.popleft()
                self.dropped[key] += 1
            queue.append(item)
            self.accepted[key] += 1
            self._condition.notify()
            return not dropped

    def get(self, timeout: float | None = None) -> tuple[Key, Item] | None:
        """(key, its oldest item) of the next key in turn that has one; None after
        ``timeout`` seconds or once closed and empty."""
        with self._condition:
            if not self._condition.wait_for(self._ready, timeout):
                return None
            for offset in range(len(self._order)):
                position = (self._next + offset) % len(self._order)
                key = self._order[position]
                queue = self._queues[key]
                if queue:
                    self._next = (position + 1) % len(self._order)
                    return key, queue.popleft()
            return None  # closed and empty

    def _ready(self) -> bool:
        return self._closed or any(self._queues.values())

    def close(self) -> None:
        """Wake every waiting :meth:`get`: from now on it returns None once the queues are
        empty."""
        with self._condition:
            self._closed = True
            self._condition.notify_all()

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` was called."""
        return self._closed

    @property
    def total_dropped(self) -> int:
        """Items dropped for newer ones, all keys."""
        with self._condition:
            return sum(self.dropped.values())


class DropOldestQueue(Generic[Item]):
    """One bounded drop-oldest queue (a :class:`FairQueues` of one source)."""

    def __init__(self, capacity: int):
        self._queues: FairQueues[None, Item] = FairQueues([None], capacity)

    def __len__(self) -> int:
        return len(self._queues)

    def put(self, item: Item) -> bool:
        """Append an item; returns False when an older one had to be dropped for it."""
        return self._queues.put(None, item)

    def get(self, timeout: float | None = None) -> Item | None:
        """The oldest item, or None after ``timeout`` seconds or once closed and empty."""
        taken = self._queues.get(timeout)
        return None if taken is None else taken[1]

    def close(self) -> None:
        """As :meth:`FairQueues.close`."""
        self._queues.close()

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` was called."""
        return self._queues.closed

    @property
    def dropped(self) -> int:
        """Items dropped for newer ones."""
        return self._queues.dropped[None]

    @property
    def accepted(self) -> int:
        """Items put."""
        return self._queues.accepted[None]
