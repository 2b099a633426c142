"""Detector cost on one KITTI-sized frame, every model measured in the same run.

For each preset: per-stage wall time (median of ``--repeat`` eval forwards after a warm-up), FLOPs per stage
(``torch.utils.flop_counter``; the sparse convolution's matmuls and POP-Fuse's in-place accumulations included), peak
resident memory (each model in its own subprocess, ``ru_maxrss``), then the POP/Voxel latency ratio next to the FLOP
ratio (the paper's GPU ratio is 142 / 72 ms = 1.97), and the pure-torch sparse convolution against spconv's CPU build
at one thread where spconv imports (goal <= 1.5x its time).

Machine-relative numbers are measured **interleaved**: one dense matmul at a POP-Fuse-like shape, then one forward,
``--repeat`` times (>= 5 pairs by default), the matmul repeated back to back for as long as the previous forward took,
so each ratio compares two timings taken over similar windows seconds apart, and its spread (min–max, IQR) shows how
much the machine moved. Reported per preset: every stage's GFLOP/s ÷ the matmul GFLOP/s
(goal for POP-Fuse of the paper preset ``pop_rcnn_v``: >= 60 %), the total time ÷ (its GFLOP ÷ the matmul GFLOP/s)
(goal for ``pop_rcnn_v``: <= 1.5), and POP-Fuse alone on the frame's pooled pyramid, interleaved the same way
(``--fuse-only`` measures just that: one forward to get the pyramid, then the pairs).

Run: ``python benchmarks/bench_detector.py [--frame FILE] [--presets a,b,...] [--repeat 5] [--threads 2]
[--device cpu|cuda] [--amp none|bf16] [--fuse-only] [--profile] [--json F]``.
The frame defaults to the shipped simulated frame in ``assets/``; an entry of ``--presets`` may also be a checkpoint
(``assets/models/pop_rcnn_v_lite.safetensors``, or ``NAME=PATH`` to name its column; trained weights keep fewer boxes
after NMS than untrained ones, so the demo models' inference time is measured on them). ``--json`` also writes every
number measured, for the model card; ``--profile`` adds one ``torch.profiler`` table per stage (one extra forward,
after the timings). ``--device cuda`` times with CUDA events and sets ``torch.backends.cudnn.benchmark``; ``--amp bf16``
runs forwards under ``torch.autocast`` to bfloat16 (the matmul reference then runs in bfloat16 too).
"""

from __future__ import annotations

import json
import resource
import statistics
import subprocess
import sys
from pathlib import Path
from typing import Any

import torch
from _timing import MatmulReference, autocast, flop_counter, fmt_spread, spread, stage_profiles, timed

from detector.checkpoint import load_model
from detector.cli import ArgumentParser, UsageError, check_device, run_guarded
from detector.data.io import atomic_write
from workbench.session import model_input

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


def stage_ratios(runs: list[dict[str, float]], mm: list[float], flops: dict[str, int]) -> dict[str, dict[str, float]]:
    """Per stage (and ``total``), the spread over pairs of ``stage GFLOP/s ÷ matmul GFLOP/s`` of the same pair."""
    out = {}
    for stage in [*STAGE_MODULES, "total"]:
        f = flops.get(stage, 0)
        vals = [f / r[stage] / 1e9 / g for r, g in zip(runs, mm, strict=True) if r.get(stage, 0) > 0]
        if f > 0 and vals:
            out[stage] = spread(vals)
    return out


def fuse_pairs(model: Any, grid: Any, ref: MatmulReference, pairs: int, device: torch.device, amp: str) -> dict:
    """POP-Fuse alone on a pooled pyramid, interleaved with the matmul reference."""

    def fuse() -> Any:
        with torch.no_grad(), autocast(device, amp):
            return model._fuse(grid, keep_nodes=False)

    window = timed(fuse, device)[0]  # warm-up
    with flop_counter() as fc:
        fuse()
    flops = fc.get_total_flops()
    times, mm = [], []
    for _ in range(pairs):
        mm.append(ref.gflops(window))
        times.append(timed(fuse, device)[0])
        window = times[-1]
    ratios = [flops / t / 1e9 / g for t, g in zip(times, mm, strict=True)]
    return {
        "rois": int(grid.rois.shape[0]),
        "gflop": flops / 1e9,
        "time_s": spread(times),
        "matmul_gflops": spread(mm),
        "ratio": spread(ratios),
        "samples": {"time_s": times, "matmul_gflops": mm},
    }


