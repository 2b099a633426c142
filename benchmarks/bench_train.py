"""Training cost of the lite presets on this machine: seconds per iteration and where the time goes.

Both presets train on the same simulated frames in one run (batch 2, full augmentation minus GT sampling); the share of
each component (voxelise, backbone, BEV, RPN, targets, POP-Pool, POP-Fuse, head, losses, backward + optimiser) is
taken from the forward's stage timer and a timed backward. ``--profile`` adds a ``torch.profiler`` table of the top
operators of one iteration per preset.

``--baseline REV`` measures the code of git revision REV side by side with the working tree in the same run: the
same frames, seeds and measuring code, alternating ``--rounds`` times between the two (a worker process per round and
tree, REV checked out in a temporary worktree), and reports the ratio of the iteration times (median and range over
the rounds, and the ratio of each tree's fastest round: on a shared VM whose speed swings by a quarter between
minutes, noise only adds time) and the largest relative difference of the losses of the first, fixed batch.

The camera-FOV crop is set explicitly (``--fov off``, the default: whole frames, as the step was measured before the
KITTI presets turned the crop on), so both trees do the same work whatever their presets say.

Run: ``python benchmarks/bench_train.py [--data DIR] [--iters 5] [--threads 2] [--fov off|on] [--baseline REV
--rounds 3]`` (DIR: a simulator dataset; default a fresh 8-frame one in a temporary folder).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import torch

from detector.config import preset
from detector.model import PopRcnn
from detector.train.augment import AugmentConfig
from detector.train.data import TrainDataset, collate

PRESETS = ("voxel_rcnn_lite", "pop_rcnn_v_lite")
ROOT = Path(__file__).resolve().parents[1]


def bench(name: str, data: Path, iters: int, profile: bool = False, fov: bool = False) -> dict[str, object]:
    """Median seconds per component over ``iters`` iterations (after one warm-up), and the first batch's losses.

    ``fov`` sets the camera-FOV crop explicitly (whatever the preset's default), so two trees compare the same work.
    """
    cfg = preset(name)
    cfg = replace(cfg, data=replace(cfg.data, fov_points_only=fov))
    torch.manual_seed(0)
    model = PopRcnn(cfg).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    ds = TrainDataset(data, "train", cfg, AugmentConfig(gt_sampling=False), seed=0)
    parts: dict[str, list[float]] = {}
    gen = torch.Generator().manual_seed(0)
    losses: dict[str, float] = {}
    table = ""
    for i in range(iters + 1):
        batch, gt = collate([ds[(2 * i) % len(ds)], ds[(2 * i + 1) % len(ds)]])
        prof = torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) if profile and i == 1 else None
        if prof is not None:
            prof.__enter__()
        t0 = time.perf_counter()
        out = model(batch, targets=gt, trace=True, generator=gen)
        t1 = time.perf_counter()
        opt.zero_grad()
        out.losses["total"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        opt.step()
        t2 = time.perf_counter()
        if prof is not None:
            prof.__exit__(None, None, None)
            table = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=20)
        if i == 0:  # warm-up; its batch is the fixed batch whose losses are compared
            losses = {k: float(v.detach()) for k, v in out.losses.items()}
            continue
        for k, v in out.trace.timings.items():
            parts.setdefault(k, []).append(v)
        parts.setdefault("backward+step", []).append(t2 - t1)
        parts.setdefault("iteration", []).append(t2 - t0)
    return {"times": {k: statistics.median(v) for k, v in parts.items()}, "losses": losses, "profile": table}


def _simulate(out: Path) -> None:
    cmd = [sys.executable, "-m", "detector.data.sim", "--out", str(out), "--frames", "8", "--seed", "1"]
    subprocess.run([*cmd, "--split-val", "0.25"], check=True, capture_output=True)


def _worker(tree: Path, data: Path, args: argparse.Namespace, out: Path) -> dict[str, dict[str, object]]:
    """This script's measurement in a fresh process that imports ``detector`` from ``tree``."""
    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": str(args.threads)}
    cmd = [sys.executable, __file__, "--worker", "--data", str(data), "--iters", str(args.iters)]
    cmd += ["--threads", str(args.threads), "--fov", args.fov]
    subprocess.run([*cmd, "--json", str(out)], check=True, env=env, cwd=tree)
    return json.loads(out.read_text())


def _table(res: dict[str, dict[str, object]], threads: int, iters: int) -> None:
    times = {n: r["times"] for n, r in res.items()}
    keys = [k for k in next(iter(times.values())) if k != "iteration"]
    print(f"{threads} threads, batch 2, median of {iters} iterations (s)")
    print(f"{'component':<16}" + "".join(f"{n:>24}" for n in times))
    for k in keys:
        cells = [f"{t.get(k, 0):>14.3f} ({100 * t.get(k, 0) / t['iteration']:4.1f} %)" for t in times.values()]
        print(f"{k:<16}" + "".join(cells))
    print(f"{'s / iteration':<16}" + "".join(f"{t['iteration']:>24.3f}" for t in times.values()))


def _compare(args: argparse.Namespace, data: Path, tmp: Path) -> None:
    base = tmp / "baseline"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(base), args.baseline], check=True)
    try:
        ratios: dict[str, list[float]] = {n: [] for n in PRESETS}
        runs: dict[str, list[dict[str, dict[str, object]]]] = {"baseline": [], "current": []}
        for r in range(args.rounds):
            for label, tree in (("baseline", base), ("current", ROOT)):
                runs[label].append(_worker(tree, data, args, tmp / f"{label}{r}.json"))
            for n in PRESETS:
                cur, old = runs["current"][-1][n]["times"], runs["baseline"][-1][n]["times"]
                ratios[n].append(cur["iteration"] / old["iteration"])  # type: ignore[index]
        print(f"baseline {args.baseline} (first round):")
        _table(runs["baseline"][0], args.threads, args.iters)
        print("working tree (first round):")
        _table(runs["current"][0], args.threads, args.iters)
        for n in PRESETS:
            lo, hi = min(ratios[n]), max(ratios[n])
            med = statistics.median(ratios[n])
            old_l, cur_l = runs["baseline"][0][n]["losses"], runs["current"][0][n]["losses"]
            diff = max(abs(cur_l[k] - old_l[k]) / max(abs(old_l[k]), 1e-6) for k in old_l)  # type: ignore[index]
            # a busy or throttled VM only ever adds time: the fastest round of each tree is its least disturbed one
            fastest = {k: min(r[n]["times"]["iteration"] for r in v) for k, v in runs.items()}  # type: ignore[index]
            best = fastest["current"] / fastest["baseline"]
            print(
                f"{n}: iteration time / baseline = {med:.2f} (range {lo:.2f}-{hi:.2f} over {args.rounds} rounds; "
                f"fastest round / fastest round {best:.2f}); largest relative loss difference on the fixed batch "
                f"{diff:.1e}"
            )
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(base)], check=False)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    parser.add_argument("--data", type=Path, help="simulator dataset (default: 8 fresh frames)")
    parser.add_argument("--iters", type=int, default=5, help="timed iterations per preset (after one warm-up)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads")
    parser.add_argument("--profile", action="store_true", help="print a torch.profiler table per preset")
    parser.add_argument(
        "--fov", choices=("off", "on"), default="off", help="camera-FOV crop of the frames (off: whole frames)"
    )
    parser.add_argument("--baseline", metavar="REV", help="git revision to measure side by side")
    parser.add_argument("--rounds", type=int, default=3, help="alternations between baseline and working tree")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--json", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        data = args.data
        split = None if data is None else data / "ImageSets" / "train.txt"
        if split is not None and not (split.is_file() and split.read_text().split()):
            print(f"bench_train: error: {data}: no frames in its train split ({split})", file=sys.stderr)
            raise SystemExit(2)
        if data is None:
            data = tmp / "sim"
            _simulate(data)
        if args.baseline:
            _compare(args, data, tmp)
            return
        res = {n: bench(n, data, args.iters, profile=args.profile, fov=args.fov == "on") for n in PRESETS}
        if args.json:
            args.json.write_text(json.dumps(res))
        if args.worker:
            return
        _table(res, args.threads, args.iters)
        for n, r in res.items():
            if r["profile"]:
                print(f"\n{n}: top operators of one iteration\n{r['profile']}")


if __name__ == "__main__":
    main()
