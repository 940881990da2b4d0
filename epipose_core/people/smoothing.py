"""Smoothing each person's joints over time with the One Euro filter (Casiez et al., CHI 2012).

A monocular model's 3D joints jitter from frame to frame. The One Euro filter is a low-pass
filter whose cut-off frequency rises with the signal's speed: slow motion is smoothed hard
(little jitter), fast motion passes with little lag. It is causal, so a live node adds no
delay beyond the filter's own. One filter state per person id and joint coordinate; a person
not seen for ``forget_s`` starts afresh.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..settings import setting
from ..shapes import check_shape

__all__ = ["OneEuroSettings", "PoseSmoother"]


@dataclass(frozen=True)
class OneEuroSettings:
    """The filter's three parameters (Casiez et al.'s names) and when a person is forgotten."""

    min_cutoff_hz: float = setting(
        1.0,
        "smoothing: the cut-off frequency at rest (lower: smoother, more lag)",
        minimum=1e-3,
        parameter="smoothing_min_cutoff_hz",
    )
    beta: float = setting(
        0.5,
        "smoothing: how fast the cut-off rises with speed (per m/s)",
        minimum=0.0,
        parameter="smoothing_beta",
    )
    derivative_cutoff_hz: float = setting(
        1.0,
        "smoothing: the cut-off of the speed estimate",
        minimum=1e-3,
        parameter="smoothing_derivative_cutoff_hz",
    )
    forget_s: float = setting(
        1.0,
        "smoothing: a person unseen this long starts afresh",
        minimum=0.0,
        parameter="smoothing_forget_s",
    )


def _alpha(cutoff_hz: np.ndarray | float, period_s: float) -> np.ndarray:
    """The exponential smoothing factor of a first-order low-pass filter at ``cutoff_hz``."""
    tau = 1.0 / (2.0 * np.pi * np.asarray(cutoff_hz, dtype=float))
    return 1.0 / (1.0 + tau / period_s)


@dataclass
class _State:
    value: np.ndarray  # (J, 3) the filtered joints, NaN where never seen
    speed: np.ndarray  # (J, 3) the filtered derivative
    stamp_ns: int


class PoseSmoother:
    """One Euro filters for every person's (J, 3) joints, by person id."""

    def __init__(self, settings: OneEuroSettings | None = None):
        self.settings = settings or OneEuroSettings()
        self._states: dict[int, _State] = {}

    def smooth(self, stamp_ns: int, ids: np.ndarray, poses: np.ndarray) -> np.ndarray:
        """The (P, J, 3) ``poses`` of the (P,) person ``ids`` at ``stamp_ns``, filtered.

        A joint that is NaN stays NaN and leaves its filter as it was; a person seen for the
        first time (or again after ``forget_s``, or at a stamp not after its last) passes as
        it is and starts its filter there.
        """
        sizes = check_shape(poses, "(P, J, 3)", "poses")
        check_shape(ids, "(P,)", "ids", sizes)
        self._forget(stamp_ns)
        smoothed = np.array(poses, dtype=float)
        for row, person in enumerate(np.asarray(ids).tolist()):
            state = self._states.get(person)
            if state is None or stamp_ns <= state.stamp_ns:
                speed = np.zeros_like(smoothed[row])
                self._states[person] = _State(smoothed[row].copy(), speed, stamp_ns)
                continue
            smoothed[row] = self._step(state, smoothed[row], stamp_ns)
        return smoothed

    def _step(self, state: _State, pose: np.ndarray, stamp_ns: int) -> np.ndarray:
        period_s = (stamp_ns - state.stamp_ns) / 1e9
        settings = self.settings
        seen = np.isfinite(pose)
        fresh = seen & ~np.isfinite(state.value)  # a joint seen for the first time
        previous = np.where(fresh, pose, state.value)
        raw_speed = np.where(seen, (pose - previous) / period_s, 0.0)
        speed_alpha = _alpha(settings.derivative_cutoff_hz, period_s)
        speed = np.where(seen, speed_alpha * raw_speed + (1 - speed_alpha) * state.speed, 0.0)
        joint_speed = np.linalg.norm(speed, axis=-1, keepdims=True)
        alpha = _alpha(settings.min_cutoff_hz + settings.beta * joint_speed, period_s)
        value = np.where(seen, alpha * pose + (1 - alpha) * previous, state.value)
        state.value, state.speed, state.stamp_ns = (
            value,
            np.where(seen, speed, state.speed),
            stamp_ns,
        )
        return np.where(seen, value, np.nan)

    def _forget(self, stamp_ns: int) -> None:
        horizon_ns = self.settings.forget_s * 1e9
        for person in [p for p, s in self._states.items() if stamp_ns - s.stamp_ns > horizon_ns]:
            del self._states[person]
