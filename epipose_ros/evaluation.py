"""``epipose eval``: a recorded pipeline output (or a predictions file) against ground truth.

From OUT.mcap it reads what ``epipose pipeline`` recorded: the monocular skeletons
``/<cam>/pose3d`` and the pseudo-labels ``/<cam>/pose3d_label`` (each in its camera's optical
frame, metres), the recovered extrinsics ``/epipose/extrinsics`` (camera 0's frame, scale from
the person's height) and, where the input bag had them, ``/epipose/ground_truth`` (world joints)
and ``/epipose/reference_extrinsics``. The truth can come from the input bag instead (``truth``).
Each skeleton or label is compared with the first true person at the same stamp, brought into
the same camera's frame by the reference extrinsics; the recovered extrinsics are compared with
the reference per camera pair and, after one similarity, by camera position.

The scoring is :mod:`epipose_core.evaluation`, the figures :mod:`epipose_core.plots`; this
module reads the bag, pairs poses with their truth and writes ``eval.json`` and the PNGs.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from epipose_core import metrics, plots
from epipose_core.camera import Camera
from epipose_core.evaluation import (
    PoseSet,
    PssReference,
    SetEvaluation,
    evaluate_pose_set,
    fit_pss_reference,
    format_table,
    load_pss_reference,
    pose_set_from_file,
)
from epipose_core.geometry import similarity_transform
from epipose_core.geometry.rotations import apply_similarity
from epipose_core.skeleton import H36M_JOINTS

from . import conversions
from .bag import BagReader
from .offline import read_rig, rotation_report
from .recordings import GROUND_TRUTH_TOPIC, REFERENCE_TOPIC

__all__ = [
    "EvaluationReport",
    "RecordedRun",
    "Truth",
    "evaluate_prediction_file",
    "evaluate_recording",
    "read_recorded_run",
]

EXTRINSICS_TOPIC = "/epipose/extrinsics"
MILLIMETRES_PER_METRE = 1000.0
# Labels are the same triangulated points in every camera's frame, stored as float32: a
# recovered camera pose that maps camera 0's labels further than this off is another camera.
_LABEL_CONSISTENCY_M = 0.01
_SKELETON_FRAMES = 3  # rows of the skeleton figures: the best, median and worst frame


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
    """

    path: Path
    cameras: list[str]
    intrinsics: dict[str, Camera]
    skeletons: dict[str, dict[int, tuple[np.ndarray, np.ndarray]]]
    labels: dict[str, dict[int, tuple[np.ndarray, np.ndarray]]]
    extrinsics: list[tuple[np.ndarray, np.ndarray]] | None = None
    ground_truth: dict[int, np.ndarray] = field(default_factory=dict)
    reference: list[tuple[np.ndarray, np.ndarray]] | None = None


@dataclass(frozen=True)
class Truth:
    """Reference cameras (posed, in the world frame) and true world joints by stamp."""

    source: str
    cameras: dict[str, Camera]
    ground_truth: dict[int, np.ndarray]


@dataclass
class EvaluationReport:
    """What ``epipose eval`` prints and writes."""

    text: str
    numbers: dict
    figures: list[Path]
    json_path: Path


def _first_person(message) -> tuple[np.ndarray, np.ndarray]:
    points, confidence = conversions.cloud_to_pose3d(message)
    if points.shape[0] == 0 or points.shape[1] != len(H36M_JOINTS):
        raise ValueError(f"a pose3d cloud holds {points.shape[:2]} joints, not (P, 17)")
    valid = (confidence[0] > 0) & np.isfinite(points[0]).all(axis=-1)
    return np.where(valid[:, None], points[0], np.nan), valid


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


def read_recorded_run(path: str | Path) -> RecordedRun:
    """Read a pipeline output's skeletons, labels, extrinsics, ground truth and cameras."""
    path = Path(path)
    reader = BagReader(path)
    topics = {topic.name: topic for topic in reader.topics()}
    names = [name[1 : -len("/camera_info")] for name in topics if name.endswith("/camera_info")]
    if not names:
        raise ValueError(
            f"{path} has no <cam>/camera_info topics: it is not an epipose pipeline output"
        )
    cameras = _camera_order(path, names)
    wanted = {GROUND_TRUTH_TOPIC, REFERENCE_TOPIC, EXTRINSICS_TOPIC}
    for name in cameras:
        wanted |= {f"/{name}/camera_info", f"/{name}/pose3d", f"/{name}/pose3d_label"}
    run = RecordedRun(path, cameras, {}, {name: {} for name in cameras},
                      {name: {} for name in cameras})  # fmt: skip
    infos = {}
    for item in reader.messages(topics=[topic for topic in wanted if topic in topics]):
        message = item.message
        if item.topic == GROUND_TRUTH_TOPIC:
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
            target = run.skeletons if kind == "pose3d" else run.labels
            target[camera][stamp] = _first_person(message)
    run.intrinsics = {
        name: conversions.camera_info_to_camera(info, name) for name, info in infos.items()
    }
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


