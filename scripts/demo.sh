#!/usr/bin/env bash
# Quick-start command 1: set up, then run the main job on the shipped demo frame: every stage of POP-RCNN-V logged to a
# Rerun recording (out.rrd), with the frame's labels for ground truth and TP/FP/FN colouring.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
frame="assets/kitti_sim/training/velodyne/000000.bin"
echo "[demo] python -m workbench.inspect $frame --rerun-save out.rrd"
.venv/bin/python -m workbench.inspect "$frame" --rerun-save out.rrd
echo "[demo] open it with: .venv/bin/rerun out.rrd   (or serve it to a browser: .venv/bin/python -m workbench.inspect $frame --rerun-serve)"
