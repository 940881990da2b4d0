"""The `epipose` command line, run through the installed console script."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import SMALL_TRAINER_PARAMS
from repo_paths import TINY

from epipose_core.cameras.calibration_files import load_calibration, write_epipose_json
from epipose_core.synthetic import ring_of_cameras
from epipose_ros.bag import BagReader
from epipose_ros.cli import build_parser, main, options_from

EPIPOSE = Path(sys.executable).parent / "epipose"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _run(*arguments: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    assert EPIPOSE.is_file(), f"console script not installed at {EPIPOSE}"
    environment = {**os.environ, "MPLBACKEND": "Agg"}
    return subprocess.run(
        [str(EPIPOSE), *arguments],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=environment,
    )


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> tuple[subprocess.CompletedProcess, Path]:
    out = tmp_path_factory.mktemp("demo")
    return _run("demo", "--out", str(out), "--frames", "120"), out


@pytest.fixture
def rig_json(tmp_path) -> Path:
    path = tmp_path / "rig.json"
    write_epipose_json(path, ring_of_cameras(2), units="m")
    return path


# --- demo ----------------------------------------------------------------------------------


def test_demo_exits_zero(demo):
    completed, _ = demo
    assert completed.returncode == 0, completed.stderr


def test_demo_prints_the_relative_rotation_error(demo):
    completed, _ = demo
    match = re.search(
        r"relative rotation error over all pairs: median ([\d.]+) deg, max ([\d.]+) deg",
        completed.stdout,
    )
    assert match, completed.stdout
    median, worst = float(match[1]), float(match[2])
    assert 0.0 <= median <= worst < 1.0


def test_demo_writes_a_png_picture(demo):
    _, out = demo
    picture = out / "rig.png"
    data = picture.read_bytes()
    assert data.startswith(PNG_SIGNATURE)
    assert data[12:16] == b"IHDR"
    width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    assert width >= 200 and height >= 200
    assert len(data) > 20_000  # a drawn figure, not an empty canvas


def test_demo_writes_a_readable_calibration(demo):
    _, out = demo
    cameras = load_calibration(out / "calibration.json")
    assert len(cameras) == 4
    np.testing.assert_allclose(cameras[0].R, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(cameras[0].t, 0.0, atol=1e-12)
    # Metric from the person's height: the ring's cameras are metres apart, not one unit.
    assert 1.5 < np.linalg.norm(cameras[1].center) < 10.0


# --- convert-calibration -------------------------------------------------------------------


def test_convert_calibration_json_to_toml(rig_json, tmp_path):
    target = tmp_path / "Calib.toml"
    completed = _run("convert-calibration", str(rig_json), str(target))
    assert completed.returncode == 0, completed.stderr
    assert f"wrote {target} (2 cameras)" in completed.stdout
    for converted, original in zip(load_calibration(target), load_calibration(rig_json)):
        np.testing.assert_allclose(converted.K, original.K, atol=1e-12)
        np.testing.assert_allclose(converted.R, original.R, atol=1e-12)
        np.testing.assert_allclose(converted.t, original.t, atol=1e-12)
        np.testing.assert_allclose(converted.dist, original.dist[:4], atol=1e-12)


def test_convert_calibration_to_yaml_writes_one_file_per_camera(rig_json, tmp_path, capsys):
    assert main(["convert-calibration", str(rig_json), str(tmp_path / "intr.yaml")]) == 0
    written = sorted(path.name for path in tmp_path.glob("intr_*.yaml"))
    assert written == ["intr_cam0.yaml", "intr_cam1.yaml"]
    assert capsys.readouterr().out.count("wrote") == 2
    (camera,) = load_calibration(tmp_path / "intr_cam1.yaml")
    np.testing.assert_allclose(camera.K, load_calibration(rig_json)[1].K)


def test_convert_calibration_units_go_into_the_json(rig_json, tmp_path, capsys):
    import json

    target = tmp_path / "copy.json"
    assert main(["convert-calibration", str(rig_json), str(target), "--units", "mm"]) == 0
    assert json.loads(target.read_text())["units"] == "mm"


def test_missing_file_gives_exit_code_2_and_a_one_line_error(tmp_path):
    missing = tmp_path / "absent.json"
    completed = _run("convert-calibration", str(missing), str(tmp_path / "out.toml"))
    assert completed.returncode == 2
    lines = completed.stderr.strip().splitlines()
    assert len(lines) == 1, completed.stderr
    assert lines[0] == f"epipose convert-calibration: error: {missing}: no such file"
    assert "Traceback" not in completed.stderr
    assert not (tmp_path / "out.toml").exists()


def test_unknown_target_format_gives_exit_code_2(rig_json, tmp_path, capsys):
    assert main(["convert-calibration", str(rig_json), str(tmp_path / "out.txt")]) == 2
    assert "write .json, .toml or .yaml" in capsys.readouterr().err


def test_corrupt_opencv_yaml_gives_exit_code_2(tmp_path):
    source = tmp_path / "corrupt.yaml"
    source.write_text("%YAML:1.0\n---\ncamera_matrix: [1, 2\n  ::: bad\n")
    completed = _run("convert-calibration", str(source), str(tmp_path / "out.json"))
    assert completed.returncode == 2
    assert "Traceback" not in completed.stderr


# --- parser --------------------------------------------------------------------------------


def test_no_subcommand_is_a_usage_error():
    completed = _run()
    assert completed.returncode == 2
    assert "usage: epipose" in completed.stderr


def test_parser_defaults():
    arguments = build_parser().parse_args(["demo"])
    assert (arguments.cameras, arguments.frames, arguments.noise, arguments.seed) == (
        4,
        300,
        1.5,
        0,
    )
    assert arguments.out == "out/demo"
    convert = build_parser().parse_args(["convert-calibration", "a.json", "b.toml"])
    assert (convert.source, convert.target, convert.units) == ("a.json", "b.toml", "m")


def test_options_from_takes_arguments_by_field_name():
    from epipose_core.training.trainer import TrainingOptions

    arguments = build_parser().parse_args(["train", "cache", "--out", "run", "--epochs", "3"])
    options = options_from(TrainingOptions, arguments, seed=7)
    assert (options.epochs, options.device, options.workers) == (3, "auto", 2)  # the parser's
    assert options.augment is TrainingOptions().augment  # no --augment: the field's default
    assert options.seed == 7  # an explicit value wins over the namesake argument


def test_help_lists_both_subcommands():
    completed = _run("--help")
    assert completed.returncode == 0
    assert "demo" in completed.stdout and "convert-calibration" in completed.stdout


# ---------------------------------------------------------------- bags and the pipeline


def test_bag_synth_then_info(tmp_path):
    bag = tmp_path / "s.mcap"
    made = _run(
        "bag",
        "synth",
        "--out",
        str(bag),
        "--cameras",
        "2",
        "--frames",
        "3",
        "--width",
        "64",
        "--height",
        "48",
    )
    assert made.returncode == 0, made.stderr
    info = _run("bag", "info", str(bag))
    assert info.returncode == 0, info.stderr
    assert "/cam1/image_raw/compressed" in info.stdout and "/epipose/ground_truth" in info.stdout


@pytest.mark.parametrize(
    ("content", "reason"),
    [(None, "truncated at byte"), (b"not a bag at all", "not an MCAP file")],
)
def test_bag_info_on_a_damaged_file_fails_with_one_line(tmp_path, content, reason):
    bag = tmp_path / "bad.mcap"
    demo = TINY.read_bytes()
    bag.write_bytes(demo[: len(demo) // 2] if content is None else content)
    info = _run("bag", "info", str(bag))
    assert info.returncode != 0
    lines = info.stderr.strip().splitlines()
    assert len(lines) == 1 and reason in lines[0] and str(bag) in lines[0]


def test_pipeline_command_on_the_tiny_bag(tmp_path):
    out = tmp_path / "out.mcap"
    tiny = TINY
    params = tmp_path / "params.yaml"
    params.write_text(SMALL_TRAINER_PARAMS)
    run = _run(
        "pipeline", str(tiny), "--out", str(out), "--params", str(params), "--train-steps", "2",
        "--inference-camera", "cam0", timeout=300,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-2000:]
    assert "detector: ground_truth" in run.stdout
    assert re.search(r"extrinsics vs reference: rotation error .* median [0-9.]+ deg", run.stdout)
    assert re.search(r"  labels +17 +180 \| +[0-9.]+ ", run.stdout)  # epipose eval's table
    assert re.search(r"training: 2 steps of 8 on \d+ samples from cam1, cam2", run.stdout)
    assert re.search(r"monocular model on cam0 \(held out of training\): 60 skeletons", run.stdout)
    assert (tmp_path / "out_training" / "run" / "last.pt").exists()
    # detect and calibrate only
    again = _run("pipeline", str(tiny), "--out", str(out), "--no-learn", timeout=300)
    assert again.returncode == 0 and "training:" not in again.stdout
    assert "monocular: none recorded" in again.stdout and "  labels " in again.stdout


def test_pipeline_refuses_a_training_dir_it_did_not_make(tmp_path):
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "thesis.tex").write_text("precious")
    tiny = TINY
    run = _run(
        "pipeline", str(tiny), "--out", str(tmp_path / "o.mcap"),
        "--training-dir", str(tmp_path / "mine"),
    )  # fmt: skip
    assert run.returncode != 0 and "holds more than an epipose training run" in run.stderr
    assert (tmp_path / "mine" / "thesis.tex").read_text() == "precious"


def test_pipeline_on_a_missing_bag_is_a_clear_error(tmp_path):
    run = _run("pipeline", str(tmp_path / "nope.mcap"), "--out", str(tmp_path / "o.mcap"))
    assert run.returncode == 2 and "nope.mcap: no such file" in run.stderr
    assert "Traceback" not in run.stderr


def test_bag_record_and_play_from_the_command_line(tmp_path):
    import signal

    recorded = tmp_path / "recorded.mcap"
    tiny = TINY
    recorder = subprocess.Popen(
        [str(EPIPOSE), "bag", "record", "-o", str(recorded)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        # Real time, and 5 s for the recorder (which looks for topics every 0.5 s) to find
        # them: at 4x with 2 s the 2-worker suite once lost one image of 60 (keep-last 10).
        played = _run("bag", "play", str(tiny), "--rate", "1", "--delay", "5", timeout=60)
        assert played.returncode == 0, played.stderr
    finally:
        recorder.send_signal(signal.SIGINT)
        output, _ = recorder.communicate(timeout=30)
    assert recorder.returncode == 0, output
    counts = {t.name: t.message_count for t in BagReader(recorded).topics()}
    assert counts["/cam1/image_raw/compressed"] == 60 and counts["/epipose/ground_truth"] == 60
