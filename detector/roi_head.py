"""Refinement head: shared FCs, regression branch, density scoring, classification branch, box decoding, final NMS.

Voxel-RCNN's head (`../shared/reference/DETECTOR.md` §1.10, §1.13) with POP-RCNN's change (paper §III-C, eq. 8-9): the
regression branch runs first, its boxes feed the density feature, and the classification MLP sees
``[f_density ‖ F_shared]``. Regression is class-agnostic in the canonical RoI frame: residuals are decoded against the
RoI with xyz and heading zeroed, then rotated by the RoI heading and moved to its centre.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from detector.boxes import ResidualCoder, limit_period, nms_bev, rotate_points_z
from detector.config import DensityConfig, RoiHeadConfig
from detector.dadcs import box_distance, density_features, points_in_refined_boxes
from detector.stages import DensityScores, Detections

__all__ = ["RoiHead", "decode_roi_boxes", "post_process"]


def _fc_stack(widths: tuple[int, ...], cin: int, dropout: float, last_dropout: bool) -> tuple[nn.Sequential, int]:
    layers: list[nn.Module] = []
    for i, w in enumerate(widths):
        layers += [nn.Linear(cin, w, bias=False), nn.BatchNorm1d(w), nn.ReLU()]
        if dropout > 0 and (last_dropout or i < len(widths) - 1):
            layers.append(nn.Dropout(dropout))
        cin = w
    return nn.Sequential(*layers), cin


def decode_roi_boxes(deltas: Tensor, rois: Tensor) -> Tensor:
    """Residuals (R, 7) in the canonical RoI frame -> boxes (R, 7) in the LiDAR frame."""
    canon = rois.clone()
    canon[:, 0:3] = 0
    canon[:, 6] = 0
    local = ResidualCoder.decode(deltas, canon)
    out = local.clone()
    out[:, 0:3] = rotate_points_z(local[:, None, 0:3], rois[:, 6])[:, 0] + rois[:, 0:3]
    out[:, 6] = limit_period(local[:, 6] + rois[:, 6])
    return out


class RoiHead(nn.Module):
    """Shared FC → reg FC → boxes → density → cls FC (see module docstring)."""

    def __init__(self, cfg: RoiHeadConfig, density: DensityConfig, in_features: int, point_cloud_range: tuple) -> None:
        super().__init__()
        self.cfg = cfg
        self.density_cfg = density
        self.point_cloud_range = point_cloud_range
        self.shared, c = _fc_stack(cfg.shared_fc, in_features, cfg.dropout, last_dropout=False)
        self.reg, cr = _fc_stack(cfg.reg_fc, c, cfg.dropout, last_dropout=False)
        self.reg_pred = nn.Linear(cr, 7)
        self.cls, cc = _fc_stack(cfg.cls_fc, c + density.num_features, cfg.dropout, last_dropout=False)
        self.cls_pred = nn.Linear(cc, 1)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_normal_(m.weight)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        nn.init.normal_(self.cls_pred.weight, 0, 0.01)
        nn.init.normal_(self.reg_pred.weight, 0, 0.001)

    def forward(
        self, flat: Tensor, rois: Tensor, roi_batch_index: Tensor, points: Tensor, point_batch_index: Tensor
    ) -> DensityScores:
        """(R, F) fused features of (R, 7) RoIs -> refined boxes, density numbers and scores."""
        r = rois.shape[0]
        if r == 0:
            z = rois.new_zeros(0)
            return DensityScores(
                rois.new_zeros(0, 7),
                z.long(),
                z,
                rois.new_zeros(0, self.density_cfg.num_features),
                z,
                z,
                rois.new_zeros(0, 7),
            )
        shared = self.shared(flat)
        deltas = self.reg_pred(self.reg(shared))
        with torch.no_grad():
            boxes = decode_roi_boxes(deltas.detach(), rois)
            n_pts = points_in_refined_boxes(boxes, roi_batch_index, points, point_batch_index)
            dens = density_features(self.density_cfg, boxes, n_pts, self.point_cloud_range)
        logits = self.cls_pred(self.cls(torch.cat([dens.to(shared.dtype), shared], dim=1)))[:, 0]
        return DensityScores(boxes, n_pts, box_distance(boxes), dens, torch.sigmoid(logits), logits, deltas)


def post_process(
    scores: DensityScores, roi_labels: Tensor, roi_batch_index: Tensor, batch_size: int, cfg: RoiHeadConfig
) -> Detections:
    """Score threshold then class-agnostic rotated NMS per frame (DETECTOR.md §1.13)."""
    keep_all = []
    for b in range(batch_size):
        idx = torch.nonzero((roi_batch_index == b) & (scores.scores >= cfg.score_thresh), as_tuple=True)[0]
        if idx.numel() == 0:
            continue
        k = nms_bev(
            scores.boxes[idx], scores.scores[idx].detach(), cfg.nms.iou_thresh, cfg.nms.pre_max, cfg.nms.post_max
        )
        keep_all.append(idx[k])
    device = scores.boxes.device
    keep = torch.cat(keep_all) if keep_all else torch.zeros(0, dtype=torch.long, device=device)
    return Detections(
        boxes=scores.boxes[keep].detach(),
        scores=scores.scores[keep].detach(),
        labels=roi_labels[keep],
        batch_index=roi_batch_index[keep],
        roi_index=keep,
    )
