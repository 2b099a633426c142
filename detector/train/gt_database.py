"""``python -m detector.train.gt_database --data DIR``: build the ground-truth database for GT sampling.

Cuts every labelled Car, Pedestrian and Cyclist (or ``--classes``) of the ``--split`` (default ``train``) out of a
KITTI-layout dataset into ``DIR/gt_database/`` (one ``.npy`` of points per class and an ``index.json``).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from detector.cli import ArgumentParser, parse, run_guarded
from detector.data.kitti import KittiDataset
from detector.train.augment import build_gt_database

__all__ = ["main"]


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    p = ArgumentParser(prog="python -m detector.train.gt_database", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="KITTI-layout dataset root")
    p.add_argument("--split", default="train", help="ImageSets split (default train)")
    p.add_argument("--out", help="output folder (default DATA/gt_database)")
    p.add_argument("--classes", default="Car,Pedestrian,Cyclist", help="comma-separated classes")
    args = parse(p, argv)

    def body() -> int:
        ds = KittiDataset(args.data, split=args.split)
        out = Path(args.out) if args.out else Path(args.data) / "gt_database"
        db = build_gt_database(ds, tuple(args.classes.split(",")), out)
        for name, entries in db.entries.items():
            print(f"{name:<12} {len(entries):6d} objects")
        print(f"wrote {out}")
        return 0

    return run_guarded(p.prog, body)


if __name__ == "__main__":
    raise SystemExit(main())
