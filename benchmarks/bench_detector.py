"""Detector cost on one KITTI-sized frame, every model measured in the same run.

For each preset: per-stage wall time (median of ``--repeat`` eval forwards after a warm-up), FLOPs per stage
(``torch.utils.flop_counter``; the sparse convolution's matmuls included), peak resident memory (each model in its own
subprocess, ``ru_maxrss``), then the POP/Voxel latency ratio next to the FLOP ratio (the paper's GPU ratio is
142 / 72 ms = 1.97), and the GFLOP/s that POP-Fuse and the BEV backbone reach as a fraction of this machine's dense
matmul GFLOP/s measured in the same run (goal >= 60 %), and the pure-torch sparse convolution against spconv's CPU
build at one thread where spconv imports (goal <= 1.5x its time).

Run: ``python benchmarks/bench_detector.py [--frame FILE] [--presets a,b,...] [--repeat 3] [--threads 2] [--json F]``.
The frame defaults to the shipped simulated frame in ``assets/``; an entry of ``--presets`` may also be a checkpoint
(``assets/models/pop_rcnn_v_lite.safetensors``, or ``NAME=PATH`` to name its column; trained weights keep fewer boxes
after NMS than untrained ones, so the demo models' inference time is measured on them). ``--json`` also writes every
number measured, for the model card.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

from detector.checkpoint import load_model
from detector.data.io import atomic_write, read_points

REPO = Path(__file__).resolve().parents[1]
DEFAULT_FRAME = REPO / "assets" / "kitti_sim" / "training" / "velodyne" / "000000.bin"
STAGE_MODULES = {
    "backbone3d": "backbone",
    "bev": "bev",
    "rpn": "rpn",
    "pop_pool": "pool",
    "pop_fuse": "fuse",
    "roi_head": "head",
}


def load_points(path: Path) -> torch.Tensor:
    return torch.from_numpy(read_points(path).points)


def matmul_gflops(repeat: int = 5) -> float:
    """Dense float32 matmul GFLOP/s at a POP-Fuse-like shape ((R·G) × 1792 @ 1792 × 256)."""
    a, b = torch.randn(29_600, 1792), torch.randn(1792, 256)
    torch.mm(a, b)
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        torch.mm(a, b)
        times.append(time.perf_counter() - t0)
    return 2 * a.shape[0] * a.shape[1] * b.shape[1] / min(times) / 1e9


def measure(name: str, frame: Path, repeat: int) -> dict:
    """Timings, FLOPs and peak RSS of one preset (run in a fresh process for the memory number)."""
    points = load_points(frame)
    torch.manual_seed(0)
    model = load_model(name)
    base_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    model.detect(points)  # warm-up
    runs = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = model.detect(points, trace=True)
        total = time.perf_counter() - t0
        runs.append({**out.trace.timings, "total": total})
    timings = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
    with FlopCounterMode(display=False) as fc:
        model.detect(points)
    per_module = fc.get_flop_counts()
    flops = {stage: sum(per_module.get(f"PopRcnn.{mod}", {}).values()) for stage, mod in STAGE_MODULES.items()}
    flops["total"] = fc.get_total_flops()
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {
        "name": name,
        "timings": timings,
        "flops": flops,
        "peak_rss_mb": peak / 1024,
        "model_rss_mb": base_rss / 1024,
        "rois": int(out.trace.proposals.mask.sum()),
        "voxels": out.trace.voxels.num_voxels,
        "points": int(points.shape[0]),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frame", type=Path, default=DEFAULT_FRAME)
    parser.add_argument("--presets", default="voxel_rcnn,pop_rcnn_v,voxel_rcnn_lite,pop_rcnn_v_lite")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--no-spconv", action="store_true", help="skip the sparse-conv vs spconv comparison")
    parser.add_argument("--json", type=Path, help="also write the measurements to this JSON file")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.worker:
        print(json.dumps(measure(args.worker, args.frame, args.repeat)))
        return
    if not args.frame.is_file():
        raise SystemExit(f"bench_detector: frame {args.frame} not found (pass --frame)")
    print(f"frame {args.frame}, torch {torch.__version__}, {args.threads} threads")
    results = {}
    for entry in args.presets.split(","):
        name, _, path = entry.rpartition("=")
        if path.endswith(".safetensors"):  # a checkpoint, named NAME=PATH or by its file stem
            if not Path(path).is_file():
                raise SystemExit(f"bench_detector: checkpoint {path} not found")
            entry, name = str(Path(path).resolve()), name or Path(path).stem
        else:
            name = entry
        cmd = [
            sys.executable,
            __file__,
            "--worker",
            entry,
            "--frame",
            str(args.frame),
            "--repeat",
            str(args.repeat),
            "--threads",
            str(args.threads),
        ]
        out = subprocess.run(cmd, capture_output=True, text=True, check=True, cwd=REPO)
        results[name] = json.loads(out.stdout.strip().splitlines()[-1])
    mm = matmul_gflops()
    r0 = next(iter(results.values()))
    print(f"{r0['points']} points, {r0['voxels']} voxels; dense matmul {mm:.1f} GFLOP/s")
    stages = ["voxelize", *STAGE_MODULES, "post_process", "total"]
    print("\nwall time per stage (s, median)")
    print(f"{'stage':<14}" + "".join(f"{n:>18}" for n in results))
    for s in stages:
        print(f"{s:<14}" + "".join(f"{r['timings'].get(s, 0.0):>18.3f}" for r in results.values()))
    print("\nGFLOP per stage")
    for s in [*STAGE_MODULES, "total"]:
        print(f"{s:<14}" + "".join(f"{r['flops'].get(s, 0) / 1e9:>18.2f}" for r in results.values()))
    print("\npeak RSS (MB)  " + "".join(f"{r['peak_rss_mb']:>18.0f}" for r in results.values()))
    print("RoIs          " + "".join(f"{r['rois']:>18d}" for r in results.values()))
    for pop, vox in (("pop_rcnn_v", "voxel_rcnn"), ("pop_rcnn_v_lite", "voxel_rcnn_lite")):
        if pop in results and vox in results:
            p, v = results[pop], results[vox]
            lat = p["timings"]["total"] / v["timings"]["total"]
            fl = p["flops"]["total"] / max(v["flops"]["total"], 1)
            print(f"\n{pop} / {vox}: latency ratio {lat:.2f} (paper, GPU: 1.97), FLOP ratio {fl:.2f}")
    for name, r in results.items():
        for stage in ("pop_fuse", "bev"):
            t, f = r["timings"].get(stage, 0.0), r["flops"].get(stage, 0)
            if t > 0 and f > 0:
                g = f / t / 1e9
                print(f"{name:<18} {stage:<9} {g:7.1f} GFLOP/s = {100 * g / mm:5.1f} % of dense matmul (goal >= 60 %)")
    if not args.no_spconv:
        # the VoxelBackBone8x stack, pure torch vs spconv's CPU build at one thread (where spconv imports), same run
        print("\nsparse convolution, 1 thread (benchmarks/bench_sparse_conv.py):")
        cmd = [
            sys.executable,
            str(Path(__file__).with_name("bench_sparse_conv.py")),
            "--threads",
            "1",
            "--iters",
            "3",
            "--no-queries",
        ]
        out = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
        print(out.stdout.strip() or out.stderr.strip().splitlines()[-1])
    if args.json:
        with atomic_write(args.json) as f:
            json.dump({"threads": args.threads, "frame": str(args.frame), "results": results}, f, indent=1)
        print(f"\nwrote {args.json}")


if __name__ == "__main__":
    main()
