"""Distance-aware density confidence scoring, DADCS (paper §III-C, eq. 8-9), and the variants it is compared with.

After the regression branch predicts the refined box b of every RoI, DADCS counts the raw LiDAR points N_b inside b and
takes the box's distance s to the sensor; the density feature ``f_density = log(N_b) ∘ s`` (eq. 8) is concatenated with
the shared features before the classification MLP (eq. 9). No gradient flows through the counts (as in PDV and the
release). Choices where the paper is silent, documented here:

* ``log`` is the natural logarithm of ``N_b + count_offset`` (default 0.5, borrowed from the release's ``N + 0.5``), so
an
  empty box gives a finite value (the paper's ``log(N_b)`` is undefined at 0);
* s is the Euclidean distance of the box centre to the LiDAR origin, in metres.

Modes: ``dadcs`` (the paper); ``release`` — ``log10(N + 0.5) · ‖(x, y, z) / range extent‖`` as the public code intends
(its ``torch.dot`` line cannot run, `../shared/reference/DETECTOR.md` §2.6, §2.8); ``pdv`` — PDV's density confidence,
``[log10(N + 0.5), x / extent_x, y / extent_y, z / extent_z]``; ``none``.
"""

from __future__ import annotations

import torch
from torch import Tensor

from detector.boxes import count_points_in_boxes
from detector.config import DensityConfig

__all__ = ["box_distance", "density_features", "points_in_refined_boxes"]


def points_in_refined_boxes(
    boxes: Tensor, box_batch_index: Tensor, points: Tensor, point_batch_index: Tensor
) -> Tensor:
    """N_b: raw points inside each box, counted per frame. Shapes (R, 7), (R,), (N, 3+), (N,) -> (R,)."""
    out = torch.zeros(boxes.shape[0], dtype=torch.long, device=boxes.device)
    for b in torch.unique(box_batch_index).tolist():
        mb = box_batch_index == b
        out[mb] = count_points_in_boxes(points[point_batch_index == b, :3], boxes[mb])
    return out


def box_distance(boxes: Tensor) -> Tensor:
    """s: Euclidean distance (m) of each box centre to the sensor at the LiDAR origin. (R, 7) -> (R,)."""
    return boxes[:, 0:3].norm(dim=1)


def density_features(
    cfg: DensityConfig, boxes: Tensor, num_points: Tensor, point_cloud_range: tuple[float, ...]
) -> Tensor:
    """The (R, k) density feature of the configured mode (k = ``cfg.num_features``)."""
    r = boxes.shape[0]
    n = num_points.to(boxes.dtype)
    if cfg.mode == "none":
        return boxes.new_zeros(r, 0)
    extent = boxes.new_tensor([point_cloud_range[i + 3] - point_cloud_range[i] for i in range(3)])
    if cfg.mode == "dadcs":
        return (torch.log(n + cfg.count_offset) * box_distance(boxes))[:, None]
    log10n = torch.log10(n + 0.5)
    if cfg.mode == "release":
        return (log10n * (boxes[:, 0:3] / extent).norm(dim=1))[:, None]
    if cfg.mode == "pdv":
        return torch.cat([log10n[:, None], boxes[:, 0:3] / extent], dim=1)
    raise ValueError(f"unknown density mode {cfg.mode!r}")
