#!/bin/sh
# Regenerates the committed bags (see bags/README.md). Run from the repository root.
set -e
EPIPOSE=${EPIPOSE:-.venv/bin/epipose}
"$EPIPOSE" bag synth --out bags/demo.mcap --cameras 4 --frames 150 --seed 0
"$EPIPOSE" bag synth --out bags/tiny.mcap --cameras 3 --frames 60 --width 160 --height 120 --seed 1
