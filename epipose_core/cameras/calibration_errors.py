"""The error every calibration reader raises for a file it cannot read, and its helpers."""

from __future__ import annotations

from pathlib import Path
from typing import NoReturn

__all__ = ["CalibrationFileError", "one_line_message", "refuse_calibration_file"]


class CalibrationFileError(ValueError):
    """A calibration file that cannot be read, with the file and the reason."""


def refuse_calibration_file(path: str | Path, reason: str) -> NoReturn:
    """Raise :class:`CalibrationFileError` naming ``path`` and ``reason``."""
    raise CalibrationFileError(f"{path}: {reason}")


def one_line_message(error: BaseException) -> str:
    """An error's message on one line (OpenCV's span several)."""
    return " ".join(str(error).split())
