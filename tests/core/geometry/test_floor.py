"""The floor from the people (epipose_core.geometry.floor): a z-up frame for the rig."""

from __future__ import annotations

import numpy as np
import pytest

from epipose_core.geometry import InsufficientDataError
from epipose_core.geometry.floor import SHOE_HEIGHT_M, estimate_floor
from epipose_core.synthetic import make_scene, walking_person

GRID = np.array([[x, y, 0.0] for x in (-2.0, 0.0, 2.0) for y in (-2.0, 0.0, 2.0)])


@pytest.fixture(scope="module")
def scene():
    return make_scene(n_cameras=4, n_frames=300, noise_px=1.0)


@pytest.mark.parametrize("camera", [0, 1, 2, 3])
def test_a_person_walking_the_room_gives_the_true_floor_from_any_camera(scene, camera):
    # the synthetic world is z up with the floor at z = 0
    view = scene.cameras[camera]
    floor = estimate_floor(view.to_camera_frame(scene.points3d), stature_m=1.75)
    assert floor.up_from == "ankles" and floor.poses == 300
    up_in_world = view.R.T @ floor.rotation[2]
    assert np.degrees(np.arccos(min(up_in_world[2], 1.0))) < 0.5
    # the barefoot figure stands a shoe (SHOE_HEIGHT_M) above the floor the frame assumes
    heights = floor.apply(view.to_camera_frame(GRID))[:, 2]
    assert np.abs(heights - SHOE_HEIGHT_M).max() < 0.01
    # x is camera 0's view laid on the floor: its optical axis has no y component
    assert floor.apply(np.array([0.0, 0.0, 1.0]))[1] == pytest.approx(floor.apply(np.zeros(3))[1])
    assert np.allclose(floor.rotation @ floor.rotation.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(floor.rotation) == pytest.approx(1.0)


def test_someone_who_stays_in_place_gives_up_from_the_legs(scene):
    person = walking_person(200, stature=1.75, seed=3, path=np.tile([0.5, 0.2], (200, 1)))
    view = scene.cameras[0]
    floor = estimate_floor(view.to_camera_frame(person), stature_m=1.75)
    assert floor.up_from == "legs"
    up_in_world = view.R.T @ floor.rotation[2]
    assert np.degrees(np.arccos(min(up_in_world[2], 1.0))) < 5.0


def test_too_few_poses_are_refused(scene):
    poses = scene.cameras[0].to_camera_frame(scene.points3d[:20]).copy()
    poses[:12, 3] = np.nan  # a missing ankle leaves a pose out
    with pytest.raises(InsufficientDataError, match="8 poses with a hip and both ankles"):
        estimate_floor(poses)


def test_cameras_posed_in_the_floor_frame_see_the_same_points(scene):
    view = scene.cameras[0]
    rig = [
        camera.with_pose(camera.R @ view.R.T, camera.t - camera.R @ view.R.T @ view.t)
        for camera in scene.cameras
    ]  # fmt: skip  (posed in camera 0's frame)
    floor = estimate_floor(view.to_camera_frame(scene.points3d), stature_m=1.75)
    in_floor = floor.apply(view.to_camera_frame(scene.points3d[:5]))
    for camera, posed in zip(rig, floor.posed(rig), strict=True):
        in_camera0 = view.to_camera_frame(scene.points3d[:5])
        np.testing.assert_allclose(posed.project(in_floor), camera.project(in_camera0), atol=1e-6)
