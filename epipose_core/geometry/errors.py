"""Errors raised by the geometry core, each naming what is wrong with the input."""

from ..shapes import ShapeError

__all__ = [
    "CalibrationError",
    "InputShapeError",
    "InsufficientDataError",
    "DegenerateGeometryError",
    "DisconnectedCamerasError",
]


class CalibrationError(ValueError):
    """Base class: the input cannot give a trustworthy calibration."""


class InputShapeError(CalibrationError, ShapeError):
    """Arrays or camera lists whose shapes or counts disagree."""


class InsufficientDataError(CalibrationError):
    """Too few frames or joints seen by two views, or a camera that sees nothing."""


class DegenerateGeometryError(CalibrationError):
    """Data that cannot fix the geometry, such as a person who never moves."""


class DisconnectedCamerasError(CalibrationError):
    """Cameras that share too few joints with the others to be placed in one frame."""
