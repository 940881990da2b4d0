"""epipose_core.evaluation's matching, identity switches and camera reports, against values
worked out by hand."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from epipose_core.cameras.camera import Camera
from epipose_core.evaluation import (
    IdentitySwitches,
    directions,
    match_people,
    position_report,
    rotation_report,
    rows_by_identity,
)


def _person(x: float, depth: float) -> np.ndarray:
    """(3, 3) three joints of a person 0.4 m tall at lateral x, the given depth (camera frame):
    directions x/depth and (y0..y2)/depth."""
    return np.array([[x, -0.2, depth], [x, 0.0, depth], [x, 0.2, depth]])


def test_directions_are_x_and_y_over_depth_and_nan_behind_the_camera():
    points = np.array([[2.0, -1.0, 4.0], [1.0, 1.0, -1.0]])
    np.testing.assert_allclose(directions(points)[0], [0.5, -0.25])
    assert np.isnan(directions(points)[1]).all()


def test_people_match_by_direction_whatever_the_scale():
    truth = np.stack([_person(-0.5, 4.0), _person(0.5, 4.0)])  # directions x = -0.125, 0.125
    poses = 0.6 * truth[::-1]  # the self-calibration's scale, rows in the other order
    assert sorted(match_people(poses, truth)) == [(0, 1), (1, 0)]
    # 0.5 m in metres apart, but the same directions: a metric test would refuse both
    assert np.linalg.norm(poses[0] - truth[1], axis=-1).mean() > 0.5


def test_a_pose_further_than_half_a_person_from_everyone_matches_nobody():
    truth = np.stack([_person(0.0, 4.0), _person(2.0, 4.0)])  # size 0.4 / 4 = 0.1 in directions
    # 0.06 off in directions (0.6 of the size) from person 0, 0.44 from person 1
    stray = _person(0.24, 4.0)[None]
    near = _person(0.16, 4.0)[None]  # 0.04 off: 0.4 of the size
    assert match_people(np.concatenate([stray, _person(2.0, 4.0)[None]]), truth) == [(1, 1)]
    assert match_people(np.concatenate([near, _person(2.0, 4.0)[None]]), truth) == [
        (0, 0),
        (1, 1),
    ]


def test_identity_switches_count_each_change_of_id_for_one_person():
    switches = IdentitySwitches()
    for person, pose_id in [(0, 7), (1, 8), (0, 7), (0, 9), (1, 8), (0, 7), (1, 8)]:
        switches.add(person, pose_id)
    assert switches.count == 2  # person 0: 7 -> 9 -> 7; person 1 stays 8


def test_rows_hold_their_person_when_the_order_flips():
    left, right = _person(-1.0, 4.0), _person(1.0, 4.0)
    people = [np.stack([left, right]), np.stack([right, left]), np.stack([right + 0.01])]
    rows = rows_by_identity(people, [0, 33_000_000, 66_000_000])
    np.testing.assert_array_equal(rows[0], rows[1])
    assert rows[2].shape == (2, 3, 3)  # person 1 alone: row 0 absent
    assert np.isnan(rows[2][0]).all() and np.allclose(rows[2][1], right + 0.01)


def _camera(name: str, rotation: np.ndarray, centre) -> Camera:
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    return Camera(K=K, R=rotation, t=-rotation @ np.asarray(centre, float), name=name)


def test_rotation_report_is_the_relative_rotation_error_of_each_pair():
    turn = Rotation.from_euler("y", 10, degrees=True).as_matrix()
    reference = [_camera("a", np.eye(3), [0, 0, 0]), _camera("b", turn, [1, 0, 0])]
    estimated = [
        _camera("a", np.eye(3), [0, 0, 0]),
        _camera("b", Rotation.from_euler("y", 13, degrees=True).as_matrix(), [1, 0, 0]),
    ]
    report = rotation_report(estimated, reference)
    assert report["pairs"] == {"a-b": pytest.approx(3.0, abs=1e-3)}
    assert report["median_deg"] == pytest.approx(3.0, abs=1e-3)


def test_position_report_undoes_one_similarity():
    reference = [_camera("a", np.eye(3), [0, 0, 0]), _camera("b", np.eye(3), [2, 0, 0])]
    # the recovered frame: half the scale, shifted by 1 m along z
    estimated = [_camera("a", np.eye(3), [0, 0, 1]), _camera("b", np.eye(3), [1, 0, 1])]
    target = np.random.default_rng(0).normal(size=(5, 17, 3))
    source = 0.5 * target + np.array([0, 0, 1])
    report, aligned, (scale, _, _) = position_report(estimated, reference, source, target)
    assert scale == pytest.approx(2.0)
    assert report["position_error_max_m"] == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(aligned[1].center, [2, 0, 0], atol=1e-9)
