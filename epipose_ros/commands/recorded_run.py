"""What an ``epipose pipeline`` output holds, and the truth to score it against.

From OUT.mcap :func:`read_recorded_run` reads what the pipeline recorded: the monocular
skeletons ``/<cam>/pose3d`` and the pseudo-labels ``/<cam>/pose3d_label`` (each in its camera's
optical frame, metres), the recovered extrinsics ``/epipose/extrinsics`` (camera 0's frame,
scale from the person's height) and, where the input bag had them, ``/epipose/ground_truth``
(world joints) and ``/epipose/reference_extrinsics``. The :class:`Truth` comes from OUT itself
(:func:`truth_from_run`), from the input bag (:func:`truth_from_bag`), or, without ground truth
(real footage), from a reference calibration (:func:`truth_from_calibration`): the recorded 2D
detections ``/<cam>/pose2d`` of all cameras, synchronised, matched into people and
triangulated through it (:mod:`epipose_core.evaluation.reference`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np

from epipose_core.cameras.calibration_files import calibration_units, load_calibration
from epipose_core.cameras.camera import Camera
from epipose_core.evaluation import (
    identity_rows,
    in_rows,
)
from epipose_core.evaluation.reference import (
    DEFAULT_METHOD,
    LIMB_JOINTS,
    MIN_AGREEING_VIEWS,
    TriangulatedReference,
    consistency_gate_for_images,
    match_reference_cameras,
    reference_people,
    threshold_for_images,
    triangulate_reference,
)
from epipose_core.people.sync import synchronise_recording
from epipose_core.skeleton import H36M_JOINTS

from .. import conversions
from ..bag import BagReader
from .make_bags import GROUND_TRUTH_TOPIC, REFERENCE_TF_TOPIC, REFERENCE_TOPIC
from .offline import read_rig

__all__ = [
    "RecordedRun",
    "Truth",
    "read_recorded_run",
    "reference_truths",
    "truth_from_bag",
    "truth_from_calibration",
    "truth_from_run",
]

EXTRINSICS_TOPIC = "/epipose/extrinsics"
RIG_INTRINSICS_PREFIX = "/epipose/"  # /epipose/<cam>/camera_info: the rig's, not a camera's
TF_STATIC = "/tf_static"
# Detections of one frame, as the calibration node and `epipose calibrate` group them.
_SLOP_MS = 15.0


@dataclass
class RecordedRun:
    """What an ``epipose pipeline`` output holds, per camera in the pipeline's order.

    Attributes:
        path: the OUT bag.
        cameras: camera names, camera 0 first (the pipeline's order, see :func:`_camera_order`).
        intrinsics: {name: Camera with intrinsics only}.
        skeletons: {name: {stamp_ns: ((P, 17, 3) metres NaN where invalid, (P, 17) bool valid,
            (P,) person ids)}} of ``<cam>/pose3d``.
        labels: the same for ``<cam>/pose3d_label``.
        extrinsics: the last recovered world-to-camera (R, t) per camera, or None.
        ground_truth: {stamp_ns: (P, 17, 3) world metres} recorded into OUT.
        reference: the reference world-to-camera (R, t) per camera, or None.
        detections: {name: {stamp_ns: ((P, 17, 2) pixels, (P, 17) confidences)}}: the H36M
            columns of ``<cam>/pose2d``, read only when asked for.
    """

    path: Path
    cameras: list[str]
    intrinsics: dict[str, Camera]
    skeletons: dict[str, dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]]
    labels: dict[str, dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]]
    extrinsics: list[tuple[np.ndarray, np.ndarray]] | None = None
    ground_truth: dict[int, np.ndarray] = field(default_factory=dict)
    reference: list[tuple[np.ndarray, np.ndarray]] | None = None
    detections: dict[str, dict[int, tuple[np.ndarray, np.ndarray]]] = field(default_factory=dict)


@dataclass(frozen=True)
class Truth:
    """Reference cameras (posed, in the world frame) and the reference world joints.

    Attributes:
        source: what the reference is, for the printed header and eval.json.
        cameras: {name: posed reference camera}.
        ground_truth: {stamp_ns: (P, 17, 3)} world joints of every person.
        by_camera: {name: {stamp_ns: (P, 17, 3)}} where each camera's stamps differ (a
            triangulation: one synchronised frame under each member's stamp); None: every
            camera looks up ``ground_truth``.
        complete: False when reference joints may be NaN (not triangulated): those joints are
            left out of the scores instead of refused.
        details: how the reference was made, for eval.json.
    """

    source: str
    cameras: dict[str, Camera]
    ground_truth: dict[int, np.ndarray]
    by_camera: dict[str, dict[int, np.ndarray]] | None = None
    complete: bool = True
    details: dict = field(default_factory=dict)

    def people_at(self, camera: str, stamp: int) -> np.ndarray | None:
        """(T, 17, 3) world joints of every person for ``camera``'s pose stamped ``stamp``,
        or None."""
        if self.by_camera is not None:
            return self.by_camera.get(camera, {}).get(stamp)
        return self.ground_truth.get(stamp)


def _people(message) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(P, 17, 3) joints (NaN where invalid), (P, 17) validity and (P,) person ids."""
    reading = conversions.read_pose3d(message)
    points, confidence = reading.points, reading.confidence
    if points.shape[0] == 0 or points.shape[1] != len(H36M_JOINTS):
        raise ValueError(f"a pose3d cloud holds {points.shape[:2]} joints, not (P, 17)")
    valid = (confidence > 0) & np.isfinite(points).all(axis=-1)
    return np.where(valid[..., None], points, np.nan), valid, reading.ids


def _camera_order(path: Path, names: list[str]) -> list[str]:
    """The pipeline's camera order: its summary's when present, else the bag's channel order
    (the recorder subscribes in the pipeline's order). Checked later against the labels."""
    summary = path.with_suffix(".summary.json")
    if summary.is_file():
        try:
            ordered = json.loads(summary.read_text()).get("cameras") or []
        except (OSError, ValueError):
            ordered = []
        if sorted(ordered) == sorted(names):
            return list(ordered)
    return names


def read_recorded_run(path: str | Path, with_detections: bool = False) -> RecordedRun:
    """Read a pipeline output's skeletons, labels, extrinsics, ground truth and cameras, and
    with ``with_detections`` its 2D detections."""
    path = Path(path)
    reader = BagReader(path)
    topics = {topic.name: topic for topic in reader.topics()}
    names = [
        name[1 : -len("/camera_info")]
        for name in topics
        if name.endswith("/camera_info") and not name.startswith(RIG_INTRINSICS_PREFIX)
    ]
    if not names:
        raise ValueError(
            f"{path} has no <cam>/camera_info topics: it is not an epipose pipeline output"
        )
    cameras = _camera_order(path, names)
    wanted = {GROUND_TRUTH_TOPIC, REFERENCE_TOPIC, REFERENCE_TF_TOPIC, EXTRINSICS_TOPIC, TF_STATIC}
    for name in cameras:
        wanted |= {f"/{name}/camera_info", f"/{name}/pose3d", f"/{name}/pose3d_label"}
        wanted |= {f"/{name}/pose2d"} if with_detections else set()
    run = RecordedRun(path, cameras, {}, {name: {} for name in cameras},
                      {name: {} for name in cameras})  # fmt: skip
    run.detections = {name: {} for name in cameras} if with_detections else {}
    infos: dict[str, Any] = {}  # CameraInfo messages
    named: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]] = {}
    for item in reader.messages(topics=[topic for topic in wanted if topic in topics]):
        message = item.message
        if item.topic in (TF_STATIC, REFERENCE_TF_TOPIC):
            named[item.topic] = conversions.tf_to_extrinsics(message)  # the last one wins
        elif item.topic == GROUND_TRUTH_TOPIC:
            stamp = conversions.stamp_to_ns(message.header.stamp)
            run.ground_truth[stamp] = conversions.cloud_to_pose3d(message)[0]
        elif item.topic == REFERENCE_TOPIC:
            run.reference = conversions.pose_array_to_extrinsics(message)
        elif item.topic == EXTRINSICS_TOPIC:
            run.extrinsics = conversions.pose_array_to_extrinsics(message)  # the last one wins
        else:
            camera, kind = item.topic[1:].rsplit("/", 1)
            if kind == "camera_info":
                infos.setdefault(camera, message)
                continue
            stamp = conversions.stamp_to_ns(message.header.stamp)
            if kind == "pose2d":
                points, confidence = conversions.cloud_to_pose2d(message)
                joints = len(H36M_JOINTS)
                run.detections[camera][stamp] = (points[:, :joints], confidence[:, :joints])
                continue
            target = run.skeletons if kind == "pose3d" else run.labels
            target[camera][stamp] = _people(message)
    run.intrinsics = {
        name: conversions.camera_info_to_camera(info, name) for name, info in infos.items()
    }
    # Poses by name where OUT has them: each camera by its optical frame, whatever the order.
    frames = [conversions.camera_frame(name, infos.get(name)) for name in cameras]
    for topic, attribute in ((TF_STATIC, "extrinsics"), (REFERENCE_TF_TOPIC, "reference")):
        poses = named.get(topic)
        if poses is not None and all(frame in poses for frame in frames):
            setattr(run, attribute, [poses[frame] for frame in frames])
    if run.extrinsics is not None:  # the rig frame may be on the floor: camera 0's, as recovered
        run.extrinsics = _relative_to_first(run.extrinsics)
    for per_camera in (run.extrinsics, run.reference):
        if per_camera is not None and len(per_camera) != len(cameras):
            raise ValueError(
                f"{path}: a PoseArray holds {len(per_camera)} cameras but the bag has "
                f"{len(cameras)} ({', '.join(cameras)})"
            )
    return run


