"""The floor the people stand on, as a z-up frame for the rig (ROS's REP 103: x forward, z up).

A self-calibrated rig lives in camera 0's optical frame (z forward, y down), in which RViz shows
gravity along whatever camera 0 happened to look at. The people say where up is: the legs they
stand on are close to vertical, and the foot they stand on touches the floor.
:func:`estimate_floor` takes up from the legs (hips over the ankles, averaged over the most
upright half of the poses: people bend, lean and squat, but stand in between), then, when the
people walked far enough for a plane to be defined, fits the plane of the standing ankles (the
lower ankle of each pose). The floor's height comes from the feet where the detector has them
(BlazePose's heels and toes): the lowest of each pose's foot keypoints, at its 10th percentile
(the poses standing flat-footed), lies about ``FOOT_KEYPOINT_HEIGHT_M`` above the floor.
Without feet it is the standing ankles' median less an ankle's height and a shoe's, which on
real footage put the floor 9-13 cm too high: BlazePose's ankles sit higher in the leg than the
anatomical ankle. It returns the frame whose z is up, whose origin lies on the floor under the
people, and whose x is camera 0's viewing direction laid on the floor.

Measured on Pose2Sim's demos, the Qualisys-triangulated detections (whose z is the lab's
vertical): the legs' direction is 0.9 deg (Demo_SinglePerson) and 3.1 deg (Demo_MultiPerson)
from vertical, the torsos' (hip to thorax) 20.9 and 10.8 deg on average; those people turn and
bend in place, so their ankles define no plane. Through the rigs our nodes found there
(``bench/bench_floor.py``), up is 0.3 and 4.5 deg from Qualisys's, and the floor from the feet
lies +3.7 cm (Demo_SinglePerson) and -2.9 cm (Demo_MultiPerson) from Qualisys's under the
people, from the ankles +9.3 and +12.8 cm.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from ..cameras.camera import Camera
from ..shapes import check_shape
from .errors import InsufficientDataError

__all__ = [
    "ANKLE_HEIGHT_OF_STATURE",
    "FOOT_KEYPOINT_HEIGHT_M",
    "SHOE_HEIGHT_M",
    "Floor",
    "estimate_floor",
]

# The ankle joint's height above the floor as a fraction of stature (Drillis & Contini, 1966),
# and what a shoe's sole and heel add to it.
ANKLE_HEIGHT_OF_STATURE = 0.039
SHOE_HEIGHT_M = 0.03
# BlazePose's heel and toe keypoints lie on the shoe's outline, not its sole: the lower of them on
# a foot standing flat sits about this high. It is chosen between the two real demos we have
# (2 cm: +4.5 / +1.5 cm, 3 cm: +3.6 / +0.8 cm), so those figures are not held out.
FOOT_KEYPOINT_HEIGHT_M = 0.025
# The percentile of the poses' lowest foot keypoint taken as standing flat on the floor: people
# lift a heel or a toe while they move; the very lowest are the detector's outliers.
_FLAT_FOOT_PERCENTILE = 10.0
_HIP, _RIGHT_FOOT, _LEFT_FOOT = 0, 3, 6
# The standing ankles must spread this far across the floor (RMS, metres, along the plane's
# narrower direction) before their plane is trusted over the spines' direction.
_MIN_SPREAD_M = 0.25
# A plane this far from the spines' mean direction is not the floor they stand on.
_MAX_TILT_DEG = 25.0
_MIN_POSES = 10
_REFITS = 3


@dataclass(frozen=True)
class Floor:
    """A z-up frame on the floor: ``x_floor = rotation @ x_camera0 + translation``.

    Attributes:
        rotation: (3, 3) rows: the floor frame's x (camera 0's view laid on the floor), y, z (up).
        translation: (3,) metres.
        up_from: 'ankles' (the plane of the standing ankles) or 'legs' (their direction).
        poses: how many poses it was estimated from.
        height_from: 'feet' (the lowest foot keypoints) or 'ankles' (the standing ankles).
        tilt_deg: the angle between the legs' direction and the chosen up.
    """

    rotation: np.ndarray
    translation: np.ndarray
    up_from: str
    poses: int
    tilt_deg: float
    height_from: str = "ankles"

    def apply(self, points: np.ndarray) -> np.ndarray:
        """(*, 3) points in camera 0's frame -> the floor frame."""
        return np.asarray(points, dtype=float) @ self.rotation.T + self.translation

    def posed(self, cameras: Sequence[Camera]) -> list[Camera]:
        """``cameras`` posed in camera 0's frame, posed in the floor frame instead."""
        back = self.rotation.T  # floor -> camera 0
        return [
            replace(camera, R=camera.R @ back, t=camera.t - camera.R @ back @ self.translation)
            for camera in cameras
        ]


def _unit(vectors: np.ndarray) -> np.ndarray:
    return vectors / np.linalg.norm(vectors, axis=-1, keepdims=True)


