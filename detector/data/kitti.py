"""KITTI object-detection dataset folders: index, frame loading and label -> LiDAR-box conversion.

Layout (the official one; our simulator writes the same)::

    ROOT/ImageSets/{train,val,test,...}.txt      one frame id per line
    ROOT/training/velodyne/<id>.bin              points
    ROOT/training/label_2/<id>.txt               labels (camera frame)
    ROOT/training/calib/<id>.txt                 calibration
    ROOT/testing/...                             same without labels

:func:`find_frame_files` finds the label and calibration that belong to a lone point file placed in this layout, so a
user can point the tools at ``.../velodyne/000001.bin`` and get its labels for free.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from detector.boxes import boxes_camera_to_lidar
from detector.data.calibration import Calibration, read_calib
from detector.data.files import DataError, read_text
from detector.data.labels import KittiObject, read_label, unknown_classes, warn_unknown_classes
from detector.data.points import KITTI_POINT_DIRS, PointCloud, read_points

__all__ = [
    "DatasetError",
    "FrameFiles",
    "KittiDataset",
    "KittiFrame",
    "LabelledBoxes",
    "find_frame_files",
    "labels_to_lidar",
    "load_frame",
    "unique_ids",
]


class DatasetError(DataError):
    """A dataset folder that does not have the KITTI layout, or a frame id it does not hold."""


@dataclass(frozen=True)
class FrameFiles:
    """Paths of one frame's files; ``None`` where the file does not exist."""

    points: Path
    label: Path | None
    calib: Path | None
    frame_id: str


@dataclass(frozen=True)
class LabelledBoxes:
    """Labels of one frame as LiDAR boxes, DontCare regions excluded (they stay in :attr:`KittiFrame.objects`)."""

    boxes: np.ndarray
    """(M, 7) float32 LiDAR boxes (x, y, z, dx, dy, dz, heading), gravity centre."""
    names: tuple[str, ...]
    """Class name of each box."""
    objects: tuple[KittiObject, ...]
    """The label line of each box, same order."""


@dataclass(frozen=True)
class KittiFrame:
    """One frame: points plus (when present) labels and calibration."""

    frame_id: str
    cloud: PointCloud
    objects: tuple[KittiObject, ...] | None
    """All label lines including DontCare; None when the frame has no label file."""
    calib: Calibration | None
    files: FrameFiles

    @property
    def points(self) -> np.ndarray:
        """(N, 4) float32 x, y, z, intensity."""
        return self.cloud.points

    def gt(self) -> LabelledBoxes | None:
        """The labels as LiDAR boxes (needs labels and calibration), or None."""
        if self.objects is None or self.calib is None:
            return None
        return labels_to_lidar(self.objects, self.calib, where=str(self.files.label))


def labels_to_lidar(
    objects: list[KittiObject] | tuple[KittiObject, ...], calib: Calibration, *, where: str = "labels"
) -> LabelledBoxes:
    """Convert label lines (camera frame) to LiDAR boxes exactly through the calibration; DontCare lines are dropped.

    Lines of a class KITTI does not know (names are case-sensitive: ``car`` is not ``Car``) are kept as boxes (for
    collision tests and drawing) and reported: one warning per new class name per process
    (:func:`detector.data.labels.warn_unknown_classes`, ``where`` names the file); the metrics ignore them like
    DontCare.

    Raises:
        CalibrationError: the calibration cannot be inverted (see :meth:`Calibration.lidar_from_rect`).
    """
    warn_unknown_classes(unknown_classes(o.type for o in objects), where)
    keep = tuple(o for o in objects if not o.is_dontcare)
    if not keep:
        return LabelledBoxes(np.zeros((0, 7), np.float32), (), ())
    calib.lidar_from_rect()  # CalibrationError (not LinAlgError) for a singular transform built in code
    loc = np.array([o.location for o in keep], dtype=np.float64)
    dims = np.array([o.dimensions for o in keep], dtype=np.float64)
    ry = np.array([o.rotation_y for o in keep], dtype=np.float64)
    boxes = boxes_camera_to_lidar(torch.from_numpy(loc), torch.from_numpy(dims), torch.from_numpy(ry), calib)
    return LabelledBoxes(boxes.float().numpy(), tuple(o.type for o in keep), keep)


