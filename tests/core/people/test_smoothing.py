"""The One Euro filter over each person's joints (epipose_core.people.smoothing)."""

from __future__ import annotations

import numpy as np
import pytest

from epipose_core.people.smoothing import OneEuroSettings, PoseSmoother
from epipose_core.shapes import ShapeError

PERIOD_NS = 33_333_333  # 30 Hz


def _run(smoother, poses, ids=(0,)):
    return np.stack(
        [
            smoother.smooth(frame * PERIOD_NS, np.array(ids), pose[None])[0]
            for frame, pose in enumerate(poses)
        ]
    )


def test_jitter_at_rest_is_smoothed(rng):
    truth = rng.normal(size=(17, 3))
    noisy = truth + rng.normal(scale=0.02, size=(300, 17, 3))
    smoothed = _run(PoseSmoother(), noisy)
    raw_error = np.abs(noisy[100:] - truth).std()
    assert np.abs(smoothed[100:] - truth).std() < raw_error / 3


def test_fast_motion_passes_with_less_lag_the_higher_beta():
    step = np.zeros((60, 17, 3))
    step[30:] += 0.5  # every joint moves half a metre at once
    lags = {}
    for beta in (0.0, 5.0):
        smoothed = _run(PoseSmoother(OneEuroSettings(beta=beta)), step)
        lags[beta] = int(np.argmax(np.abs(smoothed[30:, 0, 0] - 0.5) < 0.01))
    assert lags[5.0] < lags[0.0] and lags[5.0] <= 8


def test_a_missing_joint_stays_missing_and_leaves_its_filter_as_it_was():
    poses = np.zeros((20, 17, 3))
    poses[:, 5] = 1.0
    poses[5:10, 5] = np.nan
    smoothed = _run(PoseSmoother(), poses)
    assert np.isnan(smoothed[5:10, 5]).all() and np.isfinite(smoothed[10:, 5]).all()
    assert np.allclose(smoothed[10:, 5], 1.0)  # it was at rest before and after


def test_each_person_has_a_filter_of_their_own_and_is_forgotten_when_gone():
    smoother = PoseSmoother(OneEuroSettings(forget_s=0.5))
    first = smoother.smooth(0, np.array([1, 2]), np.stack([np.zeros((17, 3)), np.ones((17, 3))]))
    assert np.array_equal(first[1], np.ones((17, 3)))  # a new person passes as they are
    later = smoother.smooth(PERIOD_NS, np.array([2, 1]), np.zeros((2, 17, 3)))
    assert later[1].max() == 0.0 and 0.0 < later[0].min() < 1.0  # person 2 was at 1
    # after 0.5 s without them, person 2 starts afresh
    again = smoother.smooth(PERIOD_NS + 600_000_000, np.array([2]), np.full((1, 17, 3), 3.0))
    assert np.array_equal(again[0], np.full((17, 3), 3.0))


def test_shapes_that_disagree_are_refused():
    with pytest.raises(ShapeError, match=r"ids must be \(P,\) with P = 2"):
        PoseSmoother().smooth(0, np.array([1]), np.zeros((2, 17, 3)))
