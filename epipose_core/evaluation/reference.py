"""A reference for 3D poses where there is no ground truth: the 2D detections of every camera
triangulated through a trusted calibration (a mocap system's, a checkerboard's).

``epipose eval --reference-calibration`` scores pseudo-labels and monocular skeletons against
it, and ``bench/bench_real.py`` scores its model the same way. The reference is as good as the
detections and that calibration, so it says how far it can be trusted (the reprojection error
of each detection, how many cameras saw each joint). Its scale is the calibration's (metres for
Qualisys and Pose2Sim files) while the poses scored may have another: PMPJPE and NMPJPE are the
figures to read. On real footage score the :data:`LIMB_JOINTS` (the ``metrics`` protocol
``"limbs12"``), which a 2D detector finds as themselves.

Conventions as in :mod:`epipose_core.geometry`: distorted pixels in, NaN where missing, world to
camera poses ``x_cam = R x_world + t``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np

from ..cameras.camera import Camera
from ..geometry import triangulate
from ..geometry.errors import InputShapeError
from ..people.multiview import DEFAULT_ASSOCIATION_PX, associate_views
from ..shapes import check_shape
from ..skeleton import MIN_KEYPOINT_CONFIDENCE
from .metrics import H36M_LIMB_JOINTS

__all__ = [
    "DEFAULT_METHOD",
    "DEFAULT_THRESHOLD_PX",
    "CONSISTENCY_PX",
    "MIN_AGREEING_VIEWS",
    "consistency_gate_for_images",
    "THRESHOLD_IMAGE_SIDE_PX",
    "threshold_for_images",
    "LIMB_JOINTS",
    "TriangulatedReference",
    "camera_at_image_size",
    "match_reference_cameras",
    "reference_people",
    "triangulate_reference",
]

# H36M indices 1-6 and 11-16: hips, knees, ankles, shoulders, elbows, wrists.
LIMB_JOINTS: tuple[int, ...] = H36M_LIMB_JOINTS
# 'robust' drops a view that disagrees with the others (a detector's left/right swap in one
# camera) instead of letting it drag the point; the threshold is geometry.triangulate's.
DEFAULT_METHOD = "robust"
DEFAULT_THRESHOLD_PX = 8.0
# ... for images up to this side; larger images scale it (detections err in proportion to the
# person's size in pixels: 8 px on Pose2Sim's full 1920-row videos dropped good views and made
# the reference disagree with every labelling in 20 of 100 frames; 32 px did not).
THRESHOLD_IMAGE_SIDE_PX = 480
# The consistent reference keeps a joint only where this many views reproject within the gate:
# CONSISTENCY_PX per THRESHOLD_IMAGE_SIDE_PX of the image (20 px on Pose2Sim's 1920-row videos).
# Two views always agree with the point triangulated from them; a third that agrees too makes
# a joint that the detector did not contradict itself on, whichever views a labelling chose.
CONSISTENCY_PX = 5.0
MIN_AGREEING_VIEWS = 3
# Image sizes this close are one image whose encoder added or cropped padding (Pose2Sim's demo:
# a 1088-wide calibration, 1080-wide videos): the intrinsics hold as they are.
_PADDING_FRACTION = 0.02


@dataclass(frozen=True)
class TriangulatedReference:
    """Joints triangulated from every camera's detections through a given calibration.

    Attributes:
        world: (F, J, 3) joints in the calibration's world frame and units; NaN where fewer
            than two views saw a joint (or, for 'robust', agreed on it).
        in_cameras: (C, F, J, 3) the same joints in each camera's optical frame.
        reprojection_px: (C, F, J) pixels between each detection and its joint reprojected
            through that camera (NaN where either is missing); a calibration that fits the
            detections gives a few pixels.
        views: (F, J) how many cameras detected each joint.
        method: the triangulation method; threshold_px: its outlier threshold ('robust').
    """

    world: np.ndarray
    in_cameras: np.ndarray
    reprojection_px: np.ndarray
    views: np.ndarray
    method: str
    threshold_px: float

    @property
    def valid(self) -> np.ndarray:
        """(F, J) bool: the joints that were triangulated."""
        return np.isfinite(self.world).all(axis=-1)

    def agreeing_views(self, gate_px: float) -> np.ndarray:
        """(F, J) how many cameras' detections reproject within ``gate_px`` of each joint."""
        return (np.nan_to_num(self.reprojection_px, nan=np.inf) <= gate_px).sum(axis=0)

    def consistent(self, gate_px: float, min_views: int = MIN_AGREEING_VIEWS) -> np.ndarray:
        """(F, J) bool: the joints triangulated where at least ``min_views`` views agree within
        ``gate_px`` (see :data:`CONSISTENCY_PX`)."""
        return self.valid & (self.agreeing_views(gate_px) >= min_views)

    def disagreement_px(self) -> np.ndarray:
        """(F,) each frame's median reprojection error over its detections (NaN without any):
        how far the detections disagree with the calibration, frame by frame."""
        errors = self.reprojection_px.transpose(1, 0, 2).reshape(self.world.shape[0], -1)
        seen = np.isfinite(errors).any(axis=1)
        median = np.full(self.world.shape[0], np.nan)
        median[seen] = np.nanmedian(errors[seen], axis=1)
        return median

    def summary(self) -> dict:
        """Plain figures: frames, joints triangulated, reprojection median and 95th percentile
        (px, NaN without any), and the mean number of views per detected joint."""
        errors = self.reprojection_px[np.isfinite(self.reprojection_px)]
        median, p95 = np.percentile(errors, [50, 95]) if errors.size else (np.nan, np.nan)
        detected = self.views[self.views > 0]
        return {
            "frames": int(self.world.shape[0]),
            "method": self.method,
            "threshold_px": self.threshold_px,
            "joints_triangulated_fraction": float(self.valid.mean()) if self.valid.size else 0.0,
            "reprojection_median_px": float(median),
            "reprojection_p95_px": float(p95),
            "views_per_joint_mean": float(detected.mean()) if detected.size else 0.0,
        }


