"""TIDE's oracle for 3D boxes: the AP gained by fixing each error type (ΔAP), per class and range bucket.

Runs on the attribution of :mod:`workbench.analysis.false_positives` (:class:`FrameErrors`; definitions in
`../shared/reference/EVALUATION.md` §3.1, adapted to LiDAR boxes as issue 7 asks):

* **Oracle** (:func:`delta_ap`): fixing a type alone — Loc/Cls: the highest-scoring error on each unmatched GT becomes a
  TP (a Cls error takes the GT's class), the other errors of that type are removed; Dupe/Bkg/Both: those detections
  are removed; Miss: those GT leave the positive count. ``ΔAP = max(AP_fixed - AP, 0)``; ``All`` fixes every type at
  once (AP 100 wherever a class has GT or detections).
* **AP** (:func:`average_precision`): :func:`workbench.analysis.waymo_ap.mean_average_precision` (the Waymo metrics'
  trapezoid AP over the precision envelope, EVALUATION.md §2.5) on the per-detection PR points of one class, ties in
  score merged, × 100. Unlike KITTI R40 it reaches 100 on a perfect tiny case, which keeps the oracle's numbers
  readable on small splits. A cell without GT scores 100 without detections and 0 with some.
* **Range buckets** 0-30 / 30-50 / 50+ m (:data:`RANGES`; the distances of :class:`FrameErrors`): a GT by its own
  centre; a detection by the centre of the GT its status refers to (TP, Loc, Cls, Dupe), otherwise by its own centre —
  so a fixed error stays in its GT's bucket.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from workbench.analysis.false_positives import ERROR_TYPES, STATUSES, ErrorConfig, FrameErrors
from workbench.analysis.waymo_ap import mean_average_precision

__all__ = ["FIX_TYPES", "RANGES", "average_precision", "delta_ap"]

#: Types the oracle can fix (``All`` fixes every one at once).
FIX_TYPES: tuple[str, ...] = (*ERROR_TYPES, "Miss", "All")
#: Range cells of :func:`delta_ap`: every range, then the buckets (metres).
RANGES: tuple[str, ...] = ("all", "0-30", "30-50", "50+")
_TP, _LOC, _CLS, _DUPE = (STATUSES.index(s) for s in ("TP", "Loc", "Cls", "Dupe"))
_DEFAULT_CONFIG = ErrorConfig()  # frozen: one shared default


def average_precision(scores: np.ndarray, is_tp: np.ndarray, num_gt: int) -> float:
    """AP (percent) of one class from per-detection TP flags (see the module docstring for the definition).

    PR points are taken after each distinct score (descending); the area is
    :func:`workbench.analysis.waymo_ap.mean_average_precision`. ``num_gt == 0``: 100 without detections, else 0.
    """
    s = np.asarray(scores, np.float64).reshape(-1)
    t = np.asarray(is_tp, bool).reshape(-1)
    if num_gt <= 0:
        return 100.0 if len(s) == 0 else 0.0
    if len(s) == 0:
        return 0.0
    order = np.argsort(-s, kind="stable")
    s, t = s[order], t[order]
    ctp = np.cumsum(t)
    cfp = np.cumsum(~t)
    last = np.r_[s[1:] != s[:-1], True]  # last detection of each distinct score
    prec = ctp[last] / (ctp[last] + cfp[last])
    rec = ctp[last] / num_gt
    return 100.0 * mean_average_precision(prec, rec)


@dataclass(frozen=True, eq=False)
class _Flat:
    """All frames' detections and GT concatenated, with global GT ids."""

    cls: np.ndarray
    score: np.ndarray
    status: np.ndarray
    gt: np.ndarray
    """global GT id of error_gt (-1 none)."""
    bucket: np.ndarray
    gt_cls: np.ndarray
    gt_bucket: np.ndarray
    gt_evaluated: np.ndarray
    gt_matched: np.ndarray
    gt_miss: np.ndarray


def _flatten(frames: Sequence[FrameErrors], config: ErrorConfig) -> _Flat:
    def cat(xs: list[np.ndarray], dtype: type) -> np.ndarray:
        return np.concatenate(xs).astype(dtype) if xs else np.zeros(0, dtype)

    def bucket(d: np.ndarray) -> np.ndarray:
        return np.where(d < 30.0, 0, np.where(d < 50.0, 1, 2))

    offs = np.cumsum([0] + [len(f.gt_boxes) for f in frames])
    gt_id = [np.where(f.error_gt >= 0, f.error_gt + o, -1) for f, o in zip(frames, offs[:-1], strict=True)]
    gt_bucket = cat([bucket(f.gt_distance) for f in frames], np.int64)
    g = cat(gt_id, np.int64)
    own = cat([bucket(f.pred_distance) for f in frames], np.int64)
    status = cat([f.status for f in frames], np.int64)
    refers = (g >= 0) & np.isin(status, (_TP, _LOC, _CLS, _DUPE))
    gt_status = cat([f.gt_status for f in frames], np.int64)
    return _Flat(
        cls=cat([f.pred_names for f in frames], object),
        score=cat([f.pred_scores for f in frames], np.float64),
        status=status,
        gt=g,
        bucket=np.where(refers, gt_bucket[np.maximum(g, 0)] if len(gt_bucket) else own, own),
        gt_cls=cat([f.gt_names for f in frames], object),
        gt_bucket=gt_bucket,
        gt_evaluated=gt_status != -3,
        gt_matched=gt_status >= 0,
        gt_miss=gt_status == -1,
    )


