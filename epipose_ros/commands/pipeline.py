"""``epipose pipeline BAG --out OUT.mcap``: the four nodes over real DDS, fed by a bag, recorded.

Two passes over the bag. The first plays every camera through the detector, calibration and
trainer nodes: the rig calibrates itself, labels the frames, and the trainer stores image crops
with their pseudo-labels and trains ``train_steps`` steps. The second plays one camera (by
default the last, which the trainer then never sees) through the detector and the inference
node, which loads the trainer's checkpoint and publishes ``<cam>/pose3d`` and ``<cam>/skeleton``.
All nodes, a bag player and a recorder run composed in one process on one executor; they talk
over DDS like separate processes would (rclpy has no intra-process shortcut). By default the
player moves in lockstep with the node it feeds, so an offline run loses no frame however slow
the model; ``rate`` > 0 replays the first pass with the recorded timing instead, the way a live
rig would deliver it.

The pipeline drives the nodes the way a user's own code would drive those a launch file
started: it hears their topics and /diagnostics, calls their services (``epipose/flush``,
``epipose/recalibrate``) and sets their parameters over ROS (the trainer's
``training_enabled``); it never reads their attributes. A wait that times out is an error that
says what did not come. Its figures are :func:`epipose_ros.commands.evaluate.evaluate_recording` on
OUT, the numbers ``epipose eval OUT`` prints.
"""

from __future__ import annotations

import ast
import shutil
import time
from collections.abc import Callable
from pathlib import Path

from tqdm import tqdm

from epipose_core.detectors.backends import backend_named

from ..dds import open_context
from ..nodes.bag_player import BagPlayer
from ..nodes.bag_recorder import BagRecorder
from ..nodes.calibration import CalibrationNode
from ..nodes.detector import DetectorNode
from ..nodes.inference import InferenceNode
from ..nodes.trainer import TrainerNode
from .evaluate import evaluate_recording
from .make_bags import (
    GROUND_TRUTH_TOPIC,
    REFERENCE_TF_TOPIC,
    REFERENCE_TOPIC,
    TIME_OFFSETS_TOPIC,
)
from .node_session import (
    Lockstep,
    Monitor,
    NodeSession,
    PipelineError,
    await_or_fail,
)
from .offline import BagRig, read_rig
from .pipeline_options import (
    PipelineOptions,
    backend_for,
    calibration_overrides,
    detector_overrides,
    inference_camera_for,
    inference_overrides,
    train_steps,
    trainer_overrides,
    training_cameras,
)
from .pipeline_report import PipelineSummary

__all__ = ["PipelineError", "PipelineOptions", "PipelineSummary", "run_pipeline"]

_STEP_TIMEOUT_S = 120.0  # one training step on a slow CPU, with room
_CALIBRATION_TIMEOUT_S = 600.0
_DIAGNOSTICS_PERIOD_S = 1.0  # how often the nodes publish /diagnostics
# DDS discovery between the run's nodes: a second when quiet, over 30 s seen with two cores
# shared by four busy processes (the image model's inference pass, a fresh-clone suite).
_DISCOVERY_S = 120.0


def _recorded_topics(rig: BagRig, record_images: bool) -> list[str]:
    topics = [
        "/epipose/extrinsics",
        "/epipose/skeleton",
        "/diagnostics",
        "/tf_static",
        GROUND_TRUTH_TOPIC,
        REFERENCE_TOPIC,
        REFERENCE_TF_TOPIC,
        TIME_OFFSETS_TOPIC,  # a synthetic bag's true clock offsets, to score the estimate
    ]
    for camera in rig.names:
        topics += [f"/{camera}/{name}" for name in ("pose2d", "pose3d_label", "camera_info")]
        topics += [f"/{camera}/pose3d", f"/{camera}/skeleton"]
        topics += [f"/epipose/{camera}/camera_info"]  # the rig's intrinsics, found or given
    return topics + (rig.image_topics if record_images else [])