def _check_extrinsics_order(run: RecordedRun) -> None:
    """Camera i of the recovered extrinsics must map camera 0's labels onto camera i's."""
    if run.extrinsics is None:
        return
    first = run.labels[run.cameras[0]]
    for index, name in enumerate(run.cameras[1:], start=1):
        common = [stamp for stamp in run.labels[name] if stamp in first]
        if not common:
            continue
        R, t = run.extrinsics[index]
        mapped = np.stack([first[stamp][0] for stamp in common]) @ R.T + t
        labelled = np.stack([run.labels[name][stamp][0] for stamp in common])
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
) -> tuple[PoseSet | None, int]:
    """The poses of ``poses`` that have ground truth at their stamp, with that truth in their
    camera's frame, in mm; and how many had none."""
    pred, gt, valid, sequence, times, without_truth = [], [], [], [], [], 0
    for camera, by_stamp in poses.items():
        for stamp in sorted(by_stamp):
            if stamp not in truth.ground_truth:
                without_truth += 1
                continue
            points, joints_valid = by_stamp[stamp]
            pred.append(points)
            valid.append(joints_valid)
            gt.append(truth.cameras[camera].to_camera_frame(truth.ground_truth[stamp][0]))
            sequence.append(camera)
            times.append((stamp - start_ns) / 1e9)
    if not pred:
        return None, without_truth
    pose_set = PoseSet(
        name,
        MILLIMETRES_PER_METRE * np.stack(pred),
        MILLIMETRES_PER_METRE * np.stack(gt),
        np.stack(valid),
        np.array(sequence),
        np.array(times),
    )
    return pose_set, without_truth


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
        for stamp, (points, _) in run.labels[camera.name].items():
            if stamp in truth.ground_truth:
                source.append((points - camera.t) @ camera.R)  # camera frame -> recovered world
                target.append(truth.ground_truth[stamp][0])
                stamps.append(stamp)
    if not source:
        return numbers, [], None
    source, target = np.stack(source), np.stack(target)
    scale, rotation, translation = similarity_transform(source, target)
    aligned = [camera.transformed(scale, rotation, translation) for camera in estimated]
    position_errors = {
        camera.name: float(np.linalg.norm(camera.center - true.center))
        for camera, true in zip(aligned, reference)
    }
    numbers.update(
        position_error_m=position_errors,
        position_error_mean_m=float(np.mean(list(position_errors.values()))),
        position_error_max_m=float(np.max(list(position_errors.values()))),
        similarity_scale=scale,
        similarity_poses=len(source),
    )
    # Every camera labels the same frames: draw three different instants, not one thrice.
    distinct, first = np.unique(stamps, return_index=True)
    chosen = first[np.linspace(0, len(distinct) - 1, min(3, len(distinct))).round().astype(int)]
    skeletons = apply_similarity(source[chosen], scale, rotation, translation)
    return numbers, aligned, (skeletons, target[chosen])


