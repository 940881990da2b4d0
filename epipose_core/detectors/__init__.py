"""Frozen 2D pose detectors behind one interface, BlazePose's among them."""
