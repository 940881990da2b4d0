"""The training loop of the paper: smooth L1 on the soft-argmax output, Adam at 1e-3 with x0.1
steps at 90/140 and 120/140 of the run, batch 32.

``train`` writes into its run folder: ``last.pt`` (our checkpoint with the optimizer,
scheduler, epoch and RNG state, atomically after every epoch), ``loss.csv`` (one row per
epoch) and ``loss.png``. Started again on the same folder it resumes from ``last.pt``.

Started by torchrun (``WORLD_SIZE`` > 1) it trains with DistributedDataParallel: each process
takes its share of every epoch, ``options.batch_size`` is per process and the learning rate is
not rescaled; only rank 0 writes the run folder (the loss is the mean over all processes) and
every process resumes from the same ``last.pt``, so on several machines the run folder must be
shared. See ``distributed``.
"""

from __future__ import annotations

import csv
import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ..models import IntegralPoseNet, ModelConfig, read_checkpoint, save_checkpoint
from ..models.checkpoints import CheckpointError, restore_rng_state, rng_state
from .dataset import Augmentation, CropDataset, LabelCache
from .distributed import (
    Launch,
    join_process_group,
    launch_from_environment,
    leave_process_group,
    same_on_every_process,
    sum_over_processes,
    training_device,
    wait_for_every_process,
    wrap_model,
)
from .loading import training_loader

__all__ = ["TrainingOptions", "apply_if_finite", "train", "weighted_smooth_l1"]

logger = logging.getLogger(__name__)
MILESTONES = (90 / 140, 120 / 140)


@dataclass(frozen=True)
class TrainingOptions:
    """How :func:`train` trains.

    Attributes:
        epochs: epochs of the whole schedule (the rate drops x0.1 at 90/140 and 120/140 of it).
        batch_size: crops per step (per process under torchrun).
        learning_rate: Adam's rate before the drops.
        backbone: ResNet depth, 18, 34 or 50.
        depth_bins: D, the volume's depth resolution.
        targets: 'pseudo' (the triangulated labels) or 'truth' (the bag's ground truth).
        augment: apply :class:`~.dataset.Augmentation`.
        device: where to train ('cpu', 'cuda', 'cuda:N').
        workers: data loader worker processes (0: load in this process).
        seed: seeds the model's initialisation, the order of the crops and the augmentation.
    """

    epochs: int = 140
    batch_size: int = 32
    learning_rate: float = 1e-3
    backbone: int = 50
    depth_bins: int = 64
    targets: str = "pseudo"
    augment: bool = True
    device: str = "cpu"
    workers: int = 0
    seed: int = 0

    def __post_init__(self):
        if self.epochs < 1 or self.batch_size < 1:
            raise ValueError(f"need epochs, batch_size >= 1, got {self.epochs}, {self.batch_size}")


def _plot_losses(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(6, 3.5))
    axis.plot([row["epoch"] for row in rows], [row["loss"] for row in rows], marker="o")
    axis.set_xlabel("epoch")
    axis.set_ylabel("smooth L1 loss")
    axis.set_yscale("log")
    axis.grid(True, alpha=0.3)
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    plt.close(figure)


def train(
    cache_folder: str | Path,
    run_folder: str | Path,
    options: TrainingOptions = TrainingOptions(),
    indices: np.ndarray | None = None,
    stop_after_epoch: int | None = None,
) -> IntegralPoseNet:
    """Train (or resume) a model on a label cache; returns it after the last epoch, or after
    ``stop_after_epoch`` (the schedule still spans ``options.epochs``: a later call resumes).
    Under torchrun every process returns its replica (the same weights on all of them)."""
    launch = launch_from_environment()
    cache = LabelCache(cache_folder)
    run = Path(run_folder)
    if launch.is_main:
        run.mkdir(parents=True, exist_ok=True)
    augmentation = Augmentation() if options.augment else None
    dataset = CropDataset(cache, indices, options.targets, augmentation, options.seed)
    _check_one_batch_per_process(len(dataset), options.batch_size, launch, cache.folder)
    device = training_device(options.device, launch)
    made_group = join_process_group(launch, device)
    try:
        return _train_in_group(dataset, run, options, launch, device, stop_after_epoch)
    finally:
        leave_process_group(made_group)


def _check_one_batch_per_process(
    samples: int, batch_size: int, launch: Launch, folder: Path
) -> None:
    if launch.distributed and samples // launch.world_size < batch_size:
        raise ValueError(
            f"{folder}: {samples} samples shared by {launch.world_size} processes is "
            f"{samples // launch.world_size} each, fewer than one batch of {batch_size} per "
            "process; label a longer bag, lower --batch-size or start fewer processes"
        )
    if samples < batch_size:
        raise ValueError(
            f"{folder}: {samples} samples is fewer than one batch of "
            f"{batch_size}; label a longer bag or lower --batch-size"
        )


