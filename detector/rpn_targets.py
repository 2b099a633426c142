"""RPN supervision: anchor targets and RPN losses (paper §III-D, eq. 10; `../shared/reference/DETECTOR.md` §1.4-1.7).

The paper keeps Voxel-RCNN's first stage (§IV-A), so this follows OpenPCDet:

* :func:`assign_anchor_targets` — ``AxisAlignedTargetAssigner``: per class, the nearest-BEV IoU between that class's
  anchors (:func:`detector.rpn.make_anchors`) and GTs; positive at IoU >= matched, background below unmatched, and for
  every GT all anchors whose IoU equals that GT's maximum (ties included, GTs whose best IoU is 0 excluded) are forced
  positive. Regression targets (residual coder) and direction bins exist for positives only.
* :func:`rpn_losses` — L_RPN: sigmoid focal classification (α 0.25, γ 2; positives and negatives weight 1, ignored
  0; ÷ #positives per frame), smooth-L1 box regression (β 1/9) with the sin-difference heading trick (× 2.0),
  direction cross-entropy (× 0.2); sums divided by the batch size as OpenPCDet does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from detector.boxes import ResidualCoder, limit_period
from detector.config import RpnConfig
from detector.losses import sigmoid_focal_loss, smooth_l1

__all__ = ["AnchorTargets", "assign_anchor_targets", "nearest_bev_iou", "rpn_losses"]


@dataclass(frozen=True)
class AnchorTargets:
    """Targets of all anchors of one frame, in the anchor order (y, x, class, rotation)."""

    labels: Tensor
    """(N,) int64: -1 ignore, 0 background, k >= 1 class."""
    box_targets: Tensor
    """(N, 7) residuals of the matched GT (zero for non-positives)."""
    reg_weights: Tensor
    """(N,) 1 for positives, else 0."""
    dir_targets: Tensor
    """(N,) int64 direction bin of the matched GT heading."""


def _bev_rects(boxes: Tensor) -> Tensor:
    """Axis-aligned BEV rectangles (x1, y1, x2, y2), l and w swapped when the heading is nearer to ±90°."""
    rot = limit_period(boxes[:, 6], 0.5, math.pi).abs()
    swap = rot >= math.pi / 4
    lx = torch.where(swap, boxes[:, 4], boxes[:, 3])
    ly = torch.where(swap, boxes[:, 3], boxes[:, 4])
    return torch.stack([boxes[:, 0] - lx / 2, boxes[:, 1] - ly / 2, boxes[:, 0] + lx / 2, boxes[:, 1] + ly / 2], 1)


def nearest_bev_iou(a: Tensor, b: Tensor) -> Tensor:
    """OpenPCDet's ``boxes3d_nearest_bev_iou``: plain IoU of the nearest axis-aligned BEV rectangles, (N, M)."""
    ra, rb = _bev_rects(a), _bev_rects(b)
    lt = torch.maximum(ra[:, None, :2], rb[None, :, :2])
    rbt = torch.minimum(ra[:, None, 2:], rb[None, :, 2:])
    inter = (rbt - lt).clamp_min(0).prod(dim=-1)
    area_a = (ra[:, 2:] - ra[:, :2]).prod(dim=1)
    area_b = (rb[:, 2:] - rb[:, :2]).prod(dim=1)
    return inter / (area_a[:, None] + area_b[None, :] - inter).clamp_min(1e-6)


def _assign_class(anchors: Tensor, gt: Tensor, gt_cls: Tensor, matched: float, unmatched: float):
    n = anchors.shape[0]
    labels = torch.full((n,), -1, dtype=torch.long, device=anchors.device)
    gt_ids = torch.full((n,), -1, dtype=torch.long, device=anchors.device)
    if gt.shape[0] == 0 or n == 0:
        labels[:] = 0
        return labels, gt_ids
    ov = nearest_bev_iou(anchors, gt)  # (n, m)
    a2g_max, a2g_arg = ov.max(dim=1)
    g2a_max = ov.max(dim=0).values
    g2a_max = torch.where(g2a_max == 0, torch.full_like(g2a_max, -1), g2a_max)
    forced = torch.nonzero(ov == g2a_max[None, :], as_tuple=True)[0]
    forced_gt = a2g_arg[forced]
    labels[forced] = gt_cls[forced_gt]
    gt_ids[forced] = forced_gt
    pos = a2g_max >= matched
    labels[pos] = gt_cls[a2g_arg[pos]]
    gt_ids[pos] = a2g_arg[pos]
    labels[a2g_max < unmatched] = 0
    labels[forced] = gt_cls[forced_gt]  # forced positives win over background (as OpenPCDet re-applies them)
    return labels, gt_ids


