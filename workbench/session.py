"""Frames + model + labels, resolved once: the library layer under every workbench CLI and notebook.

* **Frames.** :func:`resolve_frames` turns a FRAME argument (a point file, a folder of point files, a KITTI dataset
  root) into :class:`FrameInput` rows: point file, label and calibration files when known, a name.
* **Model.** :func:`resolve_model` builds the model of ``--checkpoint`` / ``--preset`` / an OpenPCDet checkpoint, or by
  default the demo model shipped in ``assets/models/`` (:data:`DEMO_MODELS`) — until that exists, the
  ``pop_rcnn_v_lite`` preset with untrained weights and a warning. :func:`open_model` is the same plus that warning
  printed once (the CLIs); :func:`load_demo_model` is the notebooks' version (a ``UserWarning``). The demo models were
  trained on simulated LiDAR only: :func:`demo_model_note` is the one-line note ``inspect`` and ``serve`` print when
  they run one.
* **Labels.** :func:`frame_labels` reads a frame's ground truth into the LiDAR frame and matches the detections to it
  per class at :data:`workbench.analysis.matching.MATCH_IOU` (:func:`~workbench.analysis.matching.match_frame`):
  the TP/FP/FN status every view colours by.
* **Detection.** :func:`detect_points` is the one "detect a frame" path: the points the model sees
  (:func:`detector.data.fov.model_points_mask`, the camera-FOV crop when the model was trained with it; the points
  it crops away are kept beside them for the viewers, :attr:`DetectedFrame.outside`), the forward pass (with its
  :class:`~detector.stages.Trace` on request) and the class name of each box
  (:meth:`detector.stages.Detections.names`). :func:`detect_frame` runs it on a :class:`FrameInput` and adds the
  labels; :class:`Session` holds frames and model together for the tools that walk a sequence.
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from detector.checkpoint import (
    OPENPCDET_SUFFIXES,
    CheckpointError,
    checkpoint_paths,
    load_checkpoint,
    load_model,
    read_checkpoint_config,
    with_overrides,
)
from detector.cli import UsageError, add_openpcdet_arguments, add_set_argument, frame_ids
from detector.config import DetectorConfig, preset
from detector.data.fov import model_points_mask
from detector.data.io import Calibration, read_calib, read_label, read_points
from detector.data.kitti import KittiDataset, find_frame_files, labels_to_lidar, unique_ids
from detector.interop.openpcdet import load_openpcdet
from detector.model import PopRcnn
from detector.stages import Detections, DetectorOutput, Trace
from workbench.analysis.matching import MATCH_IOU, match_frame

__all__ = [
    "DEFAULT_PRESET",
    "DEMO_CHECKPOINT",
    "DEMO_MODELS",
    "POINT_SUFFIXES",
    "DetectedFrame",
    "FrameInput",
    "FrameLabels",
    "Session",
    "add_model_arguments",
    "checked_frames",
    "demo_checkpoint",
    "demo_model_note",
    "detect_frame",
    "detect_points",
    "frame_labels",
    "load_demo_model",
    "match_labels",
    "model_input",
    "open_model",
    "open_model_from_args",
    "resolve_frames",
    "resolve_model",
]

REPO = Path(__file__).resolve().parents[1]
DEFAULT_PRESET = "pop_rcnn_v_lite"
DEMO_MODELS = {name: REPO / "assets" / "models" / f"{name}.safetensors" for name in (DEFAULT_PRESET, "voxel_rcnn_lite")}
"""The demo models trained by this project (``assets/models/README.md`` is their model card)."""
DEMO_CHECKPOINT = DEMO_MODELS[DEFAULT_PRESET]
"""The default model of every tool (looked up at call time, so a test can point it elsewhere)."""
POINT_SUFFIXES = (".bin", ".npy", ".pcd", ".ply")


# ----------------------------------------------------------------------------------------------------------------------
# Frames
# ----------------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FrameInput:
    """One frame to look at: its point file and, when known, label and calibration files."""

    points: Path
    label: Path | None
    calib: Path | None
    name: str


def resolve_frames(
    target: str | os.PathLike[str],
    *,
    labels: str | None = None,
    calib: str | None = None,
    split: str = "val",
    ids: Sequence[str] | None = None,
) -> list[FrameInput]:
    """The frames a FRAME argument stands for: a point file, a folder of them, or a KITTI root.

    Labels and calibration next to a frame in KITTI layout are found automatically; ``labels``/``calib`` override
    them for a single file. A dataset root takes ``split`` (an ImageSets name or ``all``) and optional ``ids``.

    Raises:
        UsageError: a missing path, labels without a calibration, no frames.
    """
    p = Path(target)
    if not p.exists():
        raise UsageError(f"{p}: no such file or directory")
    if p.is_file():
        found = find_frame_files(p)
        label = Path(labels) if labels else found.label
        cal = Path(calib) if calib else found.calib
        if label is not None and cal is None:
            raise UsageError(f"{label}: labels need a calibration file (--calib) to become LiDAR boxes")
        return [FrameInput(p, label, cal, found.frame_id)]
    if labels or calib:
        raise UsageError("--labels/--calib apply to a single frame; a dataset folder brings its own")
    if (p / "training" / "velodyne").is_dir() or (p / "testing" / "velodyne").is_dir():
        part = "training" if (p / "training" / "velodyne").is_dir() else "testing"
        ds = KittiDataset(p, split=split, part=part)
        chosen = unique_ids(ids, "--ids") if ids else ds.ids
        out = [FrameInput(f.points, f.label, f.calib, fid) for fid in chosen for f in (ds.files(fid),)]
        if not out:
            raise UsageError(f"{p}: split {split!r} has no frames")
        return out
    files = sorted(f for f in p.iterdir() if f.is_file() and f.name.lower().endswith(POINT_SUFFIXES))
    if ids:
        wanted = set(unique_ids(ids, "--ids"))
        files = [f for f in files if f.name.split(".")[0] in wanted]
    if not files:
        raise UsageError(f"{p}: no point files ({', '.join(POINT_SUFFIXES)}) in this folder")
    return [FrameInput(f, found.label, found.calib, found.frame_id) for f in files for found in (find_frame_files(f),)]


# ----------------------------------------------------------------------------------------------------------------------
# Model
# ----------------------------------------------------------------------------------------------------------------------


def checked_frames(args: argparse.Namespace) -> list[FrameInput]:
    """The frames of a tool's ``frame`` / ``--labels`` / ``--calib`` / ``--split`` / ``--ids`` / ``--max-frames``
    options, every file read once so that bad input fails (one line) before any output."""
    frames = resolve_frames(args.frame, labels=args.labels, calib=args.calib, split=args.split, ids=frame_ids(args.ids))
    if args.max_frames is not None:
        frames = frames[: args.max_frames]
    for fr in frames:
        read_points(fr.points)
        if fr.label is not None:
            read_label(fr.label)
        if fr.calib is not None:
            read_calib(fr.calib)
    return frames


def _shown(path: Path) -> Path:
    """``path`` relative to the repository when it lies inside it (for messages)."""
    return path.relative_to(REPO) if path.is_relative_to(REPO) else path


def resolve_model(
    checkpoint: str | None,
    preset_name: str | None,
    device: str,
    openpcdet_cfg: str | None = None,
    cfg_root: str | None = None,
    overrides: Sequence[str] = (),
) -> tuple[PopRcnn, str | None]:
    """The model to run, and a warning text when its weights are untrained (None otherwise).

    ``checkpoint`` alone: the checkpoint's own config; with ``preset_name`` too: that preset's architecture, which the
    weights must fit exactly, with the checkpoint's own frame pipeline (``data``: whether it crops to the camera FOV).
    An OpenPCDet checkpoint (``.pth``, or any file with ``openpcdet_cfg``) is converted with its model yaml
    (:mod:`detector.interop.openpcdet`). Neither: the demo model (:data:`DEMO_CHECKPOINT`), or until it
    exists the :data:`DEFAULT_PRESET` untrained. ``overrides`` (``--set`` items) then change its config
    (:func:`detector.checkpoint.with_overrides`: a preset may change shape, weights keep theirs).

    Raises:
        UsageError: flags that do not fit together.
        ConfigError: an unknown preset; an override that names no field or changes the shape of loaded weights.
    """
    checkpoint = demo_checkpoint(checkpoint)
    if (openpcdet_cfg or cfg_root) and not checkpoint:
        raise UsageError("--openpcdet-cfg/--cfg-root need an OpenPCDet --checkpoint (.pth)")
    if preset_name and not checkpoint:
        model = load_model(preset_name, device=device, overrides=overrides)
        return model, f"preset {preset_name!r} with UNTRAINED weights: detections are meaningless"
    if not checkpoint and not DEMO_CHECKPOINT.is_file():
        model = load_model(DEFAULT_PRESET, device=device, overrides=overrides)
        return model, (
            f"no demo model at {_shown(DEMO_CHECKPOINT)} yet: using preset {DEFAULT_PRESET!r} with UNTRAINED "
            "weights (the stages are real, the detections are not)"
        )
    return with_overrides(_trained_model(checkpoint, preset_name, device, openpcdet_cfg, cfg_root), overrides), None


def demo_checkpoint(checkpoint: str | None) -> str | None:
    """``checkpoint``, or the file of the demo model it names (``pop_rcnn_v_lite``, ``voxel_rcnn_lite``) when no file of
    that name exists here."""
    if checkpoint in DEMO_MODELS and not Path(checkpoint).exists():
        return str(DEMO_MODELS[checkpoint])
    return checkpoint


def demo_model_note(checkpoint: str | None, preset_name: str | None = None) -> str | None:
    """The note for a demo model (trained on simulated LiDAR only) when :func:`resolve_model` of these arguments
    loads the weights of one of :data:`DEMO_MODELS` (by default, or named by ``checkpoint``); None otherwise."""
    checkpoint = demo_checkpoint(checkpoint)
    if checkpoint is None:
        if preset_name or not DEMO_CHECKPOINT.is_file():
            return None  # untrained weights: resolve_model's warning says so
        weights = DEMO_CHECKPOINT
    elif checkpoint.lower().endswith(OPENPCDET_SUFFIXES):
        return None
    else:
        weights = checkpoint_paths(checkpoint)[0]
    demos = {path.resolve(): name for name, path in DEMO_MODELS.items()}
    demos.setdefault(DEMO_CHECKPOINT.resolve(), DEFAULT_PRESET)
    name = demos.get(weights.resolve())
    if name is None:
        return None
    return (
        f"demo model {name} was trained on simulated LiDAR only; expect many false positives on real scans "
        f"(see {_shown(REPO / 'assets' / 'models' / 'README.md')})"
    )


def _trained_model(
    checkpoint: str | None, preset_name: str | None, device: str, openpcdet_cfg: str | None, cfg_root: str | None
) -> PopRcnn:
    """The weights of ``checkpoint`` (ours or OpenPCDet's; ``None``: the demo model), see :func:`resolve_model`."""
    if checkpoint and (checkpoint.lower().endswith(OPENPCDET_SUFFIXES) or openpcdet_cfg):
        if preset_name:
            raise UsageError("--preset cannot be combined with an OpenPCDet checkpoint: its yaml is the architecture")
        return load_openpcdet(checkpoint, openpcdet_cfg, cfg_root=cfg_root, device=device)[0]
    if cfg_root:
        raise UsageError("--cfg-root is for an OpenPCDet checkpoint (.pth) and its yaml")
    if checkpoint is None:
        return load_checkpoint(DEMO_CHECKPOINT, device=device)
    if preset_name:  # load the weights into that preset's architecture: a mismatch names the first bad tensor
        return load_checkpoint(checkpoint, config=_with_saved_data(preset(preset_name), checkpoint), device=device)
    read_checkpoint_config(checkpoint)
    return load_checkpoint(checkpoint, device=device)


def _with_saved_data(cfg: DetectorConfig, checkpoint: str) -> DetectorConfig:
    """``cfg`` with the frame pipeline (``data``: the camera-FOV crop) the weights of ``checkpoint`` were trained with:
    a preset names an architecture, not the points the weights expect. A checkpoint whose config cannot be read keeps
    the preset's."""
    try:
        return replace(cfg, data=read_checkpoint_config(checkpoint).data)
    except CheckpointError:
        return cfg


def open_model(
    checkpoint: str | None = None,
    preset_name: str | None = None,
    *,
    device: str = "cpu",
    openpcdet_cfg: str | None = None,
    cfg_root: str | None = None,
    warn_prefix: str = "WARNING: ",
    no_demo: str | None = None,
    overrides: Sequence[str] = (),
    demo_note: bool = False,
) -> PopRcnn:
    """:func:`resolve_model` for a CLI: its warning (untrained weights) printed once to stderr after ``warn_prefix``.

    Args:
        demo_note: print :func:`demo_model_note` (``note: ...``, stderr) when the weights are a demo model's.
        no_demo: when given, neither ``checkpoint`` nor ``preset_name`` and no demo model on disk is this one-line
            UsageError instead of the untrained fallback (tools whose output would be meaningless without weights).
        warn_prefix: what the warning line starts with (``""`` silences it: the caller warns, e.g. rank 0 only).
    """
    if no_demo is not None and checkpoint is None and preset_name is None and not DEMO_CHECKPOINT.is_file():
        raise UsageError(no_demo)
    model, warning = resolve_model(checkpoint, preset_name, device, openpcdet_cfg, cfg_root, overrides)
    if warning and warn_prefix:
        print(f"{warn_prefix}{warning}", file=sys.stderr)
    note = demo_model_note(checkpoint, preset_name) if demo_note and openpcdet_cfg is None else None
    if note:
        print(f"note: {note}", file=sys.stderr)
    return model


def add_model_arguments(p: argparse.ArgumentParser, group: argparse._ActionsContainer | None = None) -> None:
    """The model options of every tool that runs the detector: ``--checkpoint`` and ``--preset`` (added to ``group``
    when given, e.g. beside ``--predictions`` in a mutually exclusive group, which also keeps them apart),
    ``--openpcdet-cfg``/``--cfg-root``, ``--set`` and ``--device``; :func:`open_model_from_args` reads them."""
    g = p if group is None else group
    g.add_argument(
        "--checkpoint",
        help=f"a .safetensors checkpoint, a demo model ({', '.join(DEMO_MODELS)}), or an OpenPCDet .pth with "
        "--openpcdet-cfg (default: the demo model)",
    )
    with_checkpoint = "" if group is not None else ", or with --checkpoint the architecture to load into"
    g.add_argument("--preset", help=f"a detector preset: untrained weights{with_checkpoint}")
    add_openpcdet_arguments(p)
    add_set_argument(p)
    p.add_argument("--device", default="cpu", help="where the detector runs: cpu, cuda or cuda:N (default cpu)")


def open_model_from_args(args: argparse.Namespace, **kwargs: Any) -> PopRcnn:
    """:func:`open_model` of the options that :func:`add_model_arguments` added (``kwargs``: ``warn_prefix``,
    ``no_demo``, ``demo_note``)."""
    return open_model(
        args.checkpoint,
        args.preset,
        device=args.device,
        openpcdet_cfg=args.openpcdet_cfg,
        cfg_root=args.cfg_root,
        overrides=args.overrides,
        **kwargs,
    )


def load_demo_model(name: str = DEFAULT_PRESET, *, device: str = "cpu") -> PopRcnn:
    """The shipped demo model ``name`` (a key of :data:`DEMO_MODELS`), in eval mode.

    Until ``assets/models/<name>.safetensors`` exists, the preset of that name with untrained weights and a
    ``UserWarning`` saying so (every stage still runs; the detections mean nothing).
    """
    if name not in DEMO_MODELS:
        raise ValueError(f"no demo model {name!r}; choose one of {', '.join(DEMO_MODELS)}")
    path = DEMO_MODELS[name]
    if path.is_file():
        model = load_checkpoint(path, device=device)
    else:
        warnings.warn(f"no demo model at {_shown(path)} yet: preset {name!r} with UNTRAINED weights", stacklevel=2)
        model = load_model(name, device=device)
    return model.eval()


# ----------------------------------------------------------------------------------------------------------------------
# Labels
# ----------------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FrameLabels:
    """Ground truth of one frame in the LiDAR frame, with the match of the detections to it."""

    boxes: np.ndarray
    """(M, 7) ground-truth boxes."""
    names: tuple[str, ...]
    """Class name of each box."""
    pred_status: np.ndarray | None = None
    """(K,) per detection: index of its matched GT, -1 for a false positive."""
    gt_status: np.ndarray | None = None
    """(M,) per GT: index of its matched detection, -1 for a miss; -2 for GT of classes the model does not detect."""


def match_labels(
    gt_boxes: np.ndarray, gt_names: Sequence[str], dets: Detections, class_names: Sequence[str]
) -> FrameLabels:
    """The TP/FP/FN status of ``dets`` against ground truth: :func:`match_frame` per class at :data:`MATCH_IOU` (3D)."""
    names = np.array(gt_names, dtype=object)
    pred_boxes = dets.boxes.cpu().numpy()
    pred_scores = dets.scores.cpu().numpy()
    pred_names = np.array(dets.names(class_names), dtype=object)
    pred_status = np.full(len(pred_boxes), -1, np.int64)
    gt_status = np.full(len(gt_boxes), -2, np.int64)
    for cls in class_names:
        gi = np.nonzero(names == cls)[0]
        pi = np.nonzero(pred_names == cls)[0]
        m = match_frame(gt_boxes[gi], pred_boxes[pi], pred_scores[pi], MATCH_IOU.get(cls, 0.5), kind="3d")
        pred_status[pi] = np.where(m.pred_gt >= 0, gi[np.maximum(m.pred_gt, 0)] if gi.size else -1, -1)
        gt_status[gi] = np.where(m.gt_pred >= 0, pi[np.maximum(m.gt_pred, 0)] if pi.size else -1, -1)
    return FrameLabels(np.asarray(gt_boxes), tuple(gt_names), pred_status, gt_status)


def frame_labels(frame: FrameInput, dets: Detections, class_names: Sequence[str]) -> FrameLabels | None:
    """Ground truth of a frame with the TP/FP/FN status of its detections (:func:`match_labels`); None without a
    label or calibration file."""
    if frame.label is None or frame.calib is None:
        return None
    gt = labels_to_lidar(read_label(frame.label), read_calib(frame.calib), where=str(frame.label))
    return match_labels(gt.boxes, gt.names, dets, class_names)


# ----------------------------------------------------------------------------------------------------------------------
# Detection
# ----------------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class DetectedFrame:
    """One frame through the detector: what it saw, what it found, and (when labelled) how that matches."""

    name: str
    num_points: int
    """Points in the frame (before the camera-FOV crop)."""
    points: np.ndarray
    """(N, >=4) the points the model saw."""
    note: str | None
    """Why the FOV crop could not be applied (no calibration), or None."""
    output: DetectorOutput
    names: tuple[str, ...]
    """Class name of each detection."""
    labels: FrameLabels | None = None
    outside: np.ndarray | None = None
    """(M, >=4) the frame's points the model did not see (cropped away: outside the camera's field of view); None
    when it saw them all. ``len(points) + len(outside) == num_points``."""

    @property
    def detections(self) -> Detections:
        return self.output.detections

    @property
    def trace(self) -> Trace:
        """The stage outputs (only when detected with ``trace=True``)."""
        assert self.output.trace is not None, "detected without trace=True"
        return self.output.trace


def detect_points(
    model: Any,
    points: np.ndarray,
    calib: Calibration | None,
    points_path: str | os.PathLike[str] | None,
    *,
    trace: bool = False,
    name: str = "",
) -> DetectedFrame:
    """Detect in one frame's points: the camera-FOV crop of the model's data config, the forward pass, class names
    (the points cropped away in :attr:`DetectedFrame.outside`)."""
    mask, note = model_points_mask(points, calib, points_path, model.cfg.data)
    seen, outside = (points, None) if mask is None else (points[mask], points[~mask])
    out = model.detect(seen, trace=trace)
    names = tuple(out.detections.names(model.cfg.class_names))
    return DetectedFrame(name, len(points), seen, note, out, names, outside=outside)


def model_input(model: Any, frame: FrameInput | str | os.PathLike[str]) -> np.ndarray:
    """The (N, >=4) points of ``frame`` (a :class:`FrameInput` or a point file) that ``model`` sees: the camera-FOV
    crop of its data config applied as in :func:`detect_points` (benchmarks time the forward pass on these)."""
    if not isinstance(frame, FrameInput):
        frame = resolve_frames(frame)[0]
    points = read_points(frame.points).points
    calib = read_calib(frame.calib) if frame.calib is not None else None
    mask, _ = model_points_mask(points, calib, frame.points, model.cfg.data)
    return points if mask is None else points[mask]


def detect_frame(model: Any, frame: FrameInput, *, trace: bool = True, labels: bool = True) -> DetectedFrame:
    """Read ``frame`` (points, calibration), detect (:func:`detect_points`) and match to its labels when it has them."""
    cloud = read_points(frame.points)
    calib = read_calib(frame.calib) if frame.calib is not None else None
    d = detect_points(model, cloud.points, calib, frame.points, trace=trace, name=frame.name)
    if not labels:
        return d
    return replace(d, labels=frame_labels(frame, d.detections, model.cfg.class_names))


@dataclass(frozen=True, eq=False)
class Session:
    """Frames and the model that looks at them, resolved once (``inspect``, ``serve``, notebooks)."""

    frames: tuple[FrameInput, ...]
    model: Any
    """A :class:`detector.model.PopRcnn` (or anything with its ``cfg`` and ``detect``)."""

    @property
    def class_names(self) -> tuple[str, ...]:
        return tuple(self.model.cfg.class_names)

    def frame_names(self) -> list[str]:
        return [f.name for f in self.frames]

    def detect(self, index: int, *, trace: bool = True, labels: bool = True) -> DetectedFrame:
        """Frame ``index`` through the model (:func:`detect_frame`)."""
        return detect_frame(self.model, self.frames[index], trace=trace, labels=labels)
