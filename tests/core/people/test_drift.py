"""A bumped camera (epipose_core.people.drift): leave-one-out errors and the drift monitor."""

from __future__ import annotations

import numpy as np
import pytest

from epipose_core.geometry import InputShapeError, triangulate
from epipose_core.people.drift import (
    DriftMonitor,
    camera_errors_px,
    leave_one_out_errors,
)
from epipose_core.shapes import ShapeError
from epipose_core.synthetic import make_scene, observe, rolled

BUMPED = 2
BUMP_AT = 100  # sets before the bump
N_SETS = 300


def errors_of(cameras, points2d: np.ndarray, confidence: np.ndarray) -> np.ndarray:
    """(F, C) leave-one-out errors of (C, F, J, 2) sets."""
    return np.stack(
        [
            leave_one_out_errors(cameras, points2d[:, frame], confidence[:, frame])
            for frame in range(points2d.shape[1])
        ]
    )


def first_flags(monitor: DriftMonitor, errors: np.ndarray) -> list[tuple[int, int]]:
    """(set index, camera) of every set the monitor names a camera at."""
    flags = [(index, monitor.update(row)) for index, row in enumerate(errors)]
    return [(index, camera) for index, camera in flags if camera is not None]


@pytest.fixture(scope="module")
def scene():
    return make_scene(n_cameras=4, n_frames=N_SETS, noise_px=1.0)


@pytest.fixture(scope="module")
def clean_errors(scene) -> np.ndarray:
    """(F, C) leave-one-out errors of the installed rig, 1 px of noise."""
    return errors_of(scene.cameras, scene.points2d, scene.confidence)


@pytest.fixture(scope="module")
def bumped_sets(scene) -> tuple[np.ndarray, np.ndarray]:
    """(C, F, J, 2) detections, (C, F, J) confidences from BUMP_AT on, camera 2 rolled 8 deg."""
    later = scene.points3d[BUMP_AT : BUMP_AT + 100]
    detections, confidence, _ = observe([rolled(scene.cameras[BUMPED], 8.0)], later, 1.0, seed=7)
    points2d = scene.points2d[:, BUMP_AT : BUMP_AT + 100].copy()
    weights = scene.confidence[:, BUMP_AT : BUMP_AT + 100].copy()
    points2d[BUMPED], weights[BUMPED] = detections[0], confidence[0]
    return points2d, weights


# --- accuracy on the synthetic rig -----------------------------------------------------------


def test_the_installed_rig_raises_nothing_in_300_noisy_sets(clean_errors):
    assert clean_errors.shape == (N_SETS, 4)
    assert np.nanmax(clean_errors) < 4.0  # measured 1.4-1.7 px median, 2.8 px at worst
    monitor = DriftMonitor(4)
    assert first_flags(monitor, clean_errors) == []
    assert monitor.state.n_sets == N_SETS
    assert (monitor.state.n_errors == 30).all()


def test_the_bumped_camera_is_named_within_30_sets(scene, clean_errors, bumped_sets):
    errors = np.concatenate(
        [clean_errors[:BUMP_AT], errors_of(scene.cameras, *bumped_sets)], axis=0
    )
    flags = first_flags(DriftMonitor(4), errors)
    assert flags, "the bump was never noticed"
    first_set, camera = flags[0]
    assert camera == BUMPED and {camera for _, camera in flags} == {BUMPED}
    # measured: the 17th set after the bump (half the window, then the patience)
    assert BUMP_AT <= first_set < BUMP_AT + 30


def test_the_whole_rig_getting_noisy_names_no_one(scene, clean_errors):
    later = scene.points3d[BUMP_AT : BUMP_AT + 100]
    points2d, confidence, _ = observe(scene.cameras, later, noise_px=6.0, seed=11)
    errors = np.concatenate(
        [clean_errors[:BUMP_AT], errors_of(scene.cameras, points2d, confidence)]
    )
    monitor = DriftMonitor(4)
    assert first_flags(monitor, errors) == []
    # every camera is above the floor: it is the comparison with the others that holds
    assert (monitor.state.window_median_px > monitor.min_error_px).all()


def test_a_triangulation_with_the_bumped_camera_hides_its_error(scene, bumped_sets):
    points2d, confidence = bumped_sets
    with_it = np.stack(
        [
            camera_errors_px(
                scene.cameras,
                points2d[:, frame],
                confidence[:, frame],
                triangulate(points2d[:, frame], scene.cameras, confidence[:, frame]),
            )
            for frame in range(points2d.shape[1])
        ]
    )
    without_it = errors_of(scene.cameras, points2d, confidence)
    with_it, without_it = np.median(with_it, axis=0), np.median(without_it, axis=0)
    unmoved = [0, 1, 3]
    # measured with all four (DLT): 10.0 px for the bumped camera, 2.2-3.0 for the others;
    # left out: 15.5 px, and 2.4-3.3 for the others (1.4-1.7 px before the bump)
    assert with_it[BUMPED] < 0.8 * without_it[BUMPED]
    assert (
        with_it[BUMPED] / with_it[unmoved].max() < without_it[BUMPED] / without_it[unmoved].max()
    )
    assert without_it[BUMPED] > 3.0 * np.median(without_it[unmoved])


