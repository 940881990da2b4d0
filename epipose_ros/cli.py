"""The `epipose` command line. Subcommands import what they need when they run."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
from typing import TYPE_CHECKING, TypeVar

from .commands.evaluate_cli import add_evaluation_commands
from .commands.live import add_live_command

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

_Options = TypeVar("_Options", bound="DataclassInstance")


def options_from(
    options_type: type[_Options], arguments: argparse.Namespace, **explicit: object
) -> _Options:
    """An ``options_type`` dataclass from the parsed ``arguments`` by field name.

    A field takes the argument of its name; a field the parser lacks keeps its default. An
    argument with another name or meaning (``compressed=not arguments.raw``) goes in
    ``explicit``, which wins over a namesake.
    """
    named = {
        field.name: getattr(arguments, field.name)
        for field in dataclasses.fields(options_type)
        if field.init and hasattr(arguments, field.name)
    }
    return options_type(**{**named, **explicit})


def _demo(arguments: argparse.Namespace) -> int:
    from epipose_core.demo import run_geometry_demo

    run_geometry_demo(
        arguments.out, arguments.cameras, arguments.frames, arguments.noise, seed=arguments.seed
    )
    return 0


def _convert_calibration(arguments: argparse.Namespace) -> int:
    from epipose_core.cameras.calibration_files import load_calibration, save_calibration

    cameras = load_calibration(arguments.source)
    if arguments.target.lower().endswith((".yaml", ".yml")) and len(cameras) > 1:
        stem = arguments.target.rsplit(".", 1)[0]
        for camera in cameras:
            save_calibration(f"{stem}_{camera.name}.yaml", [camera])
            print(f"wrote {stem}_{camera.name}.yaml")
        return 0
    save_calibration(arguments.target, cameras, units=arguments.units)
    print(f"wrote {arguments.target} ({len(cameras)} cameras)")
    return 0


def _bag_info(arguments: argparse.Namespace) -> int:
    from epipose_ros.bag import BagError, describe_bag

    try:
        print(describe_bag(arguments.bag))
    except BagError as error:
        print(f"epipose bag info: {error}", file=sys.stderr)
        return 1
    return 0


def _milliseconds(text: str) -> tuple[float, ...]:
    """'0,17,-33' -> (0.0, 17.0, -33.0), for --time-offsets."""
    try:
        return tuple(float(value) for value in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated milliseconds such as 0,17,-33,50, got {text!r}"
        ) from None


def _bag_synth(arguments: argparse.Namespace) -> int:
    from epipose_ros.commands.make_bags import SynthOptions, synthesize_bag

    options = options_from(
        SynthOptions,
        arguments,
        compressed=not arguments.raw,
        jpeg_quality=arguments.quality,
        time_offsets_ms=arguments.time_offsets,
    )
    path = synthesize_bag(arguments.out, options)
    print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB)")
    return 0


def _bag_from_videos(arguments: argparse.Namespace) -> int:
    from epipose_ros.commands.make_bags import bag_from_videos

    path = bag_from_videos(
        arguments.videos,
        arguments.out,
        arguments.calibration,
        fps=arguments.fps,
        jpeg_quality=arguments.quality,
        max_frames=arguments.max_frames,
        scale=arguments.scale,
    )
    print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB)")
    return 0


def _bag_play(arguments: argparse.Namespace) -> int:
    from epipose_ros.nodes.bag_player import main as play

    play(["epipose bag play", *arguments.rest])
    return 0


def _bag_record(arguments: argparse.Namespace) -> int:
    from epipose_ros.nodes.bag_recorder import main as record

    record(["epipose bag record", *arguments.rest])
    return 0


def _pipeline(arguments: argparse.Namespace) -> int:
    from epipose_ros.commands.pipeline import PipelineOptions, run_pipeline

    options = options_from(
        PipelineOptions,
        arguments,
        params_file=arguments.params,
        calibration_file=arguments.calibration_out,
        extrinsics_file=arguments.extrinsics,
        noise_px=arguments.noise,
        learn=not arguments.no_learn,
        model_kind=arguments.model,
        **({"protocols": tuple(arguments.joints)} if arguments.joints else {}),
    )
    summary = run_pipeline(arguments.bag, arguments.out, options)
    print(summary.text())
    if not summary.calibration:
        print(
            "epipose pipeline: error: no calibration came out (too few frames with one "
            "person seen by two cameras?); the nodes' log above says why",
            file=sys.stderr,
        )
        return 1
    if summary.training and "error" in summary.training:
        print(
            f"epipose pipeline: error: no training: {summary.training['error']}", file=sys.stderr
        )
        return 1
    return 0


def _calibrate(arguments: argparse.Namespace) -> int:
    from epipose_core.cameras.calibration_files import save_calibration
    from epipose_core.evaluation import rotation_report
    from epipose_ros.commands.offline import calibrate_bag

    detector = arguments.detector
    result, rig = calibrate_bag(arguments.bag, detector, noise_px=arguments.noise)
    print(result.summary())
    if rig.reference is not None:
        report = rotation_report(result.cameras, rig.reference)
        pairs = report["pairs"]
        assert isinstance(pairs, dict)  # rotation_report's {'<name>-<name>': error}
        print(
            f"against the bag's reference: median {report['median_deg']:.2f} deg, "
            f"max {report['max_deg']:.2f} deg over {len(pairs)} pairs"
        )
    save_calibration(arguments.out, result.cameras, scale=result.scale)  # the file says its units
    print(f"wrote {arguments.out}")
    return 0


def _label(arguments: argparse.Namespace) -> int:
    from epipose_ros.commands.label import build_label_cache

    options = {"checkpoint": arguments.checkpoint} if arguments.checkpoint else {}
    meta = build_label_cache(
        arguments.bag,
        arguments.out,
        arguments.detector,
        arguments.size,
        arguments.noise,
        **options,
    )
    print(
        f"wrote {meta['crops']} crops of {meta['frames']} frames to {arguments.out} "
        f"({meta['frames_rejected']} frames without a label; samples skipped: "
        f"{meta['samples_skipped']['no_pelvis']} without a pelvis, "
        f"{meta['samples_skipped']['no_crop']} without a crop)"
    )
    return 0


def _train(arguments: argparse.Namespace) -> int:
    from epipose_core.training.distributed import launch_from_environment
    from epipose_core.training.trainer import TrainingOptions, train

    if arguments.model == "lifter":
        return _train_lifter(arguments)
    options = options_from(TrainingOptions, arguments)
    model = train(arguments.cache, arguments.out, options)
    launch = launch_from_environment()
    if launch.is_main:
        where = str(next(model.parameters()).device)
        if launch.distributed:
            where = f"{launch.world_size} processes (rank 0 on {where})"
        print(f"trained on {where}; wrote {arguments.out}/last.pt, loss.csv and loss.png")
    return 0


def _train_lifter(arguments: argparse.Namespace) -> int:
    import torch

    from epipose_core.training.dataset import LabelCache
    from epipose_core.training.lifting import LiftingSamples, train_lifter

    torch.set_num_threads(1)  # small matrices: one thread is as fast, and never waits on another
    cache = LabelCache(arguments.cache)
    samples = LiftingSamples.from_arrays(cache.arrays, cache.size)
    device = "cpu" if arguments.device == "auto" else arguments.device
    train_lifter(samples, arguments.out, steps=arguments.steps, device=device, seed=arguments.seed)
    print(f"trained the lifter {arguments.steps} steps; wrote {arguments.out}/last.pt, loss.csv")
    return 0


def _refine(arguments: argparse.Namespace) -> int:
    import numpy as np
    from tqdm import tqdm

    from epipose_core.models.refinement import save_refinement
    from epipose_core.training.dataset import LabelCache
    from epipose_core.training.refine_cache import fit_refinement, predict_cache

    mocap = None
    if arguments.mocap:
        with np.load(arguments.mocap) as arrays:
            if "poses" not in arrays.files:
                raise ValueError(f"{arguments.mocap}: needs 'poses' (N, 17, 3) in metres")
            mocap = arrays["poses"].astype(float)
    predictions = predict_cache(arguments.model, LabelCache(arguments.cache))
    if mocap is None and arguments.mode == "simulated":
        mocap = predictions.labels  # the rig's own labels as the clean poses
    with tqdm(total=arguments.epochs, desc="refinement", unit="epoch") as bar:
        model, report = fit_refinement(
            predictions,
            mocap,
            views=arguments.views,
            epochs=arguments.epochs,
            progress=lambda epoch, loss: (bar.update(1), bar.set_postfix(loss=f"{loss:.4f}")),
        )
    save_refinement(arguments.out, model)
    print(
        f"trained on {report.pairs} pairs; on {report.validation_pairs} held-out crops PMPJPE "
        f"against the pseudo-labels {report.before_mm:.1f} -> {report.after_mm:.1f} mm; "
        f"wrote {arguments.out} (inference node parameter 'refinement')"
    )
    return 0


def _export(arguments: argparse.Namespace) -> int:
    import numpy as np

    from epipose_core.models import load_checkpoint
    from epipose_core.models.export import (
        OPSET,
        example_inputs,
        export_onnx,
        load_onnx,
        torch_outputs,
    )

    opset = arguments.opset or OPSET
    model = load_checkpoint(arguments.checkpoint)
    print(f"exporting {arguments.checkpoint} ({model.kind}: {model.config}) ...", flush=True)
    path = export_onnx(model, arguments.out, opset=opset)
    predictor = load_onnx(path)  # the file as the inference node will open it
    inputs = [tensor.numpy() for tensor in example_inputs(model, batch=3, seed=1)]
    difference = float(np.abs(predictor(*inputs) - torch_outputs(model, *inputs)).max())
    print(
        f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB, opset {opset}, dynamic "
        f"batch); onnxruntime against torch on 3 random inputs: max |difference| "
        f"{difference:.1e}"
    )
    return 0


def _add_bag_commands(commands) -> None:
    bag = commands.add_parser("bag", help="MCAP bags: info, play, record, synth, from-videos")
    verbs = bag.add_subparsers(dest="verb", required=True)
    info = verbs.add_parser("info", help="topics, types, counts and times of a bag")
    info.add_argument("bag")
    info.set_defaults(handler=_bag_info)
    synth = verbs.add_parser("synth", help="render a synthetic multi-camera recording")
    synth.add_argument("--out", required=True, help="the .mcap file to write")
    synth.add_argument("--cameras", type=int, default=4)
    synth.add_argument("--frames", type=int, default=150)
    synth.add_argument("--fps", type=float, default=30.0)
    synth.add_argument("--width", type=int, default=320)
    synth.add_argument("--height", type=int, default=240)
    synth.add_argument("--raw", action="store_true", help="raw bgr8 images instead of JPEG")
    synth.add_argument("--quality", type=int, default=85, help="JPEG quality")
    synth.add_argument("--seed", type=int, default=0)
    synth.add_argument(
        "--people", type=int, default=1, help="people walking paths that cross (default 1)"
    )
    synth.add_argument(
        "--time-offsets",
        type=_milliseconds,
        metavar="MS,MS,...",
        help="each camera's clock offset in ms, one per camera: camera c stamps true time + "
        "offset c (default all 0; a negative first value needs --time-offsets=-33,0,...)",
    )
    synth.set_defaults(handler=_bag_synth)
    videos = verbs.add_parser(
        "from-videos", help="synchronised videos of a rig (+ calibration) into a bag"
    )
    videos.add_argument("videos", nargs="+", help="one video per camera, named after it")
    videos.add_argument("--calibration", help="intrinsics (and reference extrinsics) file")
    videos.add_argument("--out", required=True)
    videos.add_argument("--fps", type=float, help="override the videos' frame rate")
    videos.add_argument("--quality", type=int, default=90, help="JPEG quality")
    videos.add_argument("--max-frames", type=int, help="stop after this many frames")
    videos.add_argument(
        "--scale",
        type=float,
        default=1.0,
        help="resize the images by this factor (0-1]; camera_info's intrinsics follow",
    )
    videos.set_defaults(handler=_bag_from_videos)
    for verb, handler, text in (
        ("play", _bag_play, "publish a bag (BAG [--rate R] [--loop] [--clock] [--topics ...])"),
        ("record", _bag_record, "record topics into a bag until Ctrl-C (OUT [TOPIC ...])"),
    ):
        parser = verbs.add_parser(verb, help=text, add_help=False)
        parser.add_argument("rest", nargs=argparse.REMAINDER)
        parser.set_defaults(handler=handler)


def build_parser() -> argparse.ArgumentParser:
    """The ``epipose`` command line: one subcommand per verb, each with its handler."""
    from epipose_core.detectors.backends import BACKENDS  # numpy: imported when a command runs

    parser = argparse.ArgumentParser(
        prog="epipose", description="3D human pose from uncalibrated cameras (EpipolarPose)"
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    commands = parser.add_subparsers(dest="command", required=True)

    demo = commands.add_parser(
        "demo", help="self-calibrate a generated camera rig and report the errors"
    )
    demo.add_argument("--out", default="out/demo", help="folder for the picture and calibration")
    demo.add_argument("--cameras", type=int, default=4)
    demo.add_argument("--frames", type=int, default=300)
    demo.add_argument("--noise", type=float, default=1.5, help="2D noise in pixels")
    demo.add_argument("--seed", type=int, default=0)
    demo.set_defaults(handler=_demo)

    convert = commands.add_parser(
        "convert-calibration",
        help="convert between calibration formats (.json, .toml, .qca.txt, .yaml)",
    )
    convert.add_argument("source")
    convert.add_argument("target", help=".json (epipose), .toml (Pose2Sim) or .yaml (camera_info)")
    convert.add_argument("--units", default="m", help="what one unit of translation is")
    convert.set_defaults(handler=_convert_calibration)

    _add_bag_commands(commands)
    add_evaluation_commands(commands)
    add_live_command(commands)
    pipeline = commands.add_parser(
        "pipeline", help="run the nodes on a bag over DDS and record what they publish"
    )
    pipeline.add_argument("bag")
    pipeline.add_argument("--out", required=True, help="the .mcap file the outputs go to")
    pipeline.add_argument(
        "--detector",
        default="auto",
        choices=["auto", *BACKENDS],
        help="auto: ground_truth if the bag has it",
    )
    pipeline.add_argument(
        "--rate",
        type=float,
        default=0.0,
        help="replay speed; 0 (default): lockstep with the detector",
    )
    pipeline.add_argument("--params", help="ROS params YAML for the nodes (config/epipose.yaml)")
    pipeline.add_argument("--calibration-out", help="write the calibration here (.json/.toml)")
    pipeline.add_argument("--extrinsics", help="a known calibration: skip self-calibration")
    pipeline.add_argument("--noise", type=float, default=1.0, help="ground_truth noise, px")
    pipeline.add_argument("--record-images", action="store_true", help="copy images into OUT")
    pipeline.add_argument("--checkpoint", help="the torch detector's 2D checkpoint")
    pipeline.add_argument(
        "--no-learn", action="store_true", help="detect, calibrate and label only (no training)"
    )
    pipeline.add_argument(
        "--model",
        choices=["lifter", "image"],
        help="the monocular model kind (default: the params file's, else lifter: 2D keypoints "
        "to 3D; image: the paper's network on the crops)",
    )
    pipeline.add_argument(
        "--init-checkpoint",
        help="the image network's starting weights (e.g. a model trained on synthetic bags)",
    )
    pipeline.add_argument(
        "--model-checkpoint",
        help="no training: the inference node runs this trained model (another run's "
        "last.pt) on --inference-camera",
    )
    pipeline.add_argument(
        "--train-steps",
        type=int,
        help="training steps before inference (default: 28000 for the lifter, 40 for the "
        "image network)",
    )
    pipeline.add_argument(
        "--inference-camera", help="the camera the monocular model runs on (default: the last)"
    )
    pipeline.add_argument(
        "--training-dir", help="the trainer's store and checkpoints (default: OUT_training/)"
    )
    pipeline.add_argument(
        "--reference-calibration",
        metavar="CALIBRATION",
        help="score against this calibration of the rig, as epipose eval does (default: the "
        "bag's ground truth, when it has one)",
    )
    pipeline.add_argument(
        "--joints", nargs="+", metavar="PROTOCOL", help="joint protocols scored (epipose eval)"
    )
    pipeline.add_argument("--eval-dir", help="eval.json and figures (default: OUT_eval/)")
    pipeline.add_argument(
        "--inference-backend",
        default="torch",
        choices=["torch", "onnxruntime"],
        help="what runs the monocular model in the inference pass (onnxruntime: the trained "
        "checkpoint is exported beside it as .onnx first)",
    )
    pipeline.add_argument(
        "--ros-domain-id",
        type=int,
        metavar="ID",
        help="run the nodes on this DDS domain, discovered as the environment says (default: "
        "a private domain on this host only, unheard by a live rig or another run)",
    )
    pipeline.set_defaults(handler=_pipeline)

    calibrate = commands.add_parser("calibrate", help="self-calibrate a bag's cameras offline")
    calibrate.add_argument("bag")
    calibrate.add_argument("--out", default="calibration.json", help=".json, .toml or .yaml")
    calibrate.add_argument(
        "--detector",
        default="mediapipe",
        choices=[name for name, backend in BACKENDS.items() if not backend.needs_checkpoint],
    )
    calibrate.add_argument("--noise", type=float, default=1.0, help="ground_truth noise, px")
    calibrate.set_defaults(handler=_calibrate)

    label = commands.add_parser(
        "label", help="cache person crops and 3D pseudo-labels of a bag for training"
    )
    label.add_argument("bag")
    label.add_argument("--out", required=True, help="the folder for images/ and labels.npz")
    label.add_argument("--detector", default="mediapipe", choices=list(BACKENDS))
    label.add_argument("--checkpoint", help="the torch detector's 2D checkpoint")
    label.add_argument("--size", type=int, default=256, help="crop side in pixels")
    label.add_argument("--noise", type=float, default=1.0, help="ground_truth noise, px")
    label.set_defaults(handler=_label)

    training = commands.add_parser(
        "train", help="train the monocular 3D network on a label cache (resumes a run folder)"
    )
    training.add_argument("cache", help="the folder `epipose label` wrote")
    training.add_argument("--out", required=True, help="the run folder (checkpoints, curves)")
    training.add_argument(
        "--model",
        default="image",
        choices=["image", "lifter"],
        help="image: the paper's network on the crops; lifter: the keypoints to 3D",
    )
    training.add_argument("--epochs", type=int, default=140, help="image network")
    training.add_argument("--steps", type=int, default=3000, help="lifter steps (batch 256)")
    training.add_argument(
        "--batch-size",
        type=int,
        default=32,
        help="samples per step in each process: under torchrun the global batch is "
        "WORLD_SIZE x this",
    )
    training.add_argument(
        "--learning-rate",
        type=float,
        default=1e-3,
        help="Adam's rate (not rescaled for the global batch under torchrun)",
    )
    training.add_argument("--backbone", type=int, default=50, choices=[18, 34, 50])
    training.add_argument("--depth-bins", type=int, default=64)
    training.add_argument(
        "--targets",
        default="pseudo",
        choices=["pseudo", "truth"],
        help="pseudo: self-supervised; truth: the bag's ground truth",
    )
    training.add_argument(
        "--device",
        default="auto",
        help="auto (a GPU when present), cpu, cuda or cuda:1; under torchrun cuda means each "
        "process's cuda:LOCAL_RANK",
    )
    training.add_argument("--workers", type=int, default=2, help="data loader processes")
    training.add_argument("--seed", type=int, default=0)
    training.set_defaults(handler=_train)

    refinement = commands.add_parser(
        "refine", help="fit the refinement unit to a trained model (no 3D ground truth)"
    )
    refinement.add_argument("cache", help="the folder `epipose label` wrote")
    refinement.add_argument("--model", required=True, help="the monocular model (run/last.pt)")
    refinement.add_argument("--out", required=True, help="the refinement file to write")
    refinement.add_argument(
        "--mode",
        default="simulated",
        choices=["simulated", "pairs"],
        help="simulated (measured better): clean poses from random views + the model's fitted "
        "noise; pairs: the model's own poses against the cache's labels",
    )
    refinement.add_argument(
        "--mocap",
        help="clean poses for the simulated mode (.npz 'poses' (N, 17, 3), metres; any motion "
        "capture); default: the cache's pseudo-labels",
    )
    refinement.add_argument("--views", type=int, default=8, help="views per mocap pose")
    refinement.add_argument("--epochs", type=int, default=30)
    refinement.set_defaults(handler=_refine)

    export = commands.add_parser(
        "export", help="a monocular model checkpoint (either kind) to ONNX, dynamic batch"
    )
    export.add_argument("checkpoint", help="the model's checkpoint (run/last.pt)")
    export.add_argument("--out", required=True, help="the .onnx file to write")
    export.add_argument(
        "--opset", type=int, help="ONNX opset (default: epipose_core.models.export.OPSET, 18)"
    )
    export.set_defaults(handler=_export)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run one ``epipose`` command (``sys.argv`` when ``argv`` is None); its exit status, 2
    for an error it reports."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:2] in (["bag", "play"], ["bag", "record"]):
        # These hand their whole command line (options first, ROS arguments included) to the
        # player's and recorder's own parsers, which argparse.REMAINDER cannot do.
        rest = argparse.Namespace(rest=argv[2:])
        return (_bag_play if argv[1] == "play" else _bag_record)(rest)
    arguments = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if arguments.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    try:
        return arguments.handler(arguments)
    except (ValueError, OSError, RuntimeError) as error:
        print(f"epipose {arguments.command}: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
