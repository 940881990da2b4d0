"""One person's synchronised 2D poses to calibrated cameras and 3D pseudo-labels.

:class:`CorrespondenceBuffer` keeps the frames worth calibrating from,
:func:`calibrate_from_buffer` calibrates the rig from them, and :func:`label_frames` turns each
later synchronised set into a :class:`PseudoLabel`. :mod:`.everyone` builds on these for a rig
with several people, and :class:`~.session.RigSession` drives both for the calibration node and
the offline commands.

2D poses carry the 17 H36M joints first and, optionally, a detector's own keypoints after them
(``epipose_ros.conversions``). Calibration prefers those extra keypoints: BlazePose's heels, toes
and hands are measured, while several H36M joints (spine, thorax, head) are interpolated from
other landmarks and add noise to the epipolar geometry.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np

from ..cameras.camera import Camera
from ..evaluation.metrics import masked_median
from ..geometry import METHODS as TRIANGULATION_METHODS
from ..geometry import CalibrationError, CalibrationResult, calibrate, triangulate
from ..settings import setting
from ..skeleton import H36M_JOINTS, MIN_KEYPOINT_CONFIDENCE, height_scale

__all__ = [
    "CALIBRATION_COLUMNS",
    "TRIANGULATION_METHODS",
    "LabelingOptions",
    "CorrespondenceBuffer",
    "PseudoLabel",
    "calibrate_from_buffer",
    "calibration_columns",
    "label_frame",
    "label_frames",
    "single_person_frame",
]

N_H36M = len(H36M_JOINTS)
CALIBRATION_COLUMNS = ("auto", "h36m", "all")
logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class LabelingOptions:
    """Settings of the calibration-triangulation node (its ROS parameters, declared from these
    fields by ``epipose_ros.parameters.declare_config``).

    Attributes:
        min_frames: varied frames collected before the first self-calibration.
        max_frames: frames kept for calibration; beyond it every other frame is dropped, so the
            buffer keeps spanning the whole recording.
        min_motion_px: a frame joins the buffer only if its keypoints moved at least this much
            (median over joints and cameras) since the last frame kept: a person standing
            still adds no new geometry.
        min_cameras: views a frame needs to be kept or labelled.
        max_reprojection_px: a label whose median reprojection error is larger is rejected,
            and joints reprojecting worse than twice this lose their confidence.
        person_height: stature in metres that sets the metric scale (0: unit baseline).
        columns: 'auto' (the detector's extra keypoints when it has them, else the H36M
            joints), 'h36m' or 'all': which keypoint columns calibrate.
        min_confidence: keypoints below this confidence are ignored.
        triangulation: how a label is triangulated (``epipose_core.geometry.triangulate``):
            'robust' (the default: a view that disagrees by more than ``max_reprojection_px``
            is left out, so one wrong detection cannot drag a joint), 'dlt', 'median' or
            'polynomial' (the last two: the paper's, two or more views).
    """

    min_frames: int = setting(100, "varied frames before self-calibration", minimum=1)
    max_frames: int = setting(2000, "frames kept for calibration", minimum=1)
    min_motion_px: float = setting(1.0, "motion that makes a frame new", minimum=0.0)
    min_cameras: int = setting(2, "views a label needs", minimum=2)
    max_reprojection_px: float = setting(15.0, "reprojection gate of a label", minimum=0.0)
    person_height: float = setting(
        1.7, "stature (m) that sets the metric scale; 0: none", minimum=0.0
    )
    columns: str = setting(
        "auto",
        "keypoints that calibrate: 'auto' (the detector's own after the H36M joints, when it "
        "has them), 'h36m' or 'all'",
        choices=CALIBRATION_COLUMNS,
        parameter="calibration_keypoints",
    )
    min_confidence: float = setting(
        MIN_KEYPOINT_CONFIDENCE, "keypoints below are ignored", minimum=0.0, maximum=1.0
    )
    triangulation: str = setting(
        "robust",
        "labels: 'robust' (drops disagreeing views), 'dlt', 'median' or 'polynomial'",
        choices=TRIANGULATION_METHODS,
    )

    def __post_init__(self):
        if self.triangulation not in TRIANGULATION_METHODS:
            raise ValueError(
                f"triangulation must be one of {TRIANGULATION_METHODS}, got '{self.triangulation}'"
            )
        if self.columns not in CALIBRATION_COLUMNS:
            raise ValueError(f"columns must be 'auto', 'h36m' or 'all', got '{self.columns}'")
        if self.min_frames < 1 or self.max_frames < self.min_frames:
            raise ValueError(
                f"need 1 <= min_frames <= max_frames, got {self.min_frames}, {self.max_frames}"
            )
        if self.min_cameras < 2:
            raise ValueError(f"min_cameras must be at least 2, got {self.min_cameras}")


def calibration_columns(n_keypoints: int, columns: str) -> slice:
    """The keypoint columns that calibrate (see :class:`LabelingOptions`)."""
    if columns == "h36m" or (columns == "auto" and n_keypoints <= N_H36M):
        return slice(0, N_H36M)
    if columns == "auto":
        return slice(N_H36M, n_keypoints)
    return slice(0, n_keypoints)


def single_person_frame(
    n_cameras: int, views: dict[int, tuple[np.ndarray, np.ndarray]]
) -> tuple[np.ndarray, np.ndarray] | None:
    """One frame as (C, K, 2) pixels (NaN for absent cameras) and (C, K) confidences, from
    {camera index: ((P, K, 2), (P, K))} detections; None when nobody or several people are seen
    (which person is which across cameras is not solved here)."""
    people = [points.shape[0] for points, _ in views.values()]
    if not people or max(people) != 1:
        return None
    n_keypoints = next(points.shape[1] for points, _ in views.values() if points.shape[0] == 1)
    frame_points = np.full((n_cameras, n_keypoints, 2), np.nan)
    frame_confidence = np.zeros((n_cameras, n_keypoints))
    for index, (points, confidence) in views.items():
        if points.shape[0] == 1 and points.shape[1] == n_keypoints:
            frame_points[index], frame_confidence[index] = points[0], confidence[0]
    return frame_points, frame_confidence


class CorrespondenceBuffer:
    """Bounded store of the frames self-calibration will use.

    Each frame is one person's keypoints in every camera: (C, K, 2) pixels, NaN where a camera
    is missing, and (C, K) confidences.
    """

    def __init__(self, n_cameras: int, options: LabelingOptions):
        self.n_cameras = n_cameras
        self.options = options
        self._points: list[np.ndarray] = []
        self._confidence: list[np.ndarray] = []
        self._last_of_person: dict[int, np.ndarray] = {}
        self.frames_seen = 0

    def __len__(self) -> int:
        return len(self._points)

    @property
    def ready(self) -> bool:
        """Whether ``min_frames`` frames are kept, enough to calibrate from."""
        return len(self) >= self.options.min_frames

    def add(self, points2d: np.ndarray, confidence: np.ndarray, person: int = 0) -> bool:
        """Offer one frame of one person, (C, K, 2) and (C, K); returns whether it was kept.
        Motion is measured against that person's last frame kept."""
        if points2d.shape[0] != self.n_cameras or confidence.shape != points2d.shape[:2]:
            raise ValueError(
                f"a frame must be ({self.n_cameras}, K, 2) with (C, K) confidences, got "
                f"{points2d.shape} and {confidence.shape}"
            )
        self.frames_seen += 1
        seen = (confidence >= self.options.min_confidence) & np.isfinite(points2d).all(-1)
        if (seen.sum(axis=1) > 0).sum() < self.options.min_cameras:
            return False
        last = self._last_of_person.get(person)
        if last is not None and self.options.min_motion_px > 0 and last.shape == points2d.shape:
            motion = np.linalg.norm(points2d - last, axis=-1)
            if not np.isfinite(motion).any() or np.nanmedian(motion) < self.options.min_motion_px:
                return False
        if self._points and self._points[-1].shape != points2d.shape:
            raise ValueError(
                f"keypoint count changed from {self._points[-1].shape[1]} to {points2d.shape[1]}"
            )
        self._points.append(points2d.copy())
        self._confidence.append(confidence.copy())
        self._last_of_person[person] = self._points[-1]
        if len(self._points) > self.options.max_frames:
            self._points = self._points[::2]
            self._confidence = self._confidence[::2]
        return True

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(C, F, K, 2) pixels and (C, F, K) confidences of the frames kept."""
        if not self._points:
            raise ValueError("no frame has been collected yet")
        return np.stack(self._points, axis=1), np.stack(self._confidence, axis=1)


def calibrate_from_buffer(
    buffer: CorrespondenceBuffer,
    cameras: list[Camera],
    options: LabelingOptions,
    **calibration_options,
) -> CalibrationResult:
    """Self-calibrate the cameras (intrinsics as given) from the buffered frames.

    The columns chosen by ``options.columns`` find the poses; the metric scale then comes from
    the H36M joints and ``options.person_height`` (average body proportions), since only those
    joints have known proportions.
    """
    points2d, confidence = buffer.arrays()
    confidence = np.where(confidence >= options.min_confidence, confidence, 0.0)
    columns = calibration_columns(points2d.shape[2], options.columns)
    intrinsics = [(camera.K, camera.dist) for camera in cameras]
    names = [camera.name for camera in cameras]
    use_height = options.person_height > 0 and columns == slice(0, N_H36M)
    result = calibrate(
        points2d[:, :, columns],
        intrinsics,
        confidence[:, :, columns],
        names=names,
        person_height=options.person_height if use_height else None,
        **calibration_options,
    )
    errors = np.asarray(result.reprojection_error_px, dtype=float)
    if not np.isfinite(errors).all():
        broken = [names[i] or f"camera {i}" for i in np.flatnonzero(~np.isfinite(errors))]
        raise CalibrationError(
            f"the reprojection error of {broken} is not finite ({errors.tolist()} px): their "
            "intrinsics (camera_info K and distortion) cannot be those of the detections"
        )
    if options.person_height > 0 and not use_height:
        result = _rescale_by_height(result, points2d, confidence, options.person_height)
    calibrated = [
        Camera(c.K, c.dist, c.R, c.t, cameras[i].width, cameras[i].height, cameras[i].name)
        for i, c in enumerate(result.cameras)
    ]
    return replace(result, cameras=calibrated)


def _rescale_by_height(result, points2d, confidence, person_height) -> CalibrationResult:
    h36m = triangulate(points2d[:, :, :N_H36M], result.cameras, confidence[:, :, :N_H36M])
    factor = height_scale(h36m, person_height)  # the same rule calibrate applies
    if not np.isfinite(factor):
        logger.warning(
            "metric scale from person height failed (no limb was triangulated): unit baseline"
        )
        return result
    cameras = [camera.with_pose(camera.R, camera.t * factor) for camera in result.cameras]
    return replace(result, cameras=cameras, points3d=result.points3d * factor, scale="height")


@dataclass(frozen=True)
class PseudoLabel:
    """One person's triangulated H36M joints.

    Attributes:
        points3d: (J, 3) in the world frame (camera 0's), NaN where not triangulated.
        confidence: (J,) in [0, 1], 0 where a joint was not triangulated or was gated out.
        reprojection_px: (J,) median reprojection error over the views that saw each joint.
        accepted: whether the label passed the reprojection gate.
        cameras: indices of the cameras that contributed.
    """

    points3d: np.ndarray
    confidence: np.ndarray
    reprojection_px: np.ndarray
    accepted: bool
    cameras: tuple[int, ...]

    def in_camera(self, camera: Camera) -> np.ndarray:
        """(J, 3) joints in that camera's optical frame."""
        return camera.to_camera_frame(self.points3d)


def label_frame(
    cameras: list[Camera],
    points2d: np.ndarray,
    confidence: np.ndarray,
    options: LabelingOptions,
) -> PseudoLabel:
    """Triangulate one person from (C, J, 2) pixels and (C, J) confidences (H36M columns)."""
    return label_frames(cameras, points2d[:, None], confidence[:, None], options)[0]


def label_frames(
    cameras: list[Camera],
    points2d: np.ndarray,
    confidence: np.ndarray,
    options: LabelingOptions,
) -> list[PseudoLabel]:
    """Triangulate P people of one instant at once from (C, P, J, 2) pixels and (C, P, J)
    confidences (H36M columns): one triangulation of all their joints, then each gated."""
    confidence = np.where(
        (confidence >= options.min_confidence) & np.isfinite(points2d).all(-1), confidence, 0.0
    )
    n_people, n_joints = points2d.shape[1:3]
    masked = np.where(confidence[..., None] > 0, points2d, np.nan)
    seen = (confidence > 0).sum(axis=2) > 0  # (C, P)
    triangulated = triangulate(
        masked,
        cameras,
        confidence,
        method=options.triangulation,
        threshold_px=options.max_reprojection_px,
    )  # (P, J, 3)
    reprojected = np.stack([camera.project(triangulated) for camera in cameras])
    labels = []
    for person in range(n_people):
        views = tuple(int(i) for i in np.flatnonzero(seen[:, person]))
        if len(views) < options.min_cameras:
            labels.append(
                PseudoLabel(
                    np.full((n_joints, 3), np.nan),
                    np.zeros(n_joints),
                    np.full(n_joints, np.nan),
                    False,
                    views,
                )  # fmt: skip
            )
            continue
        labels.append(
            _gated(
                triangulated[person],
                reprojected[:, person],
                masked[:, person],
                confidence[:, person],
                views,
                options,
            )
        )
    return labels


def _gated(points3d, reprojected, masked, confidence, views, options) -> PseudoLabel:
    """One person's label from its (J, 3) joints, (C, J, 2) reprojections and observations
    and (C, J) confidences: joints that reproject badly are dropped, the label is accepted or
    not."""
    errors = np.linalg.norm(reprojected - masked, axis=-1)  # (C, J), NaN where unseen
    per_joint = masked_median(errors.T, (confidence > 0).T)
    good = np.isfinite(points3d).all(-1) & (per_joint <= 2 * options.max_reprojection_px)
    # the mean confidence of the views that saw each joint (nanmean warns on a joint none saw)
    seen = (confidence > 0).sum(axis=0)
    mean_seen = np.where(confidence > 0, confidence, 0.0).sum(axis=0) / np.maximum(seen, 1)
    joint_confidence = np.where(good & (seen > 0), mean_seen, 0.0)
    # The robust method leaves out disagreeing views, so its kept joints reproject well by
    # construction; most of the seen joints must survive too, or two views of garbage that
    # agree at a joint or two by chance would make a label.
    seen_by_two = (confidence > 0).sum(axis=0) >= 2
    accepted = bool(
        good.sum() >= max(1, 0.5 * seen_by_two.sum())
        and float(np.nanmedian(per_joint[good])) <= options.max_reprojection_px
    )
    points3d = np.where(good[:, None], points3d, np.nan)
    return PseudoLabel(points3d, np.nan_to_num(joint_confidence), per_joint, accepted, views)