def run_pipeline(bag: str | Path, out: str | Path, options: PipelineOptions) -> PipelineSummary:
    """Play ``bag`` through the nodes, record their output into ``out``; returns the summary.

    PipelineError when a node does not answer in time; what was recorded until then stays in
    ``out``.
    """
    started = time.perf_counter()
    rig = read_rig(bag)
    backend = backend_for(bag, rig, options)
    inference_camera = inference_camera_for(rig, options) if options.learn else None
    given = _given_model(options)
    folder = _fresh_training_dir(out, options) if options.learn and given is None else None
    ros_arguments = (
        ["--ros-args", "--params-file", options.params_file] if options.params_file else []
    )
    context, domain = open_context(ros_arguments, options.ros_domain_id)
    session = NodeSession(context)
    try:
        session.add(
            DetectorNode(
                context=context, parameter_overrides=detector_overrides(rig, backend, options)
            )
        )
        calibration = session.add(
            CalibrationNode(
                context=context, parameter_overrides=calibration_overrides(rig, options)
            )
        )
        trainer = None
        if folder is not None:
            trainer = session.add(
                TrainerNode(
                    context=context,
                    parameter_overrides=trainer_overrides(rig, inference_camera, folder, options),
                )
            )
        monitor = session.add(Monitor(rig.names, inference_camera, context=context))
        recorder = session.add(
            BagRecorder(
                out,
                _recorded_topics(rig, options.record_images),
                queue_depth=1000,
                context=context,
            )
        )
        summary = _first_pass(session, bag, out, rig, backend, options, monitor, recorder)
        summary.dds = (
            f"domain {domain}" if options.ros_domain_id is not None
            else f"private domain {domain}, this host only"
        )  # fmt: skip
        if trainer is not None:
            assert inference_camera is not None  # chosen with the training folder (learn)
            cameras = training_cameras(rig, inference_camera)
            _await_labels_taken(monitor, cameras)
            # its part is done: its timers' wake-ups would take the GIL from the training
            session.remove(calibration)
            summary.training = _train(monitor, cameras, options)
            session.remove(trainer)
        elif given is not None:  # learn is set (_given_model checked), so is the camera
            session.remove(calibration)
            summary.training = given
        if summary.training is not None and "error" not in summary.training:
            assert inference_camera is not None  # chosen with the model (learn)
            summary.monocular = _inference_pass(
                session, bag, rig, backend, inference_camera, summary.training, monitor,
                recorder, options.inference_backend,
            )  # fmt: skip
    finally:
        session.close()
    summary.evaluation = _evaluate(out, rig, options)
    summary.seconds = time.perf_counter() - started
    Path(out).with_suffix(".summary.json").write_text(summary.to_json())
    return summary


def _given_model(options: PipelineOptions) -> dict | None:
    """The ``training`` entry of a run given its model (``--model-checkpoint``), or None;
    ValueError when the file is missing or ``--no-learn`` says not to run a model."""
    if options.model_checkpoint is None:
        return None
    if not options.learn:
        raise ValueError("--model-checkpoint runs a model and --no-learn runs none: give one")
    checkpoint = Path(options.model_checkpoint)
    if not checkpoint.is_file():
        raise ValueError(f"--model-checkpoint {checkpoint}: no such file")
    return {"checkpoint": str(checkpoint), "cameras": [], "given": True}


def _fresh_training_dir(out: str | Path, options: PipelineOptions) -> Path:
    out = Path(out)
    folder = Path(options.training_dir or out.with_name(f"{out.stem}_training"))
    if folder.exists():
        if any(path.name not in ("dataset", "run") for path in folder.iterdir()):
            raise ValueError(
                f"{folder} exists and holds more than an epipose training run; "
                "give another --training-dir"
            )
        shutil.rmtree(folder)
    return folder