def _relative_to_first(
    poses: list[tuple[np.ndarray, np.ndarray]],
) -> list[tuple[np.ndarray, np.ndarray]]:
    """World-to-camera (R, t) poses expressed with camera 0 as the world (its pose identity)."""
    R0, t0 = poses[0]
    relative = []
    for R, t in poses:
        R_relative = R @ R0.T
        relative.append((R_relative, t - R_relative @ t0))
    return relative


def truth_from_run(run: RecordedRun) -> Truth | None:
    """The ground truth the pipeline recorded into OUT, or None when it did not."""
    if not run.ground_truth or run.reference is None:
        return None
    cameras = {
        name: run.intrinsics[name].with_pose(R, t)
        for name, (R, t) in zip(run.cameras, run.reference)
        if name in run.intrinsics
    }
    return Truth(f"{run.path}'s {GROUND_TRUTH_TOPIC}", cameras, dict(run.ground_truth))


def truth_from_bag(path: str | Path, run: RecordedRun) -> Truth:
    """The input bag's ground truth and reference; its camera order is the pipeline's."""
    rig = read_rig(path)
    if not rig.ground_truth or rig.reference is None:
        raise ValueError(
            f"{path} has no ground truth ({GROUND_TRUTH_TOPIC} and {REFERENCE_TOPIC}): "
            "nothing to evaluate against"
        )
    if sorted(rig.names) != sorted(run.cameras):
        raise ValueError(
            f"{path} has cameras {rig.names} but {run.path} has {run.cameras}: "
            "give the bag the pipeline ran on"
        )
    run.cameras = list(rig.names)  # the pipeline numbered the cameras as the bag does
    return Truth(str(path), {c.name: c for c in rig.reference}, dict(rig.ground_truth))


