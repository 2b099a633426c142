"""Checkpoints on disk: ``safetensors`` weights plus the JSON config they belong to.

``save_checkpoint(model, "run/model.safetensors")`` writes ``model.safetensors`` (weights, with the config JSON also in
its metadata) and ``model.json`` (the config, readable) atomically. ``load_checkpoint`` rebuilds the model from the
config and loads the weights strictly: a tensor missing, unexpected, of another shape or holding a NaN/infinity stops
loading with a one-line :class:`CheckpointError` naming the first such tensor; a ``.json`` that differs from the config
in the weights' metadata, or a config that does not build a model, stops it too. Weights never go through pickle (no
``torch.load``; OpenPCDet ``.pth`` files are read by :mod:`detector.interop.openpcdet` with ``weights_only=True``).

This is the format only; :func:`detector.checkpoint.load_model` opens any model source (preset, this format, OpenPCDet)
and re-exports these names, so ``detector.interop`` can build on this module without a cycle.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from detector.config import ConfigError, DetectorConfig
from detector.data.io import DataError, atomic_write
from detector.model import PopRcnn

__all__ = [
    "CheckpointError",
    "check_finite",
    "check_state_dict",
    "checkpoint_paths",
    "load_checkpoint",
    "read_checkpoint_config",
    "save_checkpoint",
]


class CheckpointError(DataError):
    """A checkpoint that cannot be read or does not fit the model it is loaded into."""


def checkpoint_paths(path: str | os.PathLike[str]) -> tuple[Path, Path]:
    """The ``(weights.safetensors, config.json)`` pair of a checkpoint named by either file or by its stem."""
    p = Path(path)
    if p.suffix == ".json":
        p = p.with_suffix(".safetensors")
    if p.suffix != ".safetensors":
        p = p.with_name(p.name + ".safetensors")
    return p, p.with_suffix(".json")


def save_checkpoint(model: PopRcnn, path: str | os.PathLike[str], extra: dict[str, str] | None = None) -> Path:
    """Write weights and config; returns the ``.safetensors`` path."""
    weights, cfg_path = checkpoint_paths(path)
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


def _first_difference(a: Any, b: Any, path: str = "") -> str | None:
    """Dotted path of the first field where two JSON-like values differ (``""`` for the root), None if equal."""
    if isinstance(a, dict) and isinstance(b, dict):
        for key in list(a) + [k for k in b if k not in a]:
            sub = f"{path}.{key}" if path else str(key)
            if key not in a or key not in b:
                return sub
            found = _first_difference(a[key], b[key], sub)
            if found is not None:
                return found
        return None
    if isinstance(a, list | tuple) and isinstance(b, list | tuple) and any(isinstance(v, dict) for v in (*a, *b)):
        if len(a) != len(b):  # lists of sections (pool levels, anchors): name the element; lists of numbers: the field
            return path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            found = _first_difference(x, y, f"{path}[{i}]")
            if found is not None:
                return found
        return None
    return None if a == b else path


def _lookup(data: Any, dotted: str) -> Any:
    """The value at a path of :func:`_first_difference` (``"<absent>"`` where it does not exist)."""
    cur = data
    for part in dotted.replace("[", ".[").split("."):
        if not part:
            continue
        try:
            cur = cur[int(part[1:-1])] if part.startswith("[") else cur[part]
        except (KeyError, IndexError, TypeError):
            return "<absent>"
    return cur


def _config_from(data: Any, where: str) -> DetectorConfig:
    if not isinstance(data, dict):
        raise CheckpointError(f"{where}: config must be a JSON object, got {type(data).__name__}")
    try:
        return DetectorConfig.from_dict(data)
    except (ConfigError, TypeError, ValueError, KeyError) as e:
        raise CheckpointError(f"{where}: config does not match this version: {e}") from None


def read_checkpoint_config(path: str | os.PathLike[str]) -> DetectorConfig:
    """The config stored with a checkpoint: the ``.json`` beside it and the copy in the weights' metadata.

    When both exist they must describe the same model (compared field by field after parsing, so formatting and
    fields left at their default do not count); either alone is used as it is.

    Raises:
        CheckpointError: no weights file, an unreadable or invalid config, no config at all, or a ``.json`` that
            differs from the metadata (the message names the first differing field as a dotted path and both files).
    """
    weights, cfg_path = checkpoint_paths(path)
    if not weights.is_file():
        raise CheckpointError(f"{weights}: no such checkpoint")
    from_json = None
    if cfg_path.is_file():
        try:
            from_json = _config_from(json.loads(cfg_path.read_text(encoding="utf-8")), str(cfg_path))
        except (json.JSONDecodeError, UnicodeDecodeError, OSError) as e:
            raise CheckpointError(f"{cfg_path}: unreadable config ({str(e).splitlines()[0]})") from None
    try:
        with safe_open(str(weights), framework="pt") as f:
            meta = f.metadata() or {}
    except Exception as e:  # safetensors raises its own error type for corrupt headers
        raise CheckpointError(f"{weights}: not a safetensors file ({type(e).__name__}: {e})") from None
    from_meta = None
    if "config" in meta:
        where = f"{weights} (config in its metadata)"
        try:
            from_meta = _config_from(json.loads(meta["config"]), where)
        except json.JSONDecodeError as e:
            raise CheckpointError(f"{where}: unreadable config ({e})") from None
    if from_json is None and from_meta is None:
        raise CheckpointError(f"{weights}: no config ({cfg_path.name} missing and none in the metadata)")
    if from_json is not None and from_meta is not None:
        a, b = from_json.to_dict(), from_meta.to_dict()
        field = _first_difference(a, b)
        if field is not None:
            raise CheckpointError(
                f"{cfg_path}: config differs from the one in the metadata of {weights} at {field or '<root>'} "
                f"({_lookup(a, field)!r} in the .json, {_lookup(b, field)!r} in the weights): the weights were "
                "trained with the metadata's config; fix or delete the .json"
            )
    cfg = from_json if from_json is not None else from_meta
    assert cfg is not None
    return cfg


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
    weights, cfg_path = checkpoint_paths(path)
    cfg = config if config is not None else read_checkpoint_config(weights)
    if not weights.is_file():
        raise CheckpointError(f"{weights}: no such checkpoint")
    try:
        state = load_file(str(weights), device=str(device))
    except Exception as e:  # corrupt or truncated file
        raise CheckpointError(f"{weights}: not a readable safetensors file ({type(e).__name__}: {e})") from None
    check_finite(state, str(weights))
    if config is not None:
        source = "the given config"
    else:
        source = str(cfg_path) if cfg_path.is_file() else f"{weights} (config in its metadata)"
    try:
        model = PopRcnn(cfg)
    except (ConfigError, ValueError, TypeError, KeyError, IndexError, ZeroDivisionError) as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise CheckpointError(f"{source}: the config does not build a model: {msg}") from None
    check_state_dict(model.state_dict(), state, str(weights))
    model.load_state_dict(state, strict=True)
    return model.to(device).eval()


def check_finite(state: dict[str, torch.Tensor], where: str) -> None:
    """Raise :class:`CheckpointError` naming the first floating-point tensor that holds a NaN or an infinity."""
    for k, v in state.items():
        if v.is_floating_point() or v.is_complex():
            bad = int((~torch.isfinite(v)).sum())
            if bad:
                raise CheckpointError(
                    f"{where}: tensor {k!r} {tuple(v.shape)} holds {bad} NaN/infinite value{'s' if bad > 1 else ''} "
                    "(a diverged or corrupt checkpoint)"
                )
