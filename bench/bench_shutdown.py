"""How long each node takes to exit after Ctrl-C on a busy machine (issue 22, part 1).

``ros2 launch`` sends SIGINT and escalates to SIGTERM 5 s later. Each node's executable
(``lib/epipose_ros/<name>``, what ``ros2 run`` starts) is started with config/epipose.yaml, given
time to come up (its first /diagnostics status, or a few seconds for the player and recorder),
sent SIGINT and timed until its process has ended; ``--load`` CPU-bound processes run beside it
the whole time (default: one a core). Ready means: the node's first /diagnostics status (the
four nodes), or its first log line (the player and the recorder).

    .venv/bin/python bench/bench_shutdown.py               # 3 runs a node, 2 busy processes
    .venv/bin/python bench/bench_shutdown.py --runs 5 --load 0

Prints each node's exit times; target: every one under 5 s with the machine busy. The four
nodes are also timed, in the same run and alternating, with Python's own finalisation at the end
(``spin.end_process`` replaced by ``sys.exit``): the baseline, what they did before.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import rclpy
from cpu_load import busy_cores
from diagnostic_msgs.msg import DiagnosticArray

from epipose_ros.nodes.start import NODE_MODULES

ROOT = Path(__file__).resolve().parents[1]

EPIPOSE = Path(sys.executable).parent / "epipose"
LIB = Path(sys.prefix) / "lib" / "epipose_ros"
LAUNCH_ESCALATES_S = 5.0
READY_TIMEOUT_S = 180.0
# What says each executable is up: a /diagnostics status name, or a word in its first log line.
READY = {
    "detector_node": "epipose/detector",
    "calibration_node": "epipose/calibration",
    "trainer_node": "epipose/trainer",
    "inference_node": "epipose/inference/cam3",
    "bag_player": "playing",
    "bag_recorder": "recording",
}


class DiagnosticsHeard:
    """The /diagnostics status names heard so far."""

    def __init__(self):
        rclpy.init()
        self.node = rclpy.create_node("bench_shutdown_listener")
        self.names: set[str] = set()
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._heard, 50)

    def _heard(self, message: DiagnosticArray) -> None:
        self.names.update(status.name for status in message.status)

    def spin(self, seconds: float) -> None:
        rclpy.spin_once(self.node, timeout_sec=seconds)


def _checkpoint(folder: Path) -> Path:
    """A small lifter to serve: the tiny bag through the pipeline, 50 steps."""
    out = folder / "tiny.mcap"
    subprocess.run(
        [str(EPIPOSE), "pipeline", str(ROOT / "bags" / "tiny.mcap"), "--out", str(out),
         "--train-steps", "50"],
        check=True, capture_output=True,
    )  # fmt: skip
    (checkpoint,) = folder.glob("**/last.pt")
    return checkpoint


def _commands(folder: Path, checkpoint: Path) -> dict[str, list[str]]:
    params = ["--ros-args", "--params-file", str(ROOT / "config" / "epipose.yaml")]
    store = ["-p", f"dataset_dir:={folder / 'dataset'}", "-p", f"run_dir:={folder / 'run'}"]
    return {
        "detector_node": [str(LIB / "detector_node"), *params],
        "calibration_node": [str(LIB / "calibration_node"), *params],
        "trainer_node": [str(LIB / "trainer_node"), *params, *store],
        "inference_node": [str(LIB / "inference_node"), *params, "-p", "camera:=cam3",
                           "-p", f"checkpoint:={checkpoint}"],
        "bag_player": [str(LIB / "bag_player"), str(ROOT / "bags" / "tiny.mcap"), "--rate", "0.1"],
        "bag_recorder": [str(LIB / "bag_recorder"), "-o", str(folder / "recorded.mcap")],
    }  # fmt: skip


def _with_finalisation(command: list[str]) -> list[str] | None:
    """The same node, ending through Python's finalisation (None for the player and recorder,
    which import ``end_process`` by name)."""
    node = Path(command[0]).name.removesuffix("_node")
    if node not in NODE_MODULES:
        return None
    code = (
        "import sys, epipose_ros.spin as spin; spin.end_process = sys.exit; "
        f"sys.argv[0] = {command[0]!r}; "
        f"from {NODE_MODULES[node]} import main; main()"
    )
    return [sys.executable, "-c", code, *command[1:]]


def _exit_time(command: list[str], ready: str, heard: DiagnosticsHeard) -> tuple[float, int]:
    log = tempfile.TemporaryFile(mode="w+")
    process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT)
    heard.names.clear()
    deadline = time.monotonic() + READY_TIMEOUT_S
    while ready not in heard.names and not (log.seek(0) or ready in log.read()):
        if process.poll() is not None or time.monotonic() > deadline:
            log.seek(0)
            raise SystemExit(f"{command[0]} did not come up: {log.read()[-1500:]}")
        heard.spin(0.1)
    signalled = time.monotonic()
    process.send_signal(signal.SIGINT)
    try:
        process.wait(timeout=60)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()
    return time.monotonic() - signalled, process.returncode


def _times(runs: list[tuple[float, int]]) -> str:
    seconds = ", ".join(f"{s:.2f}" for s, _ in runs)
    return f"{seconds} s; exit status {[status for _, status in runs]}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--load", type=int, default=os.cpu_count() or 2)
    parser.add_argument("--nodes", nargs="+", default=None, help="default: all six executables")
    arguments = parser.parse_args()
    os.environ.setdefault("ROS_DOMAIN_ID", str(150 + os.getpid() % 50))
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    with tempfile.TemporaryDirectory(prefix="bench_shutdown_") as name:
        folder = Path(name)
        commands = _commands(folder, _checkpoint(folder))
        heard = DiagnosticsHeard()
        with busy_cores(arguments.load):
            print(f"{arguments.load} CPU-bound processes beside each node, {os.cpu_count()} cores")
            worst = 0.0
            for node in arguments.nodes or list(commands):
                baseline = _with_finalisation(commands[node])
                shipped, before = [], []
                for _ in range(arguments.runs):
                    shipped.append(_exit_time(commands[node], READY[node], heard))
                    if baseline is not None:
                        before.append(_exit_time(baseline, READY[node], heard))
                worst = max(worst, *(seconds for seconds, _ in shipped))
                print(f"{node:17s} exit after SIGINT: {_times(shipped)}")
                if before:
                    print(f"{'':17s} with Python's finalisation: {_times(before)}")
    verdict = "under" if worst < LAUNCH_ESCALATES_S else "NOT under"
    print(f"worst {worst:.2f} s: {verdict} launch's {LAUNCH_ESCALATES_S:g} s")


if __name__ == "__main__":
    main()