def test_each_camera_is_measured_against_the_others_only(scene, bumped_sets):
    points2d, confidence = bumped_sets[0][:, 0], bumped_sets[1][:, 0]
    errors = leave_one_out_errors(scene.cameras, points2d, confidence)
    for camera in range(4):
        others = [other for other in range(4) if other != camera]
        pose = triangulate(
            points2d[others], [scene.cameras[o] for o in others], confidence[others], "robust"
        )
        alone = camera_errors_px(scene.cameras, points2d, confidence, pose)[camera]
        assert errors[camera] == pytest.approx(alone, rel=1e-6)


def test_errors_against_a_pose_match_the_noise(scene):
    frame = 50
    truth = scene.points3d[frame]
    errors = camera_errors_px(
        scene.cameras, scene.points2d[:, frame], scene.confidence[:, frame], truth
    )
    # the median of 17 distances of 2D Gaussian noise of 1 px: about 1.18 px
    assert errors.shape == (4,) and (0.5 < errors).all() and (errors < 2.0).all()
    # one pose per camera gives the same as the shared one
    per_camera = np.broadcast_to(truth, (4,) + truth.shape)
    assert np.allclose(
        camera_errors_px(
            scene.cameras, scene.points2d[:, frame], scene.confidence[:, frame], per_camera
        ),
        errors,
    )
    hidden = scene.confidence[:, frame].copy()
    hidden[1] = 0.0
    errors = camera_errors_px(scene.cameras, scene.points2d[:, frame], hidden, truth)
    assert np.isnan(errors[1]) and np.isfinite(errors[[0, 2, 3]]).all()


# --- the monitor's rules, on hand-made errors ------------------------------------------------


def steady(n_sets: int, errors=(1.0, 1.0, 1.0, 1.0)) -> np.ndarray:
    return np.tile(np.asarray(errors, dtype=float), (n_sets, 1))


def test_a_camera_is_named_once_its_window_median_and_patience_say_so():
    monitor = DriftMonitor(4, window=30, min_frames=10, patience=3)
    assert first_flags(monitor, steady(20)) == []
    # 20 sets at 1 px, then camera 1 at 10 px: its window median passes 5 px once 15 of the
    # 30 values are new ((1 + 10) / 2 = 5.5), and the third such set names it
    flags = first_flags(monitor, steady(30, (1.0, 10.0, 1.0, 1.0)))
    assert flags[0] == (16, 1)
    assert [camera for _, camera in flags] == [1] * len(flags)
    state = monitor.state
    assert state.departed.tolist() == [False, True, False, False]
    assert state.window_median_px[1] == 10.0 and state.others_median_px[1] == 1.0


def test_two_cameras_departing_together_name_neither():
    monitor = DriftMonitor(4)
    errors = np.concatenate([steady(30), steady(60, (1.0, 10.0, 12.0, 1.0))])
    assert first_flags(monitor, errors) == []
    assert monitor.state.departed.sum() == 2 and (monitor.state.streak == 0).all()


def test_errors_below_the_floor_never_depart():
    monitor = DriftMonitor(4, min_error_px=5.0)
    assert first_flags(monitor, steady(60, (0.2, 0.2, 0.2, 4.0))) == []


def test_a_set_the_camera_did_not_see_neither_counts_nor_breaks_the_streak():
    monitor = DriftMonitor(4, window=10, min_frames=5, patience=3)
    first_flags(monitor, steady(5, (1.0, 10.0, 1.0, 1.0)))
    assert monitor.state.streak[1] == 1  # the fifth set fills the window enough to judge
    assert monitor.update([1.0, np.nan, 1.0, 1.0]) is None
    assert monitor.state.streak[1] == 1
    assert monitor.update([1.0, 10.0, 1.0, 1.0]) is None
    assert monitor.update([1.0, 10.0, 1.0, 1.0]) == 1


def test_reset_forgets_the_camera_until_its_window_fills_again():
    monitor = DriftMonitor(4, window=10, min_frames=5, patience=1)
    assert first_flags(monitor, steady(10, (1.0, 10.0, 1.0, 1.0)))[0] == (4, 1)
    monitor.reset(1)
    assert monitor.state.n_errors[1] == 0 and np.isnan(monitor.state.window_median_px[1])
    # re-estimated, it agrees again: never named
    assert first_flags(monitor, steady(30)) == []
    with pytest.raises(IndexError, match="camera 4"):
        monitor.reset(4)


def test_bad_settings_and_shapes_are_refused(scene):
    with pytest.raises(ValueError, match="3 cameras"):
        DriftMonitor(2)
    with pytest.raises(ValueError, match="min_frames"):
        DriftMonitor(4, window=5, min_frames=6)
    with pytest.raises(ValueError, match="ratio"):
        DriftMonitor(4, ratio=0.5)
    with pytest.raises(ShapeError, match="errors_px"):
        DriftMonitor(4).update(np.ones(3))
    with pytest.raises(ValueError, match="3 cameras"):
        leave_one_out_errors(scene.cameras[:2], scene.points2d[:2, 0], scene.confidence[:2, 0])
    with pytest.raises(InputShapeError, match="confidence"):
        leave_one_out_errors(scene.cameras, scene.points2d[:, 0], scene.confidence[:3, 0])
