"""A bounded drop-oldest queue between a subscription callback and a worker thread.

A slow model must never back up DDS: the callback only appends, and when the worker falls
behind the oldest waiting item is dropped (and counted), so what the worker processes is always
the freshest data.
"""

from __future__ import annotations

import threading
from collections import deque
from typing import Generic, TypeVar

__all__ = ["DropOldestQueue"]

Item = TypeVar("Item")


class DropOldestQueue(Generic[Item]):
    def __init__(self, capacity: int):
        if capacity < 1:
            raise ValueError(f"queue capacity must be at least 1, got {capacity}")
        self._items: deque[Item] = deque()
        self._capacity = capacity
        self._condition = threading.Condition()
        self._closed = False
        self.dropped = 0
        self.accepted = 0

    def __len__(self) -> int:
        with self._condition:
            return len(self._items)

    def put(self, item: Item) -> bool:
        """Append an item; returns False when an older one had to be dropped for it."""
        with self._condition:
            dropped = len(self._items) >= self._capacity
            if dropped:
                self._items.popleft()
                self.dropped += 1
            self._items.append(item)
            self.accepted += 1
            self._condition.notify()
            return not dropped

    def get(self, timeout: float | None = None) -> Item | None:
        """The oldest item, or None after ``timeout`` seconds or once closed and empty."""
        with self._condition:
            if not self._condition.wait_for(lambda: self._items or self._closed, timeout):
                return None
            return self._items.popleft() if self._items else None

    def close(self) -> None:
        with self._condition:
            self._closed = True
            self._condition.notify_all()

    @property
    def closed(self) -> bool:
        return self._closed
