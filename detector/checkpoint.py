"""Checkpoints: ``safetensors`` weights plus the JSON config they belong to.

``save_checkpoint(model, "run/model.safetensors")`` writes ``model.safetensors`` (weights, with the config JSON also in
its metadata) and ``model.json`` (the config, readable) atomically. ``load_checkpoint`` rebuilds the model from the
config and loads the weights strictly: a tensor missing, unexpected or of another shape stops loading with a one-line
:class:`CheckpointError` naming the first such tensor. Weights never go through pickle (no ``torch.load``; OpenPCDet
``.pth`` files are read by :mod:`detector.interop.openpcdet` with ``weights_only=True``).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from detector.config import ConfigError, DetectorConfig
from detector.data.io import DataError, atomic_write

if TYPE_CHECKING:
    from detector.model import PopRcnn

__all__ = ["CheckpointError", "check_state_dict", "load_checkpoint", "read_checkpoint_config", "save_checkpoint"]


class CheckpointError(DataError):
    """A checkpoint that cannot be read or does not fit the model it is loaded into."""


def _paths(path: str | os.PathLike[str]) -> tuple[Path, Path]:
    p = Path(path)
    if p.suffix == ".json":
        p = p.with_suffix(".safetensors")
    if p.suffix != ".safetensors":
        p = p.with_name(p.name + ".safetensors")
    return p, p.with_suffix(".json")


def save_checkpoint(model: PopRcnn, path: str | os.PathLike[str], extra: dict[str, str] | None = None) -> Path:
    """Write weights and config; returns the ``.safetensors`` path."""
    from safetensors.torch import save_file

    weights, cfg_path = _paths(path)
    state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    meta = {"config": model.cfg.to_json(), "format": "pop-rcnn-workbench/1", **(extra or {})}
    weights.parent.mkdir(parents=True, exist_ok=True)
    # safetensors writes by path: write beside the target, then move it into place
    tmp_path = weights.with_name(f".{weights.name}.partial")
    try:
        save_file(state, str(tmp_path), metadata=meta)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp_path, 0o666 & ~umask)  # the usual permissions, like every other output (not 0600)
        os.replace(tmp_path, weights)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()
    with atomic_write(cfg_path, "w") as f:
        f.write(model.cfg.to_json() + "\n")
    return weights


def read_checkpoint_config(path: str | os.PathLike[str]) -> DetectorConfig:
    """The config stored with a checkpoint (the ``.json`` beside it, else the weights' metadata)."""
    from safetensors import safe_open

    weights, cfg_path = _paths(path)
    if not weights.is_file():
        raise CheckpointError(f"{weights}: no such checkpoint")
    try:
        if cfg_path.is_file():
            data = json.loads(cfg_path.read_text())
        else:
            with safe_open(str(weights), framework="pt") as f:
                meta = f.metadata() or {}
            if "config" not in meta:
                raise CheckpointError(f"{weights}: no config ({cfg_path.name} missing and none in the metadata)")
            data = json.loads(meta["config"])
    except (json.JSONDecodeError, OSError) as e:
        raise CheckpointError(f"{cfg_path}: unreadable config ({e})") from None
    except Exception as e:  # safetensors raises its own error type for corrupt headers
        if isinstance(e, CheckpointError):
            raise
        raise CheckpointError(f"{weights}: not a safetensors file ({type(e).__name__}: {e})") from None
    try:
        return DetectorConfig.from_dict(data)
    except ConfigError as e:
        raise CheckpointError(f"{cfg_path}: config does not match this version: {e}") from None


def check_state_dict(expected: dict[str, torch.Tensor], got: dict[str, torch.Tensor], where: str) -> None:
    """Raise :class:`CheckpointError` naming the first missing, unexpected or differently shaped tensor."""
    for k, v in expected.items():
        if k not in got:
            raise CheckpointError(f"{where}: tensor {k!r} {tuple(v.shape)} is missing from the checkpoint")
        if tuple(got[k].shape) != tuple(v.shape):
            raise CheckpointError(
                f"{where}: tensor {k!r} has shape {tuple(got[k].shape)} in the checkpoint "
                f"but {tuple(v.shape)} in the model"
            )
    for k in got:
        if k not in expected:
            raise CheckpointError(f"{where}: checkpoint tensor {k!r} does not exist in the model")


def load_checkpoint(
    path: str | os.PathLike[str], *, config: DetectorConfig | None = None, device: str | torch.device = "cpu"
) -> PopRcnn:
    """Build the model of the checkpoint's config (or ``config``) and load its weights strictly."""
    from safetensors.torch import load_file

    from detector.model import PopRcnn

    weights, _ = _paths(path)
    cfg = config if config is not None else read_checkpoint_config(weights)
    if not weights.is_file():
        raise CheckpointError(f"{weights}: no such checkpoint")
    try:
        state = load_file(str(weights), device=str(device))
    except Exception as e:  # corrupt or truncated file
        raise CheckpointError(f"{weights}: not a readable safetensors file ({type(e).__name__}: {e})") from None
    model = PopRcnn(cfg)
    check_state_dict(model.state_dict(), state, str(weights))
    model.load_state_dict(state, strict=True)
    return model.to(device).eval()