def _fixed(flat: _Flat, fix: set[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Apply the oracle for the types in ``fix``: (class, score, is_tp, bucket) of the kept detections, GT kept mask."""
    cls = flat.cls.copy()
    keep = np.ones(len(cls), bool)
    tp = flat.status == _TP
    codes = {name: i + 1 for i, name in enumerate(ERROR_TYPES)}
    for name in ("Dupe", "Bkg", "Both"):
        if name in fix:
            keep &= flat.status != codes[name]
    fixable = np.zeros(len(cls), bool)
    for name in ("Loc", "Cls"):
        if name in fix:
            fixable |= flat.status == codes[name]
    if fixable.any():
        keep &= ~fixable
        used = flat.gt_matched.copy()
        for p in np.flatnonzero(fixable)[np.argsort(-flat.score[fixable], kind="stable")]:
            g = flat.gt[p]
            if g >= 0 and not used[g]:
                used[g] = True
                keep[p], tp[p] = True, True
                if flat.status[p] == _CLS:
                    cls[p] = flat.gt_cls[g]
    gt_keep = flat.gt_evaluated.copy()
    if "Miss" in fix:
        gt_keep &= ~flat.gt_miss
    return cls[keep], flat.score[keep], tp[keep], flat.bucket[keep], gt_keep


def delta_ap(frames: Sequence[FrameErrors], config: ErrorConfig = _DEFAULT_CONFIG) -> pd.DataFrame:
    """ΔAP per error type × class × range bucket (TIDE's oracle, each type fixed alone; ``All`` fixes all at once).

    Returns a tidy table: ``category`` (a class, or ``mean`` over the classes with GT in that range), ``range``
    (``all`` or a bucket), ``error_type`` (:data:`FIX_TYPES`), ``ap``, ``ap_fixed``, ``delta_ap``
    (``max(ap_fixed - ap, 0)``), ``num_gt``, ``num_det`` (detections in the cell before fixing), ``num_errors``
    (detections of that type in the cell — a Cls error counts for its predicted class and its GT's class, since the
    fix moves it — or Miss GT; ``All``: every non-TP detection plus the Miss GT).
    """
    flat = _flatten(frames, config)
    fixes = {t: ({*ERROR_TYPES, "Miss"} if t == "All" else {t}) for t in FIX_TYPES}
    variants = {"": _fixed(flat, set())} | {t: _fixed(flat, f) for t, f in fixes.items()}
    codes = {name: i + 1 for i, name in enumerate(ERROR_TYPES)}
    det_gt_cls = np.where(flat.gt >= 0, flat.gt_cls[np.maximum(flat.gt, 0)] if len(flat.gt_cls) else "", "")
    rows = []
    for r, rname in enumerate(RANGES):
        per_type: dict[str, list[tuple[float, float]]] = {t: [] for t in FIX_TYPES}
        for c in config.classes:

            def cell(v: tuple, c: str = c, r: int = r) -> tuple[float, int]:
                cls, score, tp, bucket, gt_keep = v
                sel = (cls == c) & ((bucket == r - 1) if r else True)
                gsel = gt_keep & (flat.gt_cls == c) & ((flat.gt_bucket == r - 1) if r else True)
                n = int(gsel.sum())
                return average_precision(score[sel], tp[sel], n), n

            base, n_gt = cell(variants[""])
            in_cell = (flat.cls == c) & ((flat.bucket == r - 1) if r else True)
            n_det = int(in_cell.sum())
            g_cell = flat.gt_evaluated & (flat.gt_cls == c) & ((flat.gt_bucket == r - 1) if r else True)
            for t in FIX_TYPES:
                fixed, _ = cell(variants[t])
                if t == "Miss":
                    n_err = int((g_cell & flat.gt_miss).sum())
                elif t == "All":
                    n_err = int((in_cell & (flat.status != _TP)).sum() + (g_cell & flat.gt_miss).sum())
                elif t == "Cls":  # a Cls error counts for its own class and for the class of its GT
                    into = (det_gt_cls == c) & ((flat.bucket == r - 1) if r else True)
                    n_err = int(((in_cell | into) & (flat.status == _CLS)).sum())
                else:
                    n_err = int((in_cell & (flat.status == codes[t])).sum())
                rows.append((c, rname, t, base, fixed, max(fixed - base, 0.0), n_gt, n_det, n_err))
                if n_gt > 0:
                    per_type[t].append((base, fixed))
        for t in FIX_TYPES:
            if per_type[t]:
                b = float(np.mean([x[0] for x in per_type[t]]))
                f = float(np.mean([x[1] for x in per_type[t]]))
                mine = [row for row in rows if row[1] == rname and row[2] == t and row[0] != "mean"]
                n_gt, n_det, n_err = (int(sum(row[i] for row in mine)) for i in (6, 7, 8))
                rows.append(("mean", rname, t, b, f, max(f - b, 0.0), n_gt, n_det, n_err))
    columns = ["category", "range", "error_type", "ap", "ap_fixed", "delta_ap", "num_gt", "num_det", "num_errors"]
    return pd.DataFrame(rows, columns=columns)
