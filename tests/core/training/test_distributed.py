"""Training under torchrun: the launch, device and shard rules, then two real processes with
Gloo on the CPU on a tiny label cache (the console script, and the library with a per-rank
hook), and a single-process resume of the two-process run."""

from __future__ import annotations

import csv
import os
import shutil
import signal
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from repo_paths import TINY

torch = pytest.importorskip("torch")

from epipose_core.models import load_checkpoint, read_checkpoint  # noqa: E402
from epipose_core.training.dataset import CropDataset, LabelCache  # noqa: E402
from epipose_core.training.distributed import (  # noqa: E402
    Launch,
    epoch_sampler,
    launch_from_environment,
    training_device,
)
from epipose_core.training.trainer import TrainingOptions, train  # noqa: E402
from epipose_ros.commands.label import build_label_cache  # noqa: E402

EPIPOSE = Path(sys.executable).with_name("epipose")
SAMPLES = 8  # 4 per process: two steps of 2 each, enough to need gradient averaging
# The same network as the command line below builds, so either resumes the other's run.
OPTIONS = TrainingOptions(epochs=2, batch_size=2, backbone=18, depth_bins=8, augment=True)
COMMAND_OPTIONS = ["--batch-size", "2", "--backbone", "18", "--depth-bins", "8"]
COMMAND_OPTIONS += ["--device", "cpu", "--workers", "0"]
TIMEOUT_S = 150  # a hung collective fails the test instead of blocking the suite


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    """The first ``SAMPLES`` crops of the tiny bag's label cache at 32 px."""
    whole = tmp_path_factory.mktemp("whole_cache")
    build_label_cache(TINY, whole, "ground_truth", size=32)
    folder = tmp_path_factory.mktemp("cache")
    with np.load(whole / "labels.npz") as arrays:
        np.savez(folder / "labels.npz", **{name: arrays[name][:SAMPLES] for name in arrays})
    shutil.copy(whole / "meta.json", folder / "meta.json")
    (folder / "images").mkdir()
    for index in range(SAMPLES):
        shutil.copy(whole / "images" / f"{index:06d}.jpg", folder / "images")
    return folder


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _torchrun(arguments: list[str], folder: Path) -> str:
    """Output of ``torchrun --nproc_per_node 2 ARGUMENTS`` run in ``folder``; fails the test on
    an error or after ``TIMEOUT_S``."""
    command = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2"]
    command += ["--master_addr", "127.0.0.1", "--master_port", str(_free_port()), *arguments]
    environment = {**os.environ, "MASTER_ADDR": "127.0.0.1", "OMP_NUM_THREADS": "1"}
    process = subprocess.Popen(
        command,
        cwd=folder,
        env=environment,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,  # its own process group, so a hang can be ended whole
    )
    try:
        output, _ = process.communicate(timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        output, _ = process.communicate()
        pytest.fail(f"torchrun hung for {TIMEOUT_S} s:\n{output[-3000:]}")
    assert process.returncode == 0, output[-3000:]
    return output


def _loss_rows(run: Path) -> list[dict]:
    with open(run / "loss.csv", newline="") as stream:
        return list(csv.DictReader(stream))


# launch, device and shards


def test_launch_is_read_from_torchruns_environment():
    assert launch_from_environment({}) == Launch()
    assert not Launch().distributed and Launch().is_main
    second = launch_from_environment({"WORLD_SIZE": "2", "RANK": "1", "LOCAL_RANK": "1"})
    assert second == Launch(rank=1, local_rank=1, world_size=2)
    assert second.distributed and not second.is_main
    with pytest.raises(ValueError, match="LOCAL_RANK unset"):
        launch_from_environment({"WORLD_SIZE": "2", "RANK": "0"})
    with pytest.raises(ValueError, match="do not fit"):
        Launch(rank=2, world_size=2)


def test_device_is_the_local_ranks_gpu_and_too_few_gpus_are_named(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    first, second = Launch(0, 0, 2), Launch(1, 1, 2)
    assert training_device("cuda", first) == torch.device("cuda", 0)
    assert training_device("auto", first) == torch.device("cuda", 0)
    assert training_device("cpu", second) == torch.device("cpu")
    assert training_device("cuda", Launch()) == torch.device("cuda")  # one process: as asked
    for requested in ("cuda", "auto"):
        with pytest.raises(ValueError, match="cuda:1 but this machine has 1 GPU"):
            training_device(requested, second)
    with pytest.raises(ValueError, match="CUDA_VISIBLE_DEVICES"):
        training_device("cuda:0", first)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert training_device("auto", second) == torch.device("cpu")


@pytest.mark.parametrize("samples", [8, 9])
def test_shards_are_disjoint_and_cover_the_epoch(samples):
    dataset = list(range(samples))
    shards = [list(epoch_sampler(dataset, Launch(rank, 0, 2), 7, 3)) for rank in (0, 1)]
    assert len(shards[0]) == len(shards[1]) == samples // 2  # same steps on every process
    assert not set(shards[0]) & set(shards[1])
    assert len(set(shards[0]) | set(shards[1])) == samples - samples % 2  # the odd tail dropped
    assert list(epoch_sampler(dataset, Launch(0, 0, 2), 7, 4)) != shards[0]  # reshuffled
    assert epoch_sampler(dataset, Launch(), 7, 3) is None  # one process: the loader shuffles


def test_too_small_a_share_per_process_is_named(cache, tmp_path, monkeypatch):
    for name, value in {"WORLD_SIZE": "2", "RANK": "0", "LOCAL_RANK": "0"}.items():
        monkeypatch.setenv(name, value)
    with pytest.raises(ValueError, match="4 each, fewer than one batch of 5 per process"):
        train(cache, tmp_path / "run", TrainingOptions(batch_size=5))
    assert len(CropDataset(LabelCache(cache))) == SAMPLES


# two real processes


def test_torchrun_trains_with_the_command_and_one_process_resumes(cache, tmp_path):
    run = tmp_path / "run"
    output = _torchrun(
        [str(EPIPOSE), "train", str(cache), "--out", str(run), "--epochs", "1"] + COMMAND_OPTIONS,
        tmp_path,
    )
    assert "trained on 2 processes (rank 0 on cpu)" in output
    assert output.count("trained on") == 1  # only rank 0 reports
    assert sorted(path.name for path in run.iterdir()) == ["last.pt", "loss.csv", "loss.png"]
    rows = _loss_rows(run)
    assert [row["epoch"] for row in rows] == ["1"] and np.isfinite(float(rows[0]["loss"]))
    model = load_checkpoint(run / "last.pt")  # no 'module.' prefix from the DDP wrapper
    poses = model(torch.rand(3, 3, 32, 32))
    assert poses.shape == (3, 17, 3) and torch.isfinite(poses).all()
    # the two-process run goes on for its second epoch in this one process
    train(cache, run, OPTIONS)
    resumed = _loss_rows(run)
    assert [row["epoch"] for row in resumed] == ["1", "2"] and resumed[0] == rows[0]
    assert read_checkpoint(run / "last.pt")["training"]["epoch"] == 2


WORKER = """
import hashlib, os, sys
from pathlib import Path
from epipose_core.training.trainer import TrainingOptions, train

cache, runs = sys.argv[1:3]
rank = os.environ["RANK"]
options = TrainingOptions(epochs=2, batch_size=2, backbone=18, depth_bins=8)
# each rank is given its own run folder, to show that only rank 0 writes into it
model = train(cache, Path(runs) / f"rank{rank}", options, stop_after_epoch=1)
# parameters only: DistributedDataParallel keeps them equal, while each replica's batch-norm
# statistics take its own last batch after rank 0's were broadcast at the start of the step
weights = b"".join(value.detach().numpy().tobytes() for value in model.parameters())
(Path(runs) / f"weights{rank}.sha256").write_text(hashlib.sha256(weights).hexdigest())
"""


def test_every_process_ends_with_the_same_weights_and_only_rank_0_writes(cache, tmp_path):
    worker = tmp_path / "worker.py"
    worker.write_text(textwrap.dedent(WORKER))
    _torchrun([str(worker), str(cache), str(tmp_path)], tmp_path)
    assert (tmp_path / "rank0" / "last.pt").is_file()
    assert not (tmp_path / "rank1").exists()
    assert (tmp_path / "weights0.sha256").read_text() == (tmp_path / "weights1.sha256").read_text()
