"""Render: the textured room, the shaded colour-coded figure, and where its joints land."""

from __future__ import annotations

import numpy as np
import pytest

from epipose_core.cameras.camera import Camera
from epipose_core.synthetic import (
    BODY_PART_COLOURS,
    Room,
    cameras_at,
    render_person_view,
    render_room,
    render_views,
    ring_of_cameras,
    walking_person,
)

SIZE = (320, 240)


def _standing_person() -> np.ndarray:
    """(17, 3) H36M joints of a 1.75 m person at the origin facing +x (its left is +y), arms
    held out from the body so that the wrists are not in front of the torso."""
    joints = np.array(
        [
            [0.0, 0.0, 0.93],  # hip
            [0.0, -0.167, 0.93],  # right hip
            [0.02, -0.17, 0.50],  # right knee
            [0.0, -0.17, 0.07],  # right foot
            [0.0, 0.167, 0.93],  # left hip
            [0.02, 0.17, 0.50],  # left knee
            [0.0, 0.17, 0.07],  # left foot
            [0.0, 0.0, 1.18],  # spine
            [0.0, 0.0, 1.43],  # thorax
            [0.08, 0.0, 1.59],  # neck/nose
            [0.03, 0.0, 1.73],  # head
            [0.0, 0.227, 1.41],  # left shoulder
            [0.0, 0.38, 1.17],  # left elbow
            [0.05, 0.50, 0.96],  # left wrist
            [0.0, -0.227, 1.41],  # right shoulder
            [0.0, -0.38, 1.17],  # right elbow
            [0.05, -0.50, 0.96],  # right wrist
        ]
    )
    return joints


def _camera_at(position, distortion=(-0.05, 0.01, 0.0, 0.0, 0.0), target=(0.0, 0.0, 1.0)):
    return cameras_at(
        [position], target=target, image_size=SIZE, focal_px=300.0, distortion=distortion
    )[0]


@pytest.fixture(scope="module")
def room() -> Room:
    return Room(seed=7)


@pytest.fixture(scope="module")
def front_camera() -> Camera:
    return _camera_at([4.0, 0.0, 1.2])


def _pixel(image: np.ndarray, point: np.ndarray) -> np.ndarray:
    column, row = np.round(point).astype(int)
    return image[row, column].astype(int)


def _is_inside(camera: Camera, point: np.ndarray) -> bool:
    return bool(
        np.isfinite(point).all()
        and 0 <= point[0] < camera.width - 0.5
        and 0 <= point[1] < camera.height - 0.5
    )


# --- smoke and shapes ----------------------------------------------------------------------


def test_render_gives_a_bgr_image_of_the_camera_size(room, front_camera):
    image = render_person_view(front_camera, _standing_person(), room)
    assert image.shape == (240, 320, 3)
    assert image.dtype == np.uint8
    small = _camera_at([4.0, 0.0, 1.2])
    small = Camera(small.K * [[0.5], [0.5], [1.0]], small.dist, small.R, small.t, 160, 120)
    assert render_person_view(small, _standing_person(), room).shape == (120, 160, 3)


def test_render_views_gives_one_image_per_camera(room):
    cameras = ring_of_cameras(3, image_size=SIZE, focal_px=300)
    images = render_views(cameras, walking_person(30, seed=2)[10], room)
    assert len(images) == 3
    assert all(image.shape == (240, 320, 3) and image.dtype == np.uint8 for image in images)


def test_rendering_is_deterministic_for_the_same_seed(front_camera):
    joints = _standing_person()
    first = render_person_view(front_camera, joints, Room(seed=3))
    again = render_person_view(front_camera, joints, Room(seed=3))
    other = render_person_view(front_camera, joints, Room(seed=4))
    np.testing.assert_array_equal(first, again)
    assert np.abs(first.astype(int) - other).mean() > 5


# --- what the image shows ------------------------------------------------------------------


def test_every_joint_of_a_frontal_person_lands_on_the_figure(room, front_camera):
    joints = _standing_person()
    image = render_person_view(front_camera, joints, room).astype(int)
    empty = render_room(front_camera, room).astype(int)
    for name_index, point in enumerate(front_camera.project(joints)):
        assert _is_inside(front_camera, point)
        difference = np.abs(_pixel(image, point) - _pixel(empty, point)).sum()
        assert difference > 60, f"joint {name_index} at {point} shows the room"


def test_joints_land_where_camera_project_puts_them_under_strong_distortion(room):
    # Near the image corner this distortion moves points by up to ~17 px, more than a limb is
    # wide: an image that ignored it would miss the joints.
    camera = _camera_at([4.0, 0.0, 1.2], distortion=(-0.4, 0.12, 0.0, 0.0, 0.0))
    joints = _standing_person() + [0.0, 1.6, 0.4]
    image = render_person_view(camera, joints, room).astype(int)
    empty = render_room(camera, room).astype(int)
    pinhole = Camera(camera.K, np.zeros(0), camera.R, camera.t, camera.width, camera.height)
    shift = np.linalg.norm(camera.project(joints) - pinhole.project(joints), axis=-1)
    assert shift.max() > 12
    for name_index, point in enumerate(camera.project(joints)):
        if _is_inside(camera, point):
            difference = np.abs(_pixel(image, point) - _pixel(empty, point)).sum()
            assert difference > 60, f"joint {name_index} at {point} shows the room"


