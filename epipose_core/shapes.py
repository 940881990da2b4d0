"""One shape check for the arrays a function takes, with one error type that names them.

``check_shape(points2d, "(C, F, J, 2)", "points2d")`` reads the shape the docstrings write:
numbers must match, letters stand for a size that must be the same wherever the letter
appears (in this array, or in the ``sizes`` found for the function's other arguments), and a
leading ``*`` stands for any number of leading dimensions.
"""

from __future__ import annotations

import functools

import numpy as np

__all__ = ["ShapeError", "check_shape"]


class ShapeError(ValueError):
    """An array whose shape is not the one the function documents."""


@functools.cache  # a handful of specs, checked on every call of the hot paths (Camera.project)
def _dimensions(spec: str) -> tuple[str, ...]:
    inner = spec.strip()
    if not (inner.startswith("(") and inner.endswith(")")):
        raise ValueError(f"a shape is written like '(N, J, 3)', got {spec!r}")
    names = [part.strip() for part in inner[1:-1].split(",") if part.strip()]
    if "*" in names[1:]:
        raise ValueError(f"'*' may only lead a shape, got {spec!r}")
    return tuple(names)


def check_shape(
    array: np.ndarray,
    spec: str,
    name: str,
    sizes: dict[str, int] | None = None,
    error: type[ShapeError] = ShapeError,
) -> dict[str, int]:
    """Check ``array``'s shape against ``spec`` and return the letters' sizes.

    Args:
        array: the argument to check (anything with a ``shape``).
        spec: its documented shape, such as ``"(*, 2)"`` or ``"(C, F, J, 2)"``.
        name: the argument's name, for the message.
        sizes: letters already bound by other arguments (e.g. ``{"C": len(cameras)}``).
        error: the error class to raise (a subclass of :class:`ShapeError`).

    Returns:
        ``sizes`` with the letters this array binds added.

    Raises:
        ShapeError (or ``error``): a dimension count or size that differs, saying which.
    """
    shape = tuple(np.shape(array))
    dimensions = _dimensions(spec)
    bound = dict(sizes or {})
    if dimensions and dimensions[0] == "*":
        dimensions = dimensions[1:]
        if len(shape) < len(dimensions):
            raise error(f"{name} must be {spec}, got shape {shape}")
        shape = shape[len(shape) - len(dimensions) :]
    elif len(shape) != len(dimensions):
        raise error(f"{name} must be {spec}, got shape {shape}")
    for dimension, size in zip(dimensions, shape, strict=True):
        if dimension.isdigit():
            if size != int(dimension):
                raise error(f"{name} must be {spec}, got shape {np.shape(array)}")
        elif bound.setdefault(dimension, size) != size:
            raise error(
                f"{name} must be {spec} with {dimension} = {bound[dimension]}, got shape "
                f"{np.shape(array)}"
            )
    return bound