def _fresh(monitor: Monitor, name: str, condition: Callable[[dict], bool]) -> Callable[[], bool]:
    """A condition on the diagnostics of ``name`` that only a status newer than now can meet
    (a node publishes them once a second)."""
    begun = time.monotonic()

    def met() -> bool:
        status = monitor.status(name)
        return time.monotonic() - begun > _DIAGNOSTICS_PERIOD_S and condition(status)

    return met


def _first_pass(
    session: NodeSession,
    bag: str | Path,
    out: str | Path,
    rig: BagRig,
    backend: str,
    options: PipelineOptions,
    monitor: Monitor,
    recorder: BagRecorder,
) -> PipelineSummary:
    """Every camera through detection, calibration and labelling; the summary so far."""
    cameras = rig.names
    progress = tqdm(total=rig.frames * len(cameras), desc="pipeline", unit="image")

    def detector_answered() -> int:
        # A pose2d per image; an image that fails or is refused is counted in the detector's
        # diagnostics.
        return (
            monitor.count("/pose2d")
            + int(monitor.number("epipose/detector", "errors"))
            + int(monitor.number("epipose/detector", "rejected_images"))
        )

    pace = Lockstep(
        rig.image_topics,
        detector_answered,
        2 * len(cameras) - 1,  # the detector's queues hold 2 frames per camera
        "detector",
        monitor.get_logger(),
        progress,
    )
    player = session.add(
        BagPlayer(
            bag,
            rate=options.rate or 1.0,
            pace=None if options.rate else pace,
            context=session.context,
        )
    )
    # Start only once every subscriber is matched: DDS would drop what comes before.
    recorded = set(_recorded_topics(rig, options.record_images))
    wanted = {topic for topic in recorded if topic in set(player.topics) or "/pose2d" in topic}
    wanted |= {topic for topic in recorded if "/pose3d_label" in topic}
    await_or_fail(lambda: wanted <= set(recorder.recorded_topics), "the recorder's subscriptions",
                  _DISCOVERY_S)  # fmt: skip
    await_or_fail(
        lambda: all(player.count_subscribers(topic) > 0 for topic in player.topics),
        "subscribers of every played topic",
        _DISCOVERY_S,
    )
    player.play()  # returns at the bag's end
    sent = rig.frames * len(cameras)

    def detector_done(status: dict[str, str]) -> bool:
        handled = float(status.get("handled", 0))
        if not options.rate:
            return handled >= sent  # lockstep: every image reaches the detector
        # At the recorded timing the detector may drop frames: done once it is idle.
        arrived = sum(float(v) for key, v in status.items() if key.startswith("received/"))
        return handled >= arrived + float(status.get("rejected_images", 0))

    await_or_fail(
        _fresh(monitor, "epipose/detector", detector_done),
        f"the detector to handle the {sent} images played (epipose/detector diagnostics)",
        120,
    )
    detector = monitor.status("epipose/detector")
    published = int(detector.get("published", 0))
    await_or_fail(lambda: monitor.count("/pose2d") >= published, f"{published} pose2d messages")
    await_or_fail(
        _fresh(monitor, "epipose/calibration", lambda s: float(s.get("poses", 0)) >= published),
        f"the calibration node to take {published} poses (epipose/calibration diagnostics)",
    )
    progress.close()
    monitor.call("/epipose/flush")
    # Decide on a status from after the flush: one a second old may say "collecting" of a node
    # that has calibrated since, and a second calibration would publish the rig twice.
    await_or_fail(_fresh(monitor, "epipose/calibration", lambda status: True),
           "the calibration node's diagnostics", 10)  # fmt: skip
    state = monitor.status("epipose/calibration").get("state", "")
    if state not in ("calibrated", "calibrating"):
        response = monitor.call("/epipose/recalibrate")
        log = monitor.get_logger().info if response.success else monitor.get_logger().error
        log(f"recalibrate: {response.message}")
    await_or_fail(
        _fresh(monitor, "epipose/calibration", lambda s: s.get("busy") == "False"),
        "the calibration node to finish calibrating and labelling its backlog",
        _CALIBRATION_TIMEOUT_S,
    )
    status = monitor.status("epipose/calibration")
    calibrated = status.get("state") == "calibrated"
    if calibrated:
        await_or_fail(lambda: monitor.extrinsics is not None, "/epipose/extrinsics", 5)
    labels = int(status.get("label_messages", 0))
    await_or_fail(lambda: monitor.count("/pose3d_label") >= labels, f"{labels} label messages")
    label_topics = [f"/{camera}/pose3d_label" for camera in cameras]
    await_or_fail(
        lambda: sum(recorder.message_counts.get(topic, 0) for topic in label_topics) >= labels,
        f"the recorder to write {labels} label messages",
    )
    return PipelineSummary(
        str(bag),
        str(out),
        backend,
        cameras,
        rig.frames,
        0.0,
        {key: _value(detector.get(key)) for key in ("published", "dropped_oldest", "errors")},
        _quality(status) if calibrated else {},
        {key: int(_value(status.get(key, "0"))) for key in _LABEL_COUNTS},
    )


