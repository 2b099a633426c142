"""Training cost of the lite presets on this machine: seconds per iteration and where the time goes.

Both presets train on the same simulated frames in one run (batch 2, full augmentation minus GT sampling); the share of
each component (voxelise, backbone, BEV, RPN, targets, POP-Pool, POP-Fuse, head, losses, backward + optimiser) is
taken from the forward's stage timer and a timed backward. ``--profile`` adds a ``torch.profiler`` table of the top
operators of one iteration per preset.

``--baseline REV`` measures the code of git revision REV side by side with the working tree in the same run: the
same frames, seeds and measuring code, REV checked out in a temporary worktree and imported by a worker process of its
own, the working tree by another. The two take turns iteration by iteration (ABBA order), so every pair of iterations
is seconds apart — on a shared VM whose speed swings by a quarter between minutes, iterations minutes apart measure
the VM more than the code. Reported: the median ratio of the iteration times over the ``--iters`` pairs with its
quartiles and range, and the largest relative difference of the losses of the first, fixed batch.

The camera-FOV crop is set explicitly (``--fov off``, the default: whole frames, as the step was measured before the
KITTI presets turned the crop on), so both trees do the same work whatever their presets say.

Run: ``python benchmarks/bench_train.py [--data DIR] [--iters 5] [--threads 2] [--fov off|on] [--baseline REV]``
(DIR: a simulator dataset; default a fresh 8-frame one in a temporary folder).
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


class Trainer:
    """One preset's training loop, one iteration per :meth:`step` (batch 2, fixed seeds, frames in a fixed order).

    ``fov`` sets the camera-FOV crop explicitly (whatever the preset's default), so two trees compare the same work.
    """

    def __init__(self, name: str, data: Path, fov: bool = False) -> None:
        cfg = preset(name)
        cfg = replace(cfg, data=replace(cfg.data, fov_points_only=fov))
        torch.manual_seed(0)
        self.model = PopRcnn(cfg).train()
        self.opt = torch.optim.AdamW(self.model.parameters(), lr=1e-3)
        self.ds = TrainDataset(data, "train", cfg, AugmentConfig(gt_sampling=False), seed=0)
        self.gen = torch.Generator().manual_seed(0)
        self.i = 0

    def step(self, profile: bool = False) -> tuple[dict[str, float], dict[str, float], str]:
        """One iteration: ``(seconds per component, the losses, a profiler table or "")``."""
        i, n = self.i, len(self.ds)
        self.i += 1
        batch, gt = collate([self.ds[(2 * i) % n], self.ds[(2 * i + 1) % n]])
        prof = torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) if profile else None
        if prof is not None:
            prof.__enter__()
        t0 = time.perf_counter()
        out = self.model(batch, targets=gt, trace=True, generator=self.gen)
        t1 = time.perf_counter()
        self.opt.zero_grad()
        out.losses["total"].backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), 10.0)
        self.opt.step()
        t2 = time.perf_counter()
        table = ""
        if prof is not None:
            prof.__exit__(None, None, None)
            table = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=20)
        times = {**out.trace.timings, "backward+step": t2 - t1, "iteration": t2 - t0}
        return times, {k: float(v.detach()) for k, v in out.losses.items()}, table


def bench(name: str, data: Path, iters: int, profile: bool = False, fov: bool = False) -> dict[str, object]:
    """Median seconds per component over ``iters`` iterations (after one warm-up), and the first batch's losses."""
    trainer = Trainer(name, data, fov)
    _, losses, _ = trainer.step()  # warm-up; its batch is the fixed batch whose losses are compared
    parts: dict[str, list[float]] = {}
    table = ""
    for i in range(iters):
        times, _, t = trainer.step(profile=profile and i == 0)
        table = table or t
        for k, v in times.items():
            parts.setdefault(k, []).append(v)
    return {"times": {k: statistics.median(v) for k, v in parts.items()}, "losses": losses, "profile": table}


def _simulate(out: Path) -> None:
    cmd = [sys.executable, "-m", "detector.data.sim", "--out", str(out), "--frames", "8", "--seed", "1"]
    subprocess.run([*cmd, "--split-val", "0.25"], check=True, capture_output=True)


_REPLY = "@@bench_train "  # marks the worker's answer lines among anything else it prints


class _Worker:
    """A process that imports ``detector`` from ``tree`` and runs one training iteration of a preset per request,
    keeping each preset's model, optimiser and data between requests (so two trees can take turns iteration by
    iteration; a waiting worker sleeps on its pipe and takes no CPU)."""

    def __init__(self, label: str, tree: Path, data: Path, args: argparse.Namespace) -> None:
        self.label = label
        env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": str(args.threads)}
        cmd = [sys.executable, __file__, "--serve", "--data", str(data), "--threads", str(args.threads)]
        self.proc = subprocess.Popen(
            [*cmd, "--fov", args.fov], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env, cwd=tree
        )

    def step(self, name: str) -> dict[str, object]:
        """The next iteration of preset ``name``: ``{"times": ..., "losses": ...}``."""
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(name + "\n")
        self.proc.stdin.flush()
        for line in self.proc.stdout:
            if line.startswith(_REPLY):
                return json.loads(line[len(_REPLY) :])
        raise SystemExit(f"bench_train: error: the {self.label} worker stopped (exit {self.proc.wait()})")

    def close(self) -> None:
        """End the worker (its stdin closed, then killed if it does not exit)."""
        if self.proc.stdin is not None:
            self.proc.stdin.close()
        try:
            self.proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def _serve(data: Path, fov: bool) -> None:
    """Worker loop: a preset name per stdin line → one iteration of it, answered as one JSON line on stdout."""
    trainers: dict[str, Trainer] = {}
    for line in sys.stdin:
        name = line.strip()
        if name not in trainers:
            trainers[name] = Trainer(name, data, fov)
        times, losses, _ = trainers[name].step()
        print(_REPLY + json.dumps({"times": times, "losses": losses}), flush=True)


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
    """Baseline and working tree take turns iteration by iteration (order alternating, ABBA), so each pair of
    iterations is seconds apart; the ratio is the median over the pairs."""
    base = tmp / "baseline"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(base), args.baseline], check=True)
    workers = {"baseline": _Worker("baseline", base, data, args), "current": _Worker("current", ROOT, data, args)}
    try:
        tables: dict[str, dict[str, dict[str, object]]] = {"baseline": {}, "current": {}}
        lines = []
        for n in PRESETS:
            first = {k: w.step(n)["losses"] for k, w in workers.items()}  # warm-up: the fixed batch
            parts: dict[str, dict[str, list[float]]] = {"baseline": {}, "current": {}}
            ratios = []
            for i in range(args.iters):
                order = ("baseline", "current") if i % 2 == 0 else ("current", "baseline")
                got = {k: workers[k].step(n)["times"] for k in order}
                ratios.append(got["current"]["iteration"] / got["baseline"]["iteration"])  # type: ignore[index]
                for k, times in got.items():
                    for c, v in times.items():  # type: ignore[union-attr]
                        parts[k].setdefault(c, []).append(v)
            for k in tables:
                tables[k][n] = {"times": {c: statistics.median(v) for c, v in parts[k].items()}}
            old_l, cur_l = first["baseline"], first["current"]
            diff = max(abs(cur_l[k] - old_l[k]) / max(abs(old_l[k]), 1e-6) for k in old_l)  # type: ignore[index]
            q = statistics.quantiles(ratios, n=4) if len(ratios) > 1 else [ratios[0]] * 3
            lines.append(
                f"{n}: iteration time / baseline = {statistics.median(ratios):.2f} (median of {len(ratios)} "
                f"interleaved pairs; quartiles {q[0]:.2f}-{q[2]:.2f}, range {min(ratios):.2f}-{max(ratios):.2f}); "
                f"largest relative loss difference on the fixed batch {diff:.1e}"
            )
        print(f"baseline {args.baseline}:")
        _table(tables["baseline"], args.threads, args.iters)
        print("working tree:")
        _table(tables["current"], args.threads, args.iters)
        print("\n".join(lines))
    finally:
        for w in workers.values():
            w.close()
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(base)], check=False)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    parser.add_argument("--data", type=Path, help="simulator dataset (default: 8 fresh frames)")
    parser.add_argument("--iters", type=int, default=5, help="timed iterations per preset and tree (after one warm-up)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads")
    parser.add_argument("--profile", action="store_true", help="print a torch.profiler table per preset")
    parser.add_argument(
        "--fov", choices=("off", "on"), default="off", help="camera-FOV crop of the frames (off: whole frames)"
    )
    parser.add_argument("--baseline", metavar="REV", help="git revision to measure side by side")
    parser.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)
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
        if args.serve:
            _serve(data, args.fov == "on")
            return
        if args.baseline:
            _compare(args, data, tmp)
            return
        res = {n: bench(n, data, args.iters, profile=args.profile, fov=args.fov == "on") for n in PRESETS}
        _table(res, args.threads, args.iters)
        for n, r in res.items():
            if r["profile"]:
                print(f"\n{n}: top operators of one iteration\n{r['profile']}")


if __name__ == "__main__":
    main()
