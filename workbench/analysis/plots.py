"""Figures of the evaluation report: AP vs range per class, precision-recall curves, recall vs points in box.

Matplotlib (an optional heavy dependency) is imported inside the functions that draw (``matplotlib.figure.Figure``,
no pyplot, no global backend), so importing this module does not load it and the figures render headless. Each
function returns a ``Figure``; :func:`save_figure` writes it atomically as PNG.
"""

from __future__ import annotations

import io
import os
from collections.abc import Mapping
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from detector.data.io import atomic_write
from workbench.analysis.breakdown import MIN_RELIABLE_GT
from workbench.analysis.kitti_ap import MIN_OVERLAPS, KittiResult
from workbench.analysis.waymo_ap import WaymoResult

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = ["plot_ap_vs_range", "plot_pr_curves", "plot_range_comparison", "plot_recall_vs_points", "save_figure"]

_CATS = ("Car", "Pedestrian", "Cyclist")
_TITLES = {"Car": "Car (Waymo Vehicle)", "Pedestrian": "Pedestrian", "Cyclist": "Cyclist"}
_RANGES = ("0-30", "30-50", "50+")
_COLOURS = {"LEVEL_1": "#1f77b4", "LEVEL_2": "#d62728"}


def _figure(ncols: int, nrows: int = 1, width: float = 4.2, height: float = 3.4) -> tuple[Figure, np.ndarray]:
    from matplotlib.figure import Figure  # optional heavy dependency, loaded only when a figure is drawn

    fig = Figure(figsize=(width * ncols, height * nrows), layout="constrained")
    axes = np.asarray(fig.subplots(nrows, ncols, squeeze=False))
    return fig, axes


def plot_ap_vs_range(
    metrics: pd.DataFrame, published: pd.DataFrame | None = None, method: str = "POP-RCNN-V"
) -> Figure:
    """Waymo-style AP (solid) and APH (dashed) per range bucket, LEVEL_1 and LEVEL_2, one panel per class.

    Cells resting on fewer than 41 ground truths are drawn hollow. With ``published``, the paper's rows of ``method``
    (Tables II-IV) are added as grey crosses, labelled as published numbers on the Waymo Open Dataset.
    """
    fig, axes = _figure(3, height=4.2)
    x = np.arange(len(_RANGES))
    for ax, cat in zip(axes[0], _CATS, strict=True):
        for level in ("LEVEL_1", "LEVEL_2"):
            for metric, style in (("waymo_ap", "-"), ("waymo_aph", "--")):
                sel = metrics[
                    (metrics["metric"] == metric) & (metrics["category"] == cat) & (metrics["difficulty"] == level)
                ].set_index("range")
                vals = [float(sel.loc[r, "value"]) if r in sel.index else np.nan for r in _RANGES]
                low = [bool(sel.loc[r, "low_gt"]) if r in sel.index else True for r in _RANGES]
                kind = "AP" if metric == "waymo_ap" else "APH"
                ax.plot(x, vals, style, color=_COLOURS[level], label=f"ours {level} {kind}")
                for xi, v, lo in zip(x, vals, low, strict=True):
                    ax.plot([xi], [v], "o", color=_COLOURS[level], mfc="white" if lo else _COLOURS[level])
            if published is not None:
                pub = published[
                    (published["method"] == method)
                    & (published["category"] == cat)
                    & (published["difficulty"] == level)
                    & (published["metric"] == "waymo_ap")
                    & (published["range"] != "all")
                ].set_index("range")
                if not pub.empty:
                    vals = [float(pub.loc[r, "value"]) if r in pub.index else np.nan for r in _RANGES]
                    ax.plot(
                        x,
                        vals,
                        "x:",
                        color="0.45" if level == "LEVEL_1" else "0.7",
                        label=f"{method} {level} AP (published, WOD val)",
                    )
        ax.set_xticks(x, ["0-30 m", "30-50 m", "50+ m"])
        ax.set_ylim(0, 100)
        ax.set_title(_TITLES[cat])
        ax.set_ylabel("AP / APH (%)")
        ax.grid(alpha=0.3)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=3, fontsize=7)
    fig.suptitle(
        "Waymo-style AP vs range (hollow: < 41 ground truths; published numbers are a different dataset)", fontsize=9
    )
    return fig