def triangulate_reference(
    points2d: np.ndarray,
    cameras: Sequence[Camera],
    confidence: np.ndarray | None = None,
    method: str = DEFAULT_METHOD,
    threshold_px: float = DEFAULT_THRESHOLD_PX,
) -> TriangulatedReference:
    """Triangulate every camera's detections through ``cameras`` into a per-camera reference.

    Args:
        points2d: (C, F, J, 2) distorted pixels of C cameras over F synchronised frames (for
            H36M-17 scoring, J = 17 in H36M order), NaN where a camera did not detect a joint.
        cameras: C posed cameras (intrinsics with distortion, world-to-camera pose), in the
            order of ``points2d``, e.g. from ``calibration_io.load_calibration`` through
            :func:`match_reference_cameras`.
        confidence: (C, F, J) detection confidences, weights for 'dlt' and 'robust'; None
            weighs every detection alike.
        method: any of :func:`epipose_core.geometry.triangulate`'s.
        threshold_px: the reprojection error beyond which 'robust' drops a view.

    Returns:
        the reference (see :class:`TriangulatedReference`).

    Raises:
        InputShapeError: shapes that disagree with each other or with the cameras.
    """
    points2d = np.asarray(points2d, dtype=float)
    sizes = check_shape(points2d, "(C, F, J, 2)", "points2d", error=InputShapeError)
    cameras = list(cameras)
    if len(cameras) != sizes["C"] or len(cameras) < 2:
        raise InputShapeError(
            f"points2d holds {sizes['C']} cameras and {len(cameras)} were given; a "
            "triangulation needs the same two or more"
        )
    if confidence is not None:
        confidence = np.asarray(confidence, dtype=float)
        check_shape(confidence, "(C, F, J)", "confidence", sizes, InputShapeError)
    detected = np.isfinite(points2d).all(axis=-1)
    if confidence is not None:
        detected &= confidence > 0
    # A detection without confidence is no detection: drop it for every method, not only the
    # weighted ones.
    points2d = np.where(detected[..., None], points2d, np.nan)
    world = triangulate(points2d, cameras, confidence, method=method, threshold_px=threshold_px)
    in_cameras = np.stack([camera.to_camera_frame(world) for camera in cameras])
    reprojected = np.stack([camera.project(world) for camera in cameras])
    return TriangulatedReference(
        world,
        in_cameras,
        np.linalg.norm(reprojected - points2d, axis=-1),
        detected.sum(axis=0),
        method,
        float(threshold_px),
    )


