"""``epipose eval``: a recorded pipeline output (or a predictions file) against ground truth.

From OUT.mcap it reads what ``epipose pipeline`` recorded: the monocular skeletons
``/<cam>/pose3d`` and the pseudo-labels ``/<cam>/pose3d_label`` (each in its camera's optical
frame, metres), the recovered extrinsics ``/epipose/extrinsics`` (camera 0's frame, scale from
the person's height) and, where the input bag had them, ``/epipose/ground_truth`` (world joints)
and ``/epipose/reference_extrinsics``. The truth can come from the input bag instead (``truth``).
Each skeleton or label is compared with the true person it lies nearest at the same stamp
(one true person per pose), brought into the same camera's frame by the reference
extrinsics; the recovered extrinsics are compared with the reference per camera pair and,
after one similarity, by camera position.

Without ground truth (real footage), a reference calibration (a mocap system's) serves instead
(``reference_calibration``): the recorded 2D detections ``/<cam>/pose2d`` of all cameras,
synchronised, matched into people and triangulated through it
(:mod:`epipose_core.evaluation.reference`), are the reference joints, and its cameras the
reference extrinsics. That reference is in the calibration's units (metres for a mocap
system) while labels and skeletons may have another scale, so PMPJPE and NMPJPE are what it
measures best.

The scoring is :mod:`epipose_core.evaluation`, the figures
:mod:`epipose_core.evaluation.plots`; this
module reads the bag, pairs poses with their truth and writes ``eval.json`` and the PNGs.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from epipose_core import strict_json
from epipose_core.cameras.calibration_files import calibration_units, load_calibration
from epipose_core.cameras.camera import Camera
from epipose_core.evaluation import (
    DEFAULT_PROTOCOLS,
    PROTOCOL_NAMES,
    IdentitySwitches,
    PoseSet,
    PssReference,
    SetEvaluation,
    check_protocols,
    evaluate_pose_set,
    fit_pss_reference,
    format_table,
    load_pss_reference,
    match_people,
    mean_pose_set,
    metrics,
    plots,
    pose_set_from_file,
    position_report,
    rotation_report,
    rows_by_identity,
)
from epipose_core.evaluation.reference import (
    DEFAULT_METHOD,
    match_reference_cameras,
    reference_people,
    threshold_for_images,
    triangulate_reference,
)
from epipose_core.geometry.rotations import apply_similarity
from epipose_core.people.sync import synchronise_recording
from epipose_core.skeleton import H36M_JOINTS

from .. import conversions
from ..bag import BagReader
from .make_bags import GROUND_TRUTH_TOPIC, REFERENCE_TF_TOPIC, REFERENCE_TOPIC
from .offline import read_rig

__all__ = [
    "EvaluationReport",
    "RecordedRun",
    "Truth",
    "evaluate_prediction_file",
    "evaluate_recording",
    "read_recorded_run",
    "truth_from_calibration",
]

EXTRINSICS_TOPIC = "/epipose/extrinsics"
TF_STATIC = "/tf_static"
MILLIMETRES_PER_METRE = 1000.0
# Labels are the same triangulated points in every camera's frame, stored as float32: a
# recovered camera pose that maps camera 0's labels further than this off is another camera.
_LABEL_CONSISTENCY_M = 0.01
_SKELETON_FRAMES = 3  # rows of the skeleton figures: the best, median and worst frame
# Detections of one frame, as the calibration node and `epipose calibrate` group them.
_SLOP_MS = 15.0


@dataclass
class RecordedRun:
    """What an ``epipose pipeline`` output holds, per camera in the pipeline's order.

    Attributes:
        path: the OUT bag.
        cameras: camera names, camera 0 first (the pipeline's order, see :func:`_camera_order`).
        intrinsics: {name: Camera with intrinsics only}.
        skeletons: {name: {stamp_ns: ((17, 3) metres, (17,) bool valid)}} of ``<cam>/pose3d``.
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
    skeletons: dict[str, dict[int, tuple[np.ndarray, np.ndarray]]]
    labels: dict[str, dict[int, tuple[np.ndarray, np.ndarray]]]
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


@dataclass
class EvaluationReport:
    """What ``epipose eval`` prints and writes."""

    text: str
    numbers: dict
    figures: list[Path]
    json_path: Path


def _people(message) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(P, 17, 3) joints (NaN where invalid), (P, 17) validity and (P,) person ids."""
    reading = conversions.read_pose3d(message)
    points, confidence = reading.points, reading.confidence
    if points.shape[0] == 0 or points.shape[1] != len(H36M_JOINTS):
        raise ValueError(f"a pose3d cloud holds {points.shape[:2]} joints, not (P, 17)")
    valid = (confidence > 0) & np.isfinite(points).all(axis=-1)
    return np.where(valid[..., None], points, np.nan), valid, reading.ids


def _matched(people: tuple, truth_world: np.ndarray, camera: Camera) -> list[tuple[int, int]]:
    """Pairs of a message's people and the true people at its stamp (``match_people`` in
    ``camera``'s frame)."""
    return match_people(people[0], camera.to_camera_frame(truth_world))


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
    names = [name[1 : -len("/camera_info")] for name in topics if name.endswith("/camera_info")]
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
    infos, named = {}, {}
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
    for poses in (run.extrinsics, run.reference):
        if poses is not None and len(poses) != len(cameras):
            raise ValueError(
                f"{path}: a PoseArray holds {len(poses)} cameras but the bag has "
                f"{len(cameras)} ({', '.join(cameras)})"
            )
    return run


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
    recording = {name: run.detections[name] for name in run.cameras}
    sets = synchronise_recording(recording, int(_SLOP_MS * 1e6), min_sources=2)
    found, crowded = [], 0
    for synced in sets:
        views = {run.cameras.index(name): item for name, (_, item) in synced.members.items()}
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
) -> Truth:
    """A reference from the recorded detections, triangulated through ``calibration``
    (``threshold_px`` None: scaled to the images, see ``threshold_for_images``).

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
    ground_truth, by_camera = {}, {name: {} for name in run.cameras}
    people, first = [], 0
    for _, found in sets:
        people.append(reference.world[first : first + len(found)])
        first += len(found)
    stamps = [min(members.values()) for members, _ in sets]
    for (members, _), world in zip(sets, rows_by_identity(people, stamps), strict=True):
        ground_truth[min(members.values())] = world
        for name, stamp in members.items():
            by_camera[name][stamp] = world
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
    }
    source = (
        f"the 2D detections in {run.path} (<cam>/pose2d) triangulated ({method}) through "
        f"{calibration} (units: {units})"
    )
    camera_by_name = {camera.name: camera for camera in cameras}
    return Truth(source, camera_by_name, ground_truth, by_camera, complete=False, details=details)


def _reference_lines(truth: Truth) -> list[str]:
    """What a triangulated reference is and how far it can be trusted, for the header."""
    details = truth.details
    if details.get("kind") != "triangulated detections":
        return []
    cameras = ", ".join(
        name if name == original else f"{name}={original}"
        for name, original in details["cameras"].items()
    )
    units = details["units"]
    wording = {"m": "metric", "baseline": "in camera 0-1 distances", "unknown": "of unknown scale"}
    scale = wording.get(units, f"in {units}")
    return [
        f"  reference: {details['people']} people in {details['frames']} frames, each seen by 2+ "
        f"cameras ({details['frames_with_several_people']} frames with several people, told "
        "apart through the reference calibration), "
        f"{100 * details['joints_triangulated_fraction']:.0f} % of joints triangulated, "
        f"{details['views_per_joint_mean']:.1f} views per joint, detections reprojected "
        f"within {details['reprojection_median_px']:.1f} px (median), "
        f"{details['reprojection_p95_px']:.1f} px (95 %)",
        f"  reference cameras matched by {details['matched_by']}: {cameras}",
        f"  the reference is {scale} (the calibration's scale); labels and monocular skeletons "
        "may have another, so read PMPJPE and NMPJPE",
    ]


def _check_extrinsics_order(run: RecordedRun) -> None:
    """Camera i of the recovered extrinsics must map camera 0's labels onto camera i's."""
    if run.extrinsics is None:
        return
    first = run.labels[run.cameras[0]]
    for index, name in enumerate(run.cameras[1:], start=1):
        # one set's labels go to every camera with the same people: compare the same person
        labels = run.labels[name]
        common = [s for s in labels if s in first and labels[s][2][0] == first[s][2][0]]
        if not common:
            continue
        R, t = run.extrinsics[index]
        mapped = np.stack([first[stamp][0][0] for stamp in common]) @ R.T + t
        labelled = np.stack([run.labels[name][stamp][0][0] for stamp in common])
        offset = float(np.nanmedian(np.linalg.norm(mapped - labelled, axis=-1)))
        if offset > _LABEL_CONSISTENCY_M:
            raise ValueError(
                f"{run.path}: recovered camera {index} does not map {run.cameras[0]}'s labels "
                f"onto {name}'s ({offset:.2f} m off): the camera order {run.cameras} is not the "
                "pipeline's; give the input bag with --truth BAG"
            )


def _pose_set(
    name: str,
    poses: dict[str, dict[int, tuple[np.ndarray, np.ndarray]]],
    truth: Truth,
    start_ns: int,
) -> tuple[PoseSet | None, int, int]:
    """The poses of ``poses`` that have ground truth at their stamp, with that truth in their
    camera's frame, in mm; how many had none (a person no true person matched counts too); and
    the identity switches (most in one camera): a true person matched by another id than the
    last time."""
    pred, gt, valid, sequence, times, without_truth = [], [], [], [], [], 0
    switches = 0
    for camera, by_stamp in poses.items():
        in_camera = IdentitySwitches()
        for stamp in sorted(by_stamp):
            people = truth.people_at(camera, stamp)
            if people is None:
                without_truth += len(by_stamp[stamp][0])
                continue
            pairs = _matched(by_stamp[stamp], people, truth.cameras[camera])
            without_truth += len(by_stamp[stamp][0]) - len(pairs)
            points, joints_valid, ids = by_stamp[stamp]
            for row, person in pairs:
                pred.append(points[row])
                valid.append(joints_valid[row])
                gt.append(truth.cameras[camera].to_camera_frame(people[person]))
                sequence.append(camera)
                times.append((stamp - start_ns) / 1e9)
                in_camera.add(person, int(ids[row]))
        switches = max(switches, in_camera.count)
    if not pred:
        return None, without_truth, switches
    gt = MILLIMETRES_PER_METRE * np.stack(gt)
    pose_set = PoseSet(
        name,
        MILLIMETRES_PER_METRE * np.stack(pred),
        gt,
        np.stack(valid),
        np.array(sequence),
        np.array(times),
        None if truth.complete else np.isfinite(gt).all(axis=-1),
    )
    return pose_set, without_truth, switches


def _extrinsics_numbers(run: RecordedRun, truth: Truth) -> tuple[dict, list[Camera], np.ndarray]:
    """Rotation errors per camera pair, and camera positions after one similarity.

    The similarity maps the recovered frame (camera 0's, scaled by the person's height) onto
    the world; it is fitted on every label joint against the true joint at its stamp.

    Returns:
        (numbers, the recovered cameras in the world, ((S, 17, 3) a few labels in the world,
        (S, 17, 3) their true joints)); no cameras and no skeletons when no label has truth.
    """
    estimated = [
        run.intrinsics[name].with_pose(R, t) for name, (R, t) in zip(run.cameras, run.extrinsics)
    ]
    reference = [truth.cameras[name] for name in run.cameras]
    numbers: dict = rotation_report(estimated, reference)
    source, target, stamps = [], [], []
    for camera in estimated:
        for stamp, people in run.labels[camera.name].items():
            truth_people = truth.people_at(camera.name, stamp)
            if truth_people is None:
                continue
            for row, person in _matched(people, truth_people, truth.cameras[camera.name]):
                # camera frame -> recovered world
                source.append((people[0][row] - camera.t) @ camera.R)
                target.append(truth_people[person])
                stamps.append(stamp)
    if not source:
        return numbers, [], None
    source, target = np.stack(source), np.stack(target)
    positions, aligned, (scale, rotation, translation) = position_report(
        estimated, reference, source, target
    )
    numbers.update(positions)
    # Every camera labels the same frames: draw three different instants, not one thrice.
    distinct, first = np.unique(stamps, return_index=True)
    chosen = first[np.linspace(0, len(distinct) - 1, min(3, len(distinct))).round().astype(int)]
    skeletons = apply_similarity(source[chosen], scale, rotation, translation)
    return numbers, aligned, (skeletons, target[chosen])


def _reference_for(
    sets: list[PoseSet], pss_files: list[str] | None, protocols: Sequence[str], kind: str
) -> PssReference | None:
    """The PSS centres: from the files, else fitted on the complete reference poses; None
    when the 17 joints (which the PSS compares) are not scored."""
    if "h36m17" not in protocols:
        if pss_files:
            raise ValueError("--pss scores the 17 joints: add h36m17 to --joints")
        return None
    if pss_files:
        return load_pss_reference(pss_files)
    # Each true pose once: labels and skeletons of one camera share their stamps' truth.
    unique: dict[tuple, np.ndarray] = {}
    for pose_set in sets:
        complete = pose_set.gt_valid.all(axis=1)
        for sequence, time_s, gt in zip(
            pose_set.sequence[complete], pose_set.time_s[complete], pose_set.gt[complete]
        ):
            unique.setdefault((str(sequence), float(time_s)), gt)
    poses = np.stack(list(unique.values())) if unique else np.zeros((0, len(H36M_JOINTS), 3))
    return fit_pss_reference(poses, kind=kind)


def _skeleton_rows(pose_set: PoseSet, evaluation: SetEvaluation):
    """The best, median and worst scored frames, each pair centred on its pelvis."""
    order = np.argsort(evaluation.per_pose_mpjpe_mm, kind="stable")
    spread = np.linspace(0, len(order) - 1, _SKELETON_FRAMES).round().astype(int)
    picks = {int(order[i]) for i in spread}
    kept = np.flatnonzero(evaluation.kept)
    pred, gt, titles = [], [], []
    for pick in sorted(picks, key=lambda p: evaluation.per_pose_mpjpe_mm[p]):
        index = kept[pick]
        pred.append(pose_set.pred[index] - pose_set.pred[index, 0])
        gt.append(pose_set.gt[index] - pose_set.gt[index, 0])
        titles.append(
            f"{pose_set.sequence[index]} t={pose_set.time_s[index]:.2f}\n"
            f"MPJPE {evaluation.per_pose_mpjpe_mm[pick]:.0f} mm"
        )
    return np.stack(pred), np.stack(gt), titles


def _figures(
    out_dir: Path,
    sets: list[PoseSet],
    evaluations: list[SetEvaluation],
    reference: PssReference | None,
    rig_figure: tuple | None,
    truth_kind: str,
) -> list[Path]:
    figures = [
        plots.plot_joint_errors(
            out_dir / "errors_per_joint.png",
            {
                "MPJPE (mm, pelvis-centred)": {e.name: e.per_joint_mpjpe_mm for e in evaluations},
                "PMPJPE (mm)": {e.name: e.per_joint_pmpjpe_mm for e in evaluations},
            },
            H36M_JOINTS,
        )
    ]
    series = {}
    for pose_set, evaluation in zip(sets, evaluations):
        sequences = pose_set.sequence[evaluation.kept]
        times = pose_set.time_s[evaluation.kept]
        for label in dict.fromkeys(sequences.tolist()):
            members = sequences == label
            series[f"{pose_set.name} {label}"] = (
                times[members],
                evaluation.per_pose_mpjpe_mm[members],
            )
    protocol = evaluations[0].numbers["per_sequence_protocol"]
    figures.append(
        plots.plot_errors_over_time(
            out_dir / "errors_over_time.png",
            series,
            f"MPJPE (mm, pelvis-centred, {PROTOCOL_NAMES[protocol]})",
        )
    )
    for pose_set, evaluation in zip(sets, evaluations):
        if pose_set.name == "mean pose":
            continue  # one pose drawn again and again says nothing
        pred, gt, titles = _skeleton_rows(pose_set, evaluation)
        figures.append(
            plots.plot_skeleton_views(
                out_dir / f"skeletons_{pose_set.name}.png",
                pred,
                gt,
                titles,
                f"{pose_set.name}: predicted (colour) vs {truth_kind} (grey), pelvis-centred, in "
                "the camera's frame",
            )
        )
    for k in reference.ks if reference else []:
        figures.append(
            plots.plot_pss_centres(
                out_dir / f"pss_centres_k{k}.png",
                reference.scores[k].centres,
                f"PSS cluster centres, k={k} (front view)",
            )
        )
    if rig_figure is not None:
        cameras, reference_cameras, skeletons, truth_skeletons = rig_figure
        figures.append(
            plots.plot_rig(
                out_dir / "extrinsics.png",
                cameras,
                skeletons,
                reference_cameras,
                truth_skeletons,
                "recovered cameras (green, aligned by one similarity) vs reference (grey)",
            )
        )
    return figures


def _finish(
    sets: list[PoseSet],
    notes: dict[str, str],
    pss_files: list[str] | None,
    out_dir: Path,
    header: list[str],
    settings: dict,
    extrinsics: tuple[dict, tuple | None] | None,
    started: float,
    protocols: Sequence[str],
    identity_switches: dict[str, int] | None = None,
) -> EvaluationReport:
    """Score the sets, draw, write eval.json and compose the printed text."""
    kind = "reference" if settings.get("reference") else "ground-truth"
    reference = _reference_for(sets, pss_files, protocols, kind)
    evaluations = [evaluate_pose_set(pose_set, reference, protocols) for pose_set in sets]
    lines = header + [format_table(evaluations, reference)]
    numbers = {"settings": settings, "sets": {}}
    for pose_set, evaluation in zip(sets, evaluations):
        numbers["sets"][pose_set.name] = {
            "note": notes.get(pose_set.name, ""),
            **evaluation.numbers,
            **(
                {}
                if identity_switches is None or pose_set.name not in identity_switches
                else {"identity_switches": identity_switches[pose_set.name]}
            ),  # fmt: skip
            "per_pose": {
                "sequence": pose_set.sequence[evaluation.kept].tolist(),
                "time_s": pose_set.time_s[evaluation.kept].tolist(),
                "mpjpe_mm": evaluation.per_pose_mpjpe_mm.tolist(),
            },
        }
    numbers["settings"]["pss"] = (
        {"description": reference.description, **reference.settings}
        if reference
        else {"description": "none: the 17 joints are not scored"}
    )
    rig_figure = None
    if extrinsics is not None:
        report, rig_figure = extrinsics
        numbers["extrinsics"] = report
        lines.append(
            f"  extrinsics vs reference: rotation error per camera pair median "
            f"{report['median_deg']:.2f} deg, max {report['max_deg']:.2f} deg over "
            f"{len(report['pairs'])} pairs"
        )
        if "position_error_mean_m" in report:
            lines.append(
                f"  camera positions after one similarity (scale x{report['similarity_scale']:.3f}"
                f" to the world): mean {100 * report['position_error_mean_m']:.1f} cm, max "
                f"{100 * report['position_error_max_m']:.1f} cm"
            )
    out_dir.mkdir(parents=True, exist_ok=True)
    truth_kind = "reference" if kind == "reference" else "true"
    figures = _figures(out_dir, sets, evaluations, reference, rig_figure, truth_kind)
    numbers["figures"] = [figure.name for figure in figures]
    numbers["seconds"] = time.perf_counter() - started
    json_path = out_dir / "eval.json"
    json_path.write_text(strict_json.dumps(numbers, indent=2))
    lines.append(
        f"wrote {json_path} and {len(figures)} figures in {out_dir} ({numbers['seconds']:.1f} s)"
    )
    return EvaluationReport("\n".join(lines), numbers, figures, json_path)


def _settings(protocols: Sequence[str], **extra) -> dict:
    return {
        "units": "mm",
        "root_joint": H36M_JOINTS[0],
        "protocols": {
            name: [H36M_JOINTS[joint] for joint in metrics.PROTOCOLS[name]] for name in protocols
        },
        "pck_threshold_mm": metrics.PCK_THRESHOLD_MM,
        "auc_thresholds_mm": list(metrics.AUC_THRESHOLDS_MM),
        **extra,
    }


def evaluate_recording(
    out: str | Path,
    out_dir: str | Path | None = None,
    truth_bag: str | Path | None = None,
    pss_files: list[str] | None = None,
    camera: str | None = None,
    reference_calibration: str | Path | None = None,
    protocols: Sequence[str] = DEFAULT_PROTOCOLS,
    require_skeletons: bool = True,
) -> EvaluationReport:
    """Evaluate a pipeline output: monocular skeletons, labels and extrinsics vs the truth.

    Args:
        out: the OUT.mcap ``epipose pipeline`` wrote.
        out_dir: where eval.json and the PNGs go (default: OUT's name + '_eval' beside it).
        truth_bag: the input bag, for its ground truth (default: what OUT recorded of it).
        pss_files: PSS centre files (``epipose pss fit``); None fits them on the truth.
        camera: evaluate only this camera's skeletons and labels.
        reference_calibration: a calibration of the rig (any format ``load_calibration``
            reads) to score against instead of ground truth: OUT's 2D detections triangulated
            through it (:func:`truth_from_calibration`), its cameras the reference extrinsics.
        protocols: the joint protocols scored (``metrics.PROTOCOLS`` names); mPSS needs
            'h36m17'.
        require_skeletons: an OUT without monocular skeletons is an error (False: the labels
            and extrinsics alone are scored, as ``epipose pipeline --no-learn`` records them).
    """
    started = time.perf_counter()
    protocols = check_protocols(protocols)
    out = Path(out)
    if truth_bag and reference_calibration:
        raise ValueError("--truth and --reference-calibration are two references: give one")
    run = read_recorded_run(out, with_detections=reference_calibration is not None)
    if camera is not None and camera not in run.cameras:
        raise ValueError(f"--camera {camera} is not in {out}; it has {', '.join(run.cameras)}")
    with_skeletons = [name for name in run.cameras if run.skeletons[name]]
    if not with_skeletons and require_skeletons:
        raise ValueError(
            f"no monocular skeletons (/<cam>/pose3d) in {out}: run epipose pipeline without "
            "--no-learn, and check that its training ran"
        )
    chosen = [camera] if camera else run.cameras
    if camera and camera not in with_skeletons:
        raise ValueError(
            f"no monocular skeletons of {camera} in {out}; it has them for "
            f"{', '.join(with_skeletons)}"
        )
    if reference_calibration is not None:
        truth = truth_from_calibration(run, reference_calibration)
    else:
        truth = truth_from_bag(truth_bag, run) if truth_bag else truth_from_run(run)
    if truth is None:
        raise ValueError(
            f"no ground truth in {out} ({GROUND_TRUTH_TOPIC} and {REFERENCE_TOPIC}) and no "
            "--truth BAG: give the input bag, if it has ground truth, with --truth, or a "
            "calibration of the rig (a mocap system's) with --reference-calibration"
        )
    _check_extrinsics_order(run)
    start_ns = min(truth.ground_truth)
    lacking = "truth" if truth.complete else "a reference"
    sets, header_parts, notes, switches = [], [], {}, {}
    for name, source in (("monocular", run.skeletons), ("labels", run.labels)):
        selected = {c: source[c] for c in chosen if source[c]}
        if not selected and name == "monocular" and not require_skeletons:
            header_parts.append("monocular: none recorded")
            continue
        pose_set, without_truth, switches[name] = _pose_set(name, selected, truth, start_ns)
        total = sum(len(people[0]) for poses in selected.values() for people in poses.values())
        if pose_set is None:
            if name == "monocular":
                raise ValueError(
                    f"none of the {total} monocular skeletons in {out} has {lacking} at its "
                    f"stamp in {truth.source}: is it the bag the pipeline ran on?"
                )
            header_parts.append(f"{name}: none with {lacking}")
            continue
        notes[name] = (
            f"{total} poses from {', '.join(selected)}, {without_truth} without {lacking}, "
            f"{switches[name]} identity switches"
        )
        header_parts.append(f"{name}: {notes[name]}")
        sets.append(pose_set)
        if name == "monocular":  # the baseline a model must beat: the references' mean pose
            sets.append(mean_pose_set(pose_set))
            notes["mean pose"] = "the oracle: the monocular references' own mean pose"
    header = [f"epipose eval: {out} against {truth.source}", *_reference_lines(truth)]
    header += [f"  {part}" for part in header_parts]
    extrinsics = None
    if run.extrinsics is not None and all(name in run.intrinsics for name in run.cameras):
        report, aligned, skeletons = _extrinsics_numbers(run, truth)
        rig_figure = None
        if aligned:
            reference_cameras = [truth.cameras[name] for name in run.cameras]
            rig_figure = (aligned, reference_cameras, *skeletons)
        extrinsics = (report, rig_figure)
    else:
        header.append("  extrinsics: none recorded in OUT (no calibration?)")
    settings = _settings(
        protocols, out=str(out), truth=truth.source, cameras=run.cameras, camera=camera,
        person="every person of each message, matched to the true people at its stamp",
        reference=truth.details or None,
    )  # fmt: skip
    return _finish(sets, notes, pss_files, Path(out_dir or out.with_name(f"{out.stem}_eval")),
                   header, settings, extrinsics, started, protocols, switches)  # fmt: skip


def evaluate_prediction_file(
    path: str | Path,
    out_dir: str | Path | None = None,
    units: str | None = None,
    pss_files: list[str] | None = None,
    protocols: Sequence[str] = DEFAULT_PROTOCOLS,
) -> EvaluationReport:
    """Evaluate cached predictions (see :func:`epipose_core.evaluation.pose_set_from_file`)."""
    started = time.perf_counter()
    protocols = check_protocols(protocols)
    path = Path(path)
    pose_set = pose_set_from_file(path, units)
    sequences = len(set(pose_set.sequence.tolist()))
    header = [
        f"epipose eval: {path} ({len(pose_set)} poses, {sequences} sequence(s); "
        "per-sequence values in eval.json)"
    ]
    settings = _settings(protocols, predictions=str(path))
    return _finish([pose_set], {}, pss_files, Path(out_dir or path.with_name(f"{path.stem}_eval")),
                   header, settings, None, started, protocols)  # fmt: skip