def plot_range_comparison(tables: Mapping[str, pd.DataFrame], metric: str = "waymo_ap") -> Figure:
    """Waymo-style AP (or APH) per range bucket of several runs, one panel per class; LEVEL_1 solid, LEVEL_2 dashed.

    ``tables`` maps a run name to its :func:`workbench.analysis.breakdown.metrics_table` (or a ``metrics.csv`` read
    back). Cells resting on fewer than
    41 ground truths are drawn hollow; cells without ground truth are left out.
    """
    from matplotlib import colormaps  # optional heavy dependency, loaded only when a figure is drawn

    fig, axes = _figure(3, height=4.0)
    x = np.arange(len(_RANGES))
    colours = colormaps["tab10"].colors
    kind = "AP" if metric == "waymo_ap" else "APH"
    for ax, cat in zip(axes[0], _CATS, strict=True):
        for k, (name, table) in enumerate(tables.items()):
            for level, style in (("LEVEL_1", "-"), ("LEVEL_2", "--")):
                sel = table[
                    (table["metric"] == metric) & (table["category"] == cat) & (table["difficulty"] == level)
                ].set_index("range")
                has = [r in sel.index and int(sel.loc[r, "num_gt"]) > 0 for r in _RANGES]
                vals = [float(sel.loc[r, "value"]) if h else np.nan for r, h in zip(_RANGES, has, strict=True)]
                low = [not h or int(sel.loc[r, "num_gt"]) < MIN_RELIABLE_GT for r, h in zip(_RANGES, has, strict=True)]
                c = colours[k % len(colours)]
                ax.plot(x, vals, style, color=c, label=f"{name} {level}")
                for xi, v, lo in zip(x, vals, low, strict=True):
                    ax.plot([xi], [v], "o", color=c, mfc="white" if lo else c)
        ax.set_xticks(x, ["0-30 m", "30-50 m", "50+ m"])
        ax.set_ylim(0, 100)
        ax.set_title(_TITLES[cat])
        ax.set_ylabel(f"{kind} (%)")
        ax.grid(alpha=0.3)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=4, fontsize=7)
    fig.suptitle(f"Waymo-style {kind} vs range (hollow: < 41 ground truths)", fontsize=9)
    return fig


def plot_pr_curves(kitti: KittiResult | None, waymo: WaymoResult | None) -> Figure:
    """Precision-recall curves per class: KITTI 3D (strict IoU, 41 thresholds, interpolated) at each difficulty,
    and Waymo-style 3D at LEVEL_1/LEVEL_2 over the 101 score cutoffs (raw, before the envelope)."""
    rows = [r for r in (kitti, waymo) if r is not None]
    fig, axes = _figure(3, max(1, len(rows)))
    r = 0
    if kitti is not None:
        for ax, cat in zip(axes[r], _CATS, strict=True):
            for diff, colour in (("Easy", "#2ca02c"), ("Moderate", "#1f77b4"), ("Hard", "#d62728")):
                try:
                    c = kitti.get("3d", cat, diff, "strict")
                except KeyError:
                    continue
                n = len(c.thresholds)
                if n:  # recall at each threshold (the official recall array is max-interpolated, hence flat)
                    recall = c.tp / np.maximum(c.tp + c.fn, 1)
                    label = f"{diff} R40 {c.ap_r40:.1f} (n={c.num_gt})"
                    ax.plot(recall, c.precision[:n], ".-", ms=3, color=colour, label=label)
            ax.set_title(f"KITTI 3D {cat} (IoU {MIN_OVERLAPS['strict']['3d'][cat]:g})")
            _pr_axes(ax)
        r += 1
    if waymo is not None:
        for ax, cat in zip(axes[r], _CATS, strict=True):
            for level in ("LEVEL_1", "LEVEL_2"):
                try:
                    c = waymo.get(cat, level, "all")
                except KeyError:
                    continue
                keep = c.tp + c.fp > 0  # cutoffs with predictions, in cutoff order (recall non-increasing)
                if keep.any():
                    label = f"{level} AP {100 * c.ap:.1f} (n={c.num_gt})"
                    ax.plot(c.recall[keep], c.precision[keep], ".-", ms=2, color=_COLOURS[level], label=label)
            ax.set_title(f"Waymo-style 3D {_TITLES[cat]}")
            _pr_axes(ax)
    return fig


def _pr_axes(ax: Axes) -> None:
    ax.set_xlim(0, 1.02)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.grid(alpha=0.3)
    if ax.get_lines():
        ax.legend(fontsize=7, loc="lower left")


def plot_recall_vs_points(recall: pd.DataFrame) -> Figure:
    """Recall (every prediction, Waymo-style matching) per bin of LiDAR points in the ground-truth box."""
    fig, axes = _figure(3)
    for ax, cat in zip(axes[0], _CATS, strict=True):
        sel = recall[recall["category"] == cat]
        x = np.arange(len(sel))
        ax.bar(x, np.nan_to_num(sel["recall"].to_numpy()), color="#1f77b4")
        for xi, (n, v) in enumerate(zip(sel["num_gt"], sel["recall"], strict=True)):
            ax.text(xi, (0 if np.isnan(v) else v) + 1, f"n={n}", ha="center", fontsize=6, rotation=90)
        ax.set_xticks(x, sel["points"].tolist(), rotation=45, fontsize=7)
        ax.set_ylim(0, 110)
        ax.set_xlabel("LiDAR points in the ground-truth box")
        ax.set_ylabel("recall (%)")
        ax.set_title(_TITLES[cat])
        ax.grid(alpha=0.3, axis="y")
    return fig


def save_figure(fig: Figure, path: str | os.PathLike[str], dpi: int = 120) -> None:
    """Render ``fig`` to PNG in memory, then write it atomically."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    with atomic_write(path, "wb") as f:
        f.write(buf.getvalue())
