"""Checkpoints: the project's own (config + weights + training state, written atomically) and
the EpipolarPose authors' released files.

Ours is a dict ``{"format": "epipose-checkpoint", "version": 1, "kind": "image" or "lifter",
"config": ModelConfig or LifterConfig fields, "model": state dict, "training": {...} or None}``
(a file without "kind" is an image model, as every file before the lifter was). The training
part holds what resuming needs: optimizer and scheduler state, epoch, step and the RNG states
of torch, numpy and Python.

The authors' files are a bare state dict or one under ``"state_dict"``, with or without
DataParallel's ``module.`` prefix; the architecture is read off the weights: Bottleneck blocks
(``layer1.0.conv3``) mean ResNet-50, BasicBlocks ResNet-18 or -34 by the number of ``layer3``
blocks; ``final_layer`` has J x D outputs (their H36M models 17 x 64, self-supervised 16 x 64
in MPII order, the MPII 2D model 16 x 1).
"""

from __future__ import annotations

import io
import os
import pickle
import random
import tempfile
import zipfile
from collections import OrderedDict
from pathlib import Path

import numpy as np
import torch

from .devices import check_device
from .integral import IntegralPoseNet, ModelConfig
from .lifter import KeypointLifter, LifterConfig

MonocularModel = IntegralPoseNet | KeypointLifter
KINDS = {"image": (IntegralPoseNet, ModelConfig), "lifter": (KeypointLifter, LifterConfig)}

__all__ = [
    "KINDS",
    "CheckpointError",
    "MonocularModel",
    "config_from_state_dict",
    "load_checkpoint",
    "non_finite_tensors",
    "read_checkpoint",
    "restore_rng_state",
    "rng_state",
    "save_checkpoint",
]

FORMAT = "epipose-checkpoint"
VERSION = 1
_DEPTH_BINS = 64


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the text names the file and the reason."""


def rng_state() -> dict:
    """The torch, numpy and Python random generators' states, as a checkpoint keeps them."""
    return {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
    }


def restore_rng_state(state: dict) -> None:
    """Sets the three generators back to a ``state`` of :func:`rng_state`."""
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


def non_finite_tensors(state_dict: dict) -> list[str]:
    """The names of the floating-point tensors of ``state_dict`` that hold a NaN or inf."""
    return [
        name
        for name, value in state_dict.items()
        if torch.is_tensor(value) and value.is_floating_point() and not torch.isfinite(value).all()
    ]


def save_checkpoint(
    path: str | Path,
    model: MonocularModel,
    training: dict | None = None,
) -> Path:
    """Write ``model`` (and optional training state) to ``path`` atomically: a crash while
    writing leaves the previous checkpoint, never half a file. A model with non-finite weights
    is refused (CheckpointError), so the file on disk stays the last good one."""
    path = Path(path)
    broken = non_finite_tensors(model.state_dict())
    if broken:
        raise CheckpointError(
            f"{path}: not written: the model has non-finite weights in {len(broken)} tensors "
            f"({', '.join(broken[:3])}); the previous checkpoint is kept"
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "kind": model.kind,
        "config": model.config.to_dict(),
        "model": model.state_dict(),
        "training": training,
    }
    descriptor, temporary = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(descriptor, "wb") as stream:
            torch.save(payload, stream)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    return path


