"""``python -m detector.data.sim``: write a simulated KITTI-layout dataset.

Usage::

    python -m detector.data.sim --out DIR --frames N --seed S [--split-val 0.2]
                                [--preset kitti|kitti_measured|waymo|hdl32] [--workers K] [--quiet]

Writes ``DIR/training/{velodyne,label_2,calib,sim_info}/<id>.*``, ``DIR/ImageSets/{train,val}.txt`` and
``DIR/sim_config.json`` (formats in :mod:`detector.data.sim.writer`). Frames already complete are skipped, so a run can
be resumed with the same parameters; the same seed gives byte-identical files whatever the number of workers. Bad
arguments (negative or absurd counts: at most 1,000,000 frames and 256 workers, an output folder that cannot be
written, an unknown preset, a folder holding a dataset made with other parameters — ``--frames``, ``--split-val``,
``--seed``, ``--preset`` or the preset's settings, checked against ``sim_config.json``) print one line on stderr and
exit with status 2 before anything is written.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Sequence
from pathlib import Path

from detector.cli import ArgumentParser, UsageError, parse, run_guarded
from detector.data.sim.dataset import PRESETS, dataset_preset
from detector.data.sim.writer import MAX_FRAMES, write_dataset

__all__ = ["main"]

PRESET_NAMES = tuple(PRESETS)
MAX_WORKERS = 256


def _writable_dir(path: Path) -> None:
    if path.exists() and not path.is_dir():
        raise UsageError(f"output path {path} exists and is not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as e:
        raise UsageError(f"cannot write to output directory {path}: {e.strerror or e}") from None


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    parser = ArgumentParser(prog="python -m detector.data.sim", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True, help="dataset folder to write (created)")
    parser.add_argument("--frames", type=int, required=True, help="number of frames (ids 000000 .. N-1)")
    parser.add_argument("--seed", type=int, default=0, help="dataset seed (default 0)")
    parser.add_argument("--split-val", type=float, default=0.2, help="share of frames in ImageSets/val.txt (0.2)")
    parser.add_argument("--preset", choices=PRESET_NAMES, default="kitti", help="sensor and labelling preset")
    parser.add_argument("--workers", type=int, default=1, help="processes to generate frames with (default 1)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    args = parse(parser, argv)

    def body() -> int:
        if args.frames < 0:
            raise UsageError(f"--frames must be >= 0, got {args.frames}")
        if args.frames > MAX_FRAMES:
            raise UsageError(f"--frames must be at most {MAX_FRAMES:,}, got {args.frames:,}")
        if args.seed < 0:
            raise UsageError(f"--seed must be >= 0, got {args.seed}")
        if not 0.0 <= args.split_val <= 1.0:
            raise UsageError(f"--split-val must be in [0, 1], got {args.split_val}")
        if not 1 <= args.workers <= MAX_WORKERS:
            raise UsageError(f"--workers must be in [1, {MAX_WORKERS}], got {args.workers}")
        out = Path(args.out)
        _writable_dir(out)
        try:
            stats = write_dataset(
                out,
                args.frames,
                args.seed,
                dataset_preset(args.preset),
                args.split_val,
                args.workers,
                progress=not args.quiet,
            )
        except ValueError as e:
            raise UsageError(str(e)) from None
        except KeyboardInterrupt as e:
            # the frames written so far are complete files (each written atomically): resuming is a feature here
            e.note = f"{out} holds the frames completed so far; the same command resumes"  # type: ignore[attr-defined]
            raise
        except OSError as e:
            raise UsageError(f"writing {out} failed: {e.strerror or e}") from None
        print(
            f"{out}{os.sep}: {stats['generated']} frames generated, {stats['skipped']} already complete "
            f"(preset {args.preset}, seed {args.seed})"
        )
        return 0

    return run_guarded(parser.prog, body)
