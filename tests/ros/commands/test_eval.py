"""`epipose eval` and `epipose pss` through the console script, on a real pipeline output.

The pipeline runs once on the committed tiny bag with a small model; the evaluation's numbers
are checked against epipose_core.evaluation.metrics applied to arrays read back here with the mcap
library (not the project's bag reader), and every bad input must end in one line, no traceback.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import SMALL_TRAINER_PARAMS
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from repo_paths import TINY
from scipy.spatial.transform import Rotation

from epipose_core import strict_json
from epipose_core.cameras.calibration_files import load_calibration, write_epipose_json
from epipose_core.evaluation import metrics
from epipose_core.evaluation.pss import PoseStructureScore
from epipose_ros.bag import BagReader, BagWriter
from epipose_ros.commands.pipeline_report import PipelineSummary
from epipose_ros.commands.recorded_run import read_recorded_run, truth_from_run

EPIPOSE = Path(sys.executable).parent / "epipose"
SETS = ("monocular", "labels")
FIGURES = (
    "errors_per_joint.png",
    "errors_over_time.png",
    "skeletons_monocular.png",
    "skeletons_labels.png",
    "extrinsics.png",
)


def _run(*arguments: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(EPIPOSE), *map(str, arguments)],
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, "MPLBACKEND": "Agg"},
    )


@pytest.fixture(scope="module")
def pipeline_out(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("eval_pipeline")
    params = folder / "params.yaml"
    params.write_text(SMALL_TRAINER_PARAMS)
    out = folder / "out.mcap"
    completed = _run(
        "pipeline", TINY, "--out", out, "--params", params, "--train-steps", "2", timeout=240
    )
    assert completed.returncode == 0, completed.stderr[-2000:]
    return out


@pytest.fixture(scope="module")
def evaluated(pipeline_out, tmp_path_factory) -> tuple[subprocess.CompletedProcess, Path]:
    folder = tmp_path_factory.mktemp("eval")
    completed = _run("eval", pipeline_out, "--out", folder)
    assert completed.returncode == 0, completed.stderr
    return completed, folder


# --- an independent reading of the pipeline output ------------------------------------------


def _cloud(message) -> np.ndarray:
    """(P, 17, 4) x, y, z, confidence of a pose3d PointCloud2 (float32 fields, in order)."""
    names = [field.name for field in message.fields]
    assert names[:3] == ["x", "y", "z"] and message.point_step == 4 * len(names)
    values = np.frombuffer(bytes(message.data), "<f4").reshape(message.height, message.width, -1)
    if "confidence" not in names:
        values = np.concatenate([values, np.ones(values.shape[:2] + (1,), "f4")], axis=-1)
    return values.astype(float)


def _world_to_camera(pose) -> tuple[np.ndarray, np.ndarray]:
    orientation = pose.orientation
    camera_to_world = Rotation.from_quat(
        [orientation.x, orientation.y, orientation.z, orientation.w]
    ).as_matrix()
    position = np.array([pose.position.x, pose.position.y, pose.position.z])
    return camera_to_world.T, -camera_to_world.T @ position


def _read_back(out: Path) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """{set: (pred mm, gt mm in the camera's frame, valid)} with the mcap library alone."""
    cameras = json.loads(out.with_suffix(".summary.json").read_text())["cameras"]
    truth, reference, found = {}, None, {name: {} for name in SETS}
    with open(out, "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for _, channel, _, message in reader.iter_decoded_messages():
            topic = channel.topic
            if topic == "/epipose/ground_truth":
                stamp = message.header.stamp.sec * 10**9 + message.header.stamp.nanosec
                truth[stamp] = _cloud(message)[0, :, :3]
            elif topic == "/epipose/reference_extrinsics":
                reference = [_world_to_camera(pose) for pose in message.poses]
            elif topic.endswith(("/pose3d", "/pose3d_label")):
                camera = topic.split("/")[1]
                name = "monocular" if topic.endswith("/pose3d") else "labels"
                stamp = message.header.stamp.sec * 10**9 + message.header.stamp.nanosec
                found[name][(camera, stamp)] = _cloud(message)[0]
    arrays = {}
    for name, poses in found.items():
        keys = [key for key in poses if key[1] in truth]
        values = np.stack([poses[key] for key in keys])
        gt = []
        for camera, stamp in keys:
            R, t = reference[cameras.index(camera)]
            gt.append(truth[stamp] @ R.T + t)
        valid = (values[..., 3] > 0) & np.isfinite(values[..., :3]).all(-1)
        arrays[name] = (1000 * values[..., :3], 1000 * np.stack(gt), valid)
    return arrays


def _expected(pred, gt, valid, protocol: str, scored=("h36m17", "h36m14")) -> dict[str, float]:
    # The evaluation scores poses with a pelvis and 3 joints of every protocol it scores.
    kept = valid[:, 0]
    for name in scored:
        kept = kept & (valid[:, list(metrics.PROTOCOLS[name])].sum(1) >= 3)
    pred, gt, valid = pred[kept], gt[kept], valid[kept]
    centred = {"valid": valid, "joints": protocol, "root_joint": 0}
    return {
        "mpjpe_mm": metrics.mpjpe(pred, gt, **centred),
        "nmpjpe_mm": metrics.nmpjpe(pred, gt, **centred),
        "pmpjpe_mm": metrics.pmpjpe(pred, gt, valid=valid, joints=protocol),
        "pck150_percent": metrics.pck(pred, gt, 150.0, **centred),
        "auc_percent": metrics.auc(pred, gt, **centred),
    }


# --- the numbers ------------------------------------------------------------------------


def test_eval_json_equals_the_metrics_on_independently_read_arrays(pipeline_out, evaluated):
    _, folder = evaluated
    report = json.loads((folder / "eval.json").read_text())
    for name, (pred, gt, valid) in _read_back(pipeline_out).items():
        numbers = report["sets"][name]
        assert numbers["poses"] == len(pred)
        for protocol in ("h36m17", "h36m14"):
            expected = _expected(pred, gt, valid, protocol)
            for key, value in expected.items():
                assert numbers["protocols"][protocol][key] == pytest.approx(value, rel=1e-6), (
                    name,
                    protocol,
                    key,
                )
        per_joint = metrics.mpjpe(pred, gt, valid=valid, root_joint=0, reduce="per_joint")
        stored = numbers["protocols"]["h36m17"]["per_joint"]["mpjpe_mm"]
        assert list(stored.values())[1:] == pytest.approx(per_joint[1:], rel=1e-6)


def test_the_table_prints_the_same_numbers(pipeline_out, evaluated):
    completed, folder = evaluated
    report = json.loads((folder / "eval.json").read_text())
    for name in SETS:
        for protocol, joints in (("h36m17", 17), ("h36m14", 14)):
            values = report["sets"][name]["protocols"][protocol]
            row = re.search(rf"^\s+{name}\s+{joints}\s+(\d+) \|(.*)$", completed.stdout, re.M)
            assert row, completed.stdout
            printed = [float(cell) for cell in row[2].split() if cell != "-"]
            keys = ["mpjpe_mm", "nmpjpe_mm", "pmpjpe_mm", "pck150_percent", "auc_percent"]
            assert printed[:5] == [round(values[key], 1) for key in keys]
            assert int(row[1]) == report["sets"][name]["scored_poses"]


def test_the_default_pss_reference_says_its_smaller_k(evaluated):
    completed, folder = evaluated
    report = json.loads((folder / "eval.json").read_text())
    # 60 frames x 3 cameras of truth: too few for k=50 at 5 poses per cluster.
    assert report["settings"]["pss"]["ks"] == [18]
    assert "k = 18 (smaller" in completed.stdout
    assert "mPSS@18" in completed.stdout
    assert set(report["sets"]["labels"]["mpss_percent"]) == {"18"}


def test_a_pss_file_gives_the_mpss_of_its_centres(pipeline_out, tmp_path):
    arrays = _read_back(pipeline_out)
    poses = tmp_path / "poses.npz"
    np.savez(poses, poses=arrays["labels"][1])
    centres = tmp_path / "centres.npz"
    fitted = _run("pss", "fit", poses, "--k", "12", "--out", centres)
    assert fitted.returncode == 0, fitted.stderr
    completed = _run("eval", pipeline_out, "--out", tmp_path / "eval", "--pss", centres)
    assert completed.returncode == 0, completed.stderr
    assert f"cluster centres from {centres}, k = 12" in completed.stdout
    report = json.loads((tmp_path / "eval" / "eval.json").read_text())
    score = PoseStructureScore.load(centres)
    for name, (pred, gt, valid) in arrays.items():
        complete = valid.all(axis=1)
        expected = score.score(pred[complete], gt[complete])
        assert report["sets"][name]["mpss_percent"]["12"] == pytest.approx(expected)


def test_extrinsics_are_compared_with_the_reference(evaluated):
    completed, folder = evaluated
    extrinsics = json.loads((folder / "eval.json").read_text())["extrinsics"]
    assert len(extrinsics["pairs"]) == 3
    assert extrinsics["max_deg"] < 2.0
    assert extrinsics["position_error_max_m"] < 0.2
    assert "extrinsics vs reference: rotation error per camera pair" in completed.stdout


def test_every_promised_figure_is_a_real_image(evaluated):
    _, folder = evaluated
    report = json.loads((folder / "eval.json").read_text())
    expected = set(FIGURES) | {f"pss_centres_k{k}.png" for k in report["settings"]["pss"]["ks"]}
    assert set(report["figures"]) == expected
    for name in expected:
        image = cv2.imread(str(folder / name))
        assert image is not None, name
        assert image.shape[0] >= 200 and image.shape[1] >= 300, (name, image.shape)


def test_predictions_file_in_metres_scores_like_the_metrics(tmp_path, rng):
    gt = rng.normal(0.0, 0.25, (300, 17, 3))
    pred = gt + rng.normal(0.0, 0.03, gt.shape)
    path = tmp_path / "mine.npz"
    np.savez(path, pred=pred, gt=gt, sequence=np.repeat(["a", "b", "c"], 100))
    completed = _run("eval", path, "--units", "m", "--out", tmp_path / "eval")
    assert completed.returncode == 0, completed.stderr
    numbers = json.loads((tmp_path / "eval" / "eval.json").read_text())["sets"]["mine"]
    assert numbers["protocols"]["h36m17"]["pmpjpe_mm"] == pytest.approx(
        metrics.pmpjpe(1000 * pred, 1000 * gt)
    )
    by_sequence = metrics.per_sequence(
        metrics.mpjpe, 1000 * pred, 1000 * gt, np.repeat(["a", "b", "c"], 100), root_joint=0
    )
    assert numbers["per_sequence"]["mpjpe_mm"] == pytest.approx(by_sequence)
    for name in ("errors_per_joint.png", "errors_over_time.png", "skeletons_mine.png"):
        assert cv2.imread(str(tmp_path / "eval" / name)) is not None


# --- against a reference calibration --------------------------------------------------------


@pytest.fixture(scope="module")
def reference_calibration(pipeline_out, tmp_path_factory) -> Path:
    """The synthetic rig's true cameras in a calibration file, as a mocap system gives them."""
    run = read_recorded_run(pipeline_out)
    cameras = truth_from_run(run).cameras
    path = tmp_path_factory.mktemp("reference") / "mocap.json"
    write_epipose_json(path, [cameras[name] for name in run.cameras], units="m", scale="mocap")
    return path


@pytest.fixture(scope="module")
def against_calibration(pipeline_out, reference_calibration, tmp_path_factory):
    folder = tmp_path_factory.mktemp("eval_reference")
    completed = _run(
        "eval", pipeline_out, "--reference-calibration", reference_calibration, "--out", folder
    )
    assert completed.returncode == 0, completed.stderr
    return completed, strict_json.loads((folder / "eval.json").read_text())


def test_the_reference_calibration_says_what_the_reference_is(against_calibration):
    completed, report = against_calibration
    assert "(<cam>/pose2d) triangulated (robust) through" in completed.stdout
    assert "reference cameras matched by name: cam0, cam1, cam2" in completed.stdout
    assert "the reference is metric" in completed.stdout and "read PMPJPE" in completed.stdout
    reference = report["settings"]["reference"]
    assert reference["units"] == "m" and reference["method"] == "robust"
    # 60 frames of 3 cameras seeing one person, projected truth with a little noise.
    assert reference["frames"] == 60 and reference["joints_triangulated_fraction"] == 1.0
    assert reference["reprojection_median_px"] < 3.0


def test_labels_match_the_triangulation_through_the_true_calibration(against_calibration):
    # The labels triangulate the same detections through the self-calibration: after
    # Procrustes only the self-calibration's error remains, a few mm.
    _, report = against_calibration
    labels = report["sets"]["labels"]
    assert labels["scored_poses"] == 180
    assert labels["protocols"]["h36m17"]["pmpjpe_mm"] < 5.0
    assert labels["protocols"]["h36m17"]["nmpjpe_mm"] < 10.0


def test_the_reference_scores_like_the_ground_truth(against_calibration, evaluated):
    _, report = against_calibration
    truth = strict_json.loads((evaluated[1] / "eval.json").read_text())
    assert report["extrinsics"]["pairs"] == truth["extrinsics"]["pairs"]
    assert report["extrinsics"]["position_error_max_m"] == pytest.approx(
        truth["extrinsics"]["position_error_max_m"], abs=0.02
    )
    monocular, expected = report["sets"]["monocular"], truth["sets"]["monocular"]
    assert monocular["scored_poses"] == expected["scored_poses"]
    for key in ("pmpjpe_mm", "nmpjpe_mm"):
        assert monocular["protocols"]["h36m17"][key] == pytest.approx(
            expected["protocols"]["h36m17"][key], abs=10.0
        )


def test_a_calibration_naming_cameras_otherwise_is_matched_by_order(
    pipeline_out, reference_calibration, tmp_path
):
    # Mocap systems name cameras by serial number; bag from-videos then matches by order.
    cameras = load_calibration(reference_calibration)
    serials = tmp_path / "serials.json"
    write_epipose_json(
        serials, [replace(camera, name=f"2658{i}") for i, camera in enumerate(cameras)], "m"
    )
    completed = _run("eval", pipeline_out, "--reference-calibration", serials, "--out", tmp_path)
    assert completed.returncode == 0, completed.stderr
    assert "matched by order: cam0=26580, cam1=26581, cam2=26582" in completed.stdout
    report = strict_json.loads((tmp_path / "eval.json").read_text())
    assert report["sets"]["labels"]["protocols"]["h36m17"]["pmpjpe_mm"] < 5.0


def test_only_the_limb_joints_are_scored_when_asked(pipeline_out, tmp_path):
    completed = _run("eval", pipeline_out, "--joints", "limbs12", "--out", tmp_path)
    assert completed.returncode == 0, completed.stderr
    report = strict_json.loads((tmp_path / "eval.json").read_text())
    assert list(report["settings"]["protocols"]) == ["limbs12"]
    assert "mPSS" not in completed.stdout and report["sets"]["labels"]["mpss_percent"] == {}
    for name, (pred, gt, valid) in _read_back(pipeline_out).items():
        numbers = report["sets"][name]["protocols"]
        assert list(numbers) == ["limbs12"]
        expected = _expected(pred, gt, valid, "limbs12", scored=("limbs12",))
        for key, value in expected.items():
            assert numbers["limbs12"][key] == pytest.approx(value, rel=1e-6), (name, key)
        row = re.search(rf"^\s+{name}\s+12\s+\d+ \|\s+([\d.]+)", completed.stdout, re.M)
        assert row and float(row[1]) == round(numbers["limbs12"]["mpjpe_mm"], 1)
    assert "12 joints: 12 limb joints (hips, knees, ankles" in completed.stdout


def test_reference_calibration_mistakes_are_refused_in_one_line(
    pipeline_out, reference_calibration, tmp_path
):
    both = _run("eval", pipeline_out, "--truth", TINY, "--reference-calibration",
                reference_calibration)  # fmt: skip
    _assert_one_line_error(both, "two references")
    others = tmp_path / "others.json"
    cameras = load_calibration(reference_calibration)
    serials = [replace(camera, name=f"serial{index}") for index, camera in enumerate(cameras)]
    write_epipose_json(others, serials[:2])
    _assert_one_line_error(
        _run("eval", pipeline_out, "--reference-calibration", others), "no camera(s)", "cam0"
    )
    _assert_one_line_error(
        _run("eval", pipeline_out, "--joints", "elbows"), "joint protocols must be some of"
    )
    _assert_one_line_error(
        _run("eval", pipeline_out, "--joints", "limbs12", "--pss", others), "add h36m17"
    )
    undetected = _copy_without(pipeline_out, tmp_path / "no_pose2d.mcap",
                               lambda topic: topic.endswith("/pose2d"))  # fmt: skip
    _assert_one_line_error(
        _run("eval", undetected, "--reference-calibration", reference_calibration),
        "no 2D detections",
    )


# --- strict JSON ---------------------------------------------------------------------------


def test_the_pipeline_summary_is_strict_json(pipeline_out):
    document = strict_json.loads(pipeline_out.with_suffix(".summary.json").read_text())
    assert document["cameras"] and "nonfinite_count" not in document


def test_a_summary_with_a_nan_loss_writes_null_and_counts_it():
    training = {"steps": 40, "batch_size": 8, "samples": 100, "cameras": ["cam0"],
                "seconds": 1.0, "loss": float("nan"), "checkpoint": "last.pt"}  # fmt: skip
    summary = PipelineSummary(
        "in.mcap", "out.mcap", "mediapipe", ["cam0"], 10, 2.0, training=training,
        monocular={"camera": "cam0", "held_out": True, "skeletons": 10, "skipped": 0},
        evaluation={"text": "", "sets": {"monocular": {"protocols": {"h36m17": {
            "mpjpe_mm": float("inf"), "pmpjpe_mm": 80.0}}}}},
    )  # fmt: skip
    document = strict_json.loads(summary.to_json())
    scored = document["evaluation"]["sets"]["monocular"]["protocols"]["h36m17"]
    assert document["training"]["loss"] is None and scored["mpjpe_mm"] is None
    assert document["nonfinite_count"] == 2
    assert document["nonfinite_paths"] == [
        "training.loss",
        "evaluation.sets.monocular.protocols.h36m17.mpjpe_mm",
    ]
    assert "last loss nan" in summary.text()


def test_an_eval_with_a_joint_never_predicted_writes_null_and_counts_it(tmp_path, rng):
    gt = rng.normal(0.0, 250.0, (40, 17, 3))
    pred = gt + rng.normal(0.0, 10.0, gt.shape)
    valid = np.ones((40, 17), dtype=bool)
    valid[:, 13] = False  # the left wrist: never predicted, so its per-joint errors are NaN
    pred[:, 13] = np.nan
    path = tmp_path / "wristless.npz"
    np.savez(path, pred=pred, gt=gt, valid=valid, units="mm")
    completed = _run("eval", path, "--out", tmp_path / "eval")
    assert completed.returncode == 0, completed.stderr
    document = strict_json.loads((tmp_path / "eval" / "eval.json").read_text())
    per_joint = document["sets"]["wristless"]["protocols"]["h36m17"]["per_joint"]
    assert per_joint["mpjpe_mm"]["left_wrist"] is None
    assert per_joint["mpjpe_mm"]["right_wrist"] > 0
    paths = document["nonfinite_paths"]
    assert "sets.wristless.protocols.h36m17.per_joint.mpjpe_mm.left_wrist" in paths
    assert document["nonfinite_count"] == len(paths)


# --- bad input -----------------------------------------------------------------------------


def _copy_without(source: Path, target: Path, dropped) -> Path:
    """A copy of a bag without the topics for which ``dropped(topic)`` is true."""
    with BagWriter(target) as writer:
        for message in BagReader(source).messages(raw=True):
            if not dropped(message.topic):
                writer.write(message.topic, message.message, message.log_time_ns,
                             type_name=message.type_name)  # fmt: skip
    return target


def _assert_one_line_error(completed: subprocess.CompletedProcess, *phrases: str) -> None:
    assert completed.returncode != 0
    assert "Traceback" not in completed.stderr
    lines = completed.stderr.strip().splitlines()
    assert len(lines) == 1, completed.stderr
    for phrase in phrases:
        assert phrase in lines[0], lines[0]


def test_an_output_without_monocular_skeletons_is_refused(pipeline_out, tmp_path):
    copy = _copy_without(pipeline_out, tmp_path / "labels_only.mcap",
                         lambda topic: topic.endswith("/pose3d"))  # fmt: skip
    _assert_one_line_error(_run("eval", copy), "no monocular skeletons", "--no-learn")


def test_ground_truth_from_the_input_bag_when_the_output_has_none(pipeline_out, tmp_path):
    copy = _copy_without(
        pipeline_out,
        tmp_path / "no_truth.mcap",
        lambda topic: topic in ("/epipose/ground_truth", "/epipose/reference_extrinsics"),
    )
    _assert_one_line_error(_run("eval", copy), "no ground truth", "--truth")
    completed = _run("eval", copy, "--truth", TINY, "--out", tmp_path / "eval")
    assert completed.returncode == 0, completed.stderr
    assert f"against {TINY}" in completed.stdout


@pytest.mark.parametrize(
    "case, phrases",
    [
        ("frames", ["pred (59, 17, 3) and gt (60, 17, 3) differ"]),
        ("joints", ["must be (N, 17, 3)"]),
        ("nan", ["NaN", "valid"]),
        ("units", ["say which units"]),
        ("missing", ["no such file"]),
    ],
)
def test_bad_prediction_files_are_refused_in_one_line(tmp_path, rng, case, phrases):
    gt = rng.normal(0.0, 250.0, (60, 17, 3))
    pred = gt + 10.0
    path = tmp_path / "bad.npz"
    keys = {"pred": pred, "gt": gt, "units": "mm"}
    if case == "frames":
        keys["pred"] = pred[:59]
    elif case == "joints":
        keys = {**keys, "pred": pred[:, :14], "gt": gt[:, :14]}
    elif case == "nan":
        keys["pred"] = np.where(np.arange(17)[None, :, None] == 5, np.nan, pred)
    elif case == "units":
        del keys["units"]
    if case != "missing":
        np.savez(path, **keys)
    _assert_one_line_error(_run("eval", path), *phrases)


def test_a_pss_file_of_another_skeleton_is_refused(tmp_path, rng):
    poses = tmp_path / "fifteen.npz"
    np.savez(poses, poses=rng.normal(size=(40, 15, 3)),
             joint_names=np.array([f"joint{index}" for index in range(15)]))  # fmt: skip
    centres = tmp_path / "fifteen_centres.npz"
    assert _run("pss", "fit", poses, "--k", "4", "--out", centres).returncode == 0
    predictions = tmp_path / "mine.npz"
    gt = rng.normal(0.0, 250.0, (40, 17, 3))
    np.savez(predictions, pred=gt + 5.0, gt=gt, units="mm")
    _assert_one_line_error(_run("eval", predictions, "--pss", centres), "another skeleton")


def test_a_missing_output_bag_is_refused(tmp_path):
    _assert_one_line_error(_run("eval", tmp_path / "nothing.mcap"), "no such file")


def test_pss_stability_prints_the_matched_iou(tmp_path, rng):
    poses = tmp_path / "poses.npz"
    np.savez(poses, poses=rng.normal(size=(120, 17, 3)))
    completed = _run("pss", "stability", poses, "--k", "6", "--seeds", "3", "--n-init", "2")
    assert completed.returncode == 0, completed.stderr
    iou = re.search(r"k=6: matched cluster IoU mean ([\d.]+)", completed.stdout)
    assert iou and 0.0 < float(iou[1]) <= 1.0


def test_the_oracle_mean_pose_is_the_references_average_shape():
    from epipose_core.evaluation import PoseSet, evaluate_pose_set, mean_pose_set
    from epipose_core.synthetic import walking_person

    shape = 1000 * walking_person(1)[0]
    moved = np.stack([shape + offset for offset in ([0, 0, 0], [500, 0, 0], [0, 0, 3000])])
    moved[1, 10] = np.nan  # a joint the reference lacks in one pose
    present = np.isfinite(moved).all(-1)
    poses = PoseSet("monocular", moved, moved, present, np.zeros(3), np.arange(3.0), present)
    baseline = mean_pose_set(poses)
    assert baseline.name == "mean pose" and np.isfinite(baseline.pred).all()
    numbers = evaluate_pose_set(baseline, None, protocols=("h36m17",)).numbers
    assert numbers["protocols"]["h36m17"]["pmpjpe_mm"] < 1e-6