_LABEL_COUNTS = (
    "sets", "labelled_sets", "labels", "rejected", "partial_sets", "bad_messages",
    "label_messages",
)  # fmt: skip
_QUALITY_KEYS = ("frames", "seconds", "reprojection_px", "inlier_fraction", "scale", "source",
                 "focal_lengths_px", "focal_std_px")  # fmt: skip


def _value(text: str | None):
    """A diagnostics value back as the Python value it was written from (str() of it)."""
    if text is None:
        return None
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def _quality(status: dict[str, str]) -> dict:
    return {key: _value(status[key]) for key in _QUALITY_KEYS if key in status}


def _await_labels_taken(monitor: Monitor, cameras: list[str]) -> None:
    """Wait until the trainer has taken every label of ``cameras`` the monitor heard (one DDS
    graph: it hears what the monitor heard)."""
    labels = sum(monitor.count(f"/{camera}/pose3d_label") for camera in cameras)
    await_or_fail(
        _fresh(monitor, "epipose/trainer", lambda s: float(s.get("received_label", -1)) >= labels),
        f"the trainer to take {labels} labels (epipose/trainer diagnostics)",
    )


def _train(monitor: Monitor, cameras: list[str], options: PipelineOptions) -> dict:
    """Let the trainer learn ``train_steps`` from what it stored; what it did, or 'error'."""
    name = "epipose/trainer"
    status = monitor.status(name)
    samples, needed = int(status["samples"]), int(status["samples_needed"])
    if samples < needed:
        return {
            "error": f"{samples} samples stored (images with a pose2d and a label), training "
            f"needs {needed} (min_samples / batch_size): a longer bag, or lower min_samples"
        }
    begun = time.perf_counter()
    monitor.set_parameter("trainer", "training_enabled", True)
    progress = tqdm(total=train_steps(options), desc="training", unit="step")
    last_step, last_change = 0, time.monotonic()
    while monitor.status(name).get("state") != "done":
        step = int(monitor.number(name, "step"))
        if step != last_step:
            progress.update(step - last_step)
            last_step, last_change = step, time.monotonic()
        elif time.monotonic() - last_change > _STEP_TIMEOUT_S:
            progress.close()
            return {"error": f"training made no step for {_STEP_TIMEOUT_S:.0f} s (see its log)"}
        time.sleep(0.2)
    status = monitor.status(name)
    progress.update(int(status["step"]) - last_step)
    progress.close()
    return {
        "steps": int(status["step"]),
        "batch_size": int(status["batch_size"]),
        "model_kind": status["model_kind"],
        "skipped_steps": int(status["skipped_steps"]),
        "samples": samples,
        "cameras": cameras,
        "seconds": time.perf_counter() - begun,
        "loss": float(status["loss"]),
        "checkpoint": status["checkpoint"],
    }


