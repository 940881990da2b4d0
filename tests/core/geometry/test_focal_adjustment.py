"""Focal lengths from the people (epipose_core.geometry.focal_adjustment, and calibrate's
``estimate_focal``): a rig whose K nobody measured (issue 23)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from epipose_core.geometry import calibrate, relative_rotation_errors_deg
from epipose_core.geometry.focal_adjustment import guessed_camera
from epipose_core.synthetic import make_scene, ring_of_cameras

TRUE_FOCAL = np.array([600.0, 850.0, 1100.0, 1400.0])
WIDTH, HEIGHT = 1280, 720


@pytest.fixture(scope="module")
def rig():
    """Four cameras with focal lengths 600-1400 px on one image size, no distortion."""
    ring = ring_of_cameras(4, jitter=0.3, image_size=(WIDTH, HEIGHT), distortion=(0.0,) * 5)
    cameras = []
    for camera, focal in zip(ring, TRUE_FOCAL, strict=True):
        intrinsics = camera.K.copy()
        intrinsics[0, 0] = intrinsics[1, 1] = focal
        cameras.append(replace(camera, K=intrinsics))
    return cameras


def test_four_unknown_focal_lengths_come_out_within_one_percent(rig):
    scene = make_scene(cameras=rig, n_frames=80, noise_px=1.0)
    guesses = [guessed_camera(WIDTH, HEIGHT, camera.name) for camera in rig]
    assert guesses[0].focal_length == WIDTH  # 2.1x the shortest, 0.9x the longest
    result = calibrate(
        scene.points2d, guesses, scene.confidence, person_height=1.75,
        estimate_focal=np.ones(4, bool),
    )  # fmt: skip
    found = np.array([camera.focal_length for camera in result.cameras])
    error = np.abs(found / TRUE_FOCAL - 1)
    assert error.max() < 0.01, found
    # the stated uncertainty is of the size of the error (measured: errors 0.4-1.6 sigma)
    assert result.focal_std is not None and np.all(result.focal_std > 0)
    assert np.all(np.abs(found - TRUE_FOCAL) < 4 * result.focal_std + 1.0)
    rotations = relative_rotation_errors_deg(
        np.stack([camera.R for camera in result.cameras]), np.stack([c.R for c in rig])
    )
    assert max(rotations.values()) < 0.2
    # the principal point stays where the guess put it: the image centre
    np.testing.assert_allclose(result.cameras[2].K[:2, 2], [(WIDTH - 1) / 2, (HEIGHT - 1) / 2])


def test_a_known_focal_length_is_held(rig):
    scene = make_scene(cameras=rig, n_frames=60, noise_px=1.0)
    cameras = [rig[0]] + [guessed_camera(WIDTH, HEIGHT, camera.name) for camera in rig[1:]]
    result = calibrate(
        scene.points2d, cameras, scene.confidence, estimate_focal=np.array([0, 1, 1, 1], bool)
    )
    assert result.cameras[0].focal_length == TRUE_FOCAL[0]
    assert result.focal_std is not None and result.focal_std[0] == 0.0
    found = np.array([camera.focal_length for camera in result.cameras[1:]])
    assert np.abs(found / TRUE_FOCAL[1:] - 1).max() < 0.02, found


def test_an_unknown_camera_without_an_image_size_is_refused():
    with pytest.raises(ValueError, match="image size"):
        guessed_camera(0, 480, "cam3")