def _angle_deg(first: np.ndarray, second: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(first @ second, -1.0, 1.0))))


def _upright_direction(directions: np.ndarray) -> np.ndarray:
    """The mean of the (N, 3) unit ``directions`` closest to it (the upper half), refined a few
    times from the plain mean: the poses in which the people stand."""
    estimate = _unit(directions.mean(axis=0))
    for _ in range(_REFITS + 2):
        closest = directions[np.argsort(-(directions @ estimate))[: max(len(directions) // 2, 1)]]
        estimate = _unit(closest.mean(axis=0))
    return estimate


def _standing_ankles(ankles: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(N, 3): of each pose's two (N, 2, 3) ankles the lower along ``up`` (a missing one never)."""
    heights = np.where(np.isfinite(ankles).all(-1), ankles @ up, np.inf)
    return ankles[np.arange(len(ankles)), heights.argmin(axis=1)]


def _height_from_feet(feet: np.ndarray, up: np.ndarray, centre: np.ndarray) -> float | None:
    """The floor's height along ``up`` relative to ``centre`` from (N, F, 3) foot keypoints
    (NaN where missing), or None with fewer than ``_MIN_POSES`` poses that have one."""
    if feet.shape[1] == 0:
        return None
    heights = np.where(np.isfinite(feet).all(-1), (feet - centre) @ up, np.inf).min(axis=1)
    heights = heights[np.isfinite(heights)]
    if len(heights) < _MIN_POSES:
        return None
    return float(np.percentile(heights, _FLAT_FOOT_PERCENTILE)) - FOOT_KEYPOINT_HEIGHT_M


def estimate_floor(
    poses: np.ndarray,
    stature_m: float = 1.75,
    min_spread_m: float = _MIN_SPREAD_M,
    feet: np.ndarray | None = None,
) -> Floor:
    """The floor under (N, 17, 3) H36M poses given in camera 0's frame, metres.

    Args:
        poses: every labelled person-pose, NaN where a joint is missing.
        stature_m: the people's height (the labels' scale): the ankle joint lies
            ``ANKLE_HEIGHT_OF_STATURE`` of it above the floor, plus ``SHOE_HEIGHT_M``.
        min_spread_m: how far the standing ankles must spread for their plane to be used.
        feet: (N, F, 3) the same poses' foot keypoints (heels, toes; NaN where missing), or
            None: the floor's height from them when 10 or more poses have one.

    Raises:
        InsufficientDataError: fewer than 10 poses with a hip and both ankles.
    """
    sizes = check_shape(poses, "(N, 17, 3)", "poses")
    poses = np.asarray(poses, dtype=float)
    if feet is not None:
        check_shape(feet, "(N, F, 3)", "feet", sizes={"N": sizes["N"]})
        feet = np.asarray(feet, dtype=float)
    ankles = poses[:, [_RIGHT_FOOT, _LEFT_FOOT]]
    legs = poses[:, _HIP] - ankles.mean(axis=1)
    usable = np.isfinite(legs).all(-1)
    if usable.sum() < _MIN_POSES:
        raise InsufficientDataError(
            f"{int(usable.sum())} poses with a hip and both ankles; the floor needs {_MIN_POSES}"
        )
    ankles = ankles[usable]
    legs_up = _upright_direction(_unit(legs[usable]))
    up, up_from = legs_up, "legs"
    for _ in range(_REFITS):  # the standing foot is chosen along the latest up
        standing = _standing_ankles(ankles, up)
        centre = standing.mean(axis=0)
        _, spread, directions = np.linalg.svd(standing - centre, full_matrices=False)
        normal = directions[2] * np.sign(directions[2] @ legs_up)
        too_narrow = spread[1] / np.sqrt(len(standing)) < min_spread_m
        if too_narrow or _angle_deg(normal, legs_up) > _MAX_TILT_DEG:
            up, up_from = legs_up, "legs"
            break
        up, up_from = normal, "ankles"
    standing = _standing_ankles(ankles, up)
    centre = standing.mean(axis=0)
    lift = None if feet is None else _height_from_feet(feet[usable], up, centre)
    height_from = "feet"
    if lift is None:
        height_from = "ankles"
        lift = (
            np.median((standing - centre) @ up)
            - ANKLE_HEIGHT_OF_STATURE * stature_m
            - SHOE_HEIGHT_M
        )
    floor_point = centre + lift * up
    forward = np.array([0.0, 0.0, 1.0]) - up[2] * up  # camera 0's optical axis on the floor
    if np.linalg.norm(forward) < 1e-3:  # camera 0 looks straight down: its x instead
        forward = np.array([1.0, 0.0, 0.0]) - up[0] * up
    x_axis = _unit(forward)
    rotation = np.stack([x_axis, np.cross(up, x_axis), up])
    tilt = _angle_deg(up, legs_up)
    return Floor(rotation, -rotation @ floor_point, up_from, int(usable.sum()), tilt, height_from)
