"""Self-calibration from everyone in view, and one pseudo-label per person per set.

The calibration-triangulation node's two halves for a rig with several people and unknown
clock offsets:

- :func:`calibrate_people`: tracks -> people across cameras -> clock offsets -> every person's
  frames at common instants -> ``one_person.calibrate_from_buffer``.
- :class:`PeopleLabeler`: one synchronised set of the calibrated rig -> its people
  (``multiview.associate_views``) -> one ``PseudoLabel`` each, with a rig-wide id.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..cameras.camera import Camera
from ..geometry import CalibrationError, CalibrationResult
from .association import AssociationOptions, People, associate_tracks
from .epipolar import normalized_track
from .frames import person_frames
from .identities import PersonIdentities
from .left_right import observed, repair_left_right
from .multiview import associate_views, essential_table
from .one_person import (
    N_H36M,
    CorrespondenceBuffer,
    LabelingOptions,
    PseudoLabel,
    calibrate_from_buffer,
    calibration_columns,
    label_frames,
)
from .parts import parts_off, reject_unconfirmed_parts
from .time_offsets import OffsetOptions, TimeOffsets, estimate_time_offsets
from .tracks import TrackHistory

__all__ = ["PeopleCalibration", "PeopleLabeler", "PersonLabel", "calibrate_people"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class PeopleCalibration:
    """What :func:`calibrate_people` found.

    Attributes:
        result: the self-calibration.
        offsets: each camera's clock offset (estimated, or the known ones given).
        people: the association of tracks into people.
        frames: person-frames that calibrated (after the motion filter).
        rejected_offsets_s: (C,) estimated offsets the rig did not calibrate with, so that it
            was calibrated with none; None when the offsets were used.
        ignored_offsets_s: (C,) estimates below ``min_offset_s`` that were counted as none
            (0 where an offset was kept or none estimated); None when there were none.
        min_offset_s: the floor the estimates were held to.
    """

    result: CalibrationResult
    offsets: TimeOffsets
    people: People
    frames: int
    rejected_offsets_s: np.ndarray | None = None
    ignored_offsets_s: np.ndarray | None = None
    min_offset_s: float = 0.0


def calibrate_people(
    history: TrackHistory,
    cameras: list[Camera],
    options: LabelingOptions,
    known_offsets_s: np.ndarray | None = None,
    max_offset_s: float = 0.2,
    min_offset_s: float | None = None,
    estimate_focal: np.ndarray | None = None,
) -> PeopleCalibration:
    """Self-calibrate ``cameras`` (intrinsics as given) from every person in the history.

    Args:
        history: the cameras' frames with their track ids.
        cameras: C cameras, intrinsics as given.
        options: the node's labelling options (columns, confidence, frames, motion).
        known_offsets_s: (C,) the clock offsets when they are known: no estimation.
        max_offset_s: offsets are searched within +-this.
        min_offset_s: smaller estimated offsets count as none; None: half the rig's frame
            period (8.3 ms at 60 fps). On the low-resolution 30 fps tiny bag the estimate found
            spurious -12.6 and +4.2 ms that made the calibration worse; a floor of 15 ms (the
            synchroniser's slop) also hid a real +12.5 ms at 60 fps (estimated 12.4 ms).
        estimate_focal: (C,) bool: the cameras whose K is a guess (``guessed_camera``) and
            whose focal length the calibration finds; None: every K is known.

    Raises:
        CalibrationError: no person seen by two cameras, or what ``calibrate`` raises.
    """
    n_cameras = len(cameras)
    raw = [history.tracks(camera) for camera in range(n_cameras)]
    normalized = [[normalized_track(t, cameras[t.camera]) for t in tracks] for tracks in raw]
    focal = [camera.focal_length for camera in cameras]
    periods = [max(history.frame_period_ns(camera), 1) for camera in range(n_cameras)]
    columns = calibration_columns(history.n_keypoints or N_H36M, options.columns)
    association = AssociationOptions(min_confidence=options.min_confidence)
    people = associate_tracks(normalized, focal, periods, columns, association)
    if not people.tracks:
        raise CalibrationError(
            "no person was matched between two cameras: the cameras must see the same people "
            "at the same time (check the detections and that camera_info is each camera's own)"
        )
    ignored = None
    if known_offsets_s is None:
        offsets = estimate_time_offsets(
            people,
            n_cameras,
            periods,
            focal,
            OffsetOptions(max_offset_s=max_offset_s, min_confidence=options.min_confidence),
        )
        if min_offset_s is None:
            min_offset_s = 0.5 * float(np.median(periods)) / 1e9
        small = (np.abs(offsets.offsets_s) < min_offset_s) & (offsets.offsets_s != 0)
        if small.any():
            ignored = np.where(small, offsets.offsets_s, 0.0)
            logger.info(
                "estimated clock offsets %s ms lie below %.1f ms (half a frame): counted as none",
                np.round(1e3 * ignored, 1).tolist(),
                1e3 * min_offset_s,
            )
        offsets = TimeOffsets(np.where(small, 0.0, offsets.offsets_s), offsets.residual_px,
                              offsets.timed_against)  # fmt: skip
    else:
        offsets = _not_estimated(np.asarray(known_offsets_s, dtype=float))
    try:
        result, frames = _calibrate_at(
            history, raw, people, offsets, cameras, options, estimate_focal
        )
    except CalibrationError as error:
        if known_offsets_s is not None or not offsets.offsets_s.any():
            raise
        # An estimated offset is believed only if the rig calibrates with it. On real footage
        # where the detector swaps people between frames (Demo_MultiPerson's cam02), the
        # epipolar cost found a wrong offset significant, and the calibration then failed.
        logger.warning(
            "the rig did not calibrate with the estimated offsets %s ms (%s): calibrating "
            "with none",
            np.round(1e3 * offsets.offsets_s, 1).tolist(),
            error,
        )
        rejected = offsets.offsets_s
        offsets = _not_estimated(np.zeros(n_cameras))
        result, frames = _calibrate_at(
            history, raw, people, offsets, cameras, options, estimate_focal
        )
        return PeopleCalibration(result, offsets, people, frames, rejected, ignored,
                                 min_offset_s or 0.0)  # fmt: skip
    return PeopleCalibration(result, offsets, people, frames, None, ignored, min_offset_s or 0.0)


def _not_estimated(offsets_s: np.ndarray) -> TimeOffsets:
    """(C,) offsets taken as given: no residual, timed against no camera."""
    return TimeOffsets(offsets_s, np.full(len(offsets_s), np.nan), np.full(len(offsets_s), -1))


def _calibrate_at(history, raw, people, offsets: TimeOffsets, cameras, options, estimate_focal):
    """The self-calibration from every person-frame at these offsets, and the frame count."""
    points, confidence, _, persons = person_frames(history, raw, people, offsets.offsets_s)
    buffer = CorrespondenceBuffer(len(cameras), options)
    for frame in range(points.shape[1]):
        buffer.add(points[:, frame], confidence[:, frame], int(persons[frame]))
    if len(buffer) < 2:
        raise CalibrationError(f"only {len(buffer)} varied frames of people seen by two cameras")
    logger.info(
        "%d people, offsets %s ms, %d frames",
        len(people.tracks),
        np.round(1e3 * offsets.offsets_s, 1).tolist(),
        len(buffer),
    )
    found = calibrate_from_buffer(buffer, cameras, options, estimate_focal=estimate_focal)
    return found, len(buffer)


@dataclass(frozen=True)
class PersonLabel:
    """One labelled person of a set.

    Attributes:
        person_id: the rig-wide id (stable over time).
        label: the triangulated joints.
        detections: camera index -> row of that camera's detections that made it.
    """

    person_id: int
    label: PseudoLabel
    detections: dict[int, int]


class PeopleLabeler:
    """Labels every person of each synchronised set of a calibrated rig.

    Args:
        cameras: the calibrated cameras.
        options: the node's labelling options.
        association_px: the largest mean Sampson distance (pixels) of one person's detections.
    """

    def __init__(self, cameras: list[Camera], options: LabelingOptions, association_px: float):
        self.cameras = cameras
        self.options = options
        self.association_px = association_px
        self.identities = PersonIdentities()
        self._essentials = essential_table(cameras)
        # per camera: people whose left and right the other views swapped back, and body parts
        # no other view confirmed (dropped)
        self.left_right_repairs = np.zeros(len(cameras), dtype=np.int64)
        self.unconfirmed_parts = np.zeros(len(cameras), dtype=np.int64)

    def replace_camera(self, index: int, camera: Camera) -> None:
        """Label with ``camera`` as camera ``index`` from now on (a camera re-estimated alone),
        keeping the people's ids."""
        cameras = list(self.cameras)
        cameras[index : index + 1] = [camera]  # index == len: appended (add_camera)
        self.cameras = cameras
        self._essentials = essential_table(cameras)

    def add_camera(self, camera: Camera) -> int:
        """Label with ``camera`` too from now on (one that joined the rig and was placed
        against the others), keeping the people's ids; returns its index."""
        self.replace_camera(len(self.cameras), camera)
        self.left_right_repairs = np.append(self.left_right_repairs, 0)
        self.unconfirmed_parts = np.append(self.unconfirmed_parts, 0)
        return len(self.cameras) - 1

    def label(
        self,
        stamp_ns: int,
        views: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]],
        leave_out: Callable[[np.ndarray, np.ndarray], int | None] | None = None,
    ) -> tuple[list[PersonLabel], int]:
        """The accepted people of one set, by id, and how many candidates were rejected.

        Args:
            stamp_ns: the set's stamp in camera 0's clock.
            views: camera index -> ((P, K, 2) pixels, (P, K) confidences, (P,) track ids).
            leave_out: given the set's stacked (C, P, J, 2) pixels and (C, P, J) confidences
                of its people, a camera whose views are to be left out of this set's labels
                (they are labelled again without it), or None.
        """
        n_cameras = len(self.cameras)
        if all(len(points) <= 1 for points, _, _ in views.values()):
            # One person at most in every view: all of them are that person, and the robust
            # triangulation leaves out a view that disagrees.
            seen = {camera: 0 for camera, (points, _, _) in views.items() if len(points)}
            groups = [seen] if seen else []
        else:
            groups = associate_views(
                self.cameras,
                {
                    camera: (points, confidence)
                    for camera, (points, confidence, _) in views.items()
                },
                self.association_px,
                self.options.min_confidence,
                essentials=self._essentials,
            )
        groups = [group for group in groups if len(group) >= self.options.min_cameras]
        points = np.full((n_cameras, len(groups), N_H36M, 2), np.nan)
        confidence = np.zeros((n_cameras, len(groups), N_H36M))
        for person, group in enumerate(groups):
            for camera, row in group.items():
                points[camera, person] = views[camera][0][row, :N_H36M]
                confidence[camera, person] = views[camera][1][row, :N_H36M]
        labels = label_frames(self.cameras, points, confidence, self.options) if groups else []
        judged = points, confidence
        if groups and self._views_disagree(points, confidence, labels):
            points, confidence, judged = self._agreed(points, confidence)
            labels = label_frames(self.cameras, points, confidence, self.options)
        left_out = leave_out(*judged) if groups and leave_out else None
        if left_out is not None:
            confidence[left_out] = 0.0
            points[left_out] = np.nan
            groups = [{c: row for c, row in group.items() if c != left_out} for group in groups]
            labels = label_frames(self.cameras, points, confidence, self.options)
        accepted = [(label, group) for label, group in zip(labels, groups, strict=True)
                    if label.accepted]  # fmt: skip
        rejected = len(groups) - len(accepted)
        centres = np.array([np.nanmean(label.points3d, axis=0) for label, _ in accepted])
        tracks = [
            {(camera, int(views[camera][2][row])) for camera, row in group.items()}
            for _, group in accepted
        ]
        ids = self.identities.assign(stamp_ns, centres.reshape(-1, 3), tracks)
        people = [
            PersonLabel(pid, label, group)
            for pid, (label, group) in zip(ids, accepted, strict=True)
        ]
        return sorted(people, key=lambda person: person.person_id), rejected

    def _views_disagree(self, points: np.ndarray, confidence: np.ndarray, labels) -> bool:
        """Whether a label was rejected or a part of a view lies off its label by more than
        the gate: only then are left/right and the parts put to the other views, which on
        agreeing views (a synthetic rig) would cost 16 cameras and 3 people 3 ms a set."""
        if not all(label.accepted for label in labels):
            return True
        masked, seen, _ = observed(points, confidence, self.options.min_confidence)
        triangulated = np.stack([label.points3d for label in labels])
        off = parts_off(self.cameras, masked, seen, triangulated, self.options.max_reprojection_px)
        return bool(off.any())

    def _agreed(
        self, points: np.ndarray, confidence: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray]]:
        """(C, P, J, 2) points and (C, P, J) confidences with left and right made to agree
        across the views and the parts no other view confirms dropped; counted per camera.
        Also the points and confidences before the parts were dropped, which a bumped camera
        is judged by: its parts that disagree are most of its error (real footage: a view
        36 px off by leave-one-out kept 19 px after the drop), while a swap of left and right
        is no sign of a bump."""
        repair = repair_left_right(
            self.cameras, points, confidence,
            min_confidence=self.options.min_confidence,
            min_error_px=self.options.max_reprojection_px,
        )  # fmt: skip
        self.left_right_repairs += repair.repairs_per_camera()
        parts = reject_unconfirmed_parts(
            self.cameras, repair.points2d, repair.confidence,
            min_confidence=self.options.min_confidence,
            max_error_px=self.options.max_reprojection_px,
            triangulated=repair.triangulated,
        )  # fmt: skip
        self.unconfirmed_parts += parts.drops_per_camera()
        return repair.points2d, parts.confidence, (repair.points2d, repair.confidence)
