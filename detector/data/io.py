"""Frame and label I/O in one import: point files, KITTI ``label_2`` and ``calib`` files, errors and atomic writing.

This module re-exports the public names of the modules that hold the code, so ``from detector.data.io import ...``
keeps working for every reader and writer of the project:

* :mod:`detector.data.points`: :func:`read_points` (KITTI, nuScenes, Waymo-style ``.bin``, ``.npy``, ``.pcd``,
  ``.ply``; layout detection and its plausibility gate), :class:`PointCloud`, :func:`write_points`;
* :mod:`detector.data.labels`: :class:`KittiObject`, :func:`read_label`, :func:`write_label`, the KITTI classes and
  the unknown-class report;
* :mod:`detector.data.calibration`: :class:`Calibration`, :func:`read_calib`, :func:`write_calib`;
* :mod:`detector.data.files`: the :class:`DataError` family (one-line messages naming the file and line; CLIs print
  them and exit with status 2), :func:`read_text` and :func:`atomic_write` (a failed write never leaves a half-written
  file).
"""

from __future__ import annotations

from detector.data.calibration import Calibration, read_calib, write_calib
from detector.data.files import CalibrationError, DataError, FrameFormatError, LabelError, atomic_write, read_text
from detector.data.labels import (
    KITTI_LABEL_CLASSES,
    MAX_LABEL_DISTANCE_M,
    MAX_LABEL_SIZE_M,
    KittiObject,
    read_label,
    unknown_classes,
    warn_unknown_classes,
    write_label,
)
from detector.data.points import (
    KITTI_POINT_DIRS,
    MAX_POINT_COORD_M,
    MIN_PLAUSIBLE_FRACTION,
    Layout,
    PointCloud,
    read_points,
    write_points,
)

__all__ = [
    "KITTI_LABEL_CLASSES",
    "KITTI_POINT_DIRS",
    "MAX_LABEL_DISTANCE_M",
    "MAX_LABEL_SIZE_M",
    "MAX_POINT_COORD_M",
    "MIN_PLAUSIBLE_FRACTION",
    "Calibration",
    "CalibrationError",
    "DataError",
    "FrameFormatError",
    "KittiObject",
    "LabelError",
    "Layout",
    "PointCloud",
    "atomic_write",
    "read_calib",
    "read_label",
    "read_points",
    "read_text",
    "unknown_classes",
    "warn_unknown_classes",
    "write_calib",
    "write_label",
    "write_points",
]