def _inference_pass(
    session: NodeSession,
    bag: str | Path,
    rig: BagRig,
    backend: str,
    camera: str,
    training: dict,
    monitor: Monitor,
    recorder: BagRecorder,
    model_backend: str = "torch",
) -> dict:
    """One camera through the detector and the inference node (its model on
    ``model_backend``); what it published."""
    index = rig.names.index(camera)
    image_topic = rig.image_topics[index]
    played = [image_topic, f"/{camera}/camera_info"]
    if backend_named(backend).needs_truth:
        played.append(GROUND_TRUTH_TOPIC)
    # The first pass recorded these already; the output keeps one copy.
    recorder.stop_recording([*played, f"/{camera}/pose2d"])
    status_name = f"epipose/inference/{camera}"
    model_file = training["checkpoint"]
    if model_backend == "onnxruntime":  # the trained model as `epipose export` writes it
        from epipose_core.models import load_checkpoint
        from epipose_core.models.export import export_onnx

        model_file = str(
            export_onnx(load_checkpoint(model_file), Path(model_file).with_suffix(".onnx"))
        )
    session.add(
        InferenceNode(
            context=session.context,
            parameter_overrides=inference_overrides(rig, camera, model_file, model_backend),
        )
    )
    progress = tqdm(total=rig.frames, desc=f"inference on {camera}", unit="image")
    skeletons_before = monitor.count(f"/{camera}/pose3d")

    def answered() -> int:
        status = monitor.status(status_name)
        skipped = sum(int(v) for k, v in status.items() if k.startswith("skipped_"))
        return (
            monitor.count(f"/{camera}/pose3d")
            - skeletons_before
            + skipped
            + int(status.get("errors", 0))
        )

    pace = Lockstep([image_topic], answered, 1, "inference node", monitor.get_logger(), progress)
    player = session.add(
        BagPlayer(
            bag,
            topics=played,
            pace=pace,
            node_name="epipose_bag_player_inference",
            context=session.context,
        )
    )
    await_or_fail(lambda: f"/{camera}/pose3d" in recorder.recorded_topics, "the recorder",
                  _DISCOVERY_S)  # fmt: skip
    await_or_fail(
        lambda: all(player.count_subscribers(topic) > 0 for topic in played),
        f"subscribers of {played}",
        _DISCOVERY_S,
    )
    player.play()  # returns at the bag's end
    await_or_fail(
        lambda: answered() >= pace.sent, f"the inference node to answer {pace.sent} images", 60
    )
    progress.close()
    published = monitor.count(f"/{camera}/pose3d") - skeletons_before
    await_or_fail(
        lambda: recorder.message_counts.get(f"/{camera}/pose3d", 0) >= published,
        f"the recorder to write {published} skeletons",
    )
    return {
        "camera": camera,
        "backend": model_backend,
        "held_out": None if training.get("given") else camera not in training["cameras"],
        "skeletons": published,
        "skipped": pace.sent - published,
    }


def _evaluate(out: str | Path, rig: BagRig, options: PipelineOptions) -> dict | None:
    """``epipose eval OUT``'s numbers and text, where there is something to score against."""
    if options.reference_calibration is None and not (rig.ground_truth and rig.reference):
        return None
    try:
        report = evaluate_recording(
            out,
            options.eval_dir,
            reference_calibration=options.reference_calibration,
            protocols=options.protocols,
            require_skeletons=False,
        )
    except ValueError as error:
        return {"error": str(error)}
    sets = {
        name: {key: value for key, value in numbers.items() if key != "per_pose"}
        for name, numbers in report.numbers["sets"].items()
    }  # the per-pose values stay in eval.json
    return {"text": report.text, **report.numbers, "sets": sets, "json": str(report.json_path)}
