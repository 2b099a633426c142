"""What a simulator preset does to a model on real scans: the same fine-tuning on each preset, then real_scans.py.

For each ``--presets`` entry, ``--frames`` frames are simulated (seed ``--seed``; the nominal ``kitti`` preset, the
control, and ``kitti_measured``, fitted to the real scans by ``benchmarks/sim_vs_real.py``, by default), and
``--checkpoint`` is fine-tuned on them with the same schedule (``detector.train --init-from``, ``--iters`` iterations,
one-cycle peak ``--lr``, batch 2, seed 0). ``benchmarks/real_scans.py`` then scores the checkpoint and every
fine-tuned model side by side on the real labelled scans (recall at BEV IoU 0.5 and the KITTI 3D IoU, confident
unmatched detections per frame): the difference between the fine-tuned columns is the preset's, not the extra
training's (issue #19: "measure each change by the real-scan numbers").

Every step is skipped when its output exists in ``--work``, so a stopped run continues. On a machine busy with other
trainings, ``OMP_NUM_THREADS=1`` keeps the fine-tuning from oversubscribing the cores (10 s instead of 1.8 s per
Voxel-RCNN lite iteration on 2 cores beside two trainers).

Run: ``python benchmarks/sim_to_real.py [--checkpoint pop_rcnn_v_lite] [--presets kitti kitti_measured]
[--frames 600] [--iters 300] [--lr 0.0005] [--work DIR] [--data DIR ...] [--out report.md]``.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

from detector.checkpoint import read_checkpoint_config
from detector.data.sim.dataset import PRESETS
from workbench.session import DEMO_MODELS

ROOT = Path(__file__).resolve().parents[1]


def _run(cmd: list[str], log: Path) -> None:
    """Run a step, its output to ``log``; a failure is a one-line error naming the log."""
    with log.open("w") as f:
        r = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, cwd=ROOT, check=False)
    if r.returncode != 0:
        tail = log.read_text(errors="replace").strip().splitlines()[-1:] or [""]
        raise RuntimeError(f"{' '.join(cmd[1:4])} failed (exit {r.returncode}): {tail[0]} (log: {log})")


def main(argv: Sequence[str] | None = None) -> int:
    """Simulate, fine-tune and score; returns the exit status (2 on bad arguments or a failed step)."""
    p = argparse.ArgumentParser(prog="sim_to_real", description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", default="pop_rcnn_v_lite", help="a demo model name or a .safetensors checkpoint")
    p.add_argument("--presets", nargs="+", default=["kitti", "kitti_measured"], help=f"of: {', '.join(PRESETS)}")
    p.add_argument("--frames", type=int, default=600, help="simulated frames per preset")
    p.add_argument("--seed", type=int, default=2026, help="simulator seed (the demo models' training seed)")
    p.add_argument("--iters", type=int, default=300, help="fine-tuning iterations per preset (batch 2)")
    p.add_argument("--lr", type=float, default=0.0005, help="one-cycle peak learning rate")
    p.add_argument("--work", type=Path, default=ROOT.parent / "runs" / "sim_to_real", help="working folder")
    p.add_argument("--data", nargs="+", type=Path, help="real labelled KITTI-layout folders (real_scans.py default)")
    p.add_argument("--out", type=Path, help="also write the table (markdown) and a .json beside it")
    args = p.parse_args(None if argv is None else list(argv))

    def fail(msg: str) -> int:
        print(f"sim_to_real: error: {msg}", file=sys.stderr)
        return 2

    unknown = [n for n in args.presets if n not in PRESETS]
    if unknown:
        return fail(f"unknown preset {unknown[0]!r} (known: {', '.join(PRESETS)})")
    if args.frames < 2 or args.iters < 1 or not args.lr > 0:
        return fail("--frames must be >= 2, --iters >= 1 and --lr > 0")
    ckpt = Path(DEMO_MODELS.get(args.checkpoint, args.checkpoint))
    try:
        arch = read_checkpoint_config(ckpt).name
    except (OSError, ValueError) as e:
        return fail(str(e).splitlines()[0])
    py = sys.executable
    models = [f"base={ckpt}"]
    try:
        args.work.mkdir(parents=True, exist_ok=True)
        for name in args.presets:
            data, run = args.work / f"sim_{name}", args.work / f"run_{name}"
            if not (data / "gt_database" / "index.json").is_file():
                sim = ["-m", "detector.data.sim", "--out", str(data), "--preset", name, "--frames", str(args.frames)]
                _run([py, *sim, "--seed", str(args.seed), "--split-val", "0", "--quiet"], args.work / f"sim_{name}.log")
                _run([py, "-m", "detector.train.gt_database", "--data", str(data)], args.work / f"gt_{name}.log")
            if not (run / "model.safetensors").is_file():
                resume = ["--resume"] if (run / "state.pt").is_file() else ["--init-from", str(ckpt)]
                train = ["-m", "detector.train", "--preset", arch, "--data", str(data), "--out", str(run)]
                train += ["--iters", str(args.iters), "--batch-size", "2", "--lr", str(args.lr), "--seed", "0"]
                _run([py, *train, *resume], args.work / f"train_{name}.log")
            models.append(f"ft_{name}={run / 'model.safetensors'}")
    except (OSError, RuntimeError) as e:
        return fail(str(e))
    cmd = [py, str(ROOT / "benchmarks" / "real_scans.py"), "--models", *models]
    cmd += ["--data", *map(str, args.data)] if args.data else []
    cmd += ["--out", str(args.out)] if args.out else []
    print(
        f"{ckpt.name} fine-tuned for {args.iters} iterations (peak LR {args.lr}) on {args.frames} frames of each "
        f"preset ({', '.join(args.presets)}; seed {args.seed}); base = not fine-tuned\n",
        flush=True,
    )
    return subprocess.run(cmd, cwd=ROOT, check=False).returncode


if __name__ == "__main__":
    raise SystemExit(main())