def read_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict:
    """The raw content of a checkpoint file, with a clear error for a damaged one."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    if isinstance(map_location, str | torch.device):
        try:  # a missing GPU would otherwise fail in the unpickler, like a corrupt file
            check_device(str(map_location))
        except ValueError as error:
            raise CheckpointError(f"{path}: not loaded: {error}") from error
    try:
        # weights_only=False: our files hold numpy RNG state; only load files you trust.
        return torch.load(path, map_location=map_location, weights_only=False)
    except (
        RuntimeError,
        EOFError,
        pickle.UnpicklingError,
        zipfile.BadZipFile,
        OSError,
        io.UnsupportedOperation,
    ) as error:
        raise CheckpointError(
            f"{path}: not a readable torch checkpoint (truncated or corrupt?): {error}"
        ) from error


def _strip_module_prefix(state_dict: dict) -> OrderedDict:
    keys = list(state_dict)
    if keys and all(key.startswith("module.") for key in keys):
        return OrderedDict((key[len("module.") :], value) for key, value in state_dict.items())
    return OrderedDict(state_dict)


def config_from_state_dict(state_dict: dict, input_size: int = 256) -> ModelConfig:
    """The architecture of an authors'-style state dict, read off its keys and shapes."""
    if "final_layer.weight" not in state_dict or "layer3.0.conv1.weight" not in state_dict:
        some = sorted(state_dict)[:5]
        raise CheckpointError(
            f"not an Integral Pose ResNet state dict: no final_layer / layer3 keys (has {some})"
        )
    bottleneck = "layer1.0.conv3.weight" in state_dict
    layer3_blocks = len({key.split(".")[1] for key in state_dict if key.startswith("layer3.")})
    backbones = {(True, 6): 50, (False, 2): 18, (False, 6): 34}
    if (bottleneck, layer3_blocks) not in backbones:
        raise CheckpointError(
            f"unsupported ResNet: {'Bottleneck' if bottleneck else 'BasicBlock'} blocks with "
            f"{layer3_blocks} in layer3 (18, 34 and 50 are supported)"
        )
    outputs = int(state_dict["final_layer.weight"].shape[0])
    if outputs % _DEPTH_BINS == 0 and outputs // _DEPTH_BINS in (16, 17):
        n_joints, depth_bins = outputs // _DEPTH_BINS, _DEPTH_BINS
    else:
        n_joints, depth_bins = outputs, 1
    return ModelConfig(
        backbone=backbones[(bottleneck, layer3_blocks)],
        n_joints=n_joints,
        depth_bins=depth_bins,
        input_size=input_size,
        joint_order="h36m" if n_joints == 17 else "mpii",
        deconv_bias="deconv_layers.0.bias" in state_dict,
    )


def _load_weights(model: MonocularModel, state_dict: dict, path: Path) -> None:
    expected = model.state_dict()
    missing = [key for key in expected if key not in state_dict]
    unexpected = [key for key in state_dict if key not in expected]
    wrong = [
        f"{key} {tuple(state_dict[key].shape)} vs {tuple(value.shape)}"
        for key, value in expected.items()
        if key in state_dict and tuple(state_dict[key].shape) != tuple(value.shape)
    ]
    if missing or unexpected or wrong:
        raise CheckpointError(
            f"{path}: does not fit a {model.kind} model {model.config}: "
            f"missing {missing[:4]}, unexpected {unexpected[:4]}, wrong shapes {wrong[:4]}"
        )
    broken = non_finite_tensors(state_dict)
    if broken:
        raise CheckpointError(
            f"{path}: non-finite weights (NaN or inf) in {len(broken)} tensors "
            f"({', '.join(broken[:3])}): the training that wrote it diverged"
        )
    model.load_state_dict(state_dict)


def load_checkpoint(
    path: str | Path,
    map_location: str | torch.device = "cpu",
    expected: ModelConfig | None = None,
) -> MonocularModel:
    """A ready model (eval mode) from one of our checkpoints (either kind) or an authors' file.

    ``expected``: refuse a checkpoint whose kind, joints, depth bins or backbone differ from it.
    """
    path = Path(path)
    content = read_checkpoint(path, map_location)
    kind = "image"
    if isinstance(content, dict) and content.get("format") == FORMAT:
        if content.get("version") != VERSION:
            raise CheckpointError(
                f"{path}: checkpoint version {content.get('version')} is not "
                f"{VERSION}; this epipose cannot read it"
            )
        kind = content.get("kind", "image")
        if kind not in KINDS:
            raise CheckpointError(f"{path}: unknown model kind {kind!r} (known: {list(KINDS)})")
        try:
            config = KINDS[kind][1](**content["config"])
        except (TypeError, ValueError) as error:
            raise CheckpointError(f"{path}: a {kind} model with a bad config: {error}") from error
        state_dict = content["model"]
    elif isinstance(content, dict):
        state_dict = _strip_module_prefix(content.get("state_dict", content))
        config = config_from_state_dict(state_dict)
    else:
        raise CheckpointError(f"{path}: holds a {type(content).__name__}, not a state dict")
    if expected is not None:
        if kind != "image":
            raise CheckpointError(f"{path}: a {kind} model, expected an image model")
        differences = {
            field: (getattr(config, field), getattr(expected, field))
            for field in ("backbone", "n_joints", "depth_bins")
            if getattr(config, field) != getattr(expected, field)
        }
        if differences:
            raise CheckpointError(
                f"{path}: made for another model, (file, expected): {differences}"
            )
    model = KINDS[kind][0](config)
    _load_weights(model, state_dict, path)
    model.to(map_location)
    return model.eval()
