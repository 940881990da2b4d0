"""Counting a node's rejected input by cause, with one throttled warning per cause.

A camera that sends a broken message at 30 Hz must not fill the log with 30 lines a second,
and a second cause must not be hidden behind the first: each cause is warned about the first
time it occurs and then at most once per ``period_s`` (with the count since), and every
rejected message is counted, for ``rejected_<cause>`` in the node's /diagnostics.
"""

from __future__ import annotations

import threading
import time

__all__ = ["RejectionLog"]


class RejectionLog:
    """Counts rejections by cause and warns through ``logger`` (an rclpy logger).

    Thread-safe: subscription callbacks and worker threads may reject at the same time.
    """

    def __init__(self, logger, period_s: float = 10.0):
        self._logger = logger
        self._period_s = period_s
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}
        self._last_warning: dict[str, tuple[float, int]] = {}  # cause -> (time, count then)

    def reject(self, cause: str, text: str) -> None:
        """Count one rejected message of ``cause``; ``text`` says which and why."""
        now = time.monotonic()
        with self._lock:
            count = self._counts.get(cause, 0) + 1
            self._counts[cause] = count
            last = self._last_warning.get(cause)
            if last is not None and now - last[0] < self._period_s:
                return
            self._last_warning[cause] = (now, count)
        since = "" if last is None else f" ({count - last[1]} since the last warning)"
        self._logger.warning(f"rejected ({cause}, {count} so far{since}): {text}")

    @property
    def counts(self) -> dict[str, int]:
        """Cause -> messages rejected for it."""
        with self._lock:
            return dict(self._counts)

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())

    def diagnostic_values(self) -> dict[str, int]:
        """``rejected_<cause>`` for each cause seen."""
        return {f"rejected_{cause}": count for cause, count in sorted(self.counts.items())}