def _train_in_group(
    dataset: CropDataset,
    run: Path,
    options: TrainingOptions,
    launch: Launch,
    device: torch.device,
    stop_after_epoch: int | None,
) -> IntegralPoseNet:
    cache = dataset.cache
    # before the model: workers forked from a small process (see loading)
    loader, sampler = training_loader(
        dataset, options.batch_size, options.workers, options.seed * 100_003, launch
    )
    config = ModelConfig(
        backbone=options.backbone,
        n_joints=dataset.targets.shape[1],
        depth_bins=options.depth_bins,
        input_size=cache.size,
    )
    torch.manual_seed(options.seed)
    model = IntegralPoseNet(config).to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=options.learning_rate)
    milestones = [max(1, round(fraction * options.epochs)) for fraction in MILESTONES]
    scheduler = torch.optim.lr_scheduler.MultiStepLR(optimizer, milestones, gamma=0.1)
    start_epoch, rows = 0, []
    checkpoint = run / "last.pt"
    if checkpoint.exists():
        saved = read_checkpoint(checkpoint, map_location=device)
        if ModelConfig(**saved["config"]) != config or saved.get("training") is None:
            raise CheckpointError(
                f"{checkpoint} was made for another model or run; start in a new folder"
            )
        model.load_state_dict(saved["model"])
        optimizer.load_state_dict(saved["training"]["optimizer"])
        scheduler.load_state_dict(saved["training"]["scheduler"])
        restore_rng_state(saved["training"]["rng"])
        start_epoch, rows = saved["training"]["epoch"], saved["training"]["losses"]
        logger.info("resuming %s at epoch %d", checkpoint, start_epoch)
    if not same_on_every_process(start_epoch, device, launch):
        raise CheckpointError(
            f"rank {launch.rank} found {checkpoint} at epoch {start_epoch} but another process "
            "saw another epoch (or no file): on several machines the run folder must be shared"
        )
    network = wrap_model(model, device, launch)
    last_epoch = (
        options.epochs if stop_after_epoch is None else min(stop_after_epoch, options.epochs)
    )
    for epoch in range(start_epoch, last_epoch):
        dataset.epoch = sampler.epoch = epoch
        network.train()
        total, count, skipped, started = 0.0, 0, 0, time.perf_counter()
        bar = tqdm(
            loader,
            desc=f"epoch {epoch + 1}/{options.epochs}",
            unit="batch",
            leave=False,
            disable=not launch.is_main,
        )
        for images, targets, weights in bar:
            images, targets, weights = images.to(device), targets.to(device), weights.to(device)
            loss = weighted_smooth_l1(network(images), targets, weights)
            if not apply_if_finite(loss, network, optimizer):
                skipped += 1
                continue
            value = float(loss.detach())
            total, count = total + value * len(images), count + len(images)
            bar.set_postfix(loss=f"{value:.4f}")
        scheduler.step()
        # over every process: the loss sum, the images and the skipped steps (as floats)
        summed = sum_over_processes([total, count, skipped], device, launch)
        total_loss, images, skipped_steps = summed
        seconds = time.perf_counter() - started
        rows.append(
            {
                "epoch": epoch + 1,
                "loss": total_loss / images if images else float("nan"),
                "images_per_s": images / seconds,
                "skipped_steps": int(skipped_steps),
                "lr": optimizer.param_groups[0]["lr"],
            }
        )
        if launch.is_main:
            save_checkpoint(
                checkpoint,
                model,
                {
                    "optimizer": optimizer.state_dict(),
                    "scheduler": scheduler.state_dict(),
                    "epoch": epoch + 1,
                    "rng": rng_state(),
                    "losses": rows,
                    "options": asdict(options),
                },
            )
            _write_losses(rows, run)
        # No process runs ahead, or ends and is restarted onto last.pt, before rank 0 wrote it.
        wait_for_every_process(launch)
    return model.eval()


def apply_if_finite(loss: torch.Tensor, model: torch.nn.Module, optimizer) -> bool:
    """Backpropagate ``loss`` and step ``optimizer`` only if the loss and every gradient are
    finite; returns whether the step was applied. One NaN step would otherwise write NaN into
    every weight through Adam's moments. The backward pass runs even for a non-finite loss:
    under DDP it is where gradients are averaged, so every process sees the NaN and skips the
    same step (and none waits for another that skipped its backward)."""
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    gradients = [p.grad for p in model.parameters() if p.grad is not None]
    if finite := _all_finite(loss.detach(), gradients):
        optimizer.step()
    else:
        optimizer.zero_grad(set_to_none=True)
    return finite


def _all_finite(loss: torch.Tensor, gradients: list[torch.Tensor]) -> bool:
    """Whether the scalar ``loss`` and every entry of ``gradients`` are finite.

    A NaN or infinity anywhere makes the sum of its tensor non-finite, so one sum per tensor
    and a single host sync decide the common case: ``isfinite(...).all()`` on each gradient
    took 28 ms a step for ResNet-18's 15.5 M gradients, 5 % of a training step on 2 cores,
    where the sums take 1.6 ms. Only when a sum is not finite (a non-finite entry, or finite
    ones that overflowed it) is each entry checked."""
    sums = torch.stack([loss.float(), *(gradient.sum().float() for gradient in gradients)])
    if bool(torch.isfinite(sums.sum())):
        return True
    return bool(torch.isfinite(loss)) and all(
        bool(torch.isfinite(gradient).all()) for gradient in gradients
    )


def weighted_smooth_l1(predicted, targets, weights, beta: float = 1.0) -> torch.Tensor:
    """Mean smooth L1 over joints and axes, each joint weighted by its label confidence
    (``beta`` 0: plain L1, which picks one of two depth readings of an ambiguous 2D pose
    rather than their average).

    A joint with weight 0 or a non-finite target adds nothing, not even a NaN gradient (its
    target is replaced before the loss, since NaN x 0 is NaN)."""
    usable = (weights > 0) & torch.isfinite(targets).all(-1)
    targets = torch.where(usable[..., None], targets, torch.zeros_like(targets))
    weights = torch.where(usable, weights, torch.zeros_like(weights))
    per_joint = torch.nn.functional.smooth_l1_loss(
        predicted, targets, reduction="none", beta=beta
    ).sum(-1)
    return (per_joint * weights).sum() / weights.sum().clamp_min(1e-6)


def _write_losses(rows: list[dict], run: Path) -> None:
    with open(run / "loss.csv", "w", newline="") as stream:
        writer = csv.DictWriter(stream, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    _plot_losses(rows, run / "loss.png")
