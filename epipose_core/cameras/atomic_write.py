"""Writing a text file so that a crash never leaves half of it: a temporary file, renamed."""

from __future__ import annotations

import os
import secrets
import stat
from pathlib import Path

__all__ = ["write_text_atomically"]


def _create_temporary(path: Path) -> tuple[int, Path]:
    """Open a new, uniquely named file beside ``path`` with mode 0666, which the kernel limits
    by the umask (and any default ACL) just as for ``open(path, "w")``; tempfile.mkstemp
    would give 0600."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOINHERIT", 0)
    for _ in range(100):
        temporary = path.parent / f".{path.name}.{secrets.token_hex(6)}.tmp"
        try:
            return os.open(temporary, flags, 0o666), temporary
        except FileExistsError:
            continue
    raise FileExistsError(f"no free temporary file name beside {path}")


def write_text_atomically(path: str | Path, text: str) -> None:
    """Write ``text`` through a temporary file and rename, so a crash never leaves half a file.

    The file gets the mode a plain ``open(path, "w")`` would give it: that of the file it
    replaces, or 0666 less the umask for a new one.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        replaced_mode = stat.S_IMODE(path.stat().st_mode)
    except FileNotFoundError:
        replaced_mode = None
    handle, temporary = _create_temporary(path)
    try:
        with os.fdopen(handle, "w") as stream:
            stream.write(text)
        if replaced_mode is not None:
            os.chmod(temporary, replaced_mode)
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
