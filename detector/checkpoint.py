"""Models from any source: :func:`load_model` (a preset, a checkpoint of ours, an OpenPCDet checkpoint).

The checkpoint format itself (``safetensors`` weights + JSON config, strict loading) is :mod:`detector.weights`; its
public names are re-exported here, so ``from detector.checkpoint import load_checkpoint, save_checkpoint`` keeps
working. OpenPCDet ``.pth`` files go through :mod:`detector.interop.openpcdet`, which builds on :mod:`detector.weights`
(not on this module), so the imports point one way: model → weights → interop → checkpoint.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch

from detector.config import ConfigError, DetectorConfig, apply_overrides, preset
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
    "with_overrides",
]

OPENPCDET_SUFFIXES = (".pth", ".pt", ".ckpt")
"""File endings read as OpenPCDet checkpoints (with their model yaml) rather than as our ``.safetensors``."""


def load_model(
    preset_or_checkpoint: str | Path | DetectorConfig,
    *,
    device: str | torch.device = "cpu",
    openpcdet_cfg: str | Path | None = None,
    cfg_root: str | Path | None = None,
    overrides: Sequence[str] = (),
) -> PopRcnn:
    """A model in eval mode from a preset name, a :class:`DetectorConfig`, or a checkpoint path.

    A preset gives untrained weights; ``.safetensors`` checkpoints are loaded with :func:`load_checkpoint`; an
    OpenPCDet checkpoint (``.pth``) is converted on the fly with its model yaml ``openpcdet_cfg`` (default: the
    ``.yaml`` of the same stem beside it; ``cfg_root``: OpenPCDet's ``tools/`` folder for its ``_BASE_CONFIG_``), see
    :mod:`detector.interop.openpcdet`. ``overrides`` (``--set`` items, ``head.score_thresh=0.05``) change the
    config, see :func:`with_overrides`.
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
            model = PopRcnn(apply_overrides(preset(name), overrides))
    return with_overrides(model, overrides).to(device).eval()


def with_overrides(model: PopRcnn, overrides: Sequence[str]) -> PopRcnn:
    """``model`` with config fields set by ``--set`` items (:func:`detector.config.apply_overrides`), same weights.

    Settings that keep the network's shape (score threshold, NMS, FOV crop, ...) give a new model holding the same
    weights; a setting that changes a layer's shape raises :class:`ConfigError`, since the weights cannot fit it.
    """
    cfg = apply_overrides(model.cfg, overrides)
    if cfg == model.cfg:
        return model
    new = PopRcnn(cfg).to(next(model.parameters()).device)
    have = model.state_dict()
    try:
        check_state_dict(new.state_dict(), have, f"--set {' '.join(overrides)} changes the network")
    except CheckpointError as e:
        raise ConfigError(f"{e}, so the weights do not fit") from None
    new.load_state_dict(have, strict=True)
    return new.train(model.training)