def find_frame_files(points_path: str | os.PathLike[str]) -> FrameFiles:
    """Locate the label and calibration of a point file stored in KITTI layout (``.../velodyne/<id>.bin``).

    Also accepts ``label_2``/``calib`` files lying beside the point file with the same stem.
    """
    p = Path(points_path)
    stem = p.name.split(".")[0]
    label = calib = None
    if p.parent.name in KITTI_POINT_DIRS:
        base = p.parent.parent
        cand_l, cand_c = base / "label_2" / f"{stem}.txt", base / "calib" / f"{stem}.txt"
        label = cand_l if cand_l.is_file() else None
        calib = cand_c if cand_c.is_file() else None
    return FrameFiles(points=p, label=label, calib=calib, frame_id=stem)


def load_frame(files: FrameFiles) -> KittiFrame:
    """Read the files of one frame."""
    cloud = read_points(files.points)
    objects = tuple(read_label(files.label)) if files.label is not None else None
    calib = read_calib(files.calib) if files.calib is not None else None
    return KittiFrame(files.frame_id, cloud, objects, calib, files)


def unique_ids(ids: Sequence[str], what: str) -> list[str]:
    """``ids`` as a list, refusing a repeated id: a frame listed twice would be scored (and counted) twice.

    Args:
        ids: frame ids in the order given.
        what: where they come from, for the message (e.g. ``"--ids"``).

    Raises:
        DatasetError: ``what``, the repeated id and its two positions (1-based).
    """
    first: dict[str, int] = {}
    for pos, frame_id in enumerate(ids, start=1):
        if frame_id in first:
            raise DatasetError(f"{what}: frame id {frame_id!r} is repeated (positions {first[frame_id]} and {pos})")
        first[frame_id] = pos
    return list(ids)


def _read_split(split_file: Path) -> list[str]:
    """The ids of an ``ImageSets/<split>.txt`` file, one per line (blank lines skipped), each at most once."""
    text = read_text(split_file)
    if text is None:
        raise DatasetError(f"{split_file}: not a text file (expected one frame id per line)")
    ids: list[str] = []
    first: dict[str, int] = {}
    for lineno, line in enumerate(text.splitlines(), start=1):
        frame_id = line.strip()
        if not frame_id:
            continue
        if frame_id in first:
            raise DatasetError(
                f"{split_file}:{lineno}: frame id {frame_id!r} is repeated (first on line {first[frame_id]}); "
                "a split lists each frame once"
            )
        first[frame_id] = lineno
        ids.append(frame_id)
    return ids


class KittiDataset:
    """Index of a KITTI-layout dataset folder.

    Args:
        root: the folder holding ``training/`` (and ``ImageSets/``).
        split: an ``ImageSets/<split>.txt`` name, or ``"all"`` for every frame in the velodyne folder.

    Raises:
        DatasetError: no ``<part>/velodyne/`` folder, no such split, or a split file that is not text or lists a frame
            id twice (the message names the file, the line and the id).
        part: ``"training"`` or ``"testing"``.
    """

    def __init__(self, root: str | os.PathLike[str], split: str = "all", part: str = "training") -> None:
        self.root = Path(root)
        self.split = split
        self.part = part
        base = self.root / part
        self.velodyne_dir = base / "velodyne"
        self.label_dir = base / "label_2"
        self.calib_dir = base / "calib"
        if not self.velodyne_dir.is_dir():
            raise DatasetError(f"{self.root}: not a KITTI dataset folder (no {part}/velodyne/)")
        if split == "all":
            ids = sorted(f.name.split(".")[0] for f in self.velodyne_dir.glob("*.bin"))
        else:
            split_file = self.root / "ImageSets" / f"{split}.txt"
            if not split_file.is_file():
                have = sorted(f.stem for f in (self.root / "ImageSets").glob("*.txt"))
                raise DatasetError(f"{self.root}: no split {split!r} (ImageSets has: {', '.join(have) or 'nothing'})")
            ids = _read_split(split_file)
        self.ids: list[str] = ids

    def __len__(self) -> int:
        return len(self.ids)

    def __repr__(self) -> str:
        return f"KittiDataset({str(self.root)!r}, split={self.split!r}, frames={len(self)})"

    def files(self, frame_id: str) -> FrameFiles:
        """Paths of one frame (labels/calibration None when absent)."""
        pts = self.velodyne_dir / f"{frame_id}.bin"
        if not pts.is_file():
            raise DatasetError(f"{self.root}: frame {frame_id!r} has no point file {pts}")
        label = self.label_dir / f"{frame_id}.txt"
        calib = self.calib_dir / f"{frame_id}.txt"
        return FrameFiles(pts, label if label.is_file() else None, calib if calib.is_file() else None, frame_id)

    def frame(self, frame_id: str) -> KittiFrame:
        """Load one frame by id."""
        return load_frame(self.files(frame_id))

    def __getitem__(self, index: int) -> KittiFrame:
        return self.frame(self.ids[index])
