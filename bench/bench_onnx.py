"""torch eager against ONNX Runtime for both monocular model kinds, at batch 1 on the CPU.

For the keypoint lifter (LifterConfig's defaults) and the image network (ResNet-18 at 128 px,
64 depth bins: the trainer node's defaults), each with random weights unless a checkpoint is
given: export with ``epipose_core.models.export`` (opset 18, dynamic batch), then in one run

- the max abs difference of the outputs (crop-normalised targets, about [-0.5, 0.5)) over
  every cam0 frame of a committed bag: the inference node's own inputs, crops or lifter
  inputs around the projected ground truth;
- frames/s at batch 1, torch eager (``torch.no_grad``, numpy in and out, as the inference node
  calls it) and onnxruntime (CPU provider), both warm, with the same thread count: the median
  of ``--runs`` runs each, the two alternating so that both see the same machine.

    .venv/bin/python bench/bench_onnx.py [--runs 5] [--seconds 1.0] [--threads 1,2] [--profile]

``--profile`` adds where the image network's time goes (torch: the ResNet and deconvolutions
against the soft-argmax; onnxruntime: its profiler's time by operator type).
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import onnxruntime
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from epipose_core.models import (  # noqa: E402
    IntegralPoseNet,
    KeypointLifter,
    LifterConfig,
    ModelConfig,
    lifter_inputs,
    load_checkpoint,
    normalise_image,
)
from epipose_core.models.export import OPSET, export_onnx, load_onnx  # noqa: E402
from epipose_core.models.integral import soft_argmax  # noqa: E402
from epipose_core.training.targets import crop_around, crop_image  # noqa: E402
from epipose_ros import conversions  # noqa: E402
from epipose_ros.bag.reader import BagReader  # noqa: E402
from epipose_ros.commands.offline import read_rig  # noqa: E402


def bag_inputs(bag: Path, kind: str, size: int) -> tuple[np.ndarray, ...]:
    """The inference node's inputs for every cam0 image of ``bag`` with ground truth: (F, 3,
    size, size) normalised crops, or (F, 17, 2) lifter keypoints and (F, 17) confidences."""
    rig = read_rig(bag)
    camera = rig.reference[0]
    rows = []
    for message in BagReader(bag).messages(topics=[rig.image_topics[0]]):
        stamp = conversions.stamp_to_ns(message.message.header.stamp)
        if stamp not in rig.ground_truth:
            continue
        keypoints = camera.project(rig.ground_truth[stamp][0])
        confidence = np.ones(len(keypoints))
        crop = crop_around(keypoints, confidence, size if kind == "image" else 1.0)
        if kind == "image":
            pixels = conversions.image_message_to_array(message.message)
            rows.append((normalise_image(crop_image(pixels, crop)).numpy(),))
        else:
            rows.append(lifter_inputs(crop.to_crop(keypoints), confidence, crop.size))
    return tuple(np.stack(column) for column in zip(*rows))


def spread_image_model() -> IntegralPoseNet:
    """A random ResNet-18 image network (128 px, 64 depth bins) whose joints spread over the
    crop like a trained model's: a fresh head puts every joint at the centre, where any two
    backends agree."""
    model = IntegralPoseNet(ModelConfig(backbone=18, depth_bins=64, input_size=128))
    with torch.no_grad():
        for module in model.deconv_layers.modules():
            if isinstance(module, torch.nn.ConvTranspose2d):
                torch.nn.init.kaiming_normal_(module.weight)
        model.final_layer.weight.normal_(std=5)
    return model.eval()


def frames_per_second(call: Callable[[], object], seconds: float) -> float:
    """Calls per second of ``call`` over about ``seconds`` (the count set by a first timing)."""
    started = time.perf_counter()
    call()
    count = max(1, int(seconds / max(time.perf_counter() - started, 1e-6)))
    started = time.perf_counter()
    for _ in range(count):
        call()
    return count / (time.perf_counter() - started)


def measure(
    model: torch.nn.Module, onnx_path: Path, inputs: tuple[np.ndarray, ...], arguments
) -> list[str]:
    """Table rows, one per thread count: frames/s of both backends at batch 1 and the max
    abs difference of their outputs over all of ``inputs`` (the first axis is the batch)."""
    with torch.no_grad():
        reference = model(*(torch.from_numpy(array) for array in inputs)).numpy()
    difference = float(np.abs(load_onnx(onnx_path)(*inputs) - reference).max())
    one = tuple(array[:1] for array in inputs)
    rows = []
    for threads in arguments.threads:
        torch.set_num_threads(threads)
        predictor = load_onnx(onnx_path, threads=threads)

        def eager(one=one) -> np.ndarray:
            with torch.no_grad():
                return model(*(torch.from_numpy(array) for array in one)).numpy()

        def runtime(one=one, predictor=predictor) -> np.ndarray:
            return predictor(*one)

        for _ in range(20):  # warm: allocators, caches, onnxruntime's first-run planning
            eager(), runtime()
        rates = {"torch": [], "onnxruntime": []}
        for _ in range(arguments.runs):
            rates["torch"].append(frames_per_second(eager, arguments.seconds))
            rates["onnxruntime"].append(frames_per_second(runtime, arguments.seconds))
        torch_rate = statistics.median(rates["torch"])
        onnx_rate = statistics.median(rates["onnxruntime"])
        rows.append(
            f"| {model.kind} | {threads} | {torch_rate:,.0f} | {onnx_rate:,.0f} | "
            f"{onnx_rate / torch_rate:.2f}x | {difference:.1e} |"
        )
    return rows


def milliseconds(call: Callable[[], object], calls: int = 30) -> float:
    """Mean ms of ``call`` over ``calls`` calls after five warm ones."""
    for _ in range(5):
        call()
    started = time.perf_counter()
    for _ in range(calls):
        call()
    return 1000 * (time.perf_counter() - started) / calls


def profile_image(model: IntegralPoseNet, onnx_path: Path, image: np.ndarray) -> str:
    """Where a batch-1 forward of the image network goes on one thread: torch's ResNet and
    deconvolutions (``volume``) and its soft-argmax, and onnxruntime's time by operator type
    (its own profiler). ``image``: (1, 3, S, S)."""
    torch.set_num_threads(1)
    tensor = torch.from_numpy(image)
    config = model.config
    with torch.no_grad():
        total = milliseconds(lambda: model(tensor))
        convolutions = milliseconds(lambda: model.volume(tensor))
        volume = model.volume(tensor)
        head = milliseconds(lambda: soft_argmax(volume, config.n_joints, config.depth_bins))
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = 1
    options.enable_profiling = True
    options.profile_file_prefix = str(onnx_path.with_suffix(""))
    session = onnxruntime.InferenceSession(str(onnx_path), options, ["CPUExecutionProvider"])
    feed = {"images": image}
    runtime = milliseconds(lambda: session.run(None, feed))
    events = json.loads(Path(session.end_profiling()).read_text())
    by_operator: collections.Counter = collections.Counter()
    for event in events:
        if event.get("cat") == "Node" and event["name"].endswith("_kernel_time"):
            by_operator[event["args"]["op_name"]] += event["dur"] / 1000 / 35  # 5 + 30 runs
    largest = by_operator.most_common(4)
    operators = ", ".join(f"{name} {ms:.1f}" for name, ms in largest)
    rest = runtime - sum(ms for _, ms in largest)
    return (
        f"image network, batch 1, 1 thread: torch eager {total:.1f} ms (ResNet + "
        f"deconvolutions {convolutions:.1f}, soft-argmax {head:.1f}); onnxruntime "
        f"{runtime:.1f} ms ({operators}, the rest {rest:.1f})"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--bag", type=Path, default=ROOT / "bags" / "tiny.mcap")
    parser.add_argument("--lifter", help="a lifter checkpoint (default: random weights)")
    parser.add_argument("--image", help="an image-network checkpoint (default: random)")
    parser.add_argument("--runs", type=int, default=5, help="timed runs per backend")
    parser.add_argument("--seconds", type=float, default=1.0, help="length of one run")
    parser.add_argument(
        "--threads",
        type=lambda text: [int(value) for value in text.split(",")],
        default=sorted({1, os.cpu_count() or 1}),
        help="intra-op threads of both backends, comma-separated (default: 1 and all cores)",
    )
    parser.add_argument(
        "--profile", action="store_true", help="also where the image network's time goes"
    )
    arguments = parser.parse_args()
    torch.manual_seed(0)
    models = {
        "lifter": load_checkpoint(arguments.lifter)
        if arguments.lifter
        else KeypointLifter(LifterConfig()).eval(),
        "image": load_checkpoint(arguments.image) if arguments.image else spread_image_model(),
    }
    print(
        f"torch {torch.__version__}, onnxruntime {onnxruntime.__version__}, opset {OPSET}, "
        f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}; batch 1, median of "
        f"{arguments.runs} runs of {arguments.seconds:g} s each; inputs: {arguments.bag.name}'s "
        "cam0 frames"
    )
    print()
    print(
        "| model | threads | torch eager frames/s | onnxruntime frames/s | ratio | max abs diff |"
    )
    print("| --- | --- | --- | --- | --- | --- |")
    with tempfile.TemporaryDirectory() as folder:
        for kind, model in models.items():
            size = model.config.input_size if kind == "image" else 1
            inputs = bag_inputs(arguments.bag, kind, size)
            onnx_path = export_onnx(model, Path(folder) / f"{kind}.onnx")
            for row in measure(model, onnx_path, inputs, arguments):
                print(row, flush=True)
        if arguments.profile:
            image = bag_inputs(arguments.bag, "image", models["image"].config.input_size)[0]
            profile = profile_image(models["image"], Path(folder) / "image.onnx", image[:1])
    print()
    print(
        "lifter: LifterConfig() (512 wide, 2 blocks); image: ResNet-18, 128 px, 64 depth bins; "
        f"load average at the end {os.getloadavg()[0]:.2f}"
    )
    if arguments.profile:
        print(profile)


if __name__ == "__main__":
    main()
