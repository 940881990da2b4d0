"""End-to-end benchmarks of `epipose pipeline`, run through the command line as a user would.

    .venv/bin/python bench/bench_pipeline.py                 # both sections, print the tables
    .venv/bin/python bench/bench_pipeline.py --write-readme  # and into docs/benchmarks.md
    .venv/bin/python bench/bench_pipeline.py --section pose2sim

Sections:
  pose2sim  real footage: `epipose bag from-videos` on Pose2Sim's Demo_SinglePerson (4 cameras,
            100 frames, 1080/1088x1920) with its Qualisys calibration (intrinsics into
            camera_info, extrinsics as the reference), then `epipose pipeline --detector
            mediapipe`: the published extrinsics against the Qualisys ones.
  demo      `epipose pipeline bags/demo.mcap` (make demo-synthetic): wall time and errors.
The Pose2Sim data comes from the pose2sim wheel on PyPI (pose2sim_demo.py fetches and caches
it); without it that section prints a skip line.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
EPIPOSE = Path(sys.executable).parent / "epipose"
START, END = "<!-- bench:pipeline:start -->", "<!-- bench:pipeline:end -->"


def _epipose(*arguments: str) -> tuple[float, str]:
    started = time.perf_counter()
    run = subprocess.run([str(EPIPOSE), *arguments], capture_output=True, text=True)
    if run.returncode != 0:
        raise RuntimeError(f"epipose {' '.join(arguments)} failed:\n{run.stderr[-3000:]}")
    return time.perf_counter() - started, run.stdout


def _pairs_text(report: dict) -> str:
    return ", ".join(f"{pair} {error:.2f}" for pair, error in report["pairs"].items())


def bench_pose2sim(work: Path) -> list[str]:
    from pose2sim_demo import from_videos_arguments, pose2sim_demo

    try:
        import mediapipe  # noqa: F401
    except ImportError:
        return ["pose2sim: skipped (mediapipe is not installed: pip install -e '.[mediapipe]')"]
    demo = pose2sim_demo()
    if demo is None:
        return ["pose2sim: skipped (the pose2sim wheel could not be fetched from PyPI)"]
    bag, out = work / "pose2sim.mcap", work / "pose2sim_out.mcap"
    convert_s, _ = _epipose(*from_videos_arguments(demo, bag))
    # calibration and labels only: the footage has no 3D truth to judge a monocular model by
    reference = str(demo / "calibration" / "Calib.qca.txt")
    pipeline_s, _ = _epipose(
        "pipeline", str(bag), "--out", str(out), "--detector", "mediapipe", "--no-learn",
        "--reference-calibration", reference, "--joints", "limbs12",
    )  # fmt: skip
    summary = json.loads(out.with_suffix(".summary.json").read_text())
    report = summary["evaluation"]["extrinsics"]
    print(json.dumps({"pose2sim": report, "seconds": pipeline_s}))
    return [
        "Real footage end to end (`epipose bag from-videos` on Pose2Sim's Demo_SinglePerson, "
        "4 cameras x 100 frames, then `epipose pipeline --detector mediapipe`): published "
        "extrinsics against the Qualisys calibration, relative rotation error in degrees:",
        "",
        "| median | max | per pair | from-videos | pipeline |",
        "| --- | --- | --- | --- | --- |",
        f"| {report['median_deg']:.2f} | {report['max_deg']:.2f} | {_pairs_text(report)} | "
        f"{convert_s:.0f} s | {pipeline_s:.0f} s |",
        "",
        f"Calibration: {summary['calibration']}; labels: {summary['labels']['labels']} of "
        f"{summary['frames']} frames, {summary['labels']['rejected']} rejected by the gate.",
    ]


def bench_demo(work: Path) -> list[str]:
    out = work / "demo_out.mcap"
    seconds, stdout = _epipose("pipeline", str(ROOT / "bags" / "demo.mcap"), "--out", str(out))
    summary = json.loads(out.with_suffix(".summary.json").read_text())
    evaluation, training = summary["evaluation"], summary["training"]
    extrinsics = evaluation["extrinsics"]
    labels = evaluation["sets"]["labels"]["protocols"]["h36m17"]
    monocular = evaluation["sets"]["monocular"]["protocols"]["h36m17"]
    print(json.dumps({"demo": {"seconds": seconds, **extrinsics, "labels": labels}}))
    return [
        "The synthetic run, `epipose pipeline bags/demo.mcap` (4 synthetic cameras x 150 frames, "
        "ground_truth detector with 1 px noise; all four nodes, the lifter's 4000 training "
        "steps):",
        "",
        "| wall time | extrinsics median / max | labels PMPJPE | training | "
        "monocular on the held-out camera, PMPJPE |",
        "| --- | --- | --- | --- | --- |",
        f"| {seconds:.1f} s | {extrinsics['median_deg']:.2f} / "
        f"{extrinsics['max_deg']:.2f} deg | {labels['pmpjpe_mm']:.1f} mm | "
        f"{training['steps']} steps in {training['seconds']:.0f} s | "
        f"{monocular['pmpjpe_mm']:.0f} mm |",
        "",
        "```",
        *[line for line in stdout.strip().splitlines() if not re.match(r"^\s*$", line)],
        "```",
    ]


SECTIONS = {"pose2sim": bench_pose2sim, "demo": bench_demo}


def _write_readme(lines: list[str]) -> None:
    readme = ROOT / "docs" / "benchmarks.md"
    text = readme.read_text()
    if START not in text or END not in text:
        raise SystemExit(f"docs/benchmarks.md lacks the {START} / {END} markers")
    head, rest = text.split(START, 1)
    _, tail = rest.split(END, 1)
    readme.write_text(head + START + "\n" + "\n".join(lines) + "\n" + END + tail)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--section", choices=sorted(SECTIONS), action="append")
    parser.add_argument("--write-readme", action="store_true")
    arguments = parser.parse_args()
    lines: list[str] = []
    with tempfile.TemporaryDirectory() as folder:
        for name in arguments.section or list(SECTIONS):
            lines += SECTIONS[name](Path(folder)) + [""]
    print("\n".join(lines))
    if arguments.write_readme:
        _write_readme(lines)


if __name__ == "__main__":
    main()
