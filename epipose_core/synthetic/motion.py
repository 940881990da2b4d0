"""A walking, gesturing person: anthropometric proportions from :mod:`epipose_core.skeleton`
moved by a simple gait model (leg and arm swing, knee bend) plus slowly varying gestures
(raised arms, squats, torso twist), the variety of poses self-calibration and learning need."""

from __future__ import annotations

import numpy as np

from ..skeleton import HUMAN_PROPORTIONS

__all__ = ["walking_person"]


def _rotation_z(angle: np.ndarray) -> np.ndarray:
    cos, sin = np.cos(angle), np.sin(angle)
    zeros, ones = np.zeros_like(angle), np.ones_like(angle)
    return np.stack(
        [np.stack([cos, -sin, zeros], -1), np.stack([sin, cos, zeros], -1),
         np.stack([zeros, zeros, ones], -1)], -2,
    )  # fmt: skip


def _limb_direction(swing: np.ndarray, abduction: np.ndarray, side: float) -> np.ndarray:
    """(F, 3) unit vector in the body frame (x forward, y left, z up) of a limb hanging down,
    swung forward by ``swing`` and lifted sideways by ``abduction`` (radians)."""
    return np.stack(
        [np.sin(swing) * np.cos(abduction),
         side * np.sin(abduction),
         -np.cos(swing) * np.cos(abduction)], axis=-1,
    )  # fmt: skip


def _slow_noise(rng: np.random.Generator, n_frames: int, n_knots: int, low: float, high: float):
    """A smooth random curve in [low, high] over the frames (cosine-interpolated knots)."""
    knots = rng.uniform(low, high, size=n_knots + 1)
    position = np.linspace(0, n_knots, n_frames)
    index = np.minimum(position.astype(int), n_knots - 1)
    fraction = 0.5 - 0.5 * np.cos(np.pi * (position - index))
    return knots[index] * (1 - fraction) + knots[index + 1] * fraction


