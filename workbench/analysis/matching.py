"""Evaluation inputs and the matching machinery shared by the KITTI and Waymo-style metrics.

Everything here is columnar and vectorised over *all* frames at once:

* :class:`ObjectTable` holds the label lines of many frames as numpy columns (one row per object, rows sorted by
  frame, file order kept inside a frame), so a whole split is a handful of arrays instead of 100k Python objects.
* :class:`EvalInputs` pairs a ground-truth table with a prediction table over the same frame ids. It is built from
  :class:`FrameRecord` (label lines + calibration + points of one frame) by :func:`build_inputs`, which also converts
  every box to the LiDAR frame (:func:`detector.data.kitti.labels_to_lidar`) and counts the LiDAR points in each
  ground-truth box (:func:`detector.boxes.count_points_in_boxes`) for the Waymo LEVEL rule.
* :func:`frame_pairs` enumerates every (gt, prediction) pair that shares a frame; :func:`pair_overlaps` computes their
  rotated BEV or 3D IoU with the project's exact IoU (:func:`detector.boxes.iou_bev` / :func:`detector.boxes.iou_3d`,
  ``aligned=True``) after a cheap circumscribed-circle rejection, so one batched call covers the split.
* :func:`sequential_match` is the greedy matcher of the official KITTI evaluation (`../shared/reference/EVALUATION.md`
  §1.4) vectorised over frames and score thresholds: ground truths are visited in file order and each takes its most
  preferred candidate that is still free (and above the threshold). Only ground truths that compete for the same
  prediction depend on each other; they are found as connected components of the candidate graph and visited one
  rank at a time, all other ground truths in one step.
* :func:`max_weight_matching` is the exact assignment (Hungarian) used by the Waymo matcher (EVALUATION.md §2.3) on the
  small components where several ground truths compete.
* :func:`match_frame` gives TP/FP/FN status of one frame's boxes at an IoU threshold (for scenes and inspection).

KITTI IoU is computed in the **camera frame**, exactly as the official tool defines it (EVALUATION.md §1.7): the BEV
box lies in the camera x-z plane with heading ``-rotation_y`` and the vertical extent is ``[y - h, y]`` (``y`` is the
bottom, camera y points down). :func:`kitti_camera_boxes` maps each label line to such a box in our
``(x, y, z, dx, dy, dz, heading)`` layout, so the same exact IoU kernel serves; the official float32 GPU kernel's
identical-box defect (IoU(b, b) << 1) is not reproduced.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, fields, replace
from functools import cached_property
from typing import Literal

import numpy as np
import torch

from detector.boxes import count_points_in_boxes, iou_3d, iou_bev
from detector.data.io import KITTI_LABEL_CLASSES, Calibration, KittiObject, unknown_classes, warn_unknown_classes
from detector.data.kitti import labels_to_lidar

__all__ = [
    "MATCH_IOU",
    "EvalInputs",
    "FrameMatch",
    "FrameRecord",
    "ObjectTable",
    "build_inputs",
    "connected_components",
    "frame_pairs",
    "image_overlaps",
    "kitti_camera_boxes",
    "match_frame",
    "max_weight_matching",
    "pair_overlaps",
    "sequential_match",
]

_NO_SCORE = np.nan

MATCH_IOU: dict[str, float] = {"Car": 0.7, "Pedestrian": 0.5, "Cyclist": 0.5}
"""The one class -> IoU threshold table (KITTI's strict overlaps, Waymo's LEVEL thresholds): a box is a true positive
of its class at this IoU. Every view (``inspect``, ``serve``), ``evaluate``, ``fp`` and the model card use it; a class
not listed matches at 0.5."""


def _f64(values: Iterable[float], n: int, width: int | None = None) -> np.ndarray:
    arr = np.fromiter(values, dtype=np.float64, count=n * (width or 1))
    return arr.reshape(n, width) if width else arr


@dataclass(frozen=True, eq=False)
class ObjectTable:
    """KITTI label lines of many frames as columns; rows sorted by frame, file order kept within a frame.

    All arrays have the same length N. The camera-frame columns are the KITTI label fields
    (`../shared/reference/EVALUATION.md` §1.1); ``boxes_lidar`` and ``num_points`` are filled by :func:`build_inputs`.
    """

    frame: np.ndarray
    """(N,) int64 index into :attr:`EvalInputs.frame_ids`, non-decreasing."""
    name: np.ndarray
    """(N,) str class names as written in the file (``Car``, ``DontCare``, ...)."""
    truncated: np.ndarray
    """(N,) float64 truncation in [0, 1]."""
    occluded: np.ndarray
    """(N,) int64 occlusion 0-3 (-1 for DontCare)."""
    alpha: np.ndarray
    """(N,) float64 observation angle (rad)."""
    bbox: np.ndarray
    """(N, 4) float64 2D box left, top, right, bottom (px)."""
    dimensions: np.ndarray
    """(N, 3) float64 height, width, length (m), the file order."""
    location: np.ndarray
    """(N, 3) float64 bottom centre in the rectified camera frame (m)."""
    rotation_y: np.ndarray
    """(N,) float64 yaw about camera y (rad)."""
    score: np.ndarray
    """(N,) float64 confidence; NaN for ground truth without a score column."""
    boxes_lidar: np.ndarray | None = None
    """(N, 7) float64 LiDAR boxes (x, y, z, dx, dy, dz, heading), gravity centre; NaN rows for DontCare."""
    num_points: np.ndarray | None = None
    """(N,) int64 LiDAR points inside each box (ground truth only; -1 for DontCare)."""

    def __post_init__(self) -> None:
        n = len(self.frame)
        for key in ("name", "truncated", "occluded", "alpha", "bbox", "dimensions", "location", "rotation_y", "score"):
            if len(getattr(self, key)) != n:
                raise ValueError(f"ObjectTable.{key} has {len(getattr(self, key))} rows, frame has {n}")
        for key in ("boxes_lidar", "num_points"):
            val = getattr(self, key)
            if val is not None and len(val) != n:
                raise ValueError(f"ObjectTable.{key} has {len(val)} rows, frame has {n}")
        if n > 1 and np.any(np.diff(self.frame) < 0):
            raise ValueError("ObjectTable rows must be sorted by frame")

    def __len__(self) -> int:
        return len(self.frame)

    @cached_property
    def name_lower(self) -> np.ndarray:
        """Lower-cased names; computed once. The metrics compare names exactly (``car`` is not ``Car``, see
        :attr:`unknown`); this column is for display and diagnostics only."""
        return np.char.lower(self.name.astype(str)) if len(self) else self.name.astype(str)

    @cached_property
    def unknown(self) -> np.ndarray:
        """(N,) bool: the row's class is not a KITTI class (:data:`detector.data.io.KITTI_LABEL_CLASSES`, exact,
        case-sensitive). The metrics ignore such rows like DontCare and report them
        (:attr:`EvalInputs.unknown_classes`)."""
        return ~np.isin(self.name.astype(str), KITTI_LABEL_CLASSES) if len(self) else np.zeros(0, bool)

    @classmethod
    def empty(cls) -> ObjectTable:
        """A table with no rows."""
        z = np.zeros(0)
        return cls(
            frame=np.zeros(0, np.int64),
            name=np.zeros(0, dtype="<U16"),
            truncated=z,
            occluded=np.zeros(0, np.int64),
            alpha=z,
            bbox=np.zeros((0, 4)),
            dimensions=np.zeros((0, 3)),
            location=np.zeros((0, 3)),
            rotation_y=z,
            score=z,
            boxes_lidar=np.zeros((0, 7)),
            num_points=np.zeros(0, np.int64),
        )

    @classmethod
    def from_objects(cls, per_frame: Sequence[Sequence[KittiObject]]) -> ObjectTable:
        """Columns from label lines, one sequence per frame (frame index = position in ``per_frame``)."""
        objs = [o for frame in per_frame for o in frame]
        n = len(objs)
        if n == 0:
            return cls.empty()
        counts = np.array([len(f) for f in per_frame], dtype=np.int64)
        return cls(
            frame=np.repeat(np.arange(len(per_frame), dtype=np.int64), counts),
            name=np.array([o.type for o in objs], dtype=str),
            truncated=_f64((o.truncated for o in objs), n),
            occluded=np.fromiter((o.occluded for o in objs), dtype=np.int64, count=n),
            alpha=_f64((o.alpha for o in objs), n),
            bbox=_f64((v for o in objs for v in o.bbox), n, 4),
            dimensions=_f64((v for o in objs for v in o.dimensions), n, 3),
            location=_f64((v for o in objs for v in o.location), n, 3),
            rotation_y=_f64((o.rotation_y for o in objs), n),
            score=_f64((_NO_SCORE if o.score is None else o.score for o in objs), n),
        )

    @classmethod
    def from_lidar(
        cls,
        frame: np.ndarray,
        names: Sequence[str],
        boxes_lidar: np.ndarray,
        scores: np.ndarray | None = None,
        num_points: np.ndarray | None = None,
    ) -> ObjectTable:
        """A table of LiDAR boxes only (camera columns NaN): enough for the Waymo-style metrics, not for KITTI's."""
        n = len(frame)
        nan = np.full(n, np.nan)
        return cls(
            frame=np.asarray(frame, np.int64),
            name=np.asarray(names, dtype=str).reshape(n),
            truncated=nan,
            occluded=np.zeros(n, np.int64),
            alpha=nan,
            bbox=np.full((n, 4), np.nan),
            dimensions=np.full((n, 3), np.nan),
            location=np.full((n, 3), np.nan),
            rotation_y=nan,
            score=nan if scores is None else np.asarray(scores, np.float64),
            boxes_lidar=np.asarray(boxes_lidar, np.float64).reshape(n, 7),
            num_points=None if num_points is None else np.asarray(num_points, np.int64),
        )

    def select(self, mask: np.ndarray) -> ObjectTable:
        """The rows where ``mask`` is true (order kept)."""
        return ObjectTable(
            **{f.name: (None if (v := getattr(self, f.name)) is None else v[mask]) for f in fields(self)}
        )


