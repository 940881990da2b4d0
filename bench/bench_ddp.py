"""`epipose train` under torchrun with two processes on one device: DistributedDataParallel
on one GPU (NCCL where it takes two processes on one GPU, else Gloo) or on the CPU (Gloo).

    .venv/bin/python bench/bench_ddp.py --device cuda --backend auto   # what bench/gpu.sh runs
    .venv/bin/python bench/bench_ddp.py --device cpu --samples 32 --size 64 --batch 4

It labels the demo bag once, then starts ``torchrun --nproc_per_node 2`` on itself. Under
torchrun each process of `epipose train` takes the GPU of its LOCAL_RANK; here both share one,
so each is told it is local rank 0, as if each were a machine with one GPU. NCCL refuses two
processes on one GPU in most of its versions: ``--backend auto`` tries it and, when it fails,
says so and runs Gloo (which averages CUDA tensors too). Prints one line per backend tried and
the epoch's images/s over both processes, as rank 0's loss.csv reports it.
"""

from __future__ import annotations

import argparse
import csv
import os
import signal
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _arguments() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", help="cpu or cuda: both processes on it")
    parser.add_argument("--backend", choices=("auto", "nccl", "gloo"), default="auto")
    parser.add_argument("--samples", type=int, help="samples per epoch (default: the cache's)")
    parser.add_argument("--size", type=int, default=128, help="crop side in pixels")
    parser.add_argument("--batch", type=int, default=16, help="per process")
    parser.add_argument("--workers", type=int, default=1, help="loader processes per process")
    parser.add_argument("--timeout", type=float, default=240, help="seconds per torchrun")
    parser.add_argument("--worker", nargs=2, metavar=("CACHE", "RUN"), help=argparse.SUPPRESS)
    return parser.parse_args()


def worker(arguments: argparse.Namespace) -> None:
    """One of torchrun's processes: join the group with the asked backend, then train."""
    import torch
    import torch.distributed as dist

    from epipose_core.training.trainer import TrainingOptions, train

    os.environ["LOCAL_RANK"] = "0"  # both processes on the one device
    if arguments.device.startswith("cuda"):
        torch.cuda.set_device(0)
    # train() would choose NCCL for a GPU; a group already made is the one it uses
    dist.init_process_group(arguments.backend)
    cache, run = (Path(path) for path in arguments.worker)
    samples_of_cache = len(np.load(cache / "labels.npz")["targets"])
    samples = arguments.samples or samples_of_cache
    options = TrainingOptions(
        epochs=1,
        batch_size=arguments.batch,
        backbone=18,
        depth_bins=32,
        device="cuda" if arguments.device.startswith("cuda") else "cpu",
        workers=arguments.workers,
    )
    train(cache, run, options, indices=np.arange(samples) % samples_of_cache)
    dist.destroy_process_group()


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def torchrun(arguments: argparse.Namespace, backend: str, cache: Path, run: Path) -> str | None:
    """Rank 0's images/s line for one two-process epoch with ``backend``; None, after printing
    why, when torchrun failed or outlasted ``arguments.timeout``."""
    command = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2"]
    command += ["--master_addr", "127.0.0.1", "--master_port", str(_free_port())]
    command += [__file__, "--worker", str(cache), str(run), "--backend", backend]
    command += ["--device", arguments.device, "--batch", str(arguments.batch)]
    command += ["--workers", str(arguments.workers)]
    if arguments.samples:
        command += ["--samples", str(arguments.samples)]
    environment = {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    # its own process group, so a hung collective can be ended whole
    process = subprocess.Popen(
        command,
        env=environment,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    try:
        output, _ = process.communicate(timeout=arguments.timeout)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        output, _ = process.communicate()
        print(f"ddp {backend}: no result, torchrun hung for {arguments.timeout:.0f} s")
        print(output[-2000:])
        return None
    if process.returncode != 0:
        errors = [line for line in output.splitlines() if "Error" in line or "error" in line]
        print(f"ddp {backend}: failed (exit {process.returncode}): {' | '.join(errors[-3:])}")
        return None
    with open(run / "loss.csv", newline="") as stream:
        row = next(csv.DictReader(stream))
    return (
        f"ddp {backend}: 2 processes on one {arguments.device} device, batch {arguments.batch} "
        f"each: {float(row['images_per_s']):.1f} images/s (both together), loss "
        f"{float(row['loss']):.4f}"
    )


def main() -> None:
    arguments = _arguments()
    if arguments.worker:
        worker(arguments)
        return
    from epipose_ros.commands.label import build_label_cache

    if arguments.backend == "auto":
        backends = ["nccl", "gloo"] if arguments.device.startswith("cuda") else ["gloo"]
    else:
        backends = [arguments.backend]
    with tempfile.TemporaryDirectory() as folder:
        work = Path(folder)
        build_label_cache(
            ROOT / "bags" / "demo.mcap", work / "cache", "ground_truth", arguments.size
        )
        for backend in backends:
            line = torchrun(arguments, backend, work / "cache", work / f"run_{backend}")
            if line is not None:
                print(line, flush=True)
                return
            if backend == "nccl":
                print("ddp: NCCL did not run two processes on one GPU; trying Gloo", flush=True)
    sys.exit(1)


if __name__ == "__main__":
    main()
