"""Tidy result tables and the paper-layout tables of the report.

:func:`metrics_table` turns a :class:`~workbench.analysis.kitti_ap.KittiResult` and a
:class:`~workbench.analysis.waymo_ap.WaymoResult` into one tidy DataFrame, one row per (metric, category, difficulty
or level, range, IoU): ``metric`` is one of :data:`METRIC_NAMES`; ``value`` is percent; ``num_gt`` is the number of
ground-truth boxes the cell rests on (valid KITTI boxes at that difficulty; Waymo boxes at that level in that range);
``low_gt`` flags cells with fewer than :data:`MIN_RELIABLE_GT` = 41 boxes, where KITTI's R40 is biased low by
construction (a perfect detector scores (n - 1) / 40, `../shared/reference/EVALUATION.md` §1.5) and every AP is noisy.
KITTI rows have range ``all`` (the official protocol has no range breakdown). :func:`write_metrics_csv` writes the
exact ``metrics.csv`` columns :data:`CSV_COLUMNS`.

The ``table_*`` functions lay our numbers out like the paper's Tables I-IV and its KITTI val table, with the published
rows of :mod:`workbench.analysis.paper` beside them, each row labelled by its source.
"""

from __future__ import annotations

import itertools
import math
import os
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from detector.data.io import atomic_write

if TYPE_CHECKING:
    from workbench.analysis.kitti_ap import KittiResult
    from workbench.analysis.waymo_ap import WaymoResult

__all__ = [
    "CSV_COLUMNS",
    "METRIC_NAMES",
    "MIN_RELIABLE_GT",
    "POINT_BINS",
    "compare_runs",
    "kitti_summary_table",
    "metrics_table",
    "recall_by_points",
    "table_i",
    "table_kitti_val",
    "table_range",
    "to_markdown",
    "unknown_classes_note",
    "waymo_summary_table",
    "write_metrics_csv",
]

METRIC_NAMES: tuple[str, ...] = (
    "kitti_3d_r40",
    "kitti_bev_r40",
    "kitti_3d_r11",
    "kitti_bev_r11",
    "waymo_ap",
    "waymo_aph",
)
CSV_COLUMNS: tuple[str, ...] = ("metric", "category", "difficulty", "range", "iou", "value", "num_gt")
MIN_RELIABLE_GT = 41
#: Lower edges of the points-in-box bins of :func:`recall_by_points` (the last bin is open).
POINT_BINS: tuple[int, ...] = (1, 6, 11, 21, 51, 101, 201, 501, 1001)

_RANGES = ("all", "0-30", "30-50", "50+")
_DIFFS = ("Easy", "Moderate", "Hard", "LEVEL_1", "LEVEL_2")
_CATS = ("Car", "Pedestrian", "Cyclist")
THIS_RUN = "this run"


def metrics_table(
    kitti: KittiResult | None = None, waymo: WaymoResult | None = None, *, include_2d: bool = False
) -> pd.DataFrame:
    """One tidy row per cell; columns :data:`CSV_COLUMNS` plus ``overlap_set`` and ``low_gt``.

    Args:
        kitti: KITTI curves; BEV/3D become ``kitti_{bev,3d}_{r40,r11}`` rows.
        waymo: Waymo-style shards; each gives a ``waymo_ap`` and a ``waymo_aph`` row.
        include_2d: also ``kitti_bbox_*`` and ``kitti_aos_*`` rows (not part of ``metrics.csv``).
    """
    rows = []
    if kitti is not None:
        for c in kitti.curves:
            if c.metric == "bbox" and not include_2d:
                continue
            values = {"r40": c.ap_r40, "r11": c.ap_r11}
            for kind, v in values.items():
                rows.append(
                    (
                        f"kitti_{c.metric}_{kind}",
                        c.category,
                        c.difficulty,
                        "all",
                        c.min_overlap,
                        v,
                        c.num_gt,
                        c.overlap_set,
                    )
                )
            if c.metric == "bbox" and c.aos is not None:
                rows.append(
                    (
                        "kitti_aos_r40",
                        c.category,
                        c.difficulty,
                        "all",
                        c.min_overlap,
                        c.aos_r40,
                        c.num_gt,
                        c.overlap_set,
                    )
                )
                rows.append(
                    (
                        "kitti_aos_r11",
                        c.category,
                        c.difficulty,
                        "all",
                        c.min_overlap,
                        c.aos_r11,
                        c.num_gt,
                        c.overlap_set,
                    )
                )
    if waymo is not None:
        for w in waymo.curves:
            rows.append(("waymo_ap", w.category, w.level, w.range, w.iou_threshold, 100 * w.ap, w.num_gt, "waymo"))
            rows.append(("waymo_aph", w.category, w.level, w.range, w.iou_threshold, 100 * w.aph, w.num_gt, "waymo"))
    df = pd.DataFrame(rows, columns=[*CSV_COLUMNS, "overlap_set"])
    df["num_gt"] = df["num_gt"].astype(np.int64)
    df["low_gt"] = df["num_gt"] < MIN_RELIABLE_GT
    metric_order = (*METRIC_NAMES, "kitti_bbox_r40", "kitti_bbox_r11", "kitti_aos_r40", "kitti_aos_r11")
    ranks = {
        "_m": df["metric"].map({m: i for i, m in enumerate(metric_order)}),
        "_c": df["category"].map({c: i for i, c in enumerate(_CATS)}).fillna(len(_CATS)),
        "_d": df["difficulty"].map({d: i for i, d in enumerate(_DIFFS)}),
        "_r": df["range"].map({r: i for i, r in enumerate(_RANGES)}),
        "_i": -df["iou"],
    }
    df = df.assign(**ranks).sort_values(list(ranks), kind="stable").drop(columns=list(ranks))
    return df.reset_index(drop=True)


