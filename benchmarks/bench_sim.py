"""Simulator speed: full frames per second, split into scene build, ray cast and post-process.

``python benchmarks/bench_sim.py [--frames 30] [--preset kitti] [--seed 0] [--write]``

A *full frame* is everything :func:`detector.data.sim.dataset.simulate_frame` does: draw the street scene and move its
objects into their label-exact boxes, assemble the meshes and build the BVH (``scene``), cast one revolution of rays
(``raycast``), and apply the return model, project and label the objects, measure occlusion and count the points in
every box (``post``). ``--write`` adds writing the four files per frame to a temporary folder. The first frame (which
builds the cached class templates and warms Open3D up) is not timed.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence

import torch

from detector.data.sim.dataset import dataset_preset, simulate_frame
from detector.data.sim.writer import write_frame


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark and print a Markdown table; returns the exit status."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=30, help="timed frames (default 30)")
    p.add_argument("--preset", default="kitti", help="kitti, waymo or hdl32")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--write", action="store_true", help="also write the frames' files (to a temporary folder)")
    args = p.parse_args(None if argv is None else list(argv))
    if args.frames < 1:
        print("bench_sim: error: --frames must be >= 1", file=sys.stderr)
        return 2
    try:
        cfg = dataset_preset(args.preset)
    except ValueError as e:
        print(f"bench_sim: error: {e}", file=sys.stderr)
        return 2
    simulate_frame(cfg, args.seed, 10_000)  # warm-up: templates, Open3D, ray cache
    stages: dict[str, list[float]] = {"scene": [], "raycast": [], "post": [], "write": []}
    n_pts, n_lab = [], []
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        for i in range(args.frames):
            f = simulate_frame(cfg, args.seed, i)
            for k in ("scene", "raycast", "post"):
                stages[k].append(f.timings[k])
            if args.write:
                tw = time.perf_counter()
                write_frame(tmp, f)
                stages["write"].append(time.perf_counter() - tw)
            n_pts.append(f.points.shape[0])
            n_lab.append(len(f.info["objects"]))
        total = time.perf_counter() - t0
    fps = args.frames / total
    print(f"## Simulator speed ({args.preset}, sensor {cfg.sensor.name}, {cfg.sensor.num_rays} rays per frame)\n")
    print(f"torch threads {torch.get_num_threads()}; {args.frames} frames in {total:.2f} s: **{fps:.1f} frames/s**")
    print(f"points per frame {statistics.mean(n_pts):.0f}, labelled objects per frame {statistics.mean(n_lab):.1f}\n")
    print("| stage | mean ms | share |")
    print("|---|---:|---:|")
    per = {k: 1e3 * statistics.mean(v) for k, v in stages.items() if v}
    s = sum(per.values())
    for k, v in per.items():
        print(f"| {k} | {v:.1f} | {100 * v / s:.0f} % |")
    print(f"| total | {s:.1f} | 100 % |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
