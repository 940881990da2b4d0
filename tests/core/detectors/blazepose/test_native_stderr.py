"""LiteRT's INFO line on fd 2 goes to the DEBUG log; other native lines still reach stderr."""

from __future__ import annotations

import logging
import os
import subprocess
import sys

import pytest

from epipose_core.detectors.blazepose.native_stderr import native_info_to_debug


def test_native_info_lines_go_to_debug_and_the_rest_to_stderr(capfd, caplog):
    with caplog.at_level(logging.DEBUG), native_info_to_debug():
        os.write(2, b"INFO: Created TensorFlow Lite XNNPACK delegate for CPU.\n")
        os.write(2, b"ERROR: a real failure\n")
    captured = capfd.readouterr()
    assert captured.err == "ERROR: a real failure\n"
    assert "XNNPACK delegate" in caplog.text


def test_the_blazepose_models_start_without_a_native_log_line():
    pytest.importorskip("ai_edge_litert", reason="the mediapipe extra brings ai-edge-litert")
    # a fresh process: LiteRT prints its line once per process
    code = (
        "from epipose_core.detectors.blazepose.models import landmark_model, person_detector\n"
        "person_detector(); landmark_model(); print('made')"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0 and done.stdout == "made\n", done.stderr
    assert done.stderr == ""