def write_metrics_csv(table: pd.DataFrame, path: str | os.PathLike[str]) -> None:
    """Write the exact ``metrics.csv`` columns (only :data:`METRIC_NAMES` rows), atomically; values to 4 decimals."""
    out = table[table["metric"].isin(METRIC_NAMES)][list(CSV_COLUMNS)].copy()
    out["value"] = out["value"].round(4)
    with atomic_write(path, "w") as f:
        out.to_csv(f, index=False, lineterminator="\n")


def recall_by_points(waymo: WaymoResult, bins: tuple[int, ...] = POINT_BINS) -> pd.DataFrame:
    """Recall of ground truth binned by LiDAR points in the box, per category (every prediction, range ``all``).

    A ground truth counts as recalled when the Waymo-style matcher (3D IoU 0.7/0.5/0.5, all predictions, i.e. score
    cutoff 0) assigns it a prediction. Columns: ``category``, ``points`` (bin label), ``low``, ``num_gt``, ``recall``
    (percent, NaN for an empty bin).
    """
    edges = [*bins, math.inf]
    rows = []
    for cat in _CATS:
        mask = waymo.gt_category == cat
        pts, hit = waymo.gt_num_points[mask], waymo.gt_matched[mask]
        for lo, hi in itertools.pairwise(edges):
            sel = (pts >= lo) & (pts < hi)
            n = int(sel.sum())
            label = f"{lo}+" if math.isinf(hi) else (f"{lo}" if hi - lo == 1 else f"{lo}-{int(hi) - 1}")
            rows.append((cat, label, lo, n, 100.0 * hit[sel].mean() if n else math.nan))
    return pd.DataFrame(rows, columns=["category", "points", "low", "num_gt", "recall"])


# ----------------------------------------------------------------------------------------------------------------------
# Paper layouts
# ----------------------------------------------------------------------------------------------------------------------


def _lookup(table: pd.DataFrame, **key: object) -> pd.Series | None:
    sel = np.ones(len(table), bool)
    for k, v in key.items():
        sel &= (table[k] == v).to_numpy()
    hit = table[sel]
    return None if hit.empty else hit.iloc[0]


def _fmt(row: pd.Series | None) -> str:
    if row is None or row["value"] is None or (isinstance(row["value"], float) and math.isnan(row["value"])):
        return "-"
    if "num_gt" in row and row["num_gt"] == 0:
        return "n/a"  # no ground truth: the official tools report 0, which says nothing
    mark = "†" if bool(row.get("low_gt", False)) else ""
    return f"{row['value']:.2f}{mark}"


