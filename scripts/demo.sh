#!/usr/bin/env bash
# Quick-start command 1: set up, then run the main job on the shipped demo frame.
# Today that is reading a simulated KITTI-format frame with its labels and printing what is in it; it grows into
# `python -m workbench.inspect ... --rerun-save out.rrd` with the demo model as those pieces land.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
frame="assets/kitti_sim/training/velodyne/000000.bin"
echo "[demo] python -m detector.data.info $frame"
exec .venv/bin/python -m detector.data.info "$frame"