@dataclass(frozen=True, eq=False)
class EvalInputs:
    """Ground truth and predictions of a split, aligned by frame index."""

    frame_ids: tuple[str, ...]
    """Frame ids; :attr:`ObjectTable.frame` indexes this tuple."""
    gt: ObjectTable
    """All label lines, DontCare included."""
    pred: ObjectTable
    """All prediction lines (with scores)."""

    def __post_init__(self) -> None:
        n = len(self.frame_ids)
        for key, table in (("gt", self.gt), ("pred", self.pred)):
            if len(table) and (table.frame.min() < 0 or table.frame.max() >= n):
                raise ValueError(f"EvalInputs.{key} refers to frames outside the {n} frame ids")
        if len(self.pred) and np.isnan(self.pred.score).any():
            raise ValueError("every prediction needs a score")

    @property
    def num_frames(self) -> int:
        """Number of frames."""
        return len(self.frame_ids)

    @cached_property
    def unknown_classes(self) -> dict[str, dict[str, int]]:
        """``{"gt": {name: count}, "pred": {name: count}}`` of the classes KITTI does not know (case-sensitive); the
        metrics ignore those rows like DontCare."""
        return {
            "gt": unknown_classes(self.gt.name.astype(str).tolist()),
            "pred": unknown_classes(self.pred.name.astype(str).tolist()),
        }


