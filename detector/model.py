"""PopRcnn: the explicit composition of the stages (paper Fig. 2) and its ``detect`` API.

points → voxelisation + MeanVFE → sparse 3D backbone (x_conv1..4) → height compression + BEV backbone → anchor RPN +
proposal layer → RoI grid pyramid pooling (POP-Pool) → POP-Fuse → shared FCs → regression → DADCS → classification →
final NMS. Every stage returns its typed output (``detector.stages``); ``forward(batch, trace=True)`` returns them all
in a :class:`~detector.stages.Trace` with per-stage wall times, so tools never dig through string-keyed dicts.
The same class builds every preset: Voxel-RCNN (shared grid, no fusion, no density), POP-RCNN-V and the ablations.
Training supervision lives beside the heads that own it (:mod:`detector.rpn_targets`, :mod:`detector.roi_targets`);
models from presets and files come from :func:`detector.checkpoint.load_model`.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import torch
from torch import Tensor, nn

from detector.backbone3d import SparseBackbone3d
from detector.bev import BevBackbone, height_compression
from detector.config import ConfigError, DetectorConfig
from detector.pop_fuse import PopFuse
from detector.pop_pool import RoiGridPyramidPool
from detector.roi_head import RoiHead, post_process
from detector.roi_targets import RoiTargets, rcnn_losses, sample_rois
from detector.rpn import Rpn
from detector.rpn_targets import assign_anchor_targets, rpn_losses
from detector.stages import DetectorOutput, FusedFeatures, GridPyramid, GroundTruth, PointBatch, Proposals, Trace
from detector.voxelize import voxelize

__all__ = ["PopRcnn", "conv_out_depth"]


class PopRcnn(nn.Module):
    """The two-stage detector of a :class:`~detector.config.DetectorConfig`."""

    def __init__(self, cfg: DetectorConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.backbone = SparseBackbone3d(cfg.backbone, in_channels=4)
        z_out = conv_out_depth(cfg.voxel.spatial_shape[0] + 1)
        if z_out < 1:
            raise ConfigError(
                f"voxel grid has {cfg.voxel.spatial_shape[0]} z cells: VoxelBackBone8x needs at least 23 (4 m at 0.1 m)"
            )
        self.bev_in_channels = cfg.backbone.out_channels * z_out
        self.bev = BevBackbone(cfg.bev, self.bev_in_channels)
        self.bev_stride = 8
        self.rpn = Rpn(cfg.rpn, cfg.voxel, self.bev.out_channels, cfg.num_classes, self.bev_stride)
        channels = dict(self.backbone.channels)
        channels["bev"] = self.bev.out_channels if cfg.pool.bev_map == "rpn_features" else self.bev_in_channels
        self.pool = RoiGridPyramidPool(cfg.pool, channels, cfg.voxel.voxel_size, self.bev_stride)
        if cfg.fuse.enabled:
            self.fuse: PopFuse | None = PopFuse(cfg.fuse, self.pool.out_channels)
            flat = sum(n**3 for n in self.pool.grids) * cfg.fuse.out_channels
        else:
            self.fuse = None
            flat = sum(n**3 * c for n, c in zip(self.pool.grids, self.pool.out_channels, strict=True))
        self.flat_features = flat
        self.head = RoiHead(cfg.head, cfg.density, flat, cfg.voxel.point_cloud_range)

    # ------------------------------------------------------------------------------------------------------ forward

    def forward(
        self,
        batch: PointBatch,
        *,
        targets: GroundTruth | None = None,
        trace: bool = False,
        generator: torch.Generator | None = None,
    ) -> DetectorOutput:
        """Detect objects in a batch of frames, and compute the training losses when ``targets`` are given.

        In training (``targets`` given) the RPN is supervised through the anchor targets, and the refinement stage runs
        on RoIs sampled against the ground truth (DETECTOR.md §1.9) instead of on all proposals.

        Args:
            batch: points with batch indices.
            targets: ground truth per frame (training).
            trace: also return every stage's output (:class:`~detector.stages.Trace`).
            generator: RNG of the RoI sampling (for reproducible training).

        Returns:
            :class:`~detector.stages.DetectorOutput`; ``losses`` holds every term and ``total`` when targets are given.
        """
        timings: dict[str, float] = {}
        timed = _Timer(timings, batch.points.device)
        cfg = self.cfg
        pts = batch.points[:, :4].float()
        with timed("voxelize"):
            voxels = voxelize(
                pts, cfg.voxel, batch_index=batch.batch_index, batch_size=batch.batch_size, training=self.training
            )
        with timed("backbone3d"):
            sparse = self.backbone(voxels)
        with timed("bev"):
            spatial = height_compression(sparse.levels["conv_out"])
            bev = self.bev(spatial, self.bev_stride)
        with timed("rpn"):
            proposals = self.rpn(bev.features)
        losses: dict[str, Tensor] | None = None
        rois_padded = proposals.rois.detach()
        if targets is not None:
            with timed("targets"):
                losses = self._rpn_losses(proposals, targets)
                sampled = self._sample(proposals, targets, generator)
            roi_batch_index = torch.cat(
                [torch.full((t.rois.shape[0],), b, dtype=torch.long, device=pts.device) for b, t in enumerate(sampled)]
            )
            rois = torch.cat([t.rois for t in sampled]).detach()
            roi_labels = torch.cat([t.roi_labels for t in sampled])
        else:
            # A frame without a single voxel has no evidence for any object: its proposals are dropped.
            has_voxels = torch.zeros(batch.batch_size, dtype=torch.bool, device=pts.device)
            has_voxels[voxels.coords[:, 0].long()] = True
            mask = proposals.mask & has_voxels[:, None]
            roi_batch_index = torch.nonzero(mask, as_tuple=True)[0]
            rois = rois_padded[mask]
            roi_labels = proposals.roi_labels[mask]
        with timed("pop_pool"):
            grid: GridPyramid = self.pool(rois, roi_batch_index, sparse, bev)
        with timed("pop_fuse"):
            fused = self._fuse(grid, keep_nodes=False)
        with timed("roi_head"):
            dens = self.head(fused.flat, rois, roi_batch_index, pts, batch.batch_index)
        if targets is not None and losses is not None:
            with timed("losses"):
                cat = {
                    k: torch.cat([getattr(t, k) for t in sampled])
                    for k in ("cls_labels", "reg_mask", "reg_targets", "gt_boxes")
                }
                losses.update(
                    rcnn_losses(
                        dens.logits,
                        dens.box_deltas,
                        rois,
                        cat["cls_labels"],
                        cat["reg_mask"],
                        cat["reg_targets"],
                        cat["gt_boxes"],
                    )
                )
                losses["total"] = sum(v for k, v in losses.items() if k != "total")
        with timed("post_process"):
            dets = post_process(dens, roi_labels, roi_batch_index, batch.batch_size, cfg.head)
        tr = None
        if trace:
            tr = Trace(batch, voxels, sparse, bev, proposals, grid, fused, dens, dets, timings)
        return DetectorOutput(detections=dets, losses=losses, trace=tr)

    def _rpn_losses(self, proposals: Proposals, targets: GroundTruth) -> dict[str, Tensor]:
        b = proposals.cls_preds.shape[0]
        k = self.cfg.num_classes
        anchors = self.rpn.anchors.view(*proposals.cls_preds.shape[1:3], -1, 7)
        tg = [assign_anchor_targets(anchors, targets.boxes[i], targets.labels[i], self.cfg.rpn) for i in range(b)]
        return rpn_losses(
            proposals.cls_preds.reshape(b, -1, k),
            proposals.box_preds.reshape(b, -1, 7),
            proposals.dir_preds.reshape(b, -1, self.cfg.rpn.num_dir_bins),
            torch.stack([t.labels for t in tg]),
            torch.stack([t.box_targets for t in tg]),
            torch.stack([t.dir_targets for t in tg]),
            num_classes=k,
        )

    def _sample(
        self, proposals: Proposals, targets: GroundTruth, generator: torch.Generator | None
    ) -> list[RoiTargets]:
        out = []
        for i in range(proposals.rois.shape[0]):
            m = proposals.mask[i]
            rois, labels = proposals.rois[i][m].detach(), proposals.roi_labels[i][m]
            if self.cfg.head.add_gt_as_proposals:
                rois = torch.cat([rois, targets.boxes[i].to(rois.dtype)])
                labels = torch.cat([labels, targets.labels[i]])
            out.append(sample_rois(rois, labels, targets.boxes[i], targets.labels[i], self.cfg.head, generator))
        return out

    def _fuse(self, grid: GridPyramid, keep_nodes: bool) -> FusedFeatures:
        r = grid.rois.shape[0]
        if self.fuse is not None:
            if r == 0:
                outs = tuple(
                    grid.rois.new_zeros(0, lv.features.shape[1], self.cfg.fuse.out_channels) for lv in grid.levels
                )
                return FusedFeatures(outs, grid.rois.new_zeros(0, self.flat_features))
            return self.fuse(grid, keep_nodes=keep_nodes)
        feats = tuple(lv.features for lv in grid.levels)
        if self.cfg.pool.mode == "shared_grid":  # Voxel-RCNN: concatenate the sources per grid point
            flat = torch.cat(feats, dim=2).reshape(r, self.flat_features)
        else:
            flat = torch.cat([f.reshape(r, f.shape[1] * f.shape[2]) for f in feats], dim=1)
        return FusedFeatures(feats, flat)

    # ------------------------------------------------------------------------------------------------------ one frame

    @torch.no_grad()
    def detect(self, points: np.ndarray | Tensor, *, trace: bool = False) -> DetectorOutput:
        """Detect in one frame given as an (N, >=4) array or tensor (x, y, z, intensity, ...); eval mode, no grad."""
        pts = torch.as_tensor(np.asarray(points) if not isinstance(points, Tensor) else points)
        if pts.ndim != 2 or pts.shape[1] < 4:
            raise ValueError(f"points must be (N, >=4) x, y, z, intensity; got {tuple(pts.shape)}")
        pts = pts[:, :4].float()
        pts = pts[torch.isfinite(pts).all(dim=1)]
        device = next(self.parameters()).device
        was_training = self.training
        self.eval()
        try:
            return self(PointBatch.collate([pts.to(device)]), trace=trace)
        finally:
            self.train(was_training)

    def parameter_counts(self) -> dict[str, int]:
        """Trainable parameters per top-level module."""
        return {name: sum(p.numel() for p in m.parameters()) for name, m in self.named_children()}


def conv_out_depth(nz: int) -> int:
    """z cells after VoxelBackBone8x: three k3 convs (pad 1, 1, 0) with stride 2, then k3 s2 p0 (conv_out)."""
    for pad in (1, 1, 0):
        nz = (nz + 2 * pad - 3) // 2 + 1
    return (nz - 3) // 2 + 1


class _Timer:
    """Context manager factory recording wall time per stage (synchronising CUDA so times are real)."""

    def __init__(self, store: dict[str, float], device: torch.device) -> None:
        self.store = store
        self.cuda = device.type == "cuda"

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        if self.cuda:
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        yield
        if self.cuda:
            torch.cuda.synchronize()
        self.store[name] = time.perf_counter() - t0
