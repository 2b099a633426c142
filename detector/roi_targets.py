"""Refinement supervision: RoI sampling, its targets and the refinement losses (paper §III-D, eq. 11).

Follows OpenPCDet (`../shared/reference/DETECTOR.md` §1.9, §1.12), as Voxel-RCNN and the POP-RCNN release do:

* :func:`sample_rois` — ``ProposalTargetLayer``: rotated 3D IoU between RoIs and GTs of the same class; 64 foreground
  RoIs (IoU >= 0.55) drawn without replacement, the rest background, 80 % hard (0.1 <= IoU < 0.55) and 20 % easy,
  drawn with replacement; soft classification labels from the IoU; regression targets in the canonical RoI frame
  (:func:`canonical_targets`) with the heading flipped into (-pi/2, pi/2].
* :func:`rcnn_losses` — L_RCNN: binary cross-entropy against the IoU-based soft labels, smooth-L1 (β 1/9) on the
  canonical residuals of regressed RoIs ÷ #foreground (only RoIs above the IoU threshold τ are regressed, as in the
  paper), and the corner loss (smooth-L1 β 1 on the corner distances to the GT or the π-flipped GT, whichever is
  closer), each weight 1.0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from detector.boxes import ResidualCoder, corners, iou_3d, rotate_points_z
from detector.config import RoiHeadConfig
from detector.losses import smooth_l1
from detector.roi_head import decode_roi_boxes

__all__ = ["RoiTargets", "canonical_targets", "corner_loss", "rcnn_losses", "sample_rois"]


@dataclass(frozen=True)
class RoiTargets:
    """Sampled RoIs of one frame and their targets."""

    rois: Tensor
    """(S, 7) sampled RoIs."""
    roi_labels: Tensor
    """(S,) int64 class of each RoI (from the RPN)."""
    gt_boxes: Tensor
    """(S, 7) matched GT in the LiDAR frame (zeros where no GT)."""
    iou: Tensor
    """(S,) 3D IoU with the matched GT."""
    cls_labels: Tensor
    """(S,) soft classification label in [0, 1]."""
    reg_mask: Tensor
    """(S,) bool: regressed (IoU > reg_fg_thresh)."""
    reg_targets: Tensor
    """(S, 7) residuals of the GT in the canonical RoI frame."""


def canonical_targets(gt: Tensor, rois: Tensor) -> Tensor:
    """GT boxes in the canonical frame of their RoIs, heading flipped into (-pi/2, pi/2], encoded (DETECTOR.md §1.9)."""
    local = gt.clone()
    local[:, 0:3] = gt[:, 0:3] - rois[:, 0:3]
    ry_roi = rois[:, 6] % (2 * math.pi)
    local[:, 0:3] = rotate_points_z(local[:, None, 0:3], -ry_roi)[:, 0]
    heading = (gt[:, 6] - ry_roi) % (2 * math.pi)
    flip = (heading > math.pi / 2) & (heading < 3 * math.pi / 2)
    heading = torch.where(flip, (heading + math.pi) % (2 * math.pi), heading)
    heading = torch.where(heading > math.pi, heading - 2 * math.pi, heading)
    local[:, 6] = heading.clamp(-math.pi / 2, math.pi / 2)
    canon = rois.clone()
    canon[:, [0, 1, 2, 6]] = 0
    return ResidualCoder.encode(local, canon)


def sample_rois(
    rois: Tensor,
    roi_labels: Tensor,
    gt_boxes: Tensor,
    gt_labels: Tensor,
    cfg: RoiHeadConfig,
    generator: torch.Generator | None = None,
) -> RoiTargets:
    """Sample ``cfg.rois_per_image`` RoIs of one frame and compute their targets (see the module docstring)."""
    device = rois.device
    n = cfg.rois_per_image
    max_ov = rois.new_zeros(rois.shape[0])
    assign = torch.zeros(rois.shape[0], dtype=torch.long, device=device)
    if gt_boxes.shape[0] and rois.shape[0]:
        ov = iou_3d(rois.detach(), gt_boxes)
        same = roi_labels[:, None] == gt_labels[None, :]  # SAMPLE_ROI_BY_EACH_CLASS
        ov = torch.where(same, ov, torch.zeros_like(ov))
        max_ov, assign = ov.max(dim=1)
    fg_thresh = min(cfg.reg_fg_thresh, cfg.cls_fg_thresh)
    fg = torch.nonzero(max_ov >= fg_thresh, as_tuple=True)[0]
    easy = torch.nonzero(max_ov < cfg.cls_bg_thresh_lo, as_tuple=True)[0]
    hard = torch.nonzero((max_ov < fg_thresh) & (max_ov >= cfg.cls_bg_thresh_lo), as_tuple=True)[0]

    def perm(k: int) -> Tensor:
        return torch.randperm(k, generator=generator).to(device)

    def draw(pool: Tensor, k: int) -> Tensor:
        return pool[torch.randint(0, pool.numel(), (k,), generator=generator).to(device)]

    def background(k: int) -> Tensor:
        if k == 0:
            return fg[:0]
        if hard.numel() and easy.numel():
            nh = int(k * cfg.hard_bg_ratio)
            return torch.cat([draw(hard, nh), draw(easy, k - nh)])
        return draw(hard if hard.numel() else easy, k)

    fg_quota = round(cfg.fg_ratio * n)
    n_bg_pool = hard.numel() + easy.numel()
    if fg.numel() and n_bg_pool:
        nf = min(fg_quota, fg.numel())
        chosen = torch.cat([fg[perm(fg.numel())[:nf]], background(n - nf)])
    elif fg.numel():
        chosen = draw(fg, n)
    elif n_bg_pool:
        chosen = background(n)
    else:
        raise ValueError("cannot sample RoIs from an empty proposal set")
    s_rois = rois[chosen]
    iou = max_ov[chosen]
    has_gt = gt_boxes.shape[0] > 0
    s_gt = gt_boxes[assign[chosen]] if has_gt else rois.new_zeros(n, 7)
    s_gt = torch.where((iou > 0)[:, None], s_gt, torch.zeros_like(s_gt)) if has_gt else s_gt
    lo, hi = cfg.cls_bg_thresh, cfg.cls_fg_thresh
    soft = ((iou - lo) / (hi - lo)).clamp(0, 1)
    reg_mask = iou > cfg.reg_fg_thresh
    targets = canonical_targets(s_gt, s_rois) if has_gt else s_rois.new_zeros(n, 7)
    targets = torch.where(reg_mask[:, None], targets, torch.zeros_like(targets))
    return RoiTargets(s_rois, roi_labels[chosen], s_gt, iou, soft, reg_mask, targets)


def corner_loss(pred_boxes: Tensor, gt_boxes: Tensor) -> Tensor:
    """Mean smooth-L1 (β 1) of the per-corner distance to the GT or the π-flipped GT, whichever is closer. (F, 7)."""
    pc = corners(pred_boxes)
    gc = corners(gt_boxes)
    flipped = gt_boxes.clone()
    flipped[:, 6] = flipped[:, 6] + math.pi
    fc = corners(flipped)
    dist = torch.minimum((pc - gc).norm(dim=2), (pc - fc).norm(dim=2))
    return smooth_l1(dist, 1.0).mean(dim=1)


def rcnn_losses(
    logits: Tensor,
    deltas: Tensor,
    rois: Tensor,
    cls_labels: Tensor,
    reg_mask: Tensor,
    reg_targets: Tensor,
    gt_boxes: Tensor,
    *,
    cls_weight: float = 1.0,
    reg_weight: float = 1.0,
    corner_weight: float = 1.0,
) -> dict[str, Tensor]:
    """RCNN losses over all sampled RoIs of the batch. Shapes (S,), (S, 7), (S, 7), (S,), (S,), (S, 7), (S, 7)."""
    valid = cls_labels >= 0
    bce = F.binary_cross_entropy(torch.sigmoid(logits), cls_labels.clamp(0, 1), reduction="none")
    cls = (bce * valid.float()).sum() / valid.float().sum().clamp_min(1.0)
    fg = reg_mask.float()
    n_fg = fg.sum().clamp_min(1.0)
    reg = (smooth_l1(deltas - reg_targets, 1.0 / 9.0).sum(dim=1) * fg).sum() / n_fg
    if reg_mask.any():
        pred_boxes = decode_roi_boxes(deltas[reg_mask], rois[reg_mask].detach())
        corner = corner_loss(pred_boxes, gt_boxes[reg_mask]).mean()
    else:
        corner = deltas.sum() * 0.0
    return {"rcnn_cls": cls * cls_weight, "rcnn_reg": reg * reg_weight, "rcnn_corner": corner * corner_weight}