@dataclass(frozen=True)
class FrameRecord:
    """What :func:`build_inputs` needs of one frame."""

    frame_id: str
    gt: Sequence[KittiObject]
    """The label lines (DontCare included)."""
    pred: Sequence[KittiObject]
    """The prediction lines (each with a score)."""
    calib: Calibration | None = None
    """Needed for LiDAR boxes (Waymo-style metrics)."""
    points: np.ndarray | None = None
    """(P, 3+) LiDAR points, needed for the points-per-box LEVEL rule."""


def _lidar_boxes(objects: Sequence[KittiObject], calib: Calibration, where: str) -> np.ndarray:
    out = np.full((len(objects), 7), np.nan)
    keep = [i for i, o in enumerate(objects) if not o.is_dontcare]
    if keep:
        out[keep] = labels_to_lidar([objects[i] for i in keep], calib, where=where).boxes.astype(np.float64)
    return out


def build_inputs(frames: Iterable[FrameRecord], *, progress: bool = False, total: int | None = None) -> EvalInputs:
    """Stack frames into :class:`EvalInputs`, with LiDAR boxes and ground-truth point counts when available.

    Frames are consumed one at a time (a generator that loads each frame keeps one point cloud in memory). LiDAR
    boxes come from :func:`detector.data.kitti.labels_to_lidar` (exact through the calibration); point counts from
    :func:`detector.boxes.count_points_in_boxes` on the frame's own cloud. When any frame lacks a calibration the
    tables carry no LiDAR boxes (Waymo-style metrics then refuse to run); when any lacks points, no point counts.
    Classes KITTI does not know (names are case-sensitive) are kept as rows, warned about once per class name
    (:func:`detector.data.io.warn_unknown_classes`) and counted in :attr:`EvalInputs.unknown_classes`; the metrics
    ignore them like DontCare.
    """
    from tqdm.auto import tqdm

    ids: list[str] = []
    gts: list[tuple[KittiObject, ...]] = []
    preds: list[tuple[KittiObject, ...]] = []
    gt_boxes, pred_boxes, counts = [], [], []
    have_calib = have_points = True
    for r in tqdm(frames, total=total, desc="boxes and point counts", disable=None if progress else True, unit="frame"):
        ids.append(r.frame_id)
        gts.append(tuple(r.gt))
        preds.append(tuple(r.pred))
        have_calib = have_calib and r.calib is not None
        have_points = have_points and have_calib and r.points is not None
        if not have_calib:
            continue
        assert r.calib is not None
        g = _lidar_boxes(r.gt, r.calib, f"frame {r.frame_id} ground truth")
        gt_boxes.append(g)
        pred_boxes.append(_lidar_boxes(r.pred, r.calib, f"frame {r.frame_id} predictions"))
        if have_points:
            assert r.points is not None
            c = np.full(len(r.gt), -1, np.int64)
            ok = ~np.isnan(g[:, 0])
            if ok.any():
                pts = torch.from_numpy(np.ascontiguousarray(r.points[:, :3], dtype=np.float32))
                c[ok] = count_points_in_boxes(pts, torch.from_numpy(g[ok]).float()).numpy()
            counts.append(c)
    if len(set(ids)) != len(ids):
        raise ValueError("frame ids must be unique")
    gt = ObjectTable.from_objects(gts)
    pred = ObjectTable.from_objects(preds)
    if have_calib:
        gt = _with(gt, boxes_lidar=np.concatenate(gt_boxes) if gt_boxes else np.zeros((0, 7)))
        pred = _with(pred, boxes_lidar=np.concatenate(pred_boxes) if pred_boxes else np.zeros((0, 7)))
    else:
        gt, pred = _with(gt, boxes_lidar=None), _with(pred, boxes_lidar=None)
    num_points = (np.concatenate(counts) if counts else np.zeros(0, np.int64)) if have_points else None
    inputs = EvalInputs(tuple(ids), _with(gt, num_points=num_points), _with(pred, num_points=None))
    for key, what in (("gt", "ground truth"), ("pred", "predictions")):
        warn_unknown_classes(inputs.unknown_classes[key], f"{what} of {len(ids)} frames")
    return inputs


