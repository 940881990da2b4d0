"""The calibration-triangulation node's rig settings beside ``LabelingOptions``: the cameras,
synchronisation, clock offsets, files and backlog (its ROS parameters, one field each)."""

from __future__ import annotations

from dataclasses import dataclass

from ..settings import setting
from .multiview import DEFAULT_ASSOCIATION_PX

__all__ = ["DEFAULT_BACKLOG", "RigSettings"]

DEFAULT_BACKLOG = 3000  # sets kept until the calibration is done


@dataclass(frozen=True)
class RigSettings:
    """What the calibration node is told about its rig (``config/epipose.yaml``, calibration)."""

    cameras: list = setting(
        [],
        "camera names, camera 0 defines the frame; set at run time, a new camera is placed "
        "against the calibrated others and a removed one is no longer waited for",
        writable=True,
    )
    rig_frame: str = setting(
        "epipose_rig",
        "the TF frame of the rig on /tf_static: camera 0's optical frame under this name, the "
        "parent of every camera's optical frame",
    )
    slop_ms: float = setting(15.0, "stamps within this are one frame", minimum=0.1)
    partial_timeout_ms: float = setting(
        100.0, "wait before a set without all cameras", minimum=0.0
    )
    camera_stopped_ms: float = setting(
        100.0, "a camera silent this long (stamp time) is not waited for", minimum=1.0
    )
    arrival_grace_ms: float = setting(
        500.0,
        "a camera whose pose2d still came within this (wall clock) is waited for past "
        "partial_timeout_ms: its poses are late, not gone (a busy node, a slow link); 0: the "
        "stamps alone decide",
        minimum=0.0,
    )
    calibration_file: str = setting("", "write the result here")
    estimate_intrinsics: bool = setting(
        False,
        "find every camera's focal length from the people, whatever its camera_info says "
        "(the principal point at the image centre, no distortion); a camera_info whose K is "
        "all zeros (ROS's uncalibrated camera) always has its focal length found",
    )
    extrinsics_file: str = setting("", "known calibration: no self-cal")
    publish_markers: bool = setting(True, "epipose/skeleton markers")
    backlog: int = setting(DEFAULT_BACKLOG, "sets kept for labelling after calibration", minimum=0)
    max_stamp_lead_ms: float = setting(
        5000.0,
        "a pose2d stamped this far ahead of the other cameras is refused as implausible; "
        "0: any stamp",
        minimum=0.0,
    )
    time_offsets_ms: list = setting(
        [],
        "each camera's clock offset against camera 0 in ms (its stamp minus camera 0's for "
        "one instant), one float per camera: known, not estimated; []: estimate them from "
        "the people's motion",
        array_of="double",
    )
    time_jump_back_ms: float = setting(
        1000.0,
        "a pose2d stamped this far before its camera's previous one is a jump back in time (a "
        "looped or replayed bag): the synchroniser starts over instead of refusing the rest as "
        "out of order; 0: refuse",
        minimum=0.0,
    )
    max_time_offset_ms: float = setting(
        200.0, "clock offsets are searched within +-this", minimum=0.0
    )
    association_px: float = setting(
        DEFAULT_ASSOCIATION_PX,
        "detections of one person in two cameras lie within this (median Sampson distance, "
        "pixels) of each other's epipolar lines",
        minimum=0.1,
    )

    refine_after_join: bool = setting(
        True,
        "once a camera that joined at run time has seen people in min_frames frames, calibrate "
        "the whole rig again from its tracks (labels go on with the placed pose meanwhile); "
        "not while a removed camera is remembered (epipose/recalibrate then)",
    )
    watch_cameras: bool = setting(
        True,
        "once calibrated, watch each camera's leave-one-out reprojection error and re-estimate "
        "alone (resection) a camera that departs from the others: a bumped camera; 3 cameras "
        "or more",
    )
    drift_window: int = setting(30, "labelled sets each camera's error is judged over", minimum=3)
    drift_ratio: float = setting(
        2.0, "a camera departs when its error is this many times the others'", minimum=1.0
    )
    drift_min_error_px: float = setting(
        5.0, "an error at or below this (pixels) never departs", minimum=0.0
    )
    drift_patience: int = setting(
        3, "sets a camera must stay departed before it is named and re-estimated", minimum=1
    )
    drop_departed_views: bool = setting(
        True,
        "leave out of a set's labels a view whose leave-one-out error in that set alone departs "
        "from the others' (drift_ratio, drift_min_error_px): fewer labels with a camera bumped "
        "but not yet named",
    )
    label_hold_sets: int = setting(
        30, "with watch_cameras, each set's labels are held back this many sets: when a camera "
        "is named bumped, the held sets are labelled again without it, so that no label goes "
        "out with a pose in doubt (the watch names one 14-17 sets after the bump); 0: at once",
        minimum=0,
    )  # fmt: skip
    resection_sets: int = setting(
        30, "sets of a named camera's detections with the others' labels it is re-estimated "
        "from", minimum=1,
    )  # fmt: skip
    resection_threshold_px: float = setting(
        20.0, "a detection within this (pixels) of the re-estimated camera's projection agrees",
        minimum=0.1,
    )  # fmt: skip
    resection_min_inliers: float = setting(
        0.5, "share of the detections that must agree with a re-estimate", minimum=0.0,
        maximum=1.0,
    )  # fmt: skip
    resection_max_error_px: float = setting(
        10.0, "a re-estimate whose agreeing detections' median error (pixels) is larger is "
        "refused", minimum=0.1,
    )  # fmt: skip

    def __post_init__(self):
        if len(self.cameras) < 2:
            raise ValueError(f"parameter 'cameras' needs at least 2 cameras, got {self.cameras}")
        if not self.rig_frame:
            raise ValueError("parameter 'rig_frame' is empty: name the rig's TF frame")
        if len(self.time_offsets_ms) not in (0, len(self.cameras)):
            raise ValueError(
                f"parameter 'time_offsets_ms' needs one value per camera "
                f"({len(self.cameras)}), or none to estimate them; got "
                f"{list(self.time_offsets_ms)}"
            )
