#!/usr/bin/env bash
# The recipe of the shipped demo models (assets/models/README.md): data, training, evaluation, export.
#
#   bash scripts/train_demo_models.sh [WORK_DIR]          # default WORK_DIR: ../runs (outside the repository)
#
# Every step is resumable and skipped when its output exists, so the script can be re-run across sittings until both
# runs are done: the simulator keeps finished frames, `detector.train --resume` continues from the last resume point
# (every 100 iterations) and reproduces the uninterrupted run. Both presets train with identical data, schedule and
# seed; on a 2-core CPU they run side by side with one thread each (more throughput than one after the other with two).
# Set DEVICE=cuda to train on a GPU (one run after the other).
set -euo pipefail
cd "$(dirname "$0")/.."
work="${1:-../runs}"
py=.venv/bin/python
presets=(pop_rcnn_v_lite voxel_rcnn_lite)
device="${DEVICE:-cpu}"
train_args=(--data "$work/sim_train" --epochs 4 --batch-size 2 --lr 0.003 --seed 0 --checkpoint-every 100 --keep-every 500 --device "$device")

mkdir -p "$work"
# 1. data: 3000 training frames (seed 2026) and a separate 200-frame validation set (seed 7), HDL-64E-like sensor.
if [[ ! -f "$work/sim_train/ImageSets/train.txt" ]]; then
  $py -m detector.data.sim --out "$work/sim_train" --frames 3000 --seed 2026 --split-val 0 --workers 2
fi
if [[ ! -f "$work/sim_train/gt_database/index.json" ]]; then
  $py -m detector.train.gt_database --data "$work/sim_train"
fi
if [[ ! -f "$work/sim_val/ImageSets/val.txt" ]]; then
  $py -m detector.data.sim --out "$work/sim_val" --frames 200 --seed 7 --split-val 1 --workers 2
fi

# 2. training (4 epochs = 6000 iterations of 2 frames, one-cycle Adam, peak LR 0.003).
train_one() {
  local name=$1 run="$work/run_$1"
  [[ -f "$run/model.safetensors" ]] && return 0
  mkdir -p "$run"
  exec 9>"$run/.lock"  # one trainer per run folder: a second copy of this script waits instead of interleaving
  flock 9
  [[ -f "$run/model.safetensors" ]] && return 0
  local resume=()
  [[ -f "$run/state.pt" ]] && resume=(--resume)
  $py -m detector.train --preset "$name" --out "$run" "${train_args[@]}" "${resume[@]}"
}
if [[ "$device" == cpu ]]; then
  pids=()
  for name in "${presets[@]}"; do
    OMP_NUM_THREADS=1 train_one "$name" >> "$work/train_$name.log" 2>&1 &
    pids+=($!)
  done
  for pid in "${pids[@]}"; do wait "$pid"; done
else
  for name in "${presets[@]}"; do train_one "$name"; done
fi

# 3. export (SWA of the snapshots from half the schedule on, precise BN), evaluation on the validation set, the model
#    card, all into assets/models/ (scripts/model_card.py).
$py scripts/model_card.py --work "$work"
