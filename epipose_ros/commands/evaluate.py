"""``epipose eval``: a recorded pipeline output (or a predictions file) against ground truth.

It reads what ``epipose pipeline`` recorded and the truth to score it against
(:mod:`.recorded_run`). Each skeleton or label is compared with the true person it lies nearest
at the same stamp (one true person per pose), brought into the same camera's frame by the
reference extrinsics; the recovered extrinsics are compared with the reference per camera pair
and, after one similarity, by camera position.

Without ground truth (real footage), a reference calibration (a mocap system's) serves instead
(``reference_calibration``): the recorded 2D detections ``/<cam>/pose2d`` of all cameras,
synchronised, matched into people and triangulated through it
(:mod:`epipose_core.evaluation.reference`), are the reference joints, and its cameras the
reference extrinsics. That reference is in the calibration's units (metres for a mocap
system) while labels and skeletons may have another scale, so PMPJPE and NMPJPE are what it
measures best.

The scoring is :mod:`epipose_core.evaluation`, the figures :mod:`epipose_core.evaluation.plots`;
this module pairs poses with their truth and writes ``eval.json`` and the PNGs.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from epipose_core import strict_json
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
)
from epipose_core.geometry.rotations import apply_similarity
from epipose_core.skeleton import H36M_JOINTS

from .make_bags import GROUND_TRUTH_TOPIC, REFERENCE_TOPIC
from .recorded_run import (
    RecordedRun,
    Truth,
    read_recorded_run,
    reference_truths,
    truth_from_bag,
    truth_from_run,
)

__all__ = ["CONSISTENT_MARK", "EvaluationReport", "evaluate_prediction_file", "evaluate_recording"]

# The rows scored against the consistent reference (reference_truths' second).
CONSISTENT_MARK = "*"

MILLIMETRES_PER_METRE = 1000.0
# Labels are the same triangulated points in every camera's frame, stored as float32: a
# recovered camera pose that maps camera 0's labels further than this off is another camera.
_LABEL_CONSISTENCY_M = 0.01
_SKELETON_FRAMES = 3  # rows of the skeleton figures: the best, median and worst frame


@dataclass
class EvaluationReport:
    """What ``epipose eval`` prints and writes."""

    text: str
    numbers: dict
    figures: list[Path]
    json_path: Path


def _matched(people: tuple, truth_world: np.ndarray, camera: Camera) -> list[tuple[int, int]]:
    """Pairs of a message's people and the true people at its stamp (``match_people`` in
    ``camera``'s frame)."""
    return match_people(people[0], camera.to_camera_frame(truth_world))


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
    poses: dict[str, dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]],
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
    gt_mm = MILLIMETRES_PER_METRE * np.stack(gt)
    pose_set = PoseSet(
        name,
        MILLIMETRES_PER_METRE * np.stack(pred),
        gt_mm,
        np.stack(valid),
        np.array(sequence),
        np.array(times),
        None if truth.complete else np.isfinite(gt_mm).all(axis=-1),
    )
    return pose_set, without_truth, switches


