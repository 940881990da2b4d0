"""The floor from the people (epipose_core.geometry.floor): a z-up frame for the rig."""

from __future__ import annotations

import numpy as np
import pytest

from epipose_core.geometry import InsufficientDataError
from epipose_core.geometry.floor import FOOT_KEYPOINT_HEIGHT_M, SHOE_HEIGHT_M, estimate_floor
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


def synthetic_feet(points3d: np.ndarray, seed: int = 0) -> np.ndarray:
    """(N, 4, 3) heels and toes under each (N, 17, 3) pose's ankles (world, z up): a flat foot's
    lowest keypoint FOOT_KEYPOINT_HEIGHT_M above the floor, with 2 mm of noise (more lowers the
    lowest of four and its 10th percentile: on real footage the constant takes that in)."""
    ankles = points3d[:, [3, 6]]
    standing = ankles[..., 2].min()  # the figure's ankle joint on a foot that stands
    heels = ankles + [0.0, 0.0, FOOT_KEYPOINT_HEIGHT_M - standing]
    toes = heels + [0.15, 0.0, 0.0]
    feet = np.concatenate([heels, toes], axis=1)
    return feet + np.random.default_rng(seed).normal(scale=0.002, size=feet.shape)


def test_the_feet_put_the_floor_where_the_heels_and_toes_stand(scene):
    view = scene.cameras[1]
    feet = synthetic_feet(scene.points3d)
    feet[::7, 2] = np.nan  # a heel the views did not agree on
    poses = view.to_camera_frame(scene.points3d)
    floor = estimate_floor(poses, stature_m=1.75, feet=view.to_camera_frame(feet))
    assert floor.height_from == "feet"
    heights = floor.apply(view.to_camera_frame(GRID))[:, 2]
    # the ankles alone would put it a shoe lower (SHOE_HEIGHT_M): the feet say where it is
    assert np.abs(heights).max() < 0.01
    assert estimate_floor(poses, stature_m=1.75).height_from == "ankles"


def test_too_few_feet_leave_the_height_to_the_ankles(scene):
    view = scene.cameras[0]
    feet = synthetic_feet(scene.points3d)
    feet[9:] = np.nan  # 9 poses with a foot keypoint: too few
    floor = estimate_floor(view.to_camera_frame(scene.points3d), feet=view.to_camera_frame(feet))
    assert floor.height_from == "ankles"
    no_feet = np.zeros((len(feet), 0, 3))  # a detector without them (17 H36M joints)
    floor = estimate_floor(view.to_camera_frame(scene.points3d), feet=no_feet)
    assert floor.height_from == "ankles"
    with pytest.raises(ValueError, match="feet"):
        estimate_floor(view.to_camera_frame(scene.points3d), feet=feet[:5])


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
