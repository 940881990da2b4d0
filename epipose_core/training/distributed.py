"""Training in several processes started by torchrun: one model replica per process, each
epoch's samples split between the processes, gradients averaged by DistributedDataParallel.

torchrun gives each process ``WORLD_SIZE``, ``RANK`` (among all processes, on all machines) and
``LOCAL_RANK`` (among this machine's processes) in its environment. Without them, or with
``WORLD_SIZE=1``, every function here leaves training as it is in one process.

The batch size is per process (the global batch is ``WORLD_SIZE`` times it) and the learning
rate is not rescaled: that is the usual DistributedDataParallel convention.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import Dataset, DistributedSampler

__all__ = [
    "Launch",
    "epoch_sampler",
    "join_process_group",
    "launch_from_environment",
    "leave_process_group",
    "same_on_every_process",
    "sum_over_processes",
    "training_device",
    "wait_for_every_process",
    "wrap_model",
]


@dataclass(frozen=True)
class Launch:
    """Where this process stands among the processes torchrun started (one process: defaults)."""

    rank: int = 0
    local_rank: int = 0
    world_size: int = 1

    def __post_init__(self):
        if not 0 <= self.rank < self.world_size or self.local_rank < 0:
            raise ValueError(
                f"RANK {self.rank}, LOCAL_RANK {self.local_rank} do not fit "
                f"WORLD_SIZE {self.world_size}"
            )

    @property
    def distributed(self) -> bool:
        """Whether several processes train together (WORLD_SIZE > 1)."""
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """The process that writes the run folder and shows progress."""
        return self.rank == 0


def launch_from_environment(environment: Mapping[str, str] | None = None) -> Launch:
    """This process's ``Launch`` from torchrun's variables (``os.environ`` by default)."""
    environment = os.environ if environment is None else environment
    world_size = int(environment.get("WORLD_SIZE", "1"))
    if world_size <= 1:
        return Launch()
    missing = [name for name in ("RANK", "LOCAL_RANK") if name not in environment]
    if missing:
        raise ValueError(
            f"WORLD_SIZE is {world_size} but {' and '.join(missing)} unset: start several "
            "processes with torchrun, which sets all three"
        )
    return Launch(int(environment["RANK"]), int(environment["LOCAL_RANK"]), world_size)


def training_device(requested: str, launch: Launch) -> torch.device:
    """This process's device for ``requested``: 'cpu', 'cuda', 'cuda:K' or 'auto' (a GPU when
    present, else the CPU). Under torchrun 'cuda' and 'auto' mean ``cuda:LOCAL_RANK``."""
    if requested == "auto":
        requested = "cuda" if torch.cuda.is_available() else "cpu"
    if not launch.distributed or not requested.startswith("cuda"):
        return torch.device(requested)
    if requested != "cuda":
        # Several processes given one explicit index would share a GPU, which NCCL refuses.
        raise ValueError(
            f"under torchrun each process takes the GPU of its LOCAL_RANK; pass --device cuda "
            f"instead of {requested} and choose the GPUs with CUDA_VISIBLE_DEVICES"
        )
    count = torch.cuda.device_count()
    if count < launch.local_rank + 1:
        raise ValueError(
            f"the process with LOCAL_RANK {launch.local_rank} needs GPU cuda:{launch.local_rank} "
            f"but this machine has {count} GPU(s): start at most {count} process(es) per "
            f"machine (torchrun --nproc_per_node={count}) or train with --device cpu"
        )
    return torch.device("cuda", launch.local_rank)


def join_process_group(launch: Launch, device: torch.device) -> bool:
    """Join torchrun's processes (NCCL between GPUs, Gloo on CPUs); True when this call made
    the group, so the caller also ends it with ``leave_process_group``."""
    if not launch.distributed or dist.is_initialized():
        return False
    if device.type == "cuda":
        torch.cuda.set_device(device)  # NCCL's collectives and barriers use the current device
    dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return True


def leave_process_group(made_here: bool) -> None:
    """Ends the process group if ``join_process_group`` made it (``made_here``)."""
    if made_here and dist.is_initialized():
        dist.destroy_process_group()


def wrap_model(model: torch.nn.Module, device: torch.device, launch: Launch) -> torch.nn.Module:
    """``model`` itself in one process; else a DistributedDataParallel replica of it that
    averages gradients over the processes (keep ``model`` to save: its keys have no prefix)."""
    if not launch.distributed:
        return model
    device_ids = [device.index] if device.type == "cuda" else None
    return DistributedDataParallel(model, device_ids=device_ids)


def epoch_sampler(
    dataset: Dataset, launch: Launch, seed: int, epoch: int
) -> DistributedSampler[int] | None:
    """This process's share of one epoch: every process shuffles with the same ``seed`` and
    ``epoch``, so the shares are disjoint; the tail that does not divide evenly is dropped so
    every process runs the same number of steps. None in one process (the loader shuffles)."""
    if not launch.distributed:
        return None
    sampler: DistributedSampler[int] = DistributedSampler(
        dataset,
        num_replicas=launch.world_size,
        rank=launch.rank,
        shuffle=True,
        seed=seed,
        drop_last=True,
    )
    sampler.set_epoch(epoch)
    return sampler


def sum_over_processes(values: list[float], device: torch.device, launch: Launch) -> list[float]:
    """Each of ``values`` (N,) summed over all processes; ``values`` itself in one process."""
    if not launch.distributed:
        return values
    summed = torch.tensor(values, dtype=torch.float64, device=device)
    dist.all_reduce(summed)
    return summed.tolist()


def same_on_every_process(value: int, device: torch.device, launch: Launch) -> bool:
    """Whether every process holds the same ``value``."""
    if not launch.distributed:
        return True
    extremes = torch.tensor([value, -value], dtype=torch.int64, device=device)
    dist.all_reduce(extremes, op=dist.ReduceOp.MAX)
    return int(extremes[0]) == value == -int(extremes[1])


def wait_for_every_process(launch: Launch) -> None:
    """Returns once every process has reached this call (at once in one process)."""
    if launch.distributed:
        dist.barrier()
