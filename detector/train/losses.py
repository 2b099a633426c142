"""Losses of both stages (`../shared/reference/DETECTOR.md` §1.7 and §1.12; paper §III-D, eq. 10-12).

RPN: sigmoid focal classification (α 0.25, γ 2; positives and negatives weight 1, ignored 0; ÷ #positives per frame),
smooth-L1 box regression (β 1/9) with the sin-difference heading trick (× 2.0), direction cross-entropy (× 0.2).
RCNN: binary cross-entropy against the IoU-based soft labels, smooth-L1 (β 1/9) on the canonical residuals of regressed
RoIs ÷ #foreground, and the corner loss (smooth-L1 β 1 on the corner distances to the GT or the π-flipped GT, whichever
is closer), each weight 1.0. All sums are divided by the batch size where OpenPCDet does so.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from detector.boxes import corners
from detector.roi_head import decode_roi_boxes

__all__ = [
    "corner_loss",
    "rcnn_losses",
    "rpn_losses",
    "sigmoid_focal_loss",
    "smooth_l1",
]


def smooth_l1(x: Tensor, beta: float) -> Tensor:
    """Elementwise ``0.5 x² / β`` for ``|x| < β`` else ``|x| − 0.5 β`` (β = 0: plain L1)."""
    ax = x.abs()
    if beta < 1e-5:
        return ax
    return torch.where(ax < beta, 0.5 * ax * ax / beta, ax - 0.5 * beta)


def sigmoid_focal_loss(logits: Tensor, targets: Tensor, alpha: float = 0.25, gamma: float = 2.0) -> Tensor:
    """Elementwise focal loss: BCE-with-logits × α_t × (1 − p_t)^γ."""
    p = torch.sigmoid(logits)
    alpha_t = targets * alpha + (1 - targets) * (1 - alpha)
    pt = targets * (1 - p) + (1 - targets) * p  # 1 - p_t
    bce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    return alpha_t * pt.pow(gamma) * bce


def _sin_difference(pred: Tensor, target: Tensor) -> tuple[Tensor, Tensor]:
    """Replace the heading column by sin(p)cos(t) and cos(p)sin(t): their difference is sin(p − t)."""
    p_sin = torch.sin(pred[..., 6:7]) * torch.cos(target[..., 6:7])
    t_sin = torch.cos(pred[..., 6:7]) * torch.sin(target[..., 6:7])
    return torch.cat([pred[..., :6], p_sin, pred[..., 7:]], -1), torch.cat(
        [target[..., :6], t_sin, target[..., 7:]], -1
    )


def rpn_losses(
    cls_preds: Tensor,
    box_preds: Tensor,
    dir_preds: Tensor,
    labels: Tensor,
    box_targets: Tensor,
    dir_targets: Tensor,
    *,
    num_classes: int,
    cls_weight: float = 1.0,
    loc_weight: float = 2.0,
    dir_weight: float = 0.2,
) -> dict[str, Tensor]:
    """RPN losses over a batch.

    Shapes: cls_preds (B, N, K), box_preds (B, N, 7), dir_preds (B, N, bins); labels (B, N) in {-1, 0, 1..K};
    box_targets (B, N, 7); dir_targets (B, N).
    """
    b = cls_preds.shape[0]
    positives = labels > 0
    negatives = labels == 0
    pos_norm = positives.sum(dim=1, keepdim=True).float().clamp_min(1.0)
    cls_w = (negatives.float() + positives.float()) / pos_norm
    reg_w = positives.float() / pos_norm
    one_hot = F.one_hot(labels.clamp_min(0), num_classes + 1)[..., 1:].to(cls_preds.dtype)
    cls = (sigmoid_focal_loss(cls_preds, one_hot) * cls_w[..., None]).sum() / b
    p, t = _sin_difference(box_preds, box_targets)
    loc = (smooth_l1(p - t, 1.0 / 9.0).sum(dim=-1) * reg_w).sum() / b
    ce = F.cross_entropy(dir_preds.reshape(-1, dir_preds.shape[-1]), dir_targets.reshape(-1), reduction="none")
    direction = (ce.view_as(reg_w) * reg_w).sum() / b
    return {"rpn_cls": cls * cls_weight, "rpn_loc": loc * loc_weight, "rpn_dir": direction * dir_weight}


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
