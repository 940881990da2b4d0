"""The keypoint lifter's training step as it is against the step as it was, in the same run.

    .venv/bin/python bench/bench_lifter_step.py
    .venv/bin/python bench/bench_lifter_step.py --steps 300 --runs 5

The step as it was (until 2026-12-21): dropout 0.25 after every hidden layer, Adam's default
implementation on a CPU (a loop over the parameters), float32 throughout. As it is: no dropout,
Adam fused into one kernel, and the hidden layers in bfloat16 while training where the CPU
multiplies it natively (AVX512-BF16; elsewhere float32). Both on one thread (as the trainer
node runs it), batch 128, on the demo bag's labels (``bags/demo.mcap``, the ground-truth
detector); the two alternate ``--runs`` times and the medians are compared, each run printed as
it ends. The ratio is what lets the pipeline train 28000 steps in the time 16000 took.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from epipose_core.models import LifterConfig  # noqa: E402
from epipose_core.models.devices import multiplies_bfloat16  # noqa: E402
from epipose_core.training.dataset import LabelCache  # noqa: E402
from epipose_core.training.lifting import LifterTrainer, LiftingSamples  # noqa: E402
from epipose_ros.commands.label import build_label_cache  # noqa: E402
from epipose_ros.commands.pipeline_options import DEFAULT_TRAIN_STEPS  # noqa: E402

STEPS_BEFORE = 16000  # the pipeline's default with the step as it was


def _trainer(folder: Path, samples: LiftingSamples, as_it_was: bool) -> LifterTrainer:
    if not as_it_was:
        trainer = LifterTrainer(folder, total_steps=DEFAULT_TRAIN_STEPS["lifter"])
    else:
        trainer = LifterTrainer(folder, LifterConfig(dropout=0.25), total_steps=STEPS_BEFORE)
        trainer.model.bfloat16_hidden = False
        trainer.optimizer = torch.optim.Adam(
            trainer.model.parameters(), lr=trainer.learning_rate, fused=False, foreach=False
        )
    trainer.set_samples(samples)
    return trainer


def _ms_per_step(trainer: LifterTrainer, steps: int) -> float:
    for _ in range(20):  # warm-up: allocations, first calls
        trainer.step()
    started = time.perf_counter()
    for _ in range(steps):
        trainer.step()
    return (time.perf_counter() - started) / steps * 1000


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=200, help="timed steps per run")
    parser.add_argument("--runs", type=int, default=3, help="runs of each, alternating")
    arguments = parser.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as folder:
        work = Path(folder)
        build_label_cache(ROOT / "bags" / "demo.mcap", work / "cache", "ground_truth", 128)
        cache = LabelCache(work / "cache")
        samples = LiftingSamples.from_arrays(cache.arrays, cache.size)
        times: dict[str, list[float]] = {"as it was": [], "as it is": []}
        for run in range(arguments.runs):
            for name in times:
                trainer = _trainer(work / f"{name}_{run}".replace(" ", "_"), samples,
                                   as_it_was=name == "as it was")  # fmt: skip
                times[name].append(_ms_per_step(trainer, arguments.steps))
                print(f"run {run + 1} {name}: {times[name][-1]:.1f} ms a step", flush=True)
    before, after = (statistics.median(times[name]) for name in times)
    steps = DEFAULT_TRAIN_STEPS["lifter"]
    print(
        f"lifter step, one thread, batch 128, {len(samples)} samples (bfloat16 native here: "
        f"{multiplies_bfloat16('cpu')}): as it was {before:.1f} ms, as it is {after:.1f} ms "
        f"(medians of {arguments.runs}), {before / after:.2f}x; {steps} steps now "
        f"{steps * after / 1000:.0f} s against {STEPS_BEFORE} then "
        f"{STEPS_BEFORE * before / 1000:.0f} s"
    )


if __name__ == "__main__":
    main()
