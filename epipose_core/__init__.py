"""epipose_core: the pure library (no ROS): geometry, skeletons, cameras, synthetic scenes."""

__version__ = "0.1.0"
