"""The matchers of the official metrics: KITTI's greedy ground-truth-order matcher and Waymo's exact assignment.

These implement the official tools and stay separate from the one greedy matcher for per-frame TP/FP/FN status
(:func:`workbench.analysis.matching.match_frame`, used by the viewers and the false-positive analysis): the metrics
must reproduce the official numbers, so they keep the official matching rules.

* :func:`sequential_match` is the greedy matcher of the official KITTI evaluation (`../shared/reference/EVALUATION.md`
  §1.4) vectorised over frames and score thresholds: ground truths are visited in file order and each takes its most
  preferred candidate that is still free (and above the threshold). Only ground truths that compete for the same
  prediction depend on each other; they are found as connected components of the candidate graph
  (:func:`connected_components`) and visited one rank at a time, all other ground truths in one step.
  :mod:`workbench.analysis.kitti_ap` uses it.
* :func:`max_weight_matching` is the exact assignment (Hungarian) used by the Waymo matcher (EVALUATION.md §2.3) on the
  small components where several ground truths compete (:mod:`workbench.analysis.waymo_ap`).

The candidate pairs come from :func:`workbench.analysis.matching.frame_pairs` and
:func:`workbench.analysis.matching.pair_overlaps`.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["connected_components", "max_weight_matching", "sequential_match"]


# ----------------------------------------------------------------------------------------------------------------------
# Components and the KITTI greedy matcher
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
# Exact assignment (Waymo)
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
