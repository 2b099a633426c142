"""Training targets: RPN anchor assignment and RoI sampling (`../shared/reference/DETECTOR.md` §1.4, §1.6, §1.9).

* :func:`assign_anchor_targets` — OpenPCDet's ``AxisAlignedTargetAssigner``: per class, the nearest-BEV IoU between that
  class's anchors and GTs; positive at IoU >= matched, background below unmatched, and for every GT all anchors whose
  IoU equals that GT's maximum (ties included, GTs whose best IoU is 0 excluded) are forced positive. Regression targets
  (residual coder) and direction bins exist for positives only.
* :func:`sample_rois` — OpenPCDet's ``ProposalTargetLayer``: rotated 3D IoU between RoIs and GTs of the same class;
  64 foreground RoIs (IoU >= 0.55) drawn without replacement, the rest background, 80 % hard (0.1 <= IoU < 0.55) and 20
  % easy, drawn with replacement; soft classification labels from the IoU; regression targets in the canonical RoI frame
  with the heading flipped into (-pi/2, pi/2].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from detector.boxes import ResidualCoder, iou_3d, limit_period, rotate_points_z
from detector.config import RoiHeadConfig, RpnConfig

__all__ = [
    "AnchorTargets",
    "RoiTargets",
    "assign_anchor_targets",
    "canonical_targets",
    "nearest_bev_iou",
    "sample_rois",
]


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
