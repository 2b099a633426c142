"""Regenerate ``assets/kitti_sim/``: two simulated frames in KITTI layout (points, labels, calib, side files).

``python scripts/make_assets.py [--out assets/kitti_sim]``

The frames are :mod:`detector.data.sim` output (``kitti`` preset, seed 5, frames 000000 and 000001; seed 5 was picked
because its two frames together show all five classes, a curved street and a cross street), so the folder is
byte-identical on every run. The README demo reads ``assets/kitti_sim/training/velodyne/000000.bin``. The folder is
about 3.6 MB (each ``.bin`` holds ~115k points x 16 bytes); the script refuses to leave more than 5 MB.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from collections.abc import Sequence
from pathlib import Path

from detector.data.sim.dataset import dataset_preset
from detector.data.sim.writer import write_dataset

REPO = Path(__file__).resolve().parents[1]
SEED = 5
FRAMES = 2
LIMIT_BYTES = 5 * 1024 * 1024


def main(argv: Sequence[str] | None = None) -> int:
    """Write the asset dataset; returns the exit status."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=REPO / "assets" / "kitti_sim")
    args = p.parse_args(None if argv is None else list(argv))
    out: Path = args.out
    tmp = out.with_name(f".{out.name}.tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    write_dataset(tmp, FRAMES, SEED, dataset_preset("kitti"), val_fraction=0.5, progress=False)
    size = sum(f.stat().st_size for f in tmp.rglob("*") if f.is_file())
    if size > LIMIT_BYTES:
        shutil.rmtree(tmp)
        print(f"make_assets: error: {size / 1e6:.1f} MB would exceed the 5 MB budget of assets/", file=sys.stderr)
        return 1
    if out.exists():
        shutil.rmtree(out)
    tmp.replace(out)
    print(f"{out}: {FRAMES} frames, {size / 1e6:.2f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
