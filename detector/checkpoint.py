"""Models from any source: :func:`load_model` (a preset, a checkpoint of ours, an OpenPCDet checkpoint).

The checkpoint format itself (``safetensors`` weights + JSON config, strict loading) is :mod:`detector.weights`; its
public names are re-exported here, so ``from detector.checkpoint import load_checkpoint, save_checkpoint`` keeps
working. OpenPCDet ``.pth`` files go through :mod:`detector.interop.openpcdet`, which builds on :mod:`detector.weights`
(not on this module), so the imports point one way: model → weights → interop → checkpoint.
"""

from __future__ import annotations

from pathlib import Path

import torch

from detector.config import DetectorConfig, preset
from detector.interop.openpcdet import load_openpcdet
from detector.model import PopRcnn
from detector.weights import (
    CheckpointError,
    check_finite,
    check_state_dict,
    checkpoint_paths,
    load_checkpoint,
    read_checkpoint_config,
    save_checkpoint,
)

__all__ = [
    "OPENPCDET_SUFFIXES",
    "CheckpointError",
    "check_finite",
    "check_state_dict",
    "checkpoint_paths",
    "load_checkpoint",
    "load_model",
    "read_checkpoint_config",
    "save_checkpoint",
]

OPENPCDET_SUFFIXES = (".pth", ".pt", ".ckpt")
"""File endings read as OpenPCDet checkpoints (with their model yaml) rather than as our ``.safetensors``."""


def load_model(
    preset_or_checkpoint: str | Path | DetectorConfig,
    *,
    device: str | torch.device = "cpu",
    openpcdet_cfg: str | Path | None = None,
    cfg_root: str | Path | None = None,
) -> PopRcnn:
    """A model in eval mode from a preset name, a :class:`DetectorConfig`, or a checkpoint path.

    A preset gives untrained weights; ``.safetensors`` checkpoints are loaded with :func:`load_checkpoint`; an
    OpenPCDet checkpoint (``.pth``) is converted on the fly with its model yaml ``openpcdet_cfg`` (default: the
    ``.yaml`` of the same stem beside it; ``cfg_root``: OpenPCDet's ``tools/`` folder for its ``_BASE_CONFIG_``), see
    :mod:`detector.interop.openpcdet`.
    """
    if isinstance(preset_or_checkpoint, DetectorConfig):
        model = PopRcnn(preset_or_checkpoint)
    else:
        name = str(preset_or_checkpoint)
        if name.lower().endswith(OPENPCDET_SUFFIXES) or openpcdet_cfg is not None:
            model, _ = load_openpcdet(name, openpcdet_cfg, cfg_root=cfg_root)
        elif name.endswith((".safetensors", ".json")) or Path(name).exists():
            model = load_checkpoint(name)
        else:
            model = PopRcnn(preset(name))
    return model.to(device).eval()
