"""What a native library prints on the process's stderr while it starts, filtered.

LiteRT's C++ prints "INFO: Created TensorFlow Lite XNNPACK delegate for CPU." straight onto file
descriptor 2 when an interpreter takes its default delegate: Python's warnings and logging
levels cannot reach it, and TFLite reads no environment variable for its log level. So the
descriptor itself is redirected while the interpreter is made: its INFO lines go to this
module's logger at DEBUG (shown by ``--verbose``), anything else is written back to stderr as it
came, so that a real error, or another thread's line in that instant, is never lost.
"""

from __future__ import annotations

import logging
import os
import re
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["native_info_to_debug"]

logger = logging.getLogger(__name__)
_INFO_LINE = re.compile(r"^INFO: ")


@contextmanager
def native_info_to_debug() -> Iterator[None]:
    """Within the block, native lines starting ``INFO: `` on fd 2 go to the DEBUG log."""
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile(mode="w+b") as captured:
        os.dup2(captured.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            captured.seek(0)
            text = captured.read().decode(errors="replace")
    passed_on = []
    for line in text.splitlines(keepends=True):
        if _INFO_LINE.match(line):
            logger.debug("native: %s", line.rstrip())
        else:
            passed_on.append(line)
    if passed_on:
        sys.stderr.write("".join(passed_on))
        sys.stderr.flush()