def table_i(ours: pd.DataFrame, published: pd.DataFrame, *, label: str = THIS_RUN) -> pd.DataFrame:
    """The layout of the paper's Table I (Waymo by object type): mAP and mAPH per category and level."""
    short = {"Car": "Veh.", "Pedestrian": "Ped.", "Cyclist": "Cyc."}
    cols = [f"{short[c]} {lv} {k}" for c in _CATS for lv in ("L1", "L2") for k in ("mAP", "mAPH")]

    def cells(df: pd.DataFrame, **extra: object) -> list[str]:
        out = []
        for c in _CATS:
            for lv in ("LEVEL_1", "LEVEL_2"):
                for m in ("waymo_ap", "waymo_aph"):
                    out.append(_fmt(_lookup(df, metric=m, category=c, difficulty=lv, range="all", **extra)))
        return out

    rows = [[label, "ours", *cells(ours)]]
    pub = published[published["table"] == "I"]
    for method in dict.fromkeys(pub["method"]):
        rows.append(["published (WOD val)", method, *cells(pub, method=method)])
    return pd.DataFrame(rows, columns=["source", "method", *cols])


def table_range(ours: pd.DataFrame, published: pd.DataFrame, category: str, *, label: str = THIS_RUN) -> pd.DataFrame:
    """The layout of the paper's Tables II-IV (one category by range): ``mAP/mAPH`` per level and range bucket."""
    table_no = {"Car": "II", "Pedestrian": "III", "Cyclist": "IV"}[category]
    cols = [f"{lv} {r}" for lv in ("L1", "L2") for r in ("0-30m", "30-50m", "50m-inf")]

    def cells(df: pd.DataFrame, **extra: object) -> list[str]:
        out = []
        for lv in ("LEVEL_1", "LEVEL_2"):
            for r in ("0-30", "30-50", "50+"):
                ap = _fmt(_lookup(df, metric="waymo_ap", category=category, difficulty=lv, range=r, **extra))
                aph = _fmt(_lookup(df, metric="waymo_aph", category=category, difficulty=lv, range=r, **extra))
                out.append("n/a" if ap == aph == "n/a" else f"{ap}/{aph}")
        return out

    rows = [[label, "ours", *cells(ours)]]
    pub = published[(published["table"] == table_no)]
    for method in dict.fromkeys(pub["method"]):
        rows.append(["published (WOD val)", method, *cells(pub, method=method)])
    return pd.DataFrame(rows, columns=["source", "method", *cols])


def table_kitti_val(ours: pd.DataFrame, published: pd.DataFrame, *, label: str = THIS_RUN) -> pd.DataFrame:
    """The layout of the paper's KITTI val table: 3D AP R40 (IoU 0.7 Car, 0.5 Cyclist), Easy/Moderate/Hard."""
    cols = [f"{c} {d}" for c in ("Car", "Cyclist") for d in ("Easy", "Mod.", "Hard")]

    def cells(df: pd.DataFrame, strict: bool, **extra: object) -> list[str]:
        out = []
        for c in ("Car", "Cyclist"):
            for d in ("Easy", "Moderate", "Hard"):
                key = {"overlap_set": "strict"} if strict else {}
                out.append(_fmt(_lookup(df, metric="kitti_3d_r40", category=c, difficulty=d, **key, **extra)))
        return out

    rows = [[label, "ours", *cells(ours, True)]]
    pub = published[published["table"] == "V"]
    for group, method in dict.fromkeys(zip(pub["group"], pub["method"], strict=True)):
        rows.append([f"published (KITTI val; {group})", method, *cells(pub, False, method=method, group=group)])
    return pd.DataFrame(rows, columns=["source", "method", *cols])


def kitti_summary_table(ours: pd.DataFrame) -> pd.DataFrame:
    """All our KITTI rows: one row per (metric, IoU set), columns category x difficulty."""
    k = ours[ours["metric"].str.startswith("kitti_")]
    rows = []
    for (metric, oset), grp in k.groupby(["metric", "overlap_set"], sort=False):
        row = [metric, oset]
        for c in _CATS:
            for d in ("Easy", "Moderate", "Hard"):
                r = _lookup(grp, category=c, difficulty=d)
                row.append(_fmt(r) + (f" @{r['iou']:g}" if r is not None and d == "Easy" else ""))
        rows.append(row)
    cols = ["metric", "IoU set", *[f"{c} {d}" for c in _CATS for d in ("Easy", "Mod.", "Hard")]]
    return pd.DataFrame(rows, columns=cols)