def _extrinsics_numbers(
    run: RecordedRun, truth: Truth
) -> tuple[dict[str, Any], list[Camera], tuple[np.ndarray, np.ndarray] | None]:
    """Rotation errors per camera pair, and camera positions after one similarity.

    The similarity maps the recovered frame (camera 0's, scaled by the person's height) onto
    the world; it is fitted on every label joint against the true joint at its stamp.

    Returns:
        (numbers, the recovered cameras in the world, ((S, 17, 3) a few labels in the world,
        (S, 17, 3) their true joints)); no cameras and no skeletons when no label has truth.
    """
    assert run.extrinsics is not None  # the caller scores only a run that recovered them
    estimated = [
        run.intrinsics[name].with_pose(R, t) for name, (R, t) in zip(run.cameras, run.extrinsics)
    ]
    reference = [truth.cameras[name] for name in run.cameras]
    numbers: dict[str, Any] = rotation_report(estimated, reference)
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
    source_points, target_points = np.stack(source), np.stack(target)
    positions, aligned, (scale, rotation, translation) = position_report(
        estimated, reference, source_points, target_points
    )
    numbers.update(positions)
    # Every camera labels the same frames: draw three different instants, not one thrice.
    distinct, first = np.unique(stamps, return_index=True)
    chosen = first[np.linspace(0, len(distinct) - 1, min(3, len(distinct))).round().astype(int)]
    skeletons = apply_similarity(source_points[chosen], scale, rotation, translation)
    return numbers, aligned, (skeletons, target_points[chosen])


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
        assert pose_set.gt_valid is not None  # PoseSet fills in an all-true mask for None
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
        if pose_set.name.startswith("mean pose"):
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
    if reference is not None:
        for k in reference.ks:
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
    numbers: dict[str, Any] = {"settings": settings, "sets": {}}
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
            through it (:func:`.recorded_run.reference_truths`), its cameras the reference
            extrinsics.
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
    truth: Truth | None
    consistent: Truth | None = None
    if reference_calibration is not None:
        truth, consistent = reference_truths(run, reference_calibration)
    else:
        truth = truth_from_bag(truth_bag, run) if truth_bag else truth_from_run(run)
    if truth is None:
        raise ValueError(
            f"no ground truth in {out} ({GROUND_TRUTH_TOPIC} and {REFERENCE_TOPIC}) and no "
            "--truth BAG: give the input bag, if it has ground truth, with --truth, or a "
            "calibration of the rig (a mocap system's) with --reference-calibration"
        )
    _check_extrinsics_order(run)
    sets, header_parts, notes, switches = _scored_sets(run, chosen, truth, require_skeletons)
    header = [f"epipose eval: {out} against {truth.source}", *_reference_lines(truth)]
    header += [f"  {part}" for part in header_parts]
    if consistent is not None:
        # the same sets against the joints the detections do not contradict themselves on
        more = _scored_sets(run, chosen, consistent, False, CONSISTENT_MARK)
        sets += more[0]
        notes.update(more[2])
        switches.update(more[3])
        header += _consistent_lines(consistent, more[1])
    extrinsics = None
    if run.extrinsics is not None and all(name in run.intrinsics for name in run.cameras):
        report, aligned, skeletons = _extrinsics_numbers(run, truth)
        rig_figure = None
        if skeletons is not None:  # None (and no cameras) when no label has truth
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


def _scored_sets(
    run: RecordedRun, chosen: list[str], truth: Truth, require_skeletons: bool, mark: str = ""
) -> tuple[list[PoseSet], list[str], dict[str, str], dict[str, int]]:
    """The monocular skeletons, their oracle mean pose and the labels of ``chosen`` cameras
    paired with ``truth``, each set's name followed by ``mark``; with the header's lines, the
    notes and the identity switches by set name."""
    start_ns = min(truth.ground_truth)
    lacking = "truth" if truth.complete else "a reference"
    sets, header_parts, notes, switches = [], [], {}, {}
    for name, source in (("monocular", run.skeletons), ("labels", run.labels)):
        selected = {c: source[c] for c in chosen if source[c]}
        marked = name + mark
        if not selected and name == "monocular" and not require_skeletons:
            header_parts.append(f"{marked}: none recorded")
            continue
        pose_set, without_truth, switches[marked] = _pose_set(marked, selected, truth, start_ns)
        total = sum(len(people[0]) for poses in selected.values() for people in poses.values())
        if pose_set is None:
            if name == "monocular" and require_skeletons:
                raise ValueError(
                    f"none of the {total} monocular skeletons in {run.path} has {lacking} at "
                    f"its stamp in {truth.source}: is it the bag the pipeline ran on?"
                )
            header_parts.append(f"{marked}: none with {lacking}")
            continue
        notes[marked] = (
            f"{total} poses from {', '.join(selected)}, {without_truth} without {lacking}, "
            f"{switches[marked]} identity switches"
        )
        header_parts.append(f"{marked}: {notes[marked]}")
        sets.append(pose_set)
        if name == "monocular":  # the baseline a model must beat: the references' mean pose
            sets.append(mean_pose_set(pose_set, name="mean pose" + mark))
            notes["mean pose" + mark] = "the oracle: the monocular references' own mean pose"
    return sets, header_parts, notes, switches


def _consistent_lines(truth: Truth, parts: list[str]) -> list[str]:
    """What the consistent reference keeps, for the header."""
    details = truth.details
    frame_px = [px for px in details["disagreement_px_per_frame"] if px is not None]
    median, worst = (np.median(frame_px), max(frame_px)) if frame_px else (np.nan, np.nan)
    gate = details["consistency_gate_px"]
    return [
        "  the reference triangulates robustly: it keeps the views that agree, as the labels "
        "did, so where the detector contradicts itself it shares the labels' choice",
        f"  detections against the reference calibration, per frame: {median:.1f} px (median "
        f"frame), {worst:.1f} px (worst frame; eval.json has every frame)",
        f"  rows marked {CONSISTENT_MARK}: only the joints {details['consistency_min_views']}+ "
        f"views agree on within {gate:.0f} px "
        f"({100 * details['consistent_joints_fraction']:.0f} % of the joints; "
        f"{details['consistent_limb_frames']} of {len(frame_px)} frames with every limb joint "
        "of someone)",
        *[f"  {part}" for part in parts],
    ]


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
