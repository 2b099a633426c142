"""``python -m workbench.train``: ``python -m detector.train`` with periodic KITTI validation (``--val-every N``), and
``--init-from`` taking a demo model by name (``pop_rcnn_v_lite``, ``voxel_rcnn_lite``: fine-tuning it on your data).

Same flags as ``python -m detector.train`` (one parser, :func:`detector.train.loop.build_parser`); every ``N`` epochs
the model is scored on the first ``val_frames`` frames of the dataset's ``val`` split
(:func:`workbench.training.kitti_validation`) and the row appended to ``RUN_DIR/val_log.csv``. Works under
``torchrun`` as the detector's command does (rank 0 validates).
"""

from __future__ import annotations

from collections.abc import Sequence

from detector.cli import exit_process
from detector.train.loop import main as train_main
from workbench.session import DEMO_MODELS
from workbench.training import validation_for_run

__all__ = ["main"]

PROG = "python -m workbench.train"


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    return train_main(argv, make_validation=validation_for_run, prog=PROG, named_checkpoints=DEMO_MODELS)


if __name__ == "__main__":
    exit_process(main())