def assign_anchor_targets(anchors: Tensor, gt_boxes: Tensor, gt_labels: Tensor, cfg: RpnConfig) -> AnchorTargets:
    """Targets for (H, W, A, 7) anchors (A = classes × rotations, class-major) of one frame.

    Args:
        anchors: from :func:`detector.rpn.make_anchors`.
        gt_boxes: (M, 7) ground truth of the detected classes.
        gt_labels: (M,) 1-based class of each GT.
        cfg: anchors per class with their thresholds, and the direction-classifier settings.
    """
    h, w, _, _ = anchors.shape
    per_class_labels, per_class_boxes, per_class_w, per_class_dir = [], [], [], []
    start = 0
    for k, acfg in enumerate(cfg.anchors, start=1):
        nr = len(acfg.rotations)
        anc = anchors[:, :, start : start + nr].reshape(-1, 7)
        start += nr
        sel = gt_labels == k
        gt = gt_boxes[sel]
        labels, gt_ids = _assign_class(anc, gt, gt_labels[sel], acfg.matched_iou, acfg.unmatched_iou)
        fg = labels > 0
        boxes = anc.new_zeros(anc.shape[0], 7)
        if fg.any():
            boxes[fg] = ResidualCoder.encode(gt[gt_ids[fg]], anc[fg])
        rot = boxes[:, 6] + anc[:, 6]
        period = 2 * math.pi / cfg.num_dir_bins
        dirs = torch.floor(limit_period(rot - cfg.dir_offset, 0.0, 2 * math.pi) / period).long()
        dirs = dirs.clamp(0, cfg.num_dir_bins - 1)
        per_class_labels.append(labels.view(h * w, nr))
        per_class_boxes.append(boxes.view(h * w, nr, 7))
        per_class_w.append(fg.float().view(h * w, nr))
        per_class_dir.append(dirs.view(h * w, nr))
    return AnchorTargets(
        labels=torch.cat(per_class_labels, dim=1).reshape(-1),
        box_targets=torch.cat(per_class_boxes, dim=1).reshape(-1, 7),
        reg_weights=torch.cat(per_class_w, dim=1).reshape(-1),
        dir_targets=torch.cat(per_class_dir, dim=1).reshape(-1),
    )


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
    pos_norm = positives.sum(dim=1, keepdim=True).float().clamp_min(1.0)
    cls_w = (labels >= 0).float() / pos_norm  # positives and negatives; -1 (ignored) weighs 0
    classes = torch.arange(1, num_classes + 1, device=labels.device)
    one_hot = labels[..., None] == classes  # bool: the focal loss's short path
    cls = (sigmoid_focal_loss(cls_preds, one_hot) * cls_w[..., None]).sum() / b
    # The box and direction terms weigh only positive anchors (OpenPCDet's reg_weights): they are computed on those
    # alone (about 1 % of the anchors), not on every anchor times a weight of 0.
    pos = positives.nonzero(as_tuple=True)
    reg_w = (1.0 / pos_norm).expand_as(labels)[pos]
    p, t = _sin_difference(box_preds[pos], box_targets[pos])
    loc = (smooth_l1(p - t, 1.0 / 9.0).sum(dim=-1) * reg_w).sum() / b
    ce = F.cross_entropy(dir_preds[pos], dir_targets[pos], reduction="none")
    direction = (ce * reg_w).sum() / b
    return {"rpn_cls": cls * cls_weight, "rpn_loc": loc * loc_weight, "rpn_dir": direction * dir_weight}