def _synchronised_people(run: RecordedRun, cameras: list[Camera]) -> tuple[list, int]:
    """The recorded detections grouped into synchronised sets, and in each set into the people
    two or more cameras saw (told apart through the reference ``cameras``).

    Returns:
        ([({camera: stamp}, [((C, 17, 2) pixels NaN where unseen, (C, 17) confidences) per
        person])] for the sets with anybody in them, how many of those sets had several people).
    """
    recording: dict[str, dict[int, object]] = {
        name: {stamp: item for stamp, item in run.detections[name].items()} for name in run.cameras
    }
    sets = synchronise_recording(recording, int(_SLOP_MS * 1e6), min_sources=2)
    found, crowded = [], 0
    for synced in sets:
        # The members' items are the detections put into the recording above.
        views = {
            run.cameras.index(name): cast(tuple[np.ndarray, np.ndarray], item)
            for name, (_, item) in synced.members.items()
        }
        people = reference_people(cameras, views)
        if people:
            found.append(({name: stamp for name, (stamp, _) in synced.members.items()}, people))
            crowded += len(people) > 1
    return found, crowded


def truth_from_calibration(
    run: RecordedRun,
    calibration: str | Path,
    method: str = DEFAULT_METHOD,
    threshold_px: float | None = None,
    consistent_only: bool = False,
) -> Truth:
    """One of :func:`reference_truths`: the robust reference, or the consistent one."""
    robust, consistent = reference_truths(run, calibration, method, threshold_px)
    return consistent if consistent_only else robust


