"""Launched by ``torchrun`` from tests/test_train.py: train the tiny config a few steps, save this rank's weights.

Usage: ddp_worker.py DATA RUN_DIR OUT_DIR  (OUT_DIR holds cfg.json and tc.json; rank{r}.safetensors is written there).
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import torch
from safetensors.torch import save_file

from detector.config import DetectorConfig
from detector.train.augment import AugmentConfig
from detector.train.loop import TrainConfig, train


def main() -> None:
    data, run, out = (Path(a) for a in sys.argv[1:4])
    torch.set_num_threads(1)
    cfg = DetectorConfig.from_dict(json.loads((out / "cfg.json").read_text()))
    tc = TrainConfig(
        **json.loads((out / "tc.json").read_text()),
        augment=AugmentConfig(gt_sampling=False, flip=False, rotation=0.0, scaling=(1.0, 1.0)),
    )
    model = train(cfg, data, run, tc, progress=False)
    rank = int(os.environ["RANK"])
    save_file({k: v.detach().contiguous() for k, v in model.named_parameters()}, str(out / f"rank{rank}.safetensors"))
    torch.distributed.destroy_process_group()


if __name__ == "__main__":
    main()
