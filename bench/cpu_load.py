"""CPU-bound processes beside a measurement, to judge it on a busy machine."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def busy_cores(count: int) -> Iterator[None]:
    """``count`` processes each spinning one core for the duration of the block.

    Fresh interpreters, not forks: a fork of a process that has started rclpy inherits its
    signal handlers and ignores the SIGTERM meant to end it."""
    burners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(count)]
    try:
        yield
    finally:
        for burner in burners:
            burner.kill()
            burner.wait()