def waymo_summary_table(ours: pd.DataFrame) -> pd.DataFrame:
    """All our Waymo-style rows: one row per (category, level), columns ``AP/APH (num_gt)`` per range."""
    w = ours[ours["metric"].isin(("waymo_ap", "waymo_aph"))]
    rows = []
    for c in _CATS:
        for lv in ("LEVEL_1", "LEVEL_2"):
            row = [c, lv]
            for r in _RANGES:
                ap = _lookup(w, metric="waymo_ap", category=c, difficulty=lv, range=r)
                aph = _lookup(w, metric="waymo_aph", category=c, difficulty=lv, range=r)
                n = "" if ap is None else f" (n={int(ap['num_gt'])})"
                cell = "n/a" if _fmt(ap) == _fmt(aph) == "n/a" else f"{_fmt(ap)}/{_fmt(aph)}"
                row.append(f"{cell}{n}")
            rows.append(row)
    return pd.DataFrame(rows, columns=["category", "level", *[f"{r}" for r in _RANGES]])


def compare_runs(tables: Mapping[str, pd.DataFrame], *, ranges: Sequence[str] = _RANGES) -> pd.DataFrame:
    """Waymo-style AP and APH of two runs side by side, with the difference first − second, per cell.

    Args:
        tables: ``{name: metrics_table}`` of exactly two runs evaluated on the same frames (e.g. POP-RCNN-V and the
            Voxel-RCNN baseline); the difference is the first minus the second, whatever its sign.
        ranges: range buckets to list (default ``all``, ``0-30``, ``30-50``, ``50+``).

    Returns:
        One row per (category, level, range) with columns ``AP <a>``, ``AP <b>``, ``AP <a> − <b>``, the same for APH,
        ``num_gt`` and ``low_gt``; a cell without ground truth is NaN.
    """
    if len(tables) != 2:
        raise ValueError(f"compare_runs takes exactly two runs, got {len(tables)}")
    (a, ta), (b, tb) = tables.items()
    rows = []
    for c in _CATS:
        for lv in ("LEVEL_1", "LEVEL_2"):
            for r in ranges:
                row: dict[str, object] = {"category": c, "level": lv, "range": r}
                n_gt = None
                for kind, metric in (("AP", "waymo_ap"), ("APH", "waymo_aph")):
                    va, vb = (_lookup(t, metric=metric, category=c, difficulty=lv, range=r) for t in (ta, tb))
                    if va is not None and vb is not None and int(va["num_gt"]) != int(vb["num_gt"]):
                        raise ValueError(f"{c} {lv} {r}: the two runs were evaluated on different ground truth")
                    ref = va if va is not None else vb
                    n_gt = int(ref["num_gt"]) if ref is not None else 0
                    xa = float(va["value"]) if va is not None and n_gt else float("nan")
                    xb = float(vb["value"]) if vb is not None and n_gt else float("nan")
                    row.update({f"{kind} {a}": xa, f"{kind} {b}": xb, f"{kind} {a} − {b}": xa - xb})
                row["num_gt"] = n_gt
                row["low_gt"] = bool(n_gt is not None and n_gt < MIN_RELIABLE_GT)
                rows.append(row)
    return pd.DataFrame(rows)


def unknown_classes_note(unknown: Mapping[str, Mapping[str, int]]) -> str:
    """One Markdown line naming the label classes KITTI does not know, which the metrics ignored like DontCare.

    Args:
        unknown: ``{"gt": {name: count}, "pred": {name: count}}`` as in
            :attr:`workbench.analysis.matching.EvalInputs.unknown_classes` (or ``KittiResult.unknown_classes``).

    Returns:
        ``""`` when there are none, else e.g. ``"**Ignored classes** (not KITTI classes; names are case-sensitive):
        ground truth 'car' x3; predictions 'Vehicle' x12."``
    """
    parts = []
    for key, what in (("gt", "ground truth"), ("pred", "predictions")):
        counts = unknown.get(key, {})
        if counts:
            parts.append(f"{what} " + ", ".join(f"{name!r} x{n}" for name, n in sorted(counts.items())))
    if not parts:
        return ""
    return "**Ignored classes** (not KITTI classes; names are case-sensitive): " + "; ".join(parts) + "."


def to_markdown(df: pd.DataFrame) -> str:
    """A GitHub-flavoured Markdown table (no dependency on ``tabulate``)."""

    def cell(v: object) -> str:
        if isinstance(v, float):
            return "-" if math.isnan(v) else f"{v:.2f}"
        return str(v).replace("|", "\\|")

    header = "| " + " | ".join(str(c) for c in df.columns) + " |"
    sep = "|" + "|".join("---" for _ in df.columns) + "|"
    body = ["| " + " | ".join(cell(v) for v in row) + " |" for row in df.itertuples(index=False)]
    return "\n".join([header, sep, *body])
