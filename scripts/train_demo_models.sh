#!/usr/bin/env bash
# The recipe of the shipped demo models (assets/models/README.md): data, training, evaluation, export.
#
#   bash scripts/train_demo_models.sh [WORK_DIR]          # default WORK_DIR: ../runs (outside the repository)
#   bash scripts/train_demo_models.sh --park [WORK_DIR]   # copy both runs' resume points into training/ (to commit)
#
# Every step is resumable and skipped when its output exists, so the script can be re-run across sittings until both
# runs are done: the simulator keeps finished frames, `detector.train --resume` continues from the last resume point
# (every 100 iterations) and reproduces the uninterrupted run. Both presets train with identical data, schedule and
# seed; on a 2-core CPU they run side by side with one thread each (more throughput than one after the other with two).
# Set DEVICE=cuda to train on a GPU (one run after the other).
#
# A training longer than a sitting outlives the machine it ran on only through the repository: stop the script
# (Ctrl-C or SIGTERM; each run keeps its last resume point), run it with --park and commit training/. On a new machine
# the script regenerates the same data from its seeds, checks it against the parked fingerprint (labels and split) and
# continues each run from its parked resume point when its own run folder has none.
#
# The whole script is one function, read before it runs: editing or pulling it during a training cannot change the
# running copy.
set -euo pipefail

