"""Synthetic multi-camera recordings with exact ground truth, for tests and benchmarks.

- :mod:`.rig`: cameras looking at a point, a ring of them;
- :mod:`.motion`: a walking, gesturing person (H36M joints, world z up, metres);
- :mod:`.crowd`: several of them on paths that cross, passing closely without touching;
- :mod:`.scene`: a rig watching that person, with the 2D a detector would report;
- :mod:`.room`, :mod:`.body`, :mod:`.canvas` and :mod:`.rendering`: the images, a shaded,
  colour-coded figure in a textured room seen through each camera's lens distortion.
"""

from .body import BODY_PART_COLOURS
from .crowd import crossing_paths, walking_people
from .motion import walking_person
from .rendering import render_people_view, render_person_view, render_room, render_views
from .rig import cameras_at, look_at, ring_of_cameras, rolled
from .room import Room
from .scene import SyntheticScene, make_scene, observe

__all__ = [
    "BODY_PART_COLOURS",
    "Room",
    "SyntheticScene",
    "cameras_at",
    "crossing_paths",
    "look_at",
    "make_scene",
    "observe",
    "render_people_view",
    "render_person_view",
    "render_room",
    "render_views",
    "ring_of_cameras",
    "rolled",
    "walking_people",
    "walking_person",
]
