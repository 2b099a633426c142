"""Training cost of the lite presets on this machine: seconds per iteration and where the time goes.

Both presets train on the same simulated frames in one run (batch 2, full augmentation minus GT sampling); the share of
each component (voxelise, backbone, BEV, RPN, targets, POP-Pool, POP-Fuse, head, losses, backward + optimiser) is
taken from the forward's stage timer and a timed backward.

Run: ``python benchmarks/bench_train.py [--data DIR] [--iters 5] [--threads 2]`` (DIR: a simulator dataset; default
a fresh 8-frame one in a temporary folder).
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from detector.config import preset
from detector.model import PopRcnn
from detector.train.augment import AugmentConfig
from detector.train.data import TrainDataset, collate


def bench(name: str, data: Path, iters: int) -> dict[str, float]:
    cfg = preset(name)
    torch.manual_seed(0)
    model = PopRcnn(cfg).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    ds = TrainDataset(data, "train", cfg, AugmentConfig(gt_sampling=False), seed=0)
    parts: dict[str, list[float]] = {}
    gen = torch.Generator().manual_seed(0)
    for i in range(iters + 1):
        batch, gt = collate([ds[(2 * i) % len(ds)], ds[(2 * i + 1) % len(ds)]])
        t0 = time.perf_counter()
        out = model(batch, targets=gt, trace=True, generator=gen)
        t1 = time.perf_counter()
        opt.zero_grad()
        out.losses["total"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        opt.step()
        t2 = time.perf_counter()
        if i == 0:
            continue  # warm-up
        for k, v in out.trace.timings.items():
            parts.setdefault(k, []).append(v)
        parts.setdefault("backward+step", []).append(t2 - t1)
        parts.setdefault("iteration", []).append(t2 - t0)
    return {k: statistics.median(v) for k, v in parts.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path)
    parser.add_argument("--iters", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        data = args.data
        if data is None:
            data = Path(tmp) / "sim"
            subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "detector.data.sim",
                    "--out",
                    str(data),
                    "--frames",
                    "8",
                    "--seed",
                    "1",
                    "--split-val",
                    "0.25",
                ],
                check=True,
                capture_output=True,
            )
        res = {n: bench(n, data, args.iters) for n in ("voxel_rcnn_lite", "pop_rcnn_v_lite")}
    keys = [k for k in next(iter(res.values())) if k != "iteration"]
    print(f"{args.threads} threads, batch 2, median of {args.iters} iterations (s)")
    print(f"{'component':<16}" + "".join(f"{n:>24}" for n in res))
    for k in keys:
        print(
            f"{k:<16}"
            + "".join(f"{r.get(k, 0):>14.3f} ({100 * r.get(k, 0) / r['iteration']:4.1f} %)" for r in res.values())
        )
    print(f"{'s / iteration':<16}" + "".join(f"{r['iteration']:>24.3f}" for r in res.values()))


if __name__ == "__main__":
    main()