def _reference_for(sets: list[PoseSet], pss_files: list[str] | None) -> PssReference | None:
    if pss_files:
        return load_pss_reference(pss_files)
    # Each true pose once: labels and skeletons of one camera share their stamps' truth.
    unique: dict[tuple, np.ndarray] = {}
    for pose_set in sets:
        for sequence, time_s, gt in zip(pose_set.sequence, pose_set.time_s, pose_set.gt):
            unique.setdefault((str(sequence), float(time_s)), gt)
    return fit_pss_reference(np.stack(list(unique.values())))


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
    figures.append(
        plots.plot_errors_over_time(
            out_dir / "errors_over_time.png", series, "MPJPE (mm, pelvis-centred, 17 joints)"
        )
    )
    for pose_set, evaluation in zip(sets, evaluations):
        pred, gt, titles = _skeleton_rows(pose_set, evaluation)
        figures.append(
            plots.plot_skeleton_views(
                out_dir / f"skeletons_{pose_set.name}.png",
                pred,
                gt,
                titles,
                f"{pose_set.name}: predicted (colour) vs true (grey), pelvis-centred, in the "
                "camera's frame",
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


def _json_ready(value):
    if isinstance(value, dict):
        return {str(key): _json_ready(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_json_ready(item) for item in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def _finish(
    sets: list[PoseSet],
    notes: dict[str, str],
    pss_files: list[str] | None,
    out_dir: Path,
    header: list[str],
    settings: dict,
    extrinsics: tuple[dict, tuple | None] | None,
    started: float,
) -> EvaluationReport:
    """Score the sets, draw, write eval.json and compose the printed text."""
    reference = _reference_for(sets, pss_files)
    evaluations = [evaluate_pose_set(pose_set, reference) for pose_set in sets]
    lines = header + [format_table(evaluations, reference)]
    numbers = {"settings": settings, "sets": {}}
    for pose_set, evaluation in zip(sets, evaluations):
        numbers["sets"][pose_set.name] = {
            "note": notes.get(pose_set.name, ""),
            **evaluation.numbers,
            "per_pose": {
                "sequence": pose_set.sequence[evaluation.kept].tolist(),
                "time_s": pose_set.time_s[evaluation.kept].tolist(),
                "mpjpe_mm": evaluation.per_pose_mpjpe_mm.tolist(),
            },
        }
    numbers["settings"]["pss"] = {"description": reference.description, **reference.settings}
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
    figures = _figures(out_dir, sets, evaluations, reference, rig_figure)
    numbers["figures"] = [figure.name for figure in figures]
    numbers["seconds"] = time.perf_counter() - started
    json_path = out_dir / "eval.json"
    json_path.write_text(json.dumps(_json_ready(numbers), indent=2))
    lines.append(
        f"wrote {json_path} and {len(figures)} figures in {out_dir} ({numbers['seconds']:.1f} s)"
    )
    return EvaluationReport("\n".join(lines), numbers, figures, json_path)


def _settings(**extra) -> dict:
    return {
        "units": "mm",
        "root_joint": H36M_JOINTS[0],
        "protocols": {
            name: [H36M_JOINTS[joint] for joint in joints]
            for name, joints in metrics.PROTOCOLS.items()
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
) -> EvaluationReport:
    """Evaluate a pipeline output: monocular skeletons, labels and extrinsics vs the truth.

    Args:
        out: the OUT.mcap ``epipose pipeline`` wrote.
        out_dir: where eval.json and the PNGs go (default: OUT's name + '_eval' beside it).
        truth_bag: the input bag, for its ground truth (default: what OUT recorded of it).
        pss_files: PSS centre files (``epipose pss fit``); None fits them on the truth.
        camera: evaluate only this camera's skeletons and labels.
    """
    started = time.perf_counter()
    out = Path(out)
    run = read_recorded_run(out)
    if camera is not None and camera not in run.cameras:
        raise ValueError(f"--camera {camera} is not in {out}; it has {', '.join(run.cameras)}")
    with_skeletons = [name for name in run.cameras if run.skeletons[name]]
    if not with_skeletons:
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
    truth = truth_from_bag(truth_bag, run) if truth_bag else truth_from_run(run)
    if truth is None:
        raise ValueError(
            f"no ground truth in {out} ({GROUND_TRUTH_TOPIC} and {REFERENCE_TOPIC}) and no "
            "--truth BAG: give the input bag, if it has ground truth, with --truth"
        )
    _check_extrinsics_order(run)
    start_ns = min(truth.ground_truth)
    sets, header_parts, notes = [], [], {}
    for name, source in (("monocular", run.skeletons), ("labels", run.labels)):
        selected = {c: source[c] for c in chosen if source[c]}
        pose_set, without_truth = _pose_set(name, selected, truth, start_ns)
        total = sum(len(poses) for poses in selected.values())
        if pose_set is None:
            if name == "monocular":
                raise ValueError(
                    f"none of the {total} monocular skeletons in {out} has ground truth at its "
                    f"stamp in {truth.source}: is it the bag the pipeline ran on?"
                )
            header_parts.append(f"{name}: none with ground truth")
            continue
        notes[name] = f"{total} poses from {', '.join(selected)}, {without_truth} without truth"
        header_parts.append(f"{name}: {notes[name]}")
        sets.append(pose_set)
    header = [f"epipose eval: {out} against {truth.source}"]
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
        out=str(out), truth=truth.source, cameras=run.cameras, camera=camera,
        person="the first person of each message",
    )  # fmt: skip
    return _finish(sets, notes, pss_files, Path(out_dir or out.with_name(f"{out.stem}_eval")),
                   header, settings, extrinsics, started)  # fmt: skip


def evaluate_prediction_file(
    path: str | Path,
    out_dir: str | Path | None = None,
    units: str | None = None,
    pss_files: list[str] | None = None,
) -> EvaluationReport:
    """Evaluate cached predictions (see :func:`epipose_core.evaluation.pose_set_from_file`)."""
    started = time.perf_counter()
    path = Path(path)
    pose_set = pose_set_from_file(path, units)
    sequences = len(set(pose_set.sequence.tolist()))
    header = [
        f"epipose eval: {path} ({len(pose_set)} poses, {sequences} sequence(s); "
        "per-sequence values in eval.json)"
    ]
    settings = _settings(predictions=str(path))
    return _finish([pose_set], {}, pss_files, Path(out_dir or path.with_name(f"{path.stem}_eval")),
                   header, settings, None, started)  # fmt: skip