def measure(name: str, frame: Path, repeat: int, device: torch.device, amp: str, fuse_only: bool, prof: bool) -> dict:
    """Timings, FLOPs, interleaved ratios and peak RSS of one preset (run in a fresh process for the memory number)."""
    torch.manual_seed(0)
    model = load_model(name, device=device)
    points = torch.from_numpy(model_input(model, frame))  # what the model sees: its camera-FOV crop applied
    base_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    ref = MatmulReference(device, amp)

    def detect() -> Any:
        with autocast(device, amp_model):
            return model.detect(points, trace=True)

    amp_model, result = amp, {"name": name}
    try:
        window, out = timed(detect, device)  # warm-up; its pyramid is the one POP-Fuse is timed on
    except RuntimeError as e:  # an op without a bfloat16 path: say which, measure the rest in float32
        if amp == "none":
            raise
        result["amp_error"] = str(e).splitlines()[0]
        amp_model = "none"
        window, out = timed(detect, device)
    with flop_counter() as fc:
        detect()
    per_module = fc.get_flop_counts()
    flops = {stage: sum(per_module.get(f"PopRcnn.{mod}", {}).values()) for stage, mod in STAGE_MODULES.items()}
    flops["total"] = fc.get_total_flops()
    result["flops"] = flops
    if not fuse_only:
        runs, mm = [], []
        for _ in range(repeat):
            mm.append(ref.gflops(window))  # matmuls for as long as the last forward took
            window, out = timed(detect, device)
            runs.append({**out.trace.timings, "total": window})
        result["timings"] = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
        result["matmul_gflops"] = spread(mm)
        result["samples"] = {"runs": runs, "matmul_gflops": mm}  # every pair, for spreads over several runs
        result["ratios"] = stage_ratios(runs, mm, flops)
        # total time ÷ the time its FLOPs would take at the matmul rate of the same pair
        result["flop_bound"] = spread([r["total"] * g * 1e9 / flops["total"] for r, g in zip(runs, mm, strict=True)])
    if model.fuse is not None and out.trace.grid.rois.shape[0] > 0:
        result["fuse_alone"] = fuse_pairs(model, out.trace.grid, ref, repeat, device, amp)  # autocast here too
    if prof:
        with stage_profiles(model, STAGE_MODULES, device) as tables:
            detect()
        result["profile"] = tables
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    result.update(
        peak_rss_mb=peak / 1024,
        model_rss_mb=base_rss / 1024,
        rois=int(out.trace.proposals.mask.sum()),
        voxels=out.trace.voxels.num_voxels,
        points=int(points.shape[0]),
    )
    return result


def worker_command(entry: str, args: Any) -> list[str]:
    """The subprocess measuring one preset with the same options."""
    cmd = [sys.executable, __file__, "--worker", entry, "--frame", str(args.frame), "--repeat", str(args.repeat)]
    cmd += ["--threads", str(args.threads), "--device", args.device, "--amp", args.amp]
    return cmd + (["--fuse-only"] if args.fuse_only else []) + (["--profile"] if args.profile else [])


def print_report(results: dict[str, dict], args: Any) -> None:
    """The tables: stage times and GFLOP, memory, interleaved ratios, POP-Fuse alone."""
    r0 = next(iter(results.values()))
    print(f"{r0['points']} points, {r0['voxels']} voxels")
    timed_results = {n: r for n, r in results.items() if "timings" in r}
    if timed_results:
        stages = ["voxelize", *STAGE_MODULES, "post_process", "total"]
        print("\nwall time per stage (s, median)")
        print(f"{'stage':<14}" + "".join(f"{n:>18}" for n in timed_results))
        for s in stages:
            print(f"{s:<14}" + "".join(f"{r['timings'].get(s, 0.0):>18.3f}" for r in timed_results.values()))
    print("\nGFLOP per stage")
    print(f"{'stage':<14}" + "".join(f"{n:>18}" for n in results))
    for s in [*STAGE_MODULES, "total"]:
        print(f"{s:<14}" + "".join(f"{r['flops'].get(s, 0) / 1e9:>18.2f}" for r in results.values()))
    print("\npeak RSS (MB)  " + "".join(f"{r['peak_rss_mb']:>18.0f}" for r in results.values()))
    print("RoIs          " + "".join(f"{r['rois']:>18d}" for r in results.values()))
    for pop, vox in (("pop_rcnn_v", "voxel_rcnn"), ("pop_rcnn_v_lite", "voxel_rcnn_lite")):
        if pop in timed_results and vox in timed_results:
            p, v = results[pop], results[vox]
            lat = p["timings"]["total"] / v["timings"]["total"]
            fl = p["flops"]["total"] / max(v["flops"]["total"], 1)
            print(f"\n{pop} / {vox}: latency ratio {lat:.2f} (paper, GPU: 1.97), FLOP ratio {fl:.2f}")
    print(
        f"\ninterleaved with the dense matmul ({args.repeat} pairs per row): median [min–max, IQR] of "
        "stage GFLOP/s ÷ matmul GFLOP/s of the same pair"
    )
    for name, r in timed_results.items():
        print(f"{name}: matmul {fmt_spread(r['matmul_gflops'], pct=False)} GFLOP/s")
        for stage, s in r["ratios"].items():
            goal = "  (goal >= 60 %)" if stage == "pop_fuse" and name == "pop_rcnn_v" else ""
            print(f"  {stage:<12} {fmt_spread(s)}{goal}")
        goal = "  (goal <= 1.5)" if name == "pop_rcnn_v" else ""
        print(f"  {'total time ÷ FLOP bound':<24} {fmt_spread(r['flop_bound'], pct=False)}{goal}")
    for name, r in results.items():
        if "amp_error" in r:
            print(
                f"\n{name}: the model does not run under --amp {args.amp} ({r['amp_error']}); its forwards were "
                "timed in float32, POP-Fuse alone and the matmul under autocast"
            )
        fa = r.get("fuse_alone")
        if fa:
            goal = "  (goal >= 60 %)" if name == "pop_rcnn_v" else ""
            print(
                f"\nPOP-Fuse alone, {name}, {fa['rois']} RoIs, {fa['gflop']:.1f} GFLOP: "
                f"{fmt_spread(fa['time_s'], pct=False, digits=3)} s; "
                f"matmul {fmt_spread(fa['matmul_gflops'], pct=False)} GFLOP/s"
                f"\n  GFLOP/s ÷ matmul GFLOP/s {fmt_spread(fa['ratio'])}{goal}"
            )
        for stage, t in r.get("profile", {}).items():
            print(f"\nprofile {name} {stage}\n{t['table']}")


