"""Cost of inspecting one KITTI-sized frame: bare inference vs ``inspect --rerun-save`` end to end.

Measured in one run, same model and frame: model.detect (trace off), model.detect (trace on), the whole inspect
pipeline (read, detect with trace, match, log every layer, write the .rrd); the logging overhead as a share of bare
inference (goal <= 20 %), the .rrd size (goal <= 8 MB) and the process's peak resident memory.

Run: ``python benchmarks/bench_inspect.py [--frame FILE] [--preset pop_rcnn_v_lite] [--repeat 3]``.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import tempfile
import time
from pathlib import Path

import rerun as rr
import torch

from detector.checkpoint import load_model
from workbench.rerun_log import default_blueprint, log_static, log_trace
from workbench.session import DEMO_CHECKPOINT, model_input

REPO = Path(__file__).resolve().parents[1]
DEFAULT_FRAME = REPO / "assets" / "kitti_sim" / "training" / "velodyne" / "000000.bin"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frame", type=Path, default=DEFAULT_FRAME)
    parser.add_argument("--preset", default=None, help="default: the demo checkpoint, else pop_rcnn_v_lite")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    source = args.preset or (str(DEMO_CHECKPOINT) if DEMO_CHECKPOINT.is_file() else "pop_rcnn_v_lite")
    torch.manual_seed(0)
    model = load_model(source)
    points = model_input(model, args.frame)  # what the model sees: its camera-FOV crop applied
    model.detect(points)  # warm-up

    def timed(fn) -> float:
        runs = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            fn()
            runs.append(time.perf_counter() - t0)
        return statistics.median(runs)

    bare = timed(lambda: model.detect(points))
    traced = timed(lambda: model.detect(points, trace=True))
    sizes = []
    with tempfile.TemporaryDirectory() as tmp:

        def full() -> None:
            out = model.detect(model_input(model, args.frame), trace=True)
            path = Path(tmp) / "bench.rrd"
            rec = rr.RecordingStream("bench", recording_id="bench")
            rec.save(str(path), default_blueprint=default_blueprint())
            log_static(rec, model.cfg.class_names)
            log_trace(rec, out.trace, model.cfg.class_names)
            rec.flush()
            rec.disconnect()
            sizes.append(path.stat().st_size)

        total = timed(full)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"frame {args.frame} ({len(points):,} points), model {source}, {args.threads} threads")
    print(f"bare inference (trace off)   {bare:8.3f} s")
    print(f"inference with trace         {traced:8.3f} s")
    print(f"inspect --rerun-save total   {total:8.3f} s")
    print(f"logging overhead             {100 * (total - bare) / bare:7.1f} % of bare inference (goal <= 20 %)")
    print(f".rrd size                    {sizes[-1] / 1e6:8.2f} MB (goal <= 8 MB)")
    print(f"peak RSS                     {peak:8.0f} MB")


if __name__ == "__main__":
    main()
