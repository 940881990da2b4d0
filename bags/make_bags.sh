#!/bin/sh
# Regenerates the committed bags (see bags/README.md). Run from the repository root.
set -e
EPIPOSE=${EPIPOSE:-.venv/bin/epipose}
PYTHON=${PYTHON:-.venv/bin/python}
"$EPIPOSE" bag synth --out bags/demo.mcap --cameras 4 --frames 150 --seed 0
"$EPIPOSE" bag synth --out bags/tiny.mcap --cameras 3 --frames 60 --width 160 --height 120 --seed 1
# Real footage: Pose2Sim's demo videos (BSD-3, fetched once through pip into bench/.cache).
"$PYTHON" bags/make_real_bag.py
