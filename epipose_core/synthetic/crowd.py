"""Several people in one scene: paths that cross, people who pass each other closely and hide
one another in some views, but never walk into each other.

Each person walks an elongated loop (an ellipse) around the middle of the area, the loops
turned against each other so that every two of them cross (in space: the people reach a
crossing at different times). Where two people would come closer than ``clearance``, both
sidestep: a push apart, smoothed over about a second so that it reads as walking around each
other, repeated until every two pelvises stay ``clearance`` apart. A draw of loops where some
two come within ``near`` of each other (a close pass, with occlusion in the views along the
line between them) is preferred. Each person's gait and gestures are
:func:`~epipose_core.synthetic.motion.walking_person`'s, on that path.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.ndimage import gaussian_filter1d

from .motion import walking_person

__all__ = ["crossing_paths", "walking_people"]

_TRIES = 20  # draws of loops looked at for a close pass; each is cheap (no gait)
_SIDESTEP_ROUNDS = 200
_SIDESTEP_SECONDS = 0.3  # the smoothing of a sidestep (Gaussian sigma)


def _ellipse_paths(
    rng: np.random.Generator, n_people: int, n_frames: int, fps: float, area_radius: float
) -> np.ndarray:
    """(N, F, 2) one draw of loops: person i's long axis turned by about pi i / N."""
    seconds = np.arange(n_frames) / fps
    turn = rng.uniform(0, np.pi) + np.pi * np.arange(n_people) / n_people
    turn += rng.normal(scale=0.15, size=n_people)
    long_axis = area_radius * rng.uniform(0.75, 1.0, n_people)
    short_axis = area_radius * rng.uniform(0.2, 0.4, n_people)
    centre = rng.normal(scale=0.1 * area_radius, size=(n_people, 2))
    direction = rng.choice([-1.0, 1.0], n_people)
    period = rng.uniform(9.0, 14.0, n_people)  # seconds per loop: 0.6-0.9 m/s at most
    phase = rng.uniform(0, 2 * np.pi, n_people)
    angle = phase[:, None] + direction[:, None] * 2 * np.pi * seconds[None] / period[:, None]
    local = np.stack([long_axis[:, None] * np.cos(angle), short_axis[:, None] * np.sin(angle)], -1)
    cos, sin = np.cos(turn)[:, None], np.sin(turn)[:, None]
    world = np.stack(
        [cos * local[..., 0] - sin * local[..., 1], sin * local[..., 0] + cos * local[..., 1]], -1
    )
    return world + centre[:, None, :]


def _pair_distances(paths: np.ndarray) -> np.ndarray:
    """(pairs, F) distances between every two of (N, F, 2) paths."""
    first, second = np.triu_indices(len(paths), k=1)
    return np.linalg.norm(paths[first] - paths[second], axis=-1)


def _sidestep(paths: np.ndarray, clearance: float, fps: float) -> np.ndarray:
    """(N, F, 2) paths pushed apart where two come closer than ``clearance``, smoothly."""
    first, second = np.triu_indices(len(paths), k=1)
    correction = np.zeros_like(paths)
    for _ in range(_SIDESTEP_ROUNDS):
        current = paths + correction
        gap = current[first] - current[second]  # (pairs, F, 2)
        distance = np.linalg.norm(gap, axis=-1)
        if distance.min() >= clearance:
            return current
        # Aim a little beyond the clearance: smoothing spreads a push and dilutes it.
        shortfall = np.clip(1.1 * clearance - distance, 0, None)
        apart = np.where(
            distance[..., None] > 1e-9, gap / np.maximum(distance, 1e-9)[..., None], [1.0, 0.0]
        )
        push = np.zeros_like(paths)
        np.add.at(push, first, 0.5 * shortfall[..., None] * apart)
        np.add.at(push, second, -0.5 * shortfall[..., None] * apart)
        correction += 3 * gaussian_filter1d(push, _SIDESTEP_SECONDS * fps, axis=1, mode="nearest")
    raise ValueError(
        f"could not keep {len(paths)} people {clearance} m apart; use fewer people or a larger "
        f"area"
    )


def crossing_paths(
    n_people: int,
    n_frames: int,
    fps: float = 30.0,
    area_radius: float = 1.3,
    clearance: float = 0.5,
    near: float = 0.8,
    seed: int = 0,
) -> np.ndarray:
    """Pelvis paths of ``n_people`` that cross and pass closely without touching.

    Args:
        n_people: N >= 2.
        n_frames: F >= 1.
        fps: frames per second, which sets how far the people walk between frames.
        area_radius: the loops' long half-axes are 0.75-1 of it (metres, around the origin).
        clearance: every two pelvises stay at least this far apart at every frame (metres).
        near: a draw where some two come this close at some frame is preferred; when the clip
            is too short for one, the draw with the closest pass of a few is taken.
        seed: seeds the paths.

    Returns:
        (N, F, 2) world xy in metres.
    """
    if n_people < 2 or n_frames < 1 or fps <= 0:
        raise ValueError(
            f"need >= 2 people, >= 1 frame and fps > 0, got {n_people}, {n_frames}, {fps}"
        )
    rng = np.random.default_rng(seed)
    best, best_pass = None, np.inf
    for _ in range(_TRIES):
        loops = _ellipse_paths(rng, n_people, n_frames, fps, area_radius)
        paths = _sidestep(loops, clearance, fps)
        closest = _pair_distances(paths).min()
        if closest <= near:
            return paths
        if closest < best_pass:
            best, best_pass = paths, closest
    assert best is not None  # every draw's closest pass is a finite distance
    return best


def walking_people(
    n_people: int,
    n_frames: int,
    statures: Sequence[float] | None = None,
    area_radius: float = 1.3,
    fps: float = 30.0,
    seed: int = 0,
) -> np.ndarray:
    """3D joints of ``n_people`` walking crossing paths and gesturing.

    One person is exactly ``walking_person(n_frames, fps=fps, seed=seed)`` (its own
    wandering loop, 1.5 m area, stature 1.75 m unless given), so a one-person scene is what it
    always was.

    Args:
        n_people: N >= 1.
        n_frames: F >= 1.
        statures: N body heights in metres; default 1.75 for one person, else drawn from
            1.60-1.90 m so that people differ a little.
        area_radius: several people's loops stay within about this distance of the origin.
        fps: frames per second.
        seed: seeds the statures, gaits and paths.

    Returns:
        (N, F, 17, 3) H36M joints in metres, z up; person i is row i.
    """
    if n_people < 1:
        raise ValueError(f"need at least 1 person, got {n_people}")
    if statures is not None and len(statures) != n_people:
        raise ValueError(f"need {n_people} statures, got {len(statures)}")
    if n_people == 1:
        stature = 1.75 if statures is None else float(statures[0])
        return walking_person(n_frames, stature, fps=fps, seed=seed)[None]
    rng = np.random.default_rng(seed)
    gait_seeds = rng.integers(0, 2**31, n_people)
    drawn = rng.uniform(1.60, 1.90, n_people)
    heights = drawn if statures is None else np.asarray(statures, dtype=float)
    paths = crossing_paths(n_people, n_frames, fps, area_radius, seed=int(rng.integers(2**31)))
    return np.stack(
        [
            walking_person(n_frames, stature, fps=fps, seed=int(gait_seed), path=path)
            for stature, gait_seed, path in zip(heights, gait_seeds, paths, strict=True)
        ]
    )
