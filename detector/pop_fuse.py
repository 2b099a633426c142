"""POP-Fuse: a generalised FPN over the grid levels (paper §III-B2, eq. 5-7; `../shared/reference/DETECTOR.md`
§2.4-2.5).

Feature nodes form D columns × L levels (level 0 = finest). Columns alternate direction, as the release's GiraffeNeck
does: even columns are processed top-down (level L-1 → 0), odd columns bottom-up. Inputs of node (d, l):

* column 0: the pooled input of level l and of levels l ± 1, plus the node processed just before it in the column;
* column d ≥ 1: **shortcuts** from the same level in columns d − 1, d − 2, d − 4, … (``log2n``) or every earlier column
  (``dense``); **cross-scale** edges from column d − 1 at levels l ± 1; one **in-column** edge from the node processed
  just before it (none for a column's first node);
* one output node per level, fed by (D − 1, l), maps C_i → C_o.

Each node concatenates its inputs on channels, then Linear(in → C, no bias) + BN + ReLU + Dropout + Linear(C → C)
(the release's ``Fnode``; a Linear on (R·G, C) rows is its kernel-1 Conv1d). Inputs from another level live on that
level's grid points and are resampled to this level's points by **point-wise 3NN interpolation per RoI** (the paper's
choice for both up- and downsampling; in metric RoI-frame coordinates by default, or box-normalised ones), or used as
they are when all levels share one grid (``resample="same_grid"``, the release). The outputs are flattened and
concatenated (eq. 7). With L = 3, D = 14, 32-channel inputs this has 16.20 M parameters, with L = 4 22.48 M
(DETECTOR.md §2.4).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from detector.config import PopFuseConfig
from detector.ops.interpolate import interpolation_matrix, interpolation_weights, three_nn
from detector.stages import FusedFeatures, GridPyramid

__all__ = ["Fnode", "FuseGraph", "PopFuse", "build_graph"]

NodeRef = tuple[str, int, int]  # ("in", 0, level) or ("node", column, level)


@dataclass(frozen=True)
class FuseGraph:
    """Processing order and input edges of every internal node."""

    order: tuple[tuple[int, int], ...]
    """(column, level) of each internal node, in processing order."""
    inputs: dict[tuple[int, int], tuple[NodeRef, ...]]
    """Input references of each internal node, in concatenation order."""
    num_levels: int
    depth: int

    def edge_counts(self) -> dict[str, int]:
        """Edge statistics: shortcut edges by column gap, cross-scale, in-column and from-input edges."""
        counts: dict[str, int] = {"cross_scale": 0, "in_column": 0, "from_inputs": 0}
        for (d, lv), refs in self.inputs.items():
            for kind, c, l2 in refs:
                if kind == "in":
                    counts["from_inputs"] += 1
                elif c == d:
                    counts["in_column"] += 1
                elif l2 == lv:
                    counts[f"shortcut_d-{d - c}"] = counts.get(f"shortcut_d-{d - c}", 0) + 1
                else:
                    counts["cross_scale"] += 1
        return counts


def build_graph(num_levels: int, depth: int, shortcuts: str = "log2n") -> FuseGraph:
    """The node graph described in the module docstring."""
    order: list[tuple[int, int]] = []
    inputs: dict[tuple[int, int], tuple[NodeRef, ...]] = {}
    big = num_levels - 1
    for d in range(depth):
        levels = range(big, -1, -1) if d % 2 == 0 else range(num_levels)
        prev: int | None = None
        for lv in levels:
            refs: list[NodeRef] = []
            if d == 0:
                refs.append(("in", 0, lv))
                refs += [("in", 0, l2) for l2 in (lv - 1, lv + 1) if 0 <= l2 < num_levels]
            else:
                if shortcuts == "log2n":
                    gaps, g = [], 1
                    while d - g >= 0:
                        gaps.append(g)
                        g *= 2
                    refs += [("node", d - g, lv) for g in gaps]
                else:
                    refs += [("node", c, lv) for c in range(d - 1, -1, -1)]
                refs += [("node", d - 1, l2) for l2 in (lv - 1, lv + 1) if 0 <= l2 < num_levels]
            if prev is not None:
                refs.append(("node", d, prev))
            inputs[(d, lv)] = tuple(refs)
            order.append((d, lv))
            prev = lv
    return FuseGraph(tuple(order), inputs, num_levels, depth)


class Fnode(nn.Module):
    """Concat → Linear (no bias) → BN → ReLU → Dropout → Linear (bias)."""

    def __init__(self, in_channels: int, channels: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.fc1 = nn.Linear(in_channels, channels, bias=False)
        self.bn = nn.BatchNorm1d(channels)
        self.drop = nn.Dropout(dropout)
        self.fc2 = nn.Linear(channels, channels)
        nn.init.kaiming_normal_(self.fc1.weight)
        nn.init.kaiming_normal_(self.fc2.weight)
        nn.init.zeros_(self.fc2.bias)

    def forward(self, x: Tensor) -> Tensor:
        """(R, G, C_in) -> (R, G, C)."""
        r, g, c = x.shape
        y = self.fc1(x.reshape(r * g, c))
        y = self.fc2(self.drop(torch.relu(self.bn(y))))
        return y.reshape(r, g, -1)


class PopFuse(nn.Module):
    """POP-Fuse over the levels of a :class:`GridPyramid`.

    Args:
        cfg: fusion config.
        in_channels: pooled width of each level.
    """

    def __init__(self, cfg: PopFuseConfig, in_channels: list[int]) -> None:
        super().__init__()
        self.cfg = cfg
        self.graph = build_graph(len(in_channels), cfg.depth, cfg.shortcuts)
        ci = cfg.internal_channels
        self.nodes = nn.ModuleDict()
        for d, lv in self.graph.order:
            width = sum(in_channels[l2] if kind == "in" else ci for kind, _, l2 in self.graph.inputs[(d, lv)])
            self.nodes[f"{d}_{lv}"] = Fnode(width, ci, cfg.dropout)
        self.outputs = nn.ModuleList(Fnode(ci, cfg.out_channels, cfg.dropout) for _ in in_channels)
        self.out_channels = cfg.out_channels

    def _resamplers(self, pyramid: GridPyramid) -> dict[tuple[int, int], Tensor]:
        """(R, G_dst, G_src) 3NN interpolation matrices between adjacent levels, per RoI (no gradient)."""
        mats: dict[tuple[int, int], Tensor] = {}
        levels = pyramid.levels
        if self.cfg.resample == "same_grid":
            return mats
        for dst in range(len(levels)):
            for src in (dst - 1, dst + 1):
                if not 0 <= src < len(levels):
                    continue
                p_dst, p_src = levels[dst].local_points, levels[src].local_points
                if self.cfg.knn_space == "normalised":
                    size = pyramid.rois[:, None, 3:6].clamp_min(1e-6)
                    p_dst, p_src = p_dst / size, p_src / size
                with torch.no_grad():
                    dist, idx = three_nn(p_dst.detach(), p_src.detach())
                    w = interpolation_weights(dist)
                    mats[(dst, src)] = interpolation_matrix(idx, w, p_src.shape[1])
        return mats

    def forward(self, pyramid: GridPyramid, keep_nodes: bool = False) -> FusedFeatures:
        """Fuse the pooled levels; ``keep_nodes`` also returns every internal node's features."""
        mats = self._resamplers(pyramid)
        feats: dict[NodeRef, Tensor] = {("in", 0, i): lv.features for i, lv in enumerate(pyramid.levels)}

        def fetch(ref: NodeRef, level: int) -> Tensor:
            x = feats[ref]
            src = ref[2]
            if src == level or self.cfg.resample == "same_grid":
                return x
            return torch.bmm(mats[(level, src)].to(x.dtype), x)

        for d, lv in self.graph.order:
            x = torch.cat([fetch(ref, lv) for ref in self.graph.inputs[(d, lv)]], dim=-1)
            feats[("node", d, lv)] = self.nodes[f"{d}_{lv}"](x)
        last = self.cfg.depth - 1
        outs = tuple(head(feats[("node", last, lv)]) for lv, head in enumerate(self.outputs))
        flat = torch.cat([o.reshape(o.shape[0], o.shape[1] * o.shape[2]) for o in outs], dim=1)
        nodes = {(k[1], k[2]): v for k, v in feats.items() if k[0] == "node"} if keep_nodes else {}
        return FusedFeatures(outs, flat, nodes)