def _with(table: ObjectTable, **changes: object) -> ObjectTable:
    return replace(table, **changes)


# ----------------------------------------------------------------------------------------------------------------------
# Pairs and overlaps
# ----------------------------------------------------------------------------------------------------------------------


def frame_pairs(frame_a: np.ndarray, frame_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every pair ``(i, j)`` with ``frame_a[i] == frame_b[j]``; both inputs sorted ascending.

    Pairs come out sorted by ``i`` then ``j``.
    """
    frame_a = np.asarray(frame_a, np.int64)
    frame_b = np.asarray(frame_b, np.int64)
    if len(frame_a) == 0 or len(frame_b) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    nf = int(max(frame_a.max(), frame_b.max())) + 1
    count_b = np.bincount(frame_b, minlength=nf)
    start_b = np.cumsum(count_b) - count_b
    reps = count_b[frame_a]
    total = int(reps.sum())
    ia = np.repeat(np.arange(len(frame_a), dtype=np.int64), reps)
    offset = np.repeat(np.cumsum(reps) - reps, reps)
    ib = start_b[frame_a[ia]] + (np.arange(total, dtype=np.int64) - offset)
    return ia, ib


def kitti_camera_boxes(location: np.ndarray, dimensions_hwl: np.ndarray, rotation_y: np.ndarray) -> np.ndarray:
    """KITTI camera boxes as ``(x, y, z, dx, dy, dz, heading)`` rows whose IoU is the official camera-frame IoU.

    The BEV plane is the camera x-z plane (``(x_cam, z_cam)`` -> ``(x, y)``); the length axis of a box points along
    ``(cos ry, -sin ry)`` there (the official ``rotate_iou`` corner rotation), i.e. heading ``-ry``; the vertical
    extent ``[y_cam - h, y_cam]`` is mirrored to ``z`` in ``[-y_cam, -y_cam + h]`` (EVALUATION.md §1.7).

    Shape:
        location (N, 3), dimensions_hwl (N, 3), rotation_y (N,) -> (N, 7) float64.
    """
    loc = np.asarray(location, np.float64).reshape(-1, 3)
    dims = np.asarray(dimensions_hwl, np.float64).reshape(-1, 3)
    ry = np.asarray(rotation_y, np.float64).reshape(-1)
    h, w, length = dims[:, 0], dims[:, 1], dims[:, 2]
    return np.stack([loc[:, 0], loc[:, 2], -loc[:, 1] + h / 2, length, w, h, -ry], axis=1)


def pair_overlaps(
    boxes_a: np.ndarray,
    boxes_b: np.ndarray,
    ia: np.ndarray,
    ib: np.ndarray,
    kind: Literal["bev", "3d"],
    floor: float | np.ndarray = 0.0,
) -> np.ndarray:
    """Exact rotated IoU of the pairs ``(boxes_a[ia], boxes_b[ib])``, shape (P,) float64.

    Pairs that provably have IoU below ``floor`` (a number, or one per pair) are reported as 0 without computing
    anything: the intersection of
    two rotated boxes is at most that of their axis-aligned bounds (and than either area), which bounds the IoU from
    above. The others go through :func:`detector.boxes.iou_bev` or :func:`detector.boxes.iou_3d` with
    ``aligned=True`` in float64, so every IoU >= ``floor`` is exact. Boxes with a non-positive or non-finite size
    give 0.
    """
    out = np.zeros(len(ia), np.float64)
    if len(ia) == 0:
        return out
    a, b = boxes_a[ia], boxes_b[ib]
    ok = np.isfinite(a).all(1) & np.isfinite(b).all(1) & (a[:, 3:6] > 0).all(1) & (b[:, 3:6] > 0).all(1)

    def half_extent(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c, s = np.abs(np.cos(x[:, 6])), np.abs(np.sin(x[:, 6]))
        return c * x[:, 3] / 2 + s * x[:, 4] / 2, s * x[:, 3] / 2 + c * x[:, 4] / 2

    with np.errstate(invalid="ignore"):
        ax_, ay_ = half_extent(a)
        bx_, by_ = half_extent(b)
        wx = np.minimum(a[:, 0] + ax_, b[:, 0] + bx_) - np.maximum(a[:, 0] - ax_, b[:, 0] - bx_)
        wy = np.minimum(a[:, 1] + ay_, b[:, 1] + by_) - np.maximum(a[:, 1] - ay_, b[:, 1] - by_)
        area_a, area_b = a[:, 3] * a[:, 4], b[:, 3] * b[:, 4]
        inter = np.minimum(np.clip(wx, 0, None) * np.clip(wy, 0, None), np.minimum(area_a, area_b))
        if kind == "3d":
            top = np.minimum(a[:, 2] + a[:, 5] / 2, b[:, 2] + b[:, 5] / 2)
            bottom = np.maximum(a[:, 2] - a[:, 5] / 2, b[:, 2] - b[:, 5] / 2)
            area_a, area_b = area_a * a[:, 5], area_b * b[:, 5]
            inter = np.minimum(inter * np.clip(top - bottom, 0, None), np.minimum(area_a, area_b))
        bound = inter / np.maximum(area_a + area_b - inter, 1e-12)
    ok &= (inter > 0) & (bound >= np.asarray(floor) * (1 - 1e-6) - 1e-9)
    if ok.any():
        ta = torch.from_numpy(np.ascontiguousarray(a[ok]))
        tb = torch.from_numpy(np.ascontiguousarray(b[ok]))
        fn = iou_bev if kind == "bev" else iou_3d
        out[ok] = fn(ta, tb, aligned=True).numpy()
    return out


def image_overlaps(
    bbox_a: np.ndarray, bbox_b: np.ndarray, ia: np.ndarray, ib: np.ndarray, criterion: Literal[-1, 0] = -1
) -> np.ndarray:
    """2D box overlap of the pairs, as the official ``image_box_overlap`` (EVALUATION.md §1.3, §1.7).

    ``criterion=-1``: intersection over union; ``0``: intersection over the area of the ``bbox_a`` box. Pairs
    without positive intersection width and height give 0.
    """
    a, b = bbox_a[ia], bbox_b[ib]
    iw = np.minimum(a[:, 2], b[:, 2]) - np.maximum(a[:, 0], b[:, 0])
    ih = np.minimum(a[:, 3], b[:, 3]) - np.maximum(a[:, 1], b[:, 1])
    inter = np.where((iw > 0) & (ih > 0), iw * ih, 0.0)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    if criterion == -1:
        area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
        denom = area_a + area_b - inter
    else:
        denom = area_a
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(inter > 0, inter / denom, 0.0)


# ----------------------------------------------------------------------------------------------------------------------
# Components and the greedy matcher
# ----------------------------------------------------------------------------------------------------------------------


def connected_components(pair_gt: np.ndarray, pair_pred: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Connected components of the bipartite candidate graph given by its edges.

    Returns:
        ``(gts, comp, gt_of_pair)``: the distinct ground truths (sorted), the component label of each (the smallest
        position in ``gts`` of its component) and, per pair, the position of its ground truth in ``gts``.
    """
    gts, gt_of_pair = np.unique(pair_gt, return_inverse=True)
    comp = np.arange(len(gts), dtype=np.int64)
    if len(gts) == 0:
        return gts, comp, gt_of_pair
    preds, pred_of_pair = np.unique(pair_pred, return_inverse=True)
    if len(preds) == len(pair_pred):  # no prediction is shared: every ground truth is its own component
        return gts, comp, gt_of_pair
    big = np.iinfo(np.int64).max
    while True:
        low_p = np.full(len(preds), big, np.int64)
        np.minimum.at(low_p, pred_of_pair, comp[gt_of_pair])
        new = comp.copy()
        np.minimum.at(new, gt_of_pair, low_p[pred_of_pair])
        new = new[new]  # pointer jumping: labels point at labels that may themselves have moved
        if np.array_equal(new, comp):
            return gts, comp, gt_of_pair
        comp = new


def sequential_match(
    pair_gt: np.ndarray,
    pair_pred: np.ndarray,
    available: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Greedy matching in ground-truth order, for every threshold column at once.

    Ground truths are visited by increasing index; each takes the first candidate, in the given pair order, that is
    available in that column and not taken by an earlier ground truth in the same column. This is the loop of the
    official ``compute_statistics_jit`` (EVALUATION.md §1.4) once the candidates of each ground truth are sorted by
    its preference (highest score in the threshold pass; highest overlap, valid before ignored, in the PR pass).

    Args:
        pair_gt: (P,) ground-truth index of each candidate pair, non-decreasing.
        pair_pred: (P,) prediction index of each pair; within a ground truth, pairs are in preference order.
        available: (P, T) bool, whether the pair's prediction may be used in column ``t`` (e.g. its score reaches
            the threshold); None means always (T = 1).

    Returns:
        ``(gts, chosen)``: the distinct ground truths with candidates (sorted) and, per ground truth and column, the
        index of the chosen pair, or -1.
    """
    pair_gt = np.asarray(pair_gt, np.int64)
    pair_pred = np.asarray(pair_pred, np.int64)
    n_pairs = len(pair_gt)
    if available is None:
        available = np.ones((n_pairs, 1), bool)
    n_cols = available.shape[1]
    gts, comp, gt_of_pair = connected_components(pair_gt, pair_pred)
    chosen = np.full((len(gts), n_cols), -1, np.int64)
    if n_pairs == 0:
        return gts, chosen
    # Rank of each ground truth inside its component (components hold ground truths of one frame, in index order).
    order = np.lexsort((np.arange(len(gts)), comp))
    comp_sorted = comp[order]
    first_of_comp = np.r_[0, np.flatnonzero(np.diff(comp_sorted)) + 1]
    rank_sorted = np.arange(len(gts)) - np.repeat(first_of_comp, np.diff(np.r_[first_of_comp, len(gts)]))
    rank = np.empty(len(gts), np.int64)
    rank[order] = rank_sorted
    preds, pred_local = np.unique(pair_pred, return_inverse=True)
    taken = np.zeros((len(preds), n_cols), bool)
    pair_rank = rank[gt_of_pair]
    by_rank = np.argsort(pair_rank, kind="stable")  # keeps (gt, preference) order inside each rank
    rank_bounds = np.searchsorted(pair_rank[by_rank], np.arange(int(rank.max()) + 2))
    big = np.iinfo(np.int64).max
    for k in range(int(rank.max()) + 1):
        sel = by_rank[rank_bounds[k] : rank_bounds[k + 1]]
        if len(sel) == 0:
            continue
        g_local = gt_of_pair[sel]
        starts = np.r_[0, np.flatnonzero(np.diff(g_local)) + 1]
        free = available[sel] & ~taken[pred_local[sel]]
        pos = np.where(free, np.arange(len(sel))[:, None], big)
        first = np.minimum.reduceat(pos, starts, axis=0)  # (G_k, T)
        hit = first != big
        gi, ti = np.nonzero(hit)
        pair_idx = sel[first[gi, ti]]
        chosen[g_local[starts[gi]], ti] = pair_idx
        taken[pred_local[pair_idx], ti] = True
    return gts, chosen


# ----------------------------------------------------------------------------------------------------------------------
# Exact assignment
# ----------------------------------------------------------------------------------------------------------------------


def max_weight_matching(weights: np.ndarray) -> list[tuple[int, int]]:
    """Maximum-weight bipartite matching of a small non-negative weight matrix (Hungarian algorithm, O(n^3)).

    Pairs with weight 0 are never reported as matched (they stand for "cannot match", as in the Waymo matcher,
    EVALUATION.md §2.3). Among several optimal matchings the one found depends on the algorithm's visiting order.

    Args:
        weights: (R, C) non-negative numbers (e.g. quantised IoU).

    Returns:
        ``(row, col)`` pairs of the matching.
    """
    w = np.asarray(weights, np.float64)
    r, c = w.shape
    if r == 0 or c == 0:
        return []
    n = max(r, c)
    cost = np.zeros((n + 1, n + 1))
    cost[1 : r + 1, 1 : c + 1] = -w  # minimise -weight on a square matrix (padding costs 0)
    u = np.zeros(n + 1)
    v = np.zeros(n + 1)
    p = np.zeros(n + 1, np.int64)  # p[j]: row assigned to column j (1-based, 0 = none)
    way = np.zeros(n + 1, np.int64)
    for i in range(1, n + 1):
        p[0] = i
        j0 = 0
        minv = np.full(n + 1, math.inf)
        used = np.zeros(n + 1, bool)
        while True:
            used[j0] = True
            i0 = p[j0]
            cur = cost[i0, 1:] - u[i0] - v[1:]
            free = ~used[1:]
            better = free & (cur < minv[1:])
            minv[1:][better] = cur[better]
            way[1:][better] = j0
            cand = np.where(free, minv[1:], math.inf)
            j1 = int(np.argmin(cand)) + 1
            delta = cand[j1 - 1]
            u[p[used]] += delta
            v[used] -= delta
            minv[1:][free] -= delta
            j0 = j1
            if p[j0] == 0:
                break
        while True:
            j1 = way[j0]
            p[j0] = p[j1]
            j0 = j1
            if j0 == 0:
                break
    out = []
    for j in range(1, c + 1):
        i = int(p[j])
        if 1 <= i <= r and w[i - 1, j - 1] > 0:
            out.append((i - 1, j - 1))
    return sorted(out)


# ----------------------------------------------------------------------------------------------------------------------
# One frame, for scenes
# ----------------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class FrameMatch:
    """TP/FP/FN status of one frame's boxes at one IoU threshold."""

    pred_gt: np.ndarray
    """(K,) int64 ground truth matched to each prediction, -1 for a false positive."""
    gt_pred: np.ndarray
    """(M,) int64 prediction matched to each ground truth, -1 for a false negative."""
    iou: np.ndarray
    """(K,) float64 IoU of each prediction with its matched ground truth (0 for false positives)."""

    @property
    def num_tp(self) -> int:
        """Matched predictions."""
        return int((self.pred_gt >= 0).sum())

    @property
    def num_fp(self) -> int:
        """Unmatched predictions."""
        return int((self.pred_gt < 0).sum())

    @property
    def num_fn(self) -> int:
        """Unmatched ground truths."""
        return int((self.gt_pred < 0).sum())


def match_frame(
    gt_boxes: np.ndarray,
    pred_boxes: np.ndarray,
    pred_scores: np.ndarray,
    iou_threshold: float,
    *,
    kind: Literal["bev", "3d"] = "3d",
) -> FrameMatch:
    """Score-ordered greedy matching of one frame (COCO style): each prediction, best score first, takes the free
    ground truth it overlaps most, if that IoU reaches ``iou_threshold``.

    A simple, class-agnostic view for scenes (pass one class at a time for per-class status); the metrics use the
    official matchers in :mod:`workbench.analysis.kitti_ap` and :mod:`workbench.analysis.waymo_ap`.

    Shape:
        gt_boxes (M, 7), pred_boxes (K, 7) LiDAR boxes; pred_scores (K,).
    """
    gt_boxes = np.asarray(gt_boxes, np.float64).reshape(-1, 7)
    pred_boxes = np.asarray(pred_boxes, np.float64).reshape(-1, 7)
    m, k = len(gt_boxes), len(pred_boxes)
    ip, ig = frame_pairs(np.zeros(k, np.int64), np.zeros(m, np.int64))
    ov = np.zeros((k, m))
    ov[ip, ig] = pair_overlaps(pred_boxes, gt_boxes, ip, ig, kind)
    pred_gt = np.full(k, -1, np.int64)
    gt_pred = np.full(m, -1, np.int64)
    iou = np.zeros(k)
    for p in np.argsort(-np.asarray(pred_scores, np.float64), kind="stable"):
        if m == 0:
            break
        row = np.where(gt_pred < 0, ov[p], -1.0)
        g = int(np.argmax(row))
        if row[g] >= iou_threshold and row[g] > 0:
            pred_gt[p], gt_pred[g], iou[p] = g, p, row[g]
    return FrameMatch(pred_gt, gt_pred, iou)
