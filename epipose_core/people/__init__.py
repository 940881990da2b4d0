"""Several people in view of cameras whose clocks disagree, without ROS.

- :mod:`.tracks`: every camera's 2D tracks over time (:class:`TrackHistory`).
- :mod:`.association`: which track in each camera is which person, before calibration.
- :mod:`.time_offsets`: each camera's clock offset against camera 0, from the motion.
- :mod:`.frames`: every person at camera 0's instants, for self-calibration.
"""

from .association import AssociationOptions, People, associate_tracks
from .epipolar import normalized_track
from .frames import person_frames
from .time_offsets import OffsetOptions, TimeOffsets, estimate_time_offsets
from .tracks import Track, TrackHistory

__all__ = [
    "AssociationOptions",
    "OffsetOptions",
    "People",
    "TimeOffsets",
    "Track",
    "TrackHistory",
    "associate_tracks",
    "estimate_time_offsets",
    "normalized_track",
    "person_frames",
]
