"""The data loader of ``train``: one for the whole run, its worker processes started once, before
the model exists.

Why: a loader made per epoch forks its workers from a process that by then holds the model,
Adam's moments and the allocator's pages of the last step. Every page the training step then
writes is shared copy-on-write with the child and copied on first touch: on 2 cores with
ResNet-18 at 128 px the first step after the fork took 2.0 s instead of 0.6 s, every epoch.
Workers forked from the still small process and kept (``persistent_workers``) pay that once
and hardly at all.

Kept workers hold their own copy of the dataset, so the epoch that seeds each sample's
augmentation cannot be set on it between epochs: the sampler hands out ``(epoch, position)``
pairs instead, which :class:`~.dataset.CropDataset` takes as an index.
"""

from __future__ import annotations

from collections.abc import Iterator, Sized

import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from .distributed import Launch, epoch_sampler

__all__ = ["EpochSampler", "training_loader"]


def _size(dataset: Dataset) -> int:
    """The number of samples of a map-style dataset (torch's Dataset does not declare one)."""
    if not isinstance(dataset, Sized):
        raise TypeError(f"a {type(dataset).__name__} has no length, which the sampler needs")
    return len(dataset)


class EpochSampler(Sampler):
    """One epoch's shuffled positions of a dataset of ``size`` samples, each as an
    ``(epoch, position)`` pair; ``epoch`` is read when an epoch's iteration starts.

    In one process the order is a permutation seeded by (``seed``, epoch); under torchrun it is
    this process's share (``distributed.epoch_sampler``), disjoint from the others'.
    """

    def __init__(self, dataset: Dataset, seed: int, launch: Launch):
        self.dataset, self.seed, self.launch = dataset, seed, launch
        self.epoch = 0

    def __len__(self) -> int:
        size = _size(self.dataset)
        return size // self.launch.world_size if self.launch.distributed else size

    def __iter__(self) -> Iterator[tuple[int, int]]:
        epoch = self.epoch
        share = epoch_sampler(self.dataset, self.launch, self.seed, epoch)
        if share is None:
            order = torch.Generator().manual_seed(self.seed + epoch)
            positions = torch.randperm(_size(self.dataset), generator=order).tolist()
        else:
            positions = list(share)
        return iter([(epoch, position) for position in positions])


def training_loader(
    dataset: Dataset, batch_size: int, workers: int, seed: int, launch: Launch
) -> tuple[DataLoader, EpochSampler]:
    """The run's loader (full batches only) and its sampler, whose ``epoch`` the caller sets
    before iterating the loader for that epoch. With ``workers`` > 0 the workers start here
    (call it before building the model) and live until the loader is dropped."""
    sampler = EpochSampler(dataset, seed, launch)
    loader = DataLoader(
        dataset,
        batch_size=batch_size,
        sampler=sampler,
        drop_last=True,
        num_workers=workers,
        persistent_workers=workers > 0,
    )
    if workers > 0:
        # Start the workers now, while the process is small. The first epoch's iterator is
        # made again by the caller once the epoch is known; this one is dropped unread.
        iter(loader)
    return loader, sampler
