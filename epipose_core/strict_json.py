"""JSON that every parser accepts: a number that is not finite is written as null and counted.

Python's ``json`` writes NaN and infinity as the bare words ``NaN`` and ``Infinity``, which
are not JSON: JavaScript, jq, browsers and most other languages refuse the whole file. Every
JSON file epipose writes (the pipeline summary, ``eval.json``, the label cache's ``meta.json``,
calibration files) goes through :func:`dumps`, with one convention:

- a float that is NaN or infinite becomes ``null``;
- the document's top-level object then gets ``"nonfinite_count": N`` (how many there were) and
  ``"nonfinite_paths": [...]`` (where, as ``training.loss`` or ``sets.labels.per_pose[3]``;
  the first :data:`MAX_PATHS`). A document without non-finite numbers has neither key, so a
  reader checks ``document.get("nonfinite_count", 0)``.

The text is made with ``allow_nan=False``, so a value that slipped past the conversion raises
instead of being written. :func:`loads` is the matching strict reader.
"""

from __future__ import annotations

import json
import math
from pathlib import PurePath
from typing import Any

import numpy as np

__all__ = [
    "MAX_PATHS",
    "NONFINITE_COUNT_KEY",
    "NONFINITE_PATHS_KEY",
    "dumps",
    "json_ready",
    "loads",
]

NONFINITE_COUNT_KEY = "nonfinite_count"
NONFINITE_PATHS_KEY = "nonfinite_paths"
MAX_PATHS = 50


def _joined(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _convert(value: Any, path: str, nonfinite: list[str]) -> Any:
    if isinstance(value, dict):
        return {str(key): _convert(item, _joined(path, str(key)), nonfinite)
                for key, item in value.items()}  # fmt: skip
    if isinstance(value, list | tuple):
        return [_convert(item, f"{path}[{index}]", nonfinite) for index, item in enumerate(value)]
    if isinstance(value, np.ndarray):
        return _convert(value.tolist(), path, nonfinite)
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, bool | int | str) or value is None:
        return value
    if isinstance(value, float):
        if math.isfinite(value):
            return value
        nonfinite.append(path or "(the document)")
        return None
    if isinstance(value, PurePath):
        return str(value)
    raise TypeError(f"{path or 'the document'}: {type(value).__name__!r} is not JSON data")


def json_ready(value: Any) -> tuple[Any, list[str]]:
    """``value`` as plain JSON data (dicts with string keys, lists, numbers, strings, None).

    NumPy arrays and scalars become lists and Python numbers, tuples lists, paths strings, and
    non-finite floats None.

    Returns:
        (the converted value, the paths of the non-finite numbers in document order).

    Raises:
        TypeError: a value of another type (naming where it is).
    """
    nonfinite: list[str] = []
    return _convert(value, "", nonfinite), nonfinite


def dumps(document: Any, indent: int | None = 2) -> str:
    """Strict JSON text of ``document`` under this module's convention (see above).

    Raises:
        ValueError: non-finite numbers in a document that is not an object (there is nowhere
            to say so), or an object that already holds the count keys.
        TypeError: a value that is not JSON data.
    """
    ready, nonfinite = json_ready(document)
    if nonfinite:
        if not isinstance(ready, dict):
            raise ValueError(
                f"{len(nonfinite)} non-finite number(s) at {nonfinite[:3]} in a JSON "
                f"{type(ready).__name__}: only an object can carry {NONFINITE_COUNT_KEY!r}"
            )
        taken = [key for key in (NONFINITE_COUNT_KEY, NONFINITE_PATHS_KEY) if key in ready]
        if taken:
            raise ValueError(f"the document already holds {taken}, which this module writes")
        ready = {**ready, NONFINITE_COUNT_KEY: len(nonfinite),
                 NONFINITE_PATHS_KEY: nonfinite[:MAX_PATHS]}  # fmt: skip
    return json.dumps(ready, indent=indent, allow_nan=False)


def _refuse_constant(name: str):
    raise ValueError(f"{name} is not JSON (a non-finite number written by a lenient writer)")


def loads(text: str) -> Any:
    """Parse JSON text, refusing the ``NaN``, ``Infinity`` and ``-Infinity`` that Python's own
    ``json`` accepts.

    Raises:
        ValueError: invalid JSON (``json.JSONDecodeError``) or one of those words.
    """
    return json.loads(text, parse_constant=_refuse_constant)
