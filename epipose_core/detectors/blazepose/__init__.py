"""Multi-person BlazePose from the two models inside the mediapipe wheel, run with LiteRT."""

from .people import BlazePoseSettings, FrameCost, MultiPersonBlazePose

__all__ = ["BlazePoseSettings", "FrameCost", "MultiPersonBlazePose"]
