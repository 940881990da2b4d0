"""One camera's frame of several people standing side by side, for the multi-person node tests."""

from __future__ import annotations

import numpy as np

from epipose_core.cameras.camera import Camera
from epipose_core.synthetic import render_person_view, render_room, ring_of_cameras, walking_person

OFFSETS = (-1.5, -0.75, 0.0, 0.75, 1.5)  # metres along the camera's x: about 36 px apart


def people_frame(count: int) -> tuple[Camera, np.ndarray, np.ndarray]:
    """(camera, (count, 17, 3) world joints, (H, W, 3) BGR image) of people about 60 px tall,
    each drawn over the room where its own rendering differs from the empty room (they do not
    overlap, so no one hides another)."""
    camera = ring_of_cameras(1, image_size=(320, 160), focal_px=220)[0]
    joints = walking_person(2)[0]
    people = np.stack([joints + camera.R[0] * offset for offset in OFFSETS[:count]])
    room = render_room(camera)
    image = room.copy()
    for person in people:
        alone = render_person_view(camera, person)
        drawn = (alone != room).any(-1)
        image[drawn] = alone[drawn]
    return camera, people, image