def reference_people(
    cameras: Sequence[Camera],
    views: Mapping[int, tuple[np.ndarray, np.ndarray]],
    association_px: float = DEFAULT_ASSOCIATION_PX,
    min_confidence: float = MIN_KEYPOINT_CONFIDENCE,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Every person two or more cameras saw in one synchronised set, ready to triangulate.

    One person in every view is that person (the robust triangulation drops a view that
    disagrees); several are told apart through the reference ``cameras`` by their epipolar
    distances (:func:`epipose_core.people.multiview.associate_views`), so the reference shares
    no error with a self-calibration.

    Args:
        cameras: the C posed reference cameras.
        views: camera index -> ((P, J, 2) distorted pixels, (P, J) confidences).
        association_px: the largest median Sampson distance of one person's detections.
        min_confidence: keypoints below it do not count for the association.

    Returns:
        One ((C, J, 2) pixels NaN where unseen, (C, J) confidences) per person, those seen by
        the most cameras first.
    """
    seen = {camera: item for camera, item in views.items() if len(item[0])}
    if not seen:
        return []
    if all(len(points) == 1 for points, _ in seen.values()):
        groups = [{camera: 0 for camera in seen}]
    else:
        groups = associate_views(list(cameras), seen, association_px, min_confidence)
    n_joints = next(iter(seen.values()))[0].shape[1]
    people = []
    for group in groups:
        if len(group) < 2:
            continue
        points = np.full((len(cameras), n_joints, 2), np.nan)
        confidence = np.zeros((len(cameras), n_joints))
        for camera, row in group.items():
            points[camera], confidence[camera] = seen[camera][0][row], seen[camera][1][row]
        people.append((points, confidence))
    return people


def threshold_for_images(sizes: list[tuple[int, int]]) -> float:
    """The robust threshold in pixels for cameras of (width, height) ``sizes``:
    DEFAULT_THRESHOLD_PX per THRESHOLD_IMAGE_SIDE_PX of the largest side, never less."""
    largest = max((max(size) for size in sizes), default=THRESHOLD_IMAGE_SIDE_PX)
    return DEFAULT_THRESHOLD_PX * max(1.0, largest / THRESHOLD_IMAGE_SIDE_PX)


def consistency_gate_for_images(sizes: list[tuple[int, int]]) -> float:
    """The consistency gate in pixels for cameras of (width, height) ``sizes``:
    CONSISTENCY_PX per THRESHOLD_IMAGE_SIDE_PX of the largest side, never less."""
    largest = max((max(size) for size in sizes), default=THRESHOLD_IMAGE_SIDE_PX)
    return CONSISTENCY_PX * max(1.0, largest / THRESHOLD_IMAGE_SIDE_PX)


def camera_at_image_size(camera: Camera, width: int, height: int) -> Camera:
    """``camera`` for images of ``width`` x ``height`` made from its own by resizing.

    A size within 2 % of the camera's own is the same image with an encoder's padding added or
    cropped: the intrinsics stay. A resize by s scales the focal lengths by s and moves the
    principal point by u -> s (u + 0.5) - 0.5 (OpenCV's pixel centres); s is the larger side's
    factor, which padding changes least. Distortion is in normalised coordinates and stays.
    A camera of unknown size (0) is taken as it is.

    Raises:
        ValueError: sizes that are not one image resized (other aspect ratios).
    """
    if camera.width <= 0 or camera.height <= 0 or (width, height) == (camera.width, camera.height):
        return replace(camera, width=width, height=height)
    scale_u, scale_v = width / camera.width, height / camera.height
    if abs(scale_u - 1) <= _PADDING_FRACTION and abs(scale_v - 1) <= _PADDING_FRACTION:
        return replace(camera, width=width, height=height)
    if abs(scale_u - scale_v) > _PADDING_FRACTION * max(scale_u, scale_v):
        raise ValueError(
            f"camera {camera.name}: the calibration's images are {camera.width}x{camera.height}, "
            f"these are {width}x{height}: not the same images resized"
        )
    scale = scale_u if camera.width >= camera.height else scale_v
    K = camera.K.copy()
    K[:2, :2] *= scale
    K[:2, 2] = scale * (K[:2, 2] + 0.5) - 0.5
    return replace(camera, K=K, width=width, height=height)


def match_reference_cameras(
    reference: Sequence[Camera],
    names: Sequence[str],
    image_sizes: Mapping[str, tuple[int, int]] | None = None,
) -> tuple[list[Camera], dict[str, str]]:
    """The reference calibration's cameras for the cameras ``names``, in that order.

    Cameras are matched by name; when none of the names is in the calibration and it holds as
    many cameras, by order (as ``epipose bag from-videos`` matches a calibration to videos:
    a Qualisys file names its cameras by serial number).

    Args:
        reference: the calibration's cameras (``calibration_io.load_calibration``).
        names: the recording's camera names, in its order.
        image_sizes: {name: (width, height)} of the recording's images; a reference camera
            calibrated at another size is resized to it (:func:`camera_at_image_size`).

    Returns:
        (the matched cameras, renamed to ``names``; {name: the reference camera's name}).

    Raises:
        ValueError: cameras that cannot be matched (naming them) or sizes that do not fit.
    """
    by_name = {camera.name: camera for camera in reference}
    found = [name for name in names if name in by_name]
    if len(found) == len(names):
        chosen = [by_name[name] for name in names]
    elif not found and len(reference) == len(names):
        chosen = list(reference)
    else:
        missing = [name for name in names if name not in by_name]
        raise ValueError(
            f"the reference calibration has no camera(s) {missing}: it has "
            f"{[camera.name for camera in reference]}; name them alike, or give a calibration "
            f"of exactly these {len(names)} cameras in their order"
        )
    sizes = image_sizes or {}
    matched = []
    for name, camera in zip(names, chosen):
        camera = replace(camera, name=name)
        if name in sizes:
            camera = camera_at_image_size(camera, *sizes[name])
        matched.append(camera)
    return matched, {name: camera.name for name, camera in zip(names, chosen)}
