"""Training while the rig runs: an on-disk sample store that only grows, and a trainer that
takes one step at a time from it and checkpoints so that a kill loses no more than the steps
since the last checkpoint.

The store is a folder of ``0000042.jpg`` (the person crop) + ``0000042.npz`` (targets (17, 3),
confidence (17,), camera, stamp, and what a keypoint lifter trains on: keypoints (17, 2) in crop
pixels with their confidence, the label in the camera's frame, the crop and K) pairs. The
``.npz`` is written last and atomically, so a sample without one was cut off by a crash and is
ignored; memory holds only the sample numbers, however long the node runs.
"""

from __future__ import annotations

import logging
import os
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from ..models import (
    IntegralPoseNet,
    ModelConfig,
    load_checkpoint,
    read_checkpoint,
    save_checkpoint,
)
from ..models.checkpoints import CheckpointError, restore_rng_state, rng_state
from ..models.integral import normalise_image
from .dataset import Augmentation
from .samples import Sample
from .trainer import apply_if_finite, weighted_smooth_l1

__all__ = ["OnlineTrainer", "SampleStore", "StepwiseTrainer"]

logger = logging.getLogger(__name__)


class SampleStore:
    """The on-disk sample store in ``folder`` (see the module's text); it only grows, and its
    length is the number of complete samples."""

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self._numbers = sorted(int(path.stem) for path in self.folder.glob("*.npz"))
        self._next = (self._numbers[-1] + 1) if self._numbers else 0

    def __len__(self) -> int:
        return len(self._numbers)

    def append(
        self, crop_bgr: np.ndarray, sample: Sample, camera: int, stamp_ns: int, K: np.ndarray
    ) -> int:
        """Writes one sample (the crop as JPEG, then its ``.npz`` atomically); returns its
        number."""
        number = self._next
        self._next += 1
        stem = self.folder / f"{number:07d}"
        if not cv2.imwrite(
            str(stem.with_suffix(".jpg")), crop_bgr, [cv2.IMWRITE_JPEG_QUALITY, 95]
        ):
            raise OSError(f"could not write {stem.with_suffix('.jpg')}")
        descriptor, temporary = tempfile.mkstemp(dir=self.folder, suffix=".partial")
        with os.fdopen(descriptor, "wb") as stream:
            np.savez(
                stream,
                targets=sample.targets,
                confidence=sample.weights,
                keypoints=sample.keypoints,
                keypoint_confidence=sample.keypoint_confidence,
                label_camera=sample.joints_camera,
                crop_corner=sample.crop.corner,
                crop_side=sample.crop.side,
                K=K,
                camera=camera,
                stamp=stamp_ns,
            )
        os.replace(temporary, stem.with_suffix(".npz"))
        self._numbers.append(number)
        return number

    def arrays(self, position: int) -> dict[str, np.ndarray]:
        """Everything the ``.npz`` of the sample at ``position`` holds."""
        stem = self.folder / f"{self._numbers[position]:07d}"
        with np.load(stem.with_suffix(".npz")) as arrays:
            return {name: arrays[name] for name in arrays.files}

    def sample(self, position: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(crop pixels, targets (J, 3), weights (J,)) of the sample at ``position``."""
        arrays = self.arrays(position)
        stem = self.folder / f"{self._numbers[position]:07d}"
        image = cv2.imread(str(stem.with_suffix(".jpg")), cv2.IMREAD_COLOR)
        if image is None:
            raise ValueError(f"{stem}.jpg is missing or damaged")
        return image, arrays["targets"], arrays["confidence"]


class StepwiseTrainer:
    """What both step-at-a-time trainers share: a model and its Adam optimizer, the run
    folder's ``last.pt`` (resumed when present, written by ``save``), and the step's
    bookkeeping (a non-finite step is counted in ``skipped_steps``, never applied)."""

    def __init__(
        self, model, run_folder: str | Path, batch_size: int, learning_rate: float, seed: int
    ):
        self.checkpoint = Path(run_folder) / "last.pt"
        self.batch_size = batch_size
        self.model = model
        self.device = next(model.parameters()).device
        # one fused kernel for all the parameters: torch's default on a CPU is a loop over
        # them, 3 ms of the lifter's 24 ms step
        fused = self.device.type in ("cpu", "cuda")
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=learning_rate, fused=fused)
        self.rng = np.random.default_rng(seed)
        self.step_count, self.last_loss, self.images_per_s = 0, float("nan"), 0.0
        self.skipped_steps = 0  # steps whose loss or gradients were not finite

    def _resume(self) -> None:
        saved = read_checkpoint(self.checkpoint, map_location=self.device)
        same = saved.get("kind", "image") == self.model.kind and saved.get("training")
        if not same or type(self.model.config)(**saved["config"]) != self.model.config:
            raise CheckpointError(
                f"{self.checkpoint} was made for another model; use another run folder"
            )
        self.model.load_state_dict(saved["model"])
        self.optimizer.load_state_dict(saved["training"]["optimizer"])
        restore_rng_state(saved["training"]["rng"])
        self.step_count = saved["training"]["step"]
        self.skipped_steps = saved["training"].get("skipped_steps", 0)
        self.rng = np.random.default_rng(saved["training"]["seed_sequence"])
        logger.info("resumed %s at step %d", self.checkpoint, self.step_count)

    def _finish_step(self, loss: torch.Tensor, started: float) -> float:
        """Apply ``loss``'s step if it is finite; the counters; the last applied loss."""
        if apply_if_finite(loss, self.model, self.optimizer):
            self.last_loss = float(loss.detach())
        else:
            self.skipped_steps += 1
        self.step_count += 1
        self.images_per_s = self.batch_size / (time.perf_counter() - started)
        return self.last_loss

    def save(self, **training) -> Path:
        """Writes the run folder's ``last.pt`` atomically: the model, the optimizer, the step
        counts, the random states and ``training``; returns its path."""
        return save_checkpoint(
            self.checkpoint,
            self.model,
            {
                "optimizer": self.optimizer.state_dict(),
                "step": self.step_count,
                "skipped_steps": self.skipped_steps,
                "rng": rng_state(),
                "seed_sequence": int(self.rng.integers(2**31)),
                **training,
            },
        )


class OnlineTrainer(StepwiseTrainer):
    """The image network, one Adam step at a time on random batches of a growing store."""

    def __init__(
        self,
        store: SampleStore,
        run_folder: str | Path,
        config: ModelConfig,
        batch_size: int = 32,
        learning_rate: float = 1e-3,
        device: str = "cpu",
        seed: int = 0,
        init_checkpoint: str | Path | None = None,
    ):
        """``init_checkpoint``: weights to start from (a model of the same config, e.g. one
        trained on synthetic bags) when ``run_folder`` holds no checkpoint to resume."""
        torch.manual_seed(seed)
        model = IntegralPoseNet(config).to(torch.device(device))
        super().__init__(model, run_folder, batch_size, learning_rate, seed)
        self.store = store
        self.augmentation = Augmentation()
        if self.checkpoint.exists():
            self._resume()
        elif init_checkpoint:
            start = load_checkpoint(init_checkpoint, map_location=self.device, expected=config)
            if start.config != config:
                raise CheckpointError(
                    f"{init_checkpoint}: made for {start.config}, not {config}; start from a "
                    "model of the same input size and joint order"
                )
            self.model.load_state_dict(start.state_dict())
            logger.info("starting from the weights of %s", init_checkpoint)

    @property
    def min_samples(self) -> int:
        """Samples needed before a step: one batch, drawn without replacement."""
        return self.batch_size

    def step(self) -> float:
        """One step on a random batch; returns its loss. A step whose loss or gradients are
        not finite is counted in ``skipped_steps`` and not applied."""
        if len(self.store) < self.batch_size:
            raise ValueError(
                f"{len(self.store)} samples is fewer than one batch of {self.batch_size}"
            )
        started = time.perf_counter()
        positions = self.rng.choice(len(self.store), self.batch_size, replace=False)
        images, targets, weights = [], [], []
        for position in positions:
            image, target, confidence = self.store.sample(int(position))
            image, target = self.augmentation.apply(image, target.astype(float), self.rng)
            images.append(normalise_image(image))
            targets.append(torch.from_numpy(target.astype(np.float32)))
            weights.append(torch.from_numpy(confidence.astype(np.float32)))
        self.model.train()
        loss = weighted_smooth_l1(
            self.model(torch.stack(images).to(self.device)),
            torch.stack(targets).to(self.device),
            torch.stack(weights).to(self.device),
        )
        return self._finish_step(loss, started)