def reference_truths(
    run: RecordedRun,
    calibration: str | Path,
    method: str = DEFAULT_METHOD,
    threshold_px: float | None = None,
) -> tuple[Truth, Truth]:
    """A reference from the recorded detections, triangulated through ``calibration``
    (``threshold_px`` None: scaled to the images, see ``threshold_for_images``).

    The robust triangulation keeps the views that agree, as the labels' does, so where the
    detector contradicts itself across the cameras the reference shares the labels' choice. The
    second truth keeps a joint only where at least ``MIN_AGREEING_VIEWS`` views agree within the
    consistency gate (``consistency_gate_for_images``), a reference that shares no such choice;
    its people keep the first's rows, and the details say how many joints and frames it kept.

    Returns:
        (the robust reference, the consistent one).

    ``run`` must have been read with its detections. The calibration's cameras are matched to
    the run's by name (else by order) and resized to its camera_info's image size; in each
    synchronised frame every person two or more cameras saw (matched across the cameras
    through the calibration) gives one reference pose.
    """
    if not run.detections or not any(run.detections.values()):
        raise ValueError(
            f"no 2D detections (/<cam>/pose2d) in {run.path}: the reference calibration "
            "triangulates them; record OUT with a recent epipose pipeline"
        )
    missing = [name for name in run.cameras if name not in run.intrinsics]
    if missing:
        raise ValueError(f"{run.path} has no camera_info for {missing}")
    sizes = {
        name: (run.intrinsics[name].width, run.intrinsics[name].height) for name in run.cameras
    }
    cameras, matched = match_reference_cameras(load_calibration(calibration), run.cameras, sizes)
    sets, crowded = _synchronised_people(run, cameras)
    if not sets:
        raise ValueError(
            f"no frame of {run.path} has a person detected by two or more cameras within "
            f"{_SLOP_MS:.0f} ms: nothing to triangulate"
        )
    people = [person for _, found in sets for person in found]
    points2d = np.stack([points for points, _ in people], axis=1)  # (C, people, 17, 2)
    confidence = np.stack([weights for _, weights in people], axis=1)
    if threshold_px is None:
        threshold_px = threshold_for_images(list(sizes.values()))
    reference = triangulate_reference(points2d, cameras, confidence, method, threshold_px)
    gate_px = consistency_gate_for_images(list(sizes.values()))
    consistent = reference.consistent(gate_px)
    per_set = np.cumsum([len(found) for _, found in sets])[:-1]
    stamps = [min(members.values()) for members, _ in sets]
    # one assignment of rows, from the robust reference, for both
    rows = identity_rows(np.split(reference.world, per_set), stamps)
    units = calibration_units(calibration)
    by_order = any(name != original for name, original in matched.items())
    details = {
        "kind": "triangulated detections",
        "calibration": str(calibration),
        "units": units,
        "cameras": matched,
        "matched_by": "order" if by_order else "name",
        "detections": "/<cam>/pose2d, the 17 H36M columns, every person 2+ cameras saw",
        **reference.summary(),
        "people": reference.summary()["frames"],
        "frames": len(sets),
        "frames_with_several_people": crowded,
        **_agreement(reference, consistent, gate_px, [len(found) for _, found in sets]),
    }
    source = (
        f"the 2D detections in {run.path} (<cam>/pose2d) triangulated ({method}) through "
        f"{calibration} (units: {units})"
    )
    cameras_by_name = {camera.name: camera for camera in cameras}
    truths = []
    for consistent_only in (False, True):
        world = (
            np.where(consistent[..., None], reference.world, np.nan)
            if consistent_only else reference.world
        )  # fmt: skip
        ground_truth: dict[int, np.ndarray] = {}
        by_camera: dict[str, dict[int, np.ndarray]] = {name: {} for name in run.cameras}
        for (members, _), found, ids in zip(sets, np.split(world, per_set), rows, strict=True):
            in_set = in_rows(found, ids)
            ground_truth[min(members.values())] = in_set
            for name, stamp in members.items():
                by_camera[name][stamp] = in_set
        said = {**details, "consistent_only": consistent_only}
        agreeing = f", joints {MIN_AGREEING_VIEWS}+ views agree on within {gate_px:.0f} px"
        truths.append(Truth(source + (agreeing if consistent_only else ""), cameras_by_name,
                            ground_truth, by_camera, complete=False, details=said))  # fmt: skip
    return truths[0], truths[1]


def _agreement(
    reference: TriangulatedReference, consistent: np.ndarray, gate_px: float, people: list[int]
) -> dict:
    """How far the detections disagree with the reference calibration, per frame, and what
    the consistent reference keeps of the joints and the frames (``people`` per frame)."""
    disagreement = reference.disagreement_px()
    per_frame = np.split(disagreement, np.cumsum(people)[:-1])
    frame_px = [float(np.nanmax(values)) if np.isfinite(values).any() else None
                for values in per_frame]  # fmt: skip
    limbs = consistent[:, list(LIMB_JOINTS)]
    kept = np.split(limbs.all(axis=1), np.cumsum(people)[:-1])
    return {
        "consistency_gate_px": gate_px,
        "consistency_min_views": MIN_AGREEING_VIEWS,
        "consistent_joints_fraction": float(consistent[reference.valid].mean())
        if reference.valid.any()
        else 0.0,
        "consistent_limb_frames": int(sum(bool(frame.any()) for frame in kept)),
        "disagreement_px_per_frame": frame_px,
    }