def run(args: Any) -> None:
    """Every preset in its own process, then the report."""
    check_device(args.device)
    if args.repeat < 1:
        raise UsageError(f"--repeat {args.repeat}: give at least 1 (5 or more for the interleaved ratios)")
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True
    if args.worker:
        res = measure(args.worker, args.frame, args.repeat, device, args.amp, args.fuse_only, args.profile)
        print(json.dumps(res))
        return
    if not args.frame.is_file():
        raise UsageError(f"frame {args.frame} not found (pass --frame)")
    print(f"frame {args.frame}, torch {torch.__version__}, {args.threads} threads, {args.device}, amp {args.amp}")
    results = {}
    for entry in args.presets.split(","):
        name, _, path = entry.rpartition("=")
        if path.endswith(".safetensors"):  # a checkpoint, named NAME=PATH or by its file stem
            if not Path(path).is_file():
                raise UsageError(f"checkpoint {path} not found")
            entry, name = str(Path(path).resolve()), name or Path(path).stem
        else:
            name = entry
        out = subprocess.run(worker_command(entry, args), capture_output=True, text=True, cwd=REPO)
        if out.returncode != 0:
            raise SystemExit(f"bench_detector: {name} failed:\n{out.stderr.strip()}")
        results[name] = json.loads(out.stdout.strip().splitlines()[-1])
    print_report(results, args)
    if not args.no_spconv and not args.fuse_only:
        # the VoxelBackBone8x stack, pure torch vs spconv's CPU build at one thread (where spconv imports), same run
        print("\nsparse convolution, 1 thread (benchmarks/bench_sparse_conv.py):")
        cmd = [sys.executable, str(Path(__file__).with_name("bench_sparse_conv.py")), "--threads", "1"]
        out = subprocess.run([*cmd, "--iters", "3", "--no-queries"], capture_output=True, text=True, cwd=REPO)
        print(out.stdout.strip() or out.stderr.strip().splitlines()[-1])
    if args.json:
        meta = {"threads": args.threads, "frame": str(args.frame), "device": args.device, "amp": args.amp}
        with atomic_write(args.json) as f:
            json.dump({**meta, "torch": torch.__version__, "pairs": args.repeat, "results": results}, f, indent=1)
        print(f"\nwrote {args.json}")


def main() -> int:
    """Parse the arguments and run (bad input: one line, exit 2)."""
    parser = ArgumentParser(prog="bench_detector", description=__doc__.split("\n\n")[0])
    parser.add_argument("--frame", type=Path, default=DEFAULT_FRAME)
    parser.add_argument("--presets", default="voxel_rcnn,pop_rcnn_v,voxel_rcnn_lite,pop_rcnn_v_lite")
    parser.add_argument("--repeat", type=int, default=5, help="interleaved (matmul, forward) pairs per preset")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu", help="cpu or cuda[:N] (CUDA events, cudnn.benchmark)")
    parser.add_argument("--amp", choices=("none", "bf16"), default="none", help="autocast the forwards to bfloat16")
    parser.add_argument("--fuse-only", action="store_true", help="only POP-Fuse alone, interleaved with the matmul")
    parser.add_argument("--profile", action="store_true", help="add a torch.profiler table per stage")
    parser.add_argument("--no-spconv", action="store_true", help="skip the sparse-conv vs spconv comparison")
    parser.add_argument("--json", type=Path, help="also write the measurements to this JSON file")
    parser.add_argument("--worker", help="(internal) measure this preset and print JSON")
    args = parser.parse_args()
    return run_guarded("bench_detector", lambda: run(args))


if __name__ == "__main__":
    sys.exit(main())
