"""ONNX export of the monocular models and an ONNX Runtime predictor that stands in for them.

``export_onnx`` writes either kind (image network or keypoint lifter) with torch's
``torch.export``-based exporter (``dynamo=True``; the TorchScript one cannot export the
lifter's in-place masks) at opset ``OPSET``, every input and the output with a dynamic batch
axis N, and the model's kind and config in the file's metadata, so the file alone says how to
feed it:

- image: input ``images`` (N, 3, S, S) float32, normalised as ``normalise_image`` makes it;
- lifter: inputs ``keypoints`` (N, J, 2) and ``confidence`` (N, J) float32, as
  ``lifter_inputs`` makes them;
- both: output ``joints`` (N, J, 3) float32, the same targets as the torch model's.

``load_onnx`` opens such a file as an ``OnnxPredictor``: numpy in, numpy out, with ``kind``
and ``config`` like the torch model's, on ONNX Runtime's CPU provider or, for ``cuda[:N]``,
its CUDA provider (onnxruntime-gpu). A file it cannot use raises ``CheckpointError`` naming
the file and the cause.
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
import logging
import os
import re
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .checkpoints import KINDS, CheckpointError, MonocularModel
from .integral import IntegralPoseNet, ModelConfig
from .lifter import LifterConfig

__all__ = [
    "INPUT_NAMES",
    "OPSET",
    "OUTPUT_NAME",
    "OnnxPredictor",
    "example_inputs",
    "export_onnx",
    "load_onnx",
    "onnx_providers",
    "torch_outputs",
]

logger = logging.getLogger(__name__)

# Opset 18: the newest that torch 2.14's exporter writes without a version conversion, run by
# ONNX Runtime >= 1.14 and TensorRT >= 8.6.
OPSET = 18
INPUT_NAMES = {"image": ("images",), "lifter": ("keypoints", "confidence")}
OUTPUT_NAME = "joints"
FORMAT = "epipose-onnx"
VERSION = 1
_DEVICE = re.compile(r"cpu|cuda(?::(\d+))?")


def example_inputs(
    model: MonocularModel, batch: int = 2, seed: int = 0
) -> tuple[torch.Tensor, ...]:
    """Random float32 inputs of the model's shapes on CPU: (batch, 3, S, S) images for the image
    network; (batch, J, 2) keypoints in [-0.5, 0.5) and (batch, J) confidences in (0.3, 1] for
    the lifter."""
    generator = torch.Generator().manual_seed(seed)
    if isinstance(model, IntegralPoseNet):
        size = model.config.input_size
        return (torch.randn(batch, 3, size, size, generator=generator),)
    joints = model.config.n_joints
    keypoints = torch.rand(batch, joints, 2, generator=generator) - 0.5
    confidence = 0.3 + 0.7 * torch.rand(batch, joints, generator=generator)
    return keypoints, confidence


def export_onnx(model: MonocularModel, path: str | Path, opset: int = OPSET) -> Path:
    """Write ``model`` (either kind) to ``path`` as ONNX with a dynamic batch axis.

    The model is exported from a CPU copy in eval mode (the given one is left as it is); the
    file is written atomically, so an inference node watching ``path`` never reads half of it.

    Raises:
        CheckpointError: the model is not one of KINDS, an opset below OPSET or one the
            exporter cannot convert to, or the exporter fails (its message).
    """
    path = Path(path)
    if getattr(model, "kind", None) not in KINDS:
        raise CheckpointError(f"{path}: not written: {type(model).__name__} is not in {KINDS}")
    if opset < OPSET:  # the exporter would quietly write OPSET instead
        raise CheckpointError(
            f"{path}: not written: torch's exporter writes opset {OPSET} or newer"
        )
    cpu_model = copy.deepcopy(model).cpu().eval()
    inputs = example_inputs(cpu_model)
    names = INPUT_NAMES[cpu_model.kind]
    batch = torch.export.Dim("batch")
    try:
        # The exporter prints its progress and warns about its own internals: neither is ours.
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            program = torch.onnx.export(
                cpu_model,
                inputs,
                input_names=list(names),
                output_names=[OUTPUT_NAME],
                opset_version=opset,
                dynamo=True,
                dynamic_shapes=tuple({0: batch} for _ in names),
            )
    except Exception as error:  # the exporter raises many types; all mean "not exported"
        raise CheckpointError(
            f"{path}: not written: torch.onnx.export failed: {type(error).__name__}: {error}"
        ) from error
    assert program is not None  # torch.onnx.export returns None only when dynamo=False
    written = program.model.opset_imports.get("")
    if written != opset:
        raise CheckpointError(
            f"{path}: not written: asked for opset {opset}, the exporter made {written}"
        )
    program.model.metadata_props.update(
        {
            "epipose.format": FORMAT,
            "epipose.version": str(VERSION),
            "epipose.kind": cpu_model.kind,
            "epipose.config": json.dumps(cpu_model.config.to_dict()),
        }
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    descriptor, temporary = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    os.close(descriptor)
    try:
        program.save(temporary, external_data=False)  # one file: the weights inside
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    logger.info("exported a %s model to %s (opset %d)", cpu_model.kind, path, opset)
    return path


def onnx_providers(device: str) -> list[str | tuple[str, dict]]:
    """ONNX Runtime execution providers for ``device``: 'cpu', or 'cuda' / 'cuda:N' (CUDA,
    with the CPU for what CUDA cannot run).

    Raises:
        ValueError: another device name, or CUDA asked for where this onnxruntime has none.
    """
    import onnxruntime

    match = _DEVICE.fullmatch(str(device))
    if match is None:
        raise ValueError(f"device '{device}': the onnxruntime backend runs on 'cpu' or 'cuda[:N]'")
    if device == "cpu":
        return ["CPUExecutionProvider"]
    available = onnxruntime.get_available_providers()
    if "CUDAExecutionProvider" not in available:
        raise ValueError(
            f"device '{device}' asked for, but onnxruntime {onnxruntime.__version__} has no CUDA "
            f"provider (it has {available}; install onnxruntime-gpu); use cpu"
        )
    index = int(match.group(1) or 0)
    return [("CUDAExecutionProvider", {"device_id": index}), "CPUExecutionProvider"]


@dataclass(frozen=True)
class _Metadata:
    kind: str
    config: ModelConfig | LifterConfig


def _read_metadata(path: Path, metadata: dict[str, str]) -> _Metadata:
    if metadata.get("epipose.format") != FORMAT:
        raise CheckpointError(
            f"{path}: an ONNX model without epipose's metadata: not written by `epipose export`"
        )
    if metadata.get("epipose.version") != str(VERSION):
        raise CheckpointError(
            f"{path}: epipose ONNX version {metadata.get('epipose.version')} is not {VERSION}"
        )
    kind = metadata.get("epipose.kind")
    if kind not in KINDS:
        raise CheckpointError(f"{path}: unknown model kind {kind!r} (known: {list(KINDS)})")
    try:
        config = KINDS[kind][1](**json.loads(metadata.get("epipose.config", "")))
    except (TypeError, ValueError) as error:
        raise CheckpointError(f"{path}: a {kind} model with a bad config: {error}") from error
    return _Metadata(kind, config)


class OnnxPredictor:
    """An exported model on ONNX Runtime, called like the torch model but with numpy arrays:
    ``predictor(images)`` (N, 3, S, S) or ``predictor(keypoints, confidence)`` (N, J, 2) and
    (N, J) -> (N, J, 3) float32 joints. ``kind``, ``config`` and ``path`` describe it; each
    call runs in the calling thread."""

    def __init__(self, path: Path, session, metadata: _Metadata):
        self.path, self.kind, self.config = path, metadata.kind, metadata.config
        self._session = session
        self.providers: list[str] = session.get_providers()

    def input_shapes(self, batch: int) -> tuple[tuple[int, ...], ...]:
        """The shape of each input for ``batch`` samples."""
        if isinstance(self.config, ModelConfig):  # kind "image"
            return ((batch, 3, self.config.input_size, self.config.input_size),)
        return (batch, self.config.n_joints, 2), (batch, self.config.n_joints)

    def __call__(self, *inputs: np.ndarray) -> np.ndarray:
        """The (N, J, 3) float32 joints of (N, 3, S, S) images or of (N, J, 2) keypoints and
        (N, J) confidences, as ``input_shapes`` says; ValueError for other shapes."""
        names = INPUT_NAMES[self.kind]
        if len(inputs) != len(names) or not inputs or np.ndim(inputs[0]) < 1:
            raise ValueError(f"a {self.kind} model takes {len(names)} arrays {names}")
        expected = self.input_shapes(len(inputs[0]))
        shapes = tuple(np.shape(array) for array in inputs)
        if shapes != expected:
            raise ValueError(f"{names} must have shapes {expected}, got {shapes}")
        feed = {
            name: np.ascontiguousarray(array, dtype=np.float32)
            for name, array in zip(names, inputs)
        }
        return self._session.run([OUTPUT_NAME], feed)[0]


def load_onnx(path: str | Path, device: str = "cpu", threads: int = 0) -> OnnxPredictor:
    """An ``OnnxPredictor`` of a file ``export_onnx`` wrote.

    Args:
        path: the .onnx file.
        device: 'cpu' or 'cuda[:N]' (see ``onnx_providers``).
        threads: ONNX Runtime's intra-op threads; 0: its default (one per physical core).

    Raises:
        CheckpointError: no such file, a file ONNX Runtime cannot read (truncated, corrupt or
            not ONNX, e.g. a torch checkpoint), one not exported by epipose, or a device this
            onnxruntime cannot use.
    """
    import onnxruntime

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such ONNX model file")
    try:
        providers = onnx_providers(device)
    except ValueError as error:
        raise CheckpointError(f"{path}: not loaded: {error}") from error
    with path.open("rb") as stream:
        if stream.read(2) == b"PK":  # a zip: torch.save's format
            raise CheckpointError(
                f"{path}: a torch checkpoint, not an ONNX model: export it with "
                f"`epipose export {path} --out MODEL.onnx`"
            )
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = threads
    options.log_severity_level = 3  # errors only: the cause comes back in our error
    try:
        session = onnxruntime.InferenceSession(str(path), options, providers=providers)
    except Exception as error:  # onnxruntime's errors derive from Exception only
        raise CheckpointError(
            f"{path}: not a readable ONNX model (truncated or corrupt?): "
            f"{type(error).__name__}: {error}"
        ) from error
    metadata = _read_metadata(path, session.get_modelmeta().custom_metadata_map)
    inputs = tuple(argument.name for argument in session.get_inputs())
    outputs = tuple(argument.name for argument in session.get_outputs())
    if inputs != INPUT_NAMES[metadata.kind] or outputs != (OUTPUT_NAME,):
        raise CheckpointError(
            f"{path}: a {metadata.kind} model must take {INPUT_NAMES[metadata.kind]} and give "
            f"({OUTPUT_NAME!r},), this one takes {inputs} and gives {outputs}"
        )
    return OnnxPredictor(path, session, metadata)


def torch_outputs(model: MonocularModel, *inputs: np.ndarray) -> np.ndarray:
    """(N, J, 3) float32 outputs of the torch ``model`` for numpy inputs (no gradients), on
    the model's device: the reference an ``OnnxPredictor`` is compared with."""
    device = next(model.parameters()).device
    with torch.no_grad():
        tensors = tuple(
            torch.from_numpy(np.asarray(array, np.float32)).to(device) for array in inputs
        )
        return model(*tensors).cpu().numpy()