def walking_person(
    n_frames: int,
    stature: float = 1.75,
    area_radius: float = 1.5,
    fps: float = 30.0,
    seed: int = 0,
    path: np.ndarray | None = None,
) -> np.ndarray:
    """3D joints of a person walking a smooth random path and gesturing.

    Args:
        n_frames: number of frames.
        stature: body height in metres.
        area_radius: the person stays within this distance of the origin (of its own path).
        fps: frames per second.
        seed: seeds the motion.
        path: (F, 2) the pelvis's world xy in metres, to walk a given path (several people's
            paths designed together); None walks a wandering loop of its own.

    Returns:
        (F, 17, 3) H36M joints in metres, z up.
    """
    if path is not None:
        path = np.asarray(path, dtype=float)
        if path.shape != (n_frames, 2) or not np.isfinite(path).all():
            raise ValueError(f"path must be finite ({n_frames}, 2) metres, got {path.shape}")
    rng = np.random.default_rng(seed)
    frames = np.arange(n_frames)
    seconds = frames / fps
    segment = {bone: fraction * stature for bone, fraction in HUMAN_PROPORTIONS.items()}
    # Path: a wandering loop, never leaving the capture area.
    n_knots = max(2, n_frames // 45)
    path_angle = 2 * np.pi * seconds / rng.uniform(12, 20) + rng.uniform(0, 2 * np.pi)
    path_radius = _slow_noise(rng, n_frames, n_knots, 0.2, area_radius)
    root_xy = np.column_stack([path_radius * np.cos(path_angle), path_radius * np.sin(path_angle)])
    if path is not None:  # the loop's draws above still happen, so the gait is the same
        root_xy = path
    if n_frames >= 2:
        velocity = np.gradient(root_xy, axis=0)
    else:  # too few frames to differentiate: face along the loop (increasing path_angle)
        velocity = np.column_stack([-np.sin(path_angle), np.cos(path_angle)])
    heading = np.unwrap(np.arctan2(velocity[:, 1], velocity[:, 0]))
    heading += _slow_noise(rng, n_frames, n_knots, -0.6, 0.6)  # looking around, side steps

    phase = 2 * np.pi * seconds / rng.uniform(0.9, 1.2)
    squat = _slow_noise(rng, n_frames, n_knots, -0.6, 1.0).clip(0, None)  # 0 standing, 1 deep
    thigh_amplitude = np.radians(25) * (1 - 0.6 * squat)
    arm_raise = [_slow_noise(rng, n_frames, n_knots, -0.5, 2.6).clip(0, None) for _ in range(2)]
    arm_forward = [_slow_noise(rng, n_frames, n_knots, -0.4, 1.4) for _ in range(2)]
    elbow_bend = [_slow_noise(rng, n_frames, n_knots, 0.1, 1.8) for _ in range(2)]
    twist = _slow_noise(rng, n_frames, n_knots, -0.5, 0.5)
    lean = _slow_noise(rng, n_frames, n_knots, -0.1, 0.5)

    joints = np.zeros((n_frames, 17, 3))
    for side, (hip, knee, foot), offset in ((-1.0, (1, 2, 3), 0.0), (1.0, (4, 5, 6), np.pi)):
        joints[:, hip] = [0.0, side * segment[(0, hip)], 0.0]
        thigh = thigh_amplitude * np.sin(phase + offset) + np.radians(70) * squat
        knee_flexion = np.radians(35) * np.clip(np.sin(phase + offset + 1.2), 0, None)
        knee_flexion += np.radians(5) + np.radians(120) * squat
        joints[:, knee] = joints[:, hip] + segment[(hip, knee)] * _limb_direction(
            thigh, np.zeros(n_frames), side
        )
        joints[:, foot] = joints[:, knee] + segment[(knee, foot)] * _limb_direction(
            thigh - knee_flexion, np.zeros(n_frames), side
        )
    # Torso: lean forward (rotation about the body's y axis) and twist about z.
    up = np.stack([np.sin(lean), np.zeros(n_frames), np.cos(lean)], axis=-1)
    joints[:, 7] = segment[(0, 7)] * up
    joints[:, 8] = joints[:, 7] + segment[(7, 8)] * up
    twist_rotation = _rotation_z(twist)
    forward = np.einsum("fij,j->fi", twist_rotation, [1.0, 0.0, 0.0])
    left = np.einsum("fij,j->fi", twist_rotation, [0.0, 1.0, 0.0])
    joints[:, 9] = joints[:, 8] + segment[(8, 9)] * (0.9 * up + 0.45 * forward)
    joints[:, 10] = joints[:, 9] + segment[(9, 10)] * (up - 0.3 * forward)
    for arm, (side, shoulder, elbow, wrist), offset in (
        (0, (1.0, 11, 12, 13), 0.0), (1, (-1.0, 14, 15, 16), np.pi),
    ):  # fmt: skip
        joints[:, shoulder] = joints[:, 8] + segment[(8, shoulder)] * side * left - 0.02 * up
        swing = np.radians(20) * np.sin(phase + offset) * (1 - squat) + arm_forward[arm]
        upper = _limb_direction(swing, arm_raise[arm], side)
        upper = np.einsum("fij,fj->fi", twist_rotation, upper)
        joints[:, elbow] = joints[:, shoulder] + segment[(shoulder, elbow)] * upper
        lower = _limb_direction(swing + elbow_bend[arm], arm_raise[arm], side)
        lower = np.einsum("fij,fj->fi", twist_rotation, lower)
        joints[:, wrist] = joints[:, elbow] + segment[(elbow, wrist)] * lower

    # Root height: hips at 0.53 of stature, lowered as the knees bend so that feet stay down.
    lowest_foot = joints[:, [3, 6], 2].min(axis=1)
    root_height = -lowest_foot + 0.039 * stature
    world = np.einsum("fij,fkj->fki", _rotation_z(heading), joints)
    world[..., :2] += root_xy[:, None, :]
    world[..., 2] += root_height[:, None]
    return world