def test_left_is_blue_and_right_is_red(room, front_camera):
    joints = _standing_person()
    image = render_person_view(front_camera, joints, room).astype(int)
    projected = front_camera.project(joints)
    # Facing the camera, the person's left appears on the image's right.
    assert projected[13, 0] > projected[16, 0]
    for left, right in ((13, 16), (12, 15), (5, 2), (6, 3)):
        blue, _, red = _pixel(image, projected[left])
        assert blue > red + 40, (
            f"left joint {left} is not blue: BGR {_pixel(image, projected[left])}"
        )
        blue, _, red = _pixel(image, projected[right])
        assert red > blue + 40, (
            f"right joint {right} is not red: BGR {_pixel(image, projected[right])}"
        )


def test_colour_table_keeps_left_blue_and_right_red():
    for name, (front, back) in BODY_PART_COLOURS.items():
        if name.startswith("left_"):
            assert front[0] > front[2] and back[0] > back[2], name
        if name.startswith("right_"):
            assert front[2] > front[0] and back[2] > back[0], name


def test_the_front_of_the_torso_is_lighter_than_its_back(room, front_camera):
    joints = _standing_person()
    back_camera = _camera_at([-4.0, 0.0, 1.2])
    seen_from_front = render_person_view(front_camera, joints, room)
    seen_from_back = render_person_view(back_camera, joints, room)
    front = _pixel(seen_from_front, front_camera.project(joints[7])).mean()
    back = _pixel(seen_from_back, back_camera.project(joints[7])).mean()
    assert front > back + 40


def test_a_person_behind_the_camera_leaves_only_the_room(room, front_camera):
    # The camera looks towards -x; put the person 3 m behind it.
    joints = _standing_person() + [front_camera.center[0] + 3.0, 0.0, 0.0]
    assert np.all(front_camera.to_camera_frame(joints)[:, 2] < 0)
    image = render_person_view(front_camera, joints, room)
    np.testing.assert_array_equal(image, render_room(front_camera, room))


def test_missing_joints_are_skipped(room, front_camera):
    empty = render_room(front_camera, room)
    all_missing = np.full((17, 3), np.nan)
    np.testing.assert_array_equal(render_person_view(front_camera, all_missing, room), empty)
    joints = _standing_person()
    joints[[12, 13]] = np.nan  # the left forearm and hand go, the rest stays
    image = render_person_view(front_camera, joints, room).astype(int)
    projected = front_camera.project(_standing_person())
    assert np.abs(_pixel(image, projected[13]) - _pixel(empty, projected[13])).sum() < 30
    assert np.abs(_pixel(image, projected[16]) - _pixel(empty, projected[16])).sum() > 60


def test_a_person_partly_outside_the_image_renders(room, front_camera):
    joints = _standing_person() + [0.0, 2.2, 0.0]  # off to one side, partly out of view
    projected = front_camera.project(joints)
    assert not all(_is_inside(front_camera, point) for point in projected)
    image = render_person_view(front_camera, joints, room)
    assert np.any(image != render_room(front_camera, room))


def test_the_shadow_only_darkens(room, front_camera):
    joints = _standing_person()
    lit = render_person_view(front_camera, joints, room, shadow=False).astype(int)
    shaded = render_person_view(front_camera, joints, room, shadow=True).astype(int)
    assert np.all(shaded <= lit)
    assert (lit - shaded).max() > 20


def test_the_room_is_textured(room, front_camera):
    image = render_room(front_camera, room).astype(float)
    floor = image[200:, :].mean(axis=-1)  # the bottom of the image sees the floor
    walls = image[60:110, :].mean(axis=-1)
    assert floor.std() > 8
    assert walls.std() > 8


# --- exceptions ----------------------------------------------------------------------------


@pytest.mark.parametrize("shape", [(16, 3), (17, 2), (2, 17, 3)])
def test_wrong_joint_shapes_raise(room, front_camera, shape):
    with pytest.raises(ValueError, match=r"joints3d must be \(17, 3\)"):
        render_person_view(front_camera, np.zeros(shape), room)


def test_a_camera_without_image_size_raises(room, front_camera):
    sizeless = Camera(front_camera.K, front_camera.dist, front_camera.R, front_camera.t)
    with pytest.raises(ValueError, match="image size"):
        render_person_view(sizeless, _standing_person(), room)
    with pytest.raises(ValueError, match="image size"):
        render_room(sizeless, room)


def test_a_bad_light_direction_raises(room, front_camera):
    with pytest.raises(ValueError, match="light_direction"):
        render_person_view(front_camera, _standing_person(), room, light_direction=(0, 0, 0))


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"half_size": -1.0}, "half_size"),
        ({"wall_height": 0.0}, "wall_height"),
        ({"pixels_per_metre": 0.0}, "pixels_per_metre"),
        ({"half_size": 500.0}, "floor texture"),
    ],
)
def test_bad_rooms_raise(options, message):
    with pytest.raises(ValueError, match=message):
        Room(**options)
