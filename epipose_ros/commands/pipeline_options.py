"""What one ``epipose pipeline`` run is told, and the parameters each node gets from it.

The overrides are built from the nodes' own settings classes (:func:`..parameters.overrides`),
so a name that is not a node's parameter fails here instead of being ignored by the node.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from rclpy.parameter import Parameter

from epipose_core.detectors.backends import backend_named
from epipose_core.detectors.settings import DetectorNodeSettings
from epipose_core.evaluation import DEFAULT_PROTOCOLS
from epipose_core.models.settings import InferenceSettings
from epipose_core.people.one_person import LabelingOptions
from epipose_core.people.settings import DEFAULT_BACKLOG, RigSettings
from epipose_core.training.settings import TrainerSettings

from ..parameters import ImageInputSettings, overrides, params_file_value
from .offline import BagRig

__all__ = [
    "DEFAULT_TRAIN_STEPS",
    "PipelineOptions",
    "backend_for",
    "backlog",
    "calibration_overrides",
    "detector_overrides",
    "inference_camera_for",
    "inference_overrides",
    "model_kind",
    "train_steps",
    "trainer_overrides",
    "training_cameras",
]

DEFAULT_TRAIN_STEPS = {"lifter": 28000, "image": 40}


@dataclass(frozen=True)
class PipelineOptions:
    """Settings of one pipeline run.

    Attributes:
        detector: 'auto' (ground_truth when the bag has ground truth, else mediapipe) or a
            backend of :data:`epipose_core.detectors.backends.BACKENDS`.
        rate: 0 for lockstep with the detector, else the replay speed factor.
        params_file: a ROS params YAML (config/epipose.yaml) for the nodes.
        calibration_file: where the calibration node writes its result.
        extrinsics_file: a known calibration: no self-calibration.
        noise_px: pixel noise of the ground_truth detector.
        record_images: also copy the images into OUT (large).
        checkpoint: the 2D checkpoint of the 'torch' detector.
        learn: run the trainer and inference nodes (False: detect and calibrate only).
        model_kind: 'lifter' or 'image' (None: the params file's trainer.model_kind, else the
            trainer node's default, the lifter).
        train_steps: the trainer's steps before the inference pass (None: 28000 for the lifter,
            whose steps take milliseconds, 40 for the image network).
        init_checkpoint: the image network's starting weights (the trainer's init_checkpoint).
        model_checkpoint: a trained monocular model (``last.pt`` of another run): no trainer;
            the inference pass runs this model on ``inference_camera`` (new people, another
            recording of the rig).
        inference_camera: the camera the monocular model runs on (default: the last one,
            held out of training when the rig has three or more cameras).
        training_dir: the trainer's store and checkpoints (default: OUT's name + '_training'
            beside it; a run replaces what an earlier run left there).
        reference_calibration: score against this calibration of the rig (a mocap system's)
            as ``epipose eval --reference-calibration`` does; without it, against the bag's
            ground truth when it has one.
        protocols: the joint protocols scored (``epipose eval --joints``).
        eval_dir: where eval.json and the figures go (default: OUT's name + '_eval').
        inference_backend: what runs the monocular model in the inference pass: 'torch' or
            'onnxruntime' (the trained checkpoint exported beside it as .onnx first).
        ros_domain_id: the DDS domain the run's nodes talk on, with the environment's
            discovery settings (None: a private domain of its own, discovered on this host
            only, so that neither a live rig nor another run hears it).
    """

    detector: str = "auto"
    rate: float = 0.0
    params_file: str | None = None
    calibration_file: str | None = None
    extrinsics_file: str | None = None
    noise_px: float = 1.0
    record_images: bool = False
    checkpoint: str | None = None
    learn: bool = True
    model_kind: str | None = None
    train_steps: int | None = None
    init_checkpoint: str | None = None
    model_checkpoint: str | None = None
    inference_camera: str | None = None
    training_dir: str | None = None
    reference_calibration: str | None = None
    protocols: tuple[str, ...] = DEFAULT_PROTOCOLS
    eval_dir: str | None = None
    inference_backend: str = "torch"
    ros_domain_id: int | None = None


def backend_for(bag: str | Path, rig: BagRig, options: PipelineOptions) -> str:
    """The detector backend to run: ``options.detector``, or for 'auto' the bag's ground truth
    where it has one and mediapipe otherwise; ValueError when the bag or the options lack
    what it needs."""
    backend = options.detector
    if backend == "auto":
        backend = "ground_truth" if rig.ground_truth and rig.reference else "mediapipe"
    chosen = backend_named(backend)
    if chosen.needs_truth and not (rig.ground_truth and rig.reference):
        raise ValueError(f"{bag} has no ground truth for the {backend} detector")
    if chosen.needs_checkpoint and not options.checkpoint:
        raise ValueError(f"--detector {backend} needs --checkpoint (a 2D model file)")
    return backend


def inference_camera_for(rig: BagRig, options: PipelineOptions) -> str:
    """The camera the monocular model runs on: the one asked for, else the bag's last."""
    camera = options.inference_camera or rig.names[-1]
    if camera not in rig.names:
        raise ValueError(f"inference camera '{camera}' is not in the bag; it has {rig.names}")
    return camera


def training_cameras(rig: BagRig, inference_camera: str | None) -> list[str]:
    """Every camera but the inference one, when that leaves two to learn from."""
    others = [name for name in rig.names if name != inference_camera]
    return others if len(others) >= 2 else rig.names


def detector_overrides(rig: BagRig, backend: str, options: PipelineOptions) -> list[Parameter]:
    """The detector node's parameters for this bag, backend and options."""
    return overrides(
        DetectorNodeSettings,
        ImageInputSettings,
        cameras=rig.names,
        backend=backend,
        # The lockstep lets 2 frames per camera be in flight, unevenly when a camera skips.
        queue_size=2 * len(rig.names),
        noise_px=float(options.noise_px),
        checkpoint=str(options.checkpoint or ""),
        **_lockstep_images(rig),
    )


def _lockstep_images(rig: BagRig) -> dict:
    """Images reliable, with a reader as deep as the frames the lockstep lets be in flight:
    the player waits for the detector, so a reader never holds more."""
    return {
        "image_transport": "compressed" if rig.compressed else "raw",
        "reliable_images": True,
        "image_queue_depth": 2 * len(rig.names),
    }


def calibration_overrides(rig: BagRig, options: PipelineOptions) -> list[Parameter]:
    """The calibration node's parameters: the bag's cameras, ``min_frames`` fitted to a short
    bag (unless the params file sets it), and the calibration files given."""
    values: dict = {"cameras": rig.names}
    if params_file_value(options.params_file, "calibration", "min_frames") is None:
        # Calibrate once most of a short bag is in, not after a fixed count it never reaches.
        values["min_frames"] = max(2, min(300, int(0.9 * rig.frames)))
    for name, value in (
        ("calibration_file", options.calibration_file),
        ("extrinsics_file", options.extrinsics_file),
    ):
        if value:
            values[name] = str(value)
    return overrides(RigSettings, LabelingOptions, **values)


def trainer_overrides(
    rig: BagRig, inference_camera: str | None, folder: Path, options: PipelineOptions
) -> list[Parameter]:
    """The trainer node's parameters: the training cameras, its store and run in ``folder``,
    and collecting (not training) through the first pass."""
    init = {"init_checkpoint": str(options.init_checkpoint)} if options.init_checkpoint else {}
    return overrides(
        TrainerSettings,
        ImageInputSettings,
        cameras=training_cameras(rig, inference_camera),
        dataset_dir=str(folder / "dataset"),
        run_dir=str(folder / "run"),
        model_kind=model_kind(options),
        max_steps=train_steps(options),
        # Labels come after calibration: a crop may wait for its label as long as the
        # calibration node keeps frames in its backlog (the trainer keeps crops, not images).
        pairing_window=min(rig.frames, backlog(options)) + 10,
        # Collect the whole first pass, then train on all of it.
        training_enabled=False,
        **init,
        **_lockstep_images(rig),
    )


def model_kind(options: PipelineOptions) -> str:
    """The monocular model kind to train: the options', the params file's, else 'lifter'."""
    return (
        options.model_kind
        or params_file_value(options.params_file, "trainer", "model_kind")
        or "lifter"
    )


def train_steps(options: PipelineOptions) -> int:
    """The trainer's steps before the inference pass (the model kind's default unless told)."""
    if options.train_steps is not None:
        return int(options.train_steps)
    return DEFAULT_TRAIN_STEPS[model_kind(options)]


def backlog(options: PipelineOptions) -> int:
    """The calibration node's backlog: the frames it labels once it has calibrated."""
    value = params_file_value(options.params_file, "calibration", "backlog")
    return DEFAULT_BACKLOG if value is None else int(value)


# An image of the lockstep replay waits this long for its pose2d: the detector's time on it.
LOCKSTEP_INPUT_WAIT_S = 60.0


def inference_overrides(
    rig: BagRig, camera: str, model_file: str, model_backend: str
) -> list[Parameter]:
    """The inference node's parameters: ``camera``'s images through ``model_file`` on
    ``model_backend``, received reliably, each waiting as long as its pose2d takes (the bag is
    replayed in lockstep: a busy machine's slow detector must not cost skeletons)."""
    return overrides(
        InferenceSettings,
        ImageInputSettings,
        camera=camera,
        checkpoint=model_file,
        backend=model_backend,
        image_transport="compressed" if rig.compressed else "raw",
        reliable_images=True,
        input_wait_s=LOCKSTEP_INPUT_WAIT_S,
    )
