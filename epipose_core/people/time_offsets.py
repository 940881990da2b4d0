"""Each camera's clock offset against camera 0, from the people's motion.

Camera c's stamp of the instant camera 0 stamps t is t + offset_c. For a trial offset, c's
tracks are interpolated at camera 0's stamps shifted by it, and the pairs are scored by how
well one rigid two-view geometry explains them: a wrong offset pairs a moving person's joints
from two instants, which no epipolar geometry fits. A coarse search (half-frame steps, an
essential matrix fitted robustly at each) finds the basin; a 1 ms search around it re-fits
the relative pose by robust least squares from the coarse solution (smooth in the offset), and
a parabola through the best three gives the sub-millisecond minimum. Cameras that share no
person with camera 0 are timed against one that does.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from ..geometry.rotations import skew_matrix
from .association import People
from .epipolar import fit_essential, keypoint_grid, paired_keypoints, sampson_px

__all__ = ["OffsetOptions", "TimeOffsets", "estimate_time_offsets"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class OffsetOptions:
    """Settings of :func:`estimate_time_offsets`.

    Attributes:
        max_offset_s: offsets searched within +-this.
        min_pairs: keypoint pairs a camera pair needs at a trial offset.
        ransac_px: inlier threshold of the coarse essential-matrix fits, pixels.
        min_confidence: keypoints below it are ignored.
        significance: an offset is kept only if it lowers the epipolar cost by this many
            standard errors against no offset at all.
    """

    max_offset_s: float = 0.2
    min_pairs: int = 60
    ransac_px: float = 3.0
    min_confidence: float = 0.3
    significance: float = 2.5


@dataclass(frozen=True)
class TimeOffsets:
    """Estimated clock offsets.

    Attributes:
        offsets_s: (C,) camera c's stamp minus camera 0's for one instant, seconds.
        residual_px: (C,) robust epipolar residual at the estimate (NaN for camera 0 and for
            cameras that could not be timed).
        timed_against: (C,) the camera each was timed against (-1: camera 0 itself or none).
    """

    offsets_s: np.ndarray
    residual_px: np.ndarray
    timed_against: np.ndarray


def _pairs(people: People, reference: int, other: int, shift_ns: int, gap_ns: int, options):
    """(N, 2), (N, 2) normalized pairs of every shared person and their (N,) noise scales."""
    found = [
        paired_keypoints(track_r, track_o, shift_ns, gap_ns, options.min_confidence, slice(None))
        for person in range(len(people.tracks))
        for track_r in people.in_camera(person, reference)
        for track_o in people.in_camera(person, other)
    ]
    if not found:
        return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0)
    return tuple(np.concatenate(parts) for parts in zip(*found, strict=True))


def _essential(params: np.ndarray) -> np.ndarray:
    rotation = Rotation.from_rotvec(params[:3]).as_matrix()
    translation = np.array(
        [np.cos(params[3]) * np.cos(params[4]), np.cos(params[3]) * np.sin(params[4]),
         np.sin(params[3])]
    )  # fmt: skip
    return skew_matrix(translation) @ rotation


def _params_of(essential: np.ndarray, first: np.ndarray, second: np.ndarray) -> np.ndarray:
    _, rotation, translation, _ = cv2.recoverPose(
        essential, first.reshape(-1, 1, 2), second.reshape(-1, 1, 2), np.eye(3)
    )
    t = translation.ravel() / np.linalg.norm(translation)
    elevation, azimuth = np.arcsin(np.clip(t[2], -1, 1)), np.arctan2(t[1], t[0])
    return np.concatenate([Rotation.from_matrix(rotation).as_rotvec(), [elevation, azimuth]])


def _refined_cost(params, first, second, noise, focal_px, truncation_px):
    """Mean truncated squared Sampson distance (px^2, each pair's over its noise scale)
    after re-fitting the relative pose from ``params``; and the re-fitted ``params``. A wrong
    offset adds the motion's error in quadrature, so the cost is a parabola in the offset."""

    def residuals(p):
        return sampson_px(_essential(p), first, second, focal_px) / noise

    fit = least_squares(residuals, params, loss="soft_l1", f_scale=truncation_px / 3, max_nfev=30)
    cost = np.minimum(residuals(fit.x), truncation_px) ** 2
    return cost, fit.x


def _better_than_none(people, reference, other, shift_ns, gap_ns, params, focal_px,
                      truncation_px, options) -> bool:  # fmt: skip
    """Whether ``shift_ns`` lowers the epipolar cost significantly against no shift: a paired
    test on the keypoints both shifts pair, each cost after its own re-fit of the pose."""
    grids = [
        (keypoint_grid(r, o, 0, gap_ns, options.min_confidence, slice(None)),
         keypoint_grid(r, o, shift_ns, gap_ns, options.min_confidence, slice(None)))
        for person in range(len(people.tracks))
        for r in people.in_camera(person, reference)
        for o in people.in_camera(person, other)
    ]  # fmt: skip
    costs = []
    for which in (0, 1):
        parts = [(grid[which][0][both], grid[which][1][both], grid[which][2][both])
                 for grid in grids for both in [grid[0][3] & grid[1][3]]]  # fmt: skip
        if not parts:
            return False
        first, second, noise = (np.concatenate(part) for part in zip(*parts, strict=True))
        if len(first) < options.min_pairs:
            return False
        cost, _ = _refined_cost(params, first, second, noise, focal_px, truncation_px)
        costs.append(cost)
    gain = costs[0] - costs[1]
    return bool(gain.mean() > options.significance * gain.std() / np.sqrt(len(gain)))


def _pair_offset(people, reference, other, periods_ns, focal_px, options):
    """(offset of ``other`` against ``reference`` in ns, residual px), or None."""
    period = periods_ns[other]
    gap = int(1.5 * period)
    max_ns = int(options.max_offset_s * 1e9)
    coarse = []
    for shift in range(-max_ns, max_ns + 1, max(period // 2, 1)):
        first, second, _ = _pairs(people, reference, other, shift, gap, options)
        if len(first) < options.min_pairs:
            continue
        fit = fit_essential(first, second, options.ransac_px / focal_px)
        if fit is not None:
            cost = float(np.median(sampson_px(fit[0], first, second, focal_px)))
            coarse.append((cost, shift, fit[0]))
    if not coarse:
        return None
    best_cost, best_shift, essential = min(coarse, key=lambda entry: entry[0])
    first, second, _ = _pairs(people, reference, other, best_shift, gap, options)
    params = _params_of(essential, first, second)
    truncation = 4 * max(best_cost, options.ransac_px / 4)
    fine, spread = [], {}
    for shift in range(best_shift - period, best_shift + period + 1, 1_000_000):
        first, second, noise = _pairs(people, reference, other, shift, gap, options)
        if len(first) < options.min_pairs:
            continue
        cost, params = _refined_cost(params, first, second, noise, focal_px, truncation)
        fine.append((shift, float(cost.mean())))
        spread[shift] = float(cost.std() / np.sqrt(len(cost)))
    if len(fine) < 5:
        return None
    shifts, costs = np.array(fine).T
    # The cost is noise + (motion x offset error)^2 near its minimum: a parabola through the
    # trials within half a frame of the best uses them all, so noise in one cannot move it.
    best = shifts[int(np.argmin(costs))]
    near = np.abs(shifts - best) <= period / 2
    offset = best
    if near.sum() >= 5:
        curvature, slope, _ = np.polyfit((shifts[near] - best) / 1e6, costs[near], 2)
        if curvature > 0 and abs(slope / (2 * curvature)) * 1e6 <= period / 2:
            offset = best - 1e6 * slope / (2 * curvature)
    # Synchronised unless the offset explains the motion significantly better than none: on
    # noisy detections of few people the cost is flat, and its minimum anywhere.
    if not _better_than_none(people, reference, other, int(offset), gap, params, focal_px,
                             truncation, options):  # fmt: skip
        offset = 0.0
    return offset, float(np.sqrt(costs.min()))


def estimate_time_offsets(
    people: People,
    n_cameras: int,
    periods_ns: list[int],
    focal_px: list[float],
    options: OffsetOptions = OffsetOptions(),
) -> TimeOffsets:
    """Every camera's clock offset against camera 0 (see the module's docstring).

    Args:
        people: the associated tracks, normalized coordinates (``associate_tracks``).
        n_cameras: C.
        periods_ns: per camera, its frame period.
        focal_px: per camera, its focal length (distances in pixels).
        options: the search's settings (:class:`OffsetOptions`).
    """
    offsets = np.full(n_cameras, np.nan)
    residuals = np.full(n_cameras, np.nan)
    against = np.full(n_cameras, -1)
    offsets[0] = 0.0
    timed = [0]
    while True:
        progress = False
        for other in range(n_cameras):
            if np.isfinite(offsets[other]):
                continue
            for reference in timed:
                focal = float(np.sqrt(focal_px[reference] * focal_px[other]))
                found = _pair_offset(people, reference, other, periods_ns, focal, options)
                if found is not None:
                    offsets[other] = offsets[reference] + found[0] / 1e9
                    residuals[other], against[other] = found[1], reference
                    timed.append(other)
                    progress = True
                    break
        if not progress:
            break
    untimed = np.flatnonzero(~np.isfinite(offsets))
    if len(untimed):
        logger.warning("cameras %s share no person with a timed camera: offset 0", untimed)
        offsets[untimed] = 0.0
    return TimeOffsets(offsets, residuals, against)