main() {
  cd "$(dirname "$0")/.."
  park=0
  if [[ "${1:-}" == --park ]]; then park=1; shift; fi
  work="${1:-../runs}"
  py=.venv/bin/python
  presets=(pop_rcnn_v_lite voxel_rcnn_lite)
  device="${DEVICE:-cpu}"
  train_args=(--data "$work/sim_train" --epochs 4 --batch-size 2 --lr 0.003 --seed 0 --checkpoint-every 100 --keep-every 500 --device "$device")

  parked=training
  # A fingerprint of the training data: split, labels and GT database (the points follow from the same seeds).
  fingerprint() {
    (cd "$work/sim_train" && cat ImageSets/train.txt training/label_2/*.txt gt_database/index.json | sha256sum | cut -d' ' -f1)
  }

  if (( park )); then
    local rows=()
    for name in "${presets[@]}"; do
      run="$work/run_$name" dest="$parked/run_$name"
      if [[ -f "$run/model.safetensors" ]]; then echo "run_$name: finished, nothing to park"; continue; fi
      [[ -f "$run/state.pt" ]] || { echo "error: $run: no resume point to park" >&2; exit 2; }
      exec 9>"$run/.lock"
      flock -n 9 || { echo "error: $run: a trainer is still running; stop it first (Ctrl-C or SIGTERM)" >&2; exit 2; }
      mkdir -p "$dest"
      rm -f "$dest"/*
      cp "$run"/{state.pt,last.safetensors,last.json,config.json,train_config.json,train_log.csv} "$dest"/
      # the kept snapshots the SWA averages (from half the 6000-iteration schedule on; model_card.py's default)
      for snap in "$run"/iter_*.safetensors; do
        [[ -f "$snap" ]] || continue
        local n=${snap##*/iter_}
        n=$((10#${n%.safetensors}))
        (( n >= 3000 )) && cp "$snap" "${snap%.safetensors}.json" "$dest"/
      done
      exec 9>&-
      local at
      at=$($py -c 'import sys, torch; print(torch.load(sys.argv[1], weights_only=True)["iteration"])' "$dest/state.pt")
      echo "run_$name: parked at iteration $at in $dest"
      rows+=("| \`run_$name\` | $at | $(ls "$dest" | tr '\n' ' ') |")
    done
    fingerprint > "$parked/data_fingerprint.txt"
    {
      echo "# Parked demo-model training (resume points)"
      echo
      echo "Written by \`bash scripts/train_demo_models.sh --park\` on $(date -u +%Y-%m-%d): the resume points of the demo-model"
      echo "runs that are not finished, so that a training longer than a sitting continues on any machine."
      echo "\`bash scripts/train_demo_models.sh [WORK_DIR]\` regenerates the data from its seeds, checks it against"
      echo "\`data_fingerprint.txt\` (SHA-256 of the split, the labels and the GT database) and continues each run from here"
      echo "when its own run folder has no resume point. Removed once the models ship (\`assets/models/\`)."
      echo
      echo "| run | iteration | files |"
      echo "|---|---:|---|"
      printf '%s\n' "${rows[@]}"
    } > "$parked/README.md"
    echo "commit $parked/ to continue on another machine"
    exit 0
  fi

  mkdir -p "$work"
  # 1. data: 3000 training frames (seed 2026), a separate 200-frame validation set (seed 7) and a 100-frame selection
  #    set (seed 11), HDL-64E-like sensor.
  if [[ ! -f "$work/sim_train/ImageSets/train.txt" ]]; then
    $py -m detector.data.sim --out "$work/sim_train" --frames 3000 --seed 2026 --split-val 0 --workers 2
  fi
  if [[ ! -f "$work/sim_train/gt_database/index.json" ]]; then
    $py -m detector.train.gt_database --data "$work/sim_train"
  fi
  if [[ ! -f "$work/sim_val/ImageSets/val.txt" ]]; then
    $py -m detector.data.sim --out "$work/sim_val" --frames 200 --seed 7 --split-val 1 --workers 2
  fi
  # the selection set that picks final weights or SWA (scripts/model_card.py), apart from the validation set
  if [[ ! -f "$work/sim_select/ImageSets/val.txt" ]]; then
    $py -m detector.data.sim --out "$work/sim_select" --frames 100 --seed 11 --split-val 1 --workers 2
  fi
  # the sim-to-real fine-tuning of scripts/model_card.py: 600 frames of the kitti_measured preset (the sensor and scene
  # fitted to the real KITTI scans by benchmarks/sim_vs_real.py) and a selection set of it (seed 13)
  if [[ ! -f "$work/sim_measured/ImageSets/train.txt" ]]; then
    $py -m detector.data.sim --out "$work/sim_measured" --preset kitti_measured --frames 600 --seed 2026 --split-val 0 --workers 2
  fi
  if [[ ! -f "$work/sim_measured/gt_database/index.json" ]]; then
    $py -m detector.train.gt_database --data "$work/sim_measured"
  fi
  if [[ ! -f "$work/sim_select_measured/ImageSets/val.txt" ]]; then
    $py -m detector.data.sim --out "$work/sim_select_measured" --preset kitti_measured --frames 100 --seed 13 --split-val 1 --workers 2
  fi

  if [[ -f "$parked/data_fingerprint.txt" && "$(fingerprint)" != "$(cat "$parked/data_fingerprint.txt")" ]]; then
    echo "error: $work/sim_train differs from the data the parked runs in $parked/ were trained on" >&2
    exit 2
  fi

  # 2. training (4 epochs = 6000 iterations of 2 frames, one-cycle Adam, peak LR 0.003).
  train_one() {
    local name=$1 run="$work/run_$1"
    [[ -f "$run/model.safetensors" ]] && return 0
    mkdir -p "$run"
    exec 9>"$run/.lock"  # one trainer per run folder: a second copy of this script waits instead of interleaving
    flock 9
    [[ -f "$run/model.safetensors" ]] && return 0
    if [[ ! -f "$run/state.pt" && -f "$parked/run_$1/state.pt" ]]; then  # continue from the repository's resume point
      cp "$parked/run_$1"/* "$run"/
      echo "run_$1: continuing from the parked resume point in $parked/run_$1"
    fi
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

  # 3. export (final weights or SWA of the snapshots from half the schedule on, picked on the selection set; precise
  #    BN), the sim-to-real fine-tuning on kitti_measured (shipped only by its fixed rule), evaluation on the validation
  #    set, the model card, all into assets/models/ (scripts/model_card.py).
  $py scripts/model_card.py --work "$work"
  if [[ -d "$parked" ]]; then
    echo "the models are shipped: the parked resume points in $parked/ can go (git rm -r $parked)"
  fi
}

main "$@"; exit  # one line: bash reads no further from this file once main has run, even if it changed
