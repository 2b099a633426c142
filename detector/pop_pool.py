"""POP-Pool: point pyramid grid pooling (paper §III-B1, eq. 3-4), plus the Voxel-RCNN and Pyramid-RCNN variants.

Each level l of the pyramid places an ``n_l³`` grid of points uniformly inside every RoI and aggregates **one** feature
source with S(F^l, P^l_key, G^l) (eq. 4): for the sparse voxel sources (x_conv1..4) S is Voxel-RCNN's voxel-query +
max-pool aggregation (`NeighborVoxelSAModuleMSG`, `../shared/reference/DETECTOR.md` §1.10-1.11); for the BEV source it
is bilinear sampling of the BEV map at the grid points' (x, y) — the paper does not say how BEV is pooled, so this
follows PV-RCNN's ``interpolate_from_bev_features`` (pixel = (x − x_min) / cell, no half-pixel offset, §2.7) followed by
a Linear + BN + ReLU to the level's width. The paper default is four levels: x_conv2 6³, x_conv3 4³, x_conv4 2³, BEV 2³.

Modes (``RoiPoolConfig.mode``):

* ``pop_pool`` — one source per level on the level's own grid (the paper);
* ``shared_grid`` — every level on the first level's grid (Voxel-RCNN's Voxel RoI pooling; the release's POP-RCNN-V);
* ``pyramid`` — Pyramid-RCNN's RoI-grid pyramid: every level's grid pools *all* sources, concatenated (the ablation that
  POP-Pool replaces).

Grid points: local = (idx + 0.5) / n · size − size / 2 with idx from a row-major n³ index (x slowest, z fastest),
rotated by the RoI heading and shifted to its centre (Voxel-RCNN ``get_dense_grid_points``).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from detector.boxes import rotate_points_z
from detector.config import SOURCE_STRIDE, PoolLevelConfig, RoiPoolConfig
from detector.ops.voxel_query import max_over_neighbors, voxel_coords_of_points, voxel_query
from detector.stages import BevFeatures, GridLevel, GridPyramid, SparseLevels

__all__ = ["BevBilinearPool", "NeighborVoxelPool", "RoiGridPyramidPool", "roi_grid_points"]


def roi_grid_points(rois: Tensor, n: int) -> tuple[Tensor, Tensor]:
    """``n³`` grid points per RoI.

    Returns:
        ``(local (R, n³, 3), lidar (R, n³, 3))``: points in the RoI frame and in the LiDAR frame (metres).
    """
    r = rois.shape[0]
    ar = torch.arange(n, device=rois.device, dtype=rois.dtype)
    gx, gy, gz = torch.meshgrid(ar, ar, ar, indexing="ij")
    idx = torch.stack([gx, gy, gz], dim=-1).reshape(1, -1, 3)  # x slowest, z fastest
    size = rois[:, None, 3:6]
    local = (idx + 0.5) / n * size - size / 2
    lidar = rotate_points_z(local, rois[:, 6]) + rois[:, None, 0:3]
    return local.expand(r, -1, -1), lidar


def _bn1d(c: int) -> nn.BatchNorm1d:
    return nn.BatchNorm1d(c, eps=1e-5, momentum=0.1)


def _linear_bn_affine(linear: nn.Linear, bn: nn.BatchNorm1d, x: Tensor) -> tuple[Tensor, Tensor]:
    """``(W', b')`` with ``bn(linear(x)) == x @ W'.T + b'`` for the rows of ``x`` (N, C_in), as ``bn`` computes it.

    In training the batch mean and (biased) variance of ``linear(x)`` follow exactly from the mean and covariance of
    ``x`` (``W·μ + b`` and ``diag(W Σ Wᵀ)``), so a narrow input (the 3-d offsets of the voxel query) never has to be
    expanded to C channels; the running statistics are updated as ``BatchNorm1d`` updates them (unbiased variance,
    its momentum or cumulative average). In eval mode the running statistics are used.
    """
    w = linear.weight
    b = linear.bias
    if bn.training or bn.running_mean is None:
        n = x.shape[0]
        xd = x.detach().double()
        mu = xd.mean(dim=0)
        xc = xd - mu
        cov = (xc.T @ xc / n).to(w.dtype)
        mean = w @ mu.to(w.dtype) + (b if b is not None else 0)
        var = ((w @ cov) * w).sum(dim=1)
        if bn.training and bn.running_mean is not None and bn.running_var is not None:
            with torch.no_grad():
                assert bn.num_batches_tracked is not None
                bn.num_batches_tracked.add_(1)
                f = 1.0 / float(bn.num_batches_tracked) if bn.momentum is None else bn.momentum
                bn.running_mean.mul_(1 - f).add_(mean.detach(), alpha=f)
                bn.running_var.mul_(1 - f).add_(var.detach() * (n / max(n - 1, 1)), alpha=f)
    else:
        mean, var = bn.running_mean, bn.running_var
        assert var is not None
    inv = torch.rsqrt(var + bn.eps)
    if bn.weight is not None:
        inv = inv * bn.weight
    w_eff = w * inv[:, None]
    b_eff = -(mean - (b if b is not None else 0)) * inv
    if bn.bias is not None:
        b_eff = b_eff + bn.bias
    return w_eff, b_eff


class NeighborVoxelPool(nn.Module):
    """Voxel-query aggregation of one sparse source at a set of points (OpenPCDet ``NeighborVoxelSAModuleMSG``).

    (1) a linear + BN on every source voxel (PRE_MLP, commutes with the gather); (2) voxel query; (3) position encoding
    linear + BN of (voxel centre − point); h = ReLU(feature + encoding), empty balls feature 0 and offset 0; (4) max
    over neighbours; (5) output linear + BN + ReLU layers.
    """

    def __init__(self, cfg: PoolLevelConfig, in_channels: int, voxel_size: tuple[float, float, float]) -> None:
        super().__init__()
        self.cfg = cfg
        self.stride = SOURCE_STRIDE[cfg.source]
        self.voxel_size = tuple(v * self.stride for v in voxel_size)
        c0 = cfg.mlp[0]
        self.mlp_in = nn.Sequential(nn.Linear(in_channels, c0, bias=False), _bn1d(c0))
        self.mlp_pos = nn.Sequential(nn.Linear(3, c0, bias=False), _bn1d(c0))
        layers: list[nn.Module] = []
        for a, b in zip(cfg.mlp[:-1], cfg.mlp[1:], strict=True):
            layers += [nn.Linear(a, b, bias=False), _bn1d(b), nn.ReLU()]
        self.mlp_out = nn.Sequential(*layers) if layers else nn.Identity()
        self.out_channels = cfg.mlp[-1]
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.kaiming_normal_(m.weight)

    def forward(self, points: Tensor, batch_index: Tensor, sparse: SparseLevels) -> tuple[Tensor, Tensor]:
        """Pool at (M, 3) points of frames ``batch_index`` (M,) -> ``(features (M, C), empty (M,))``."""
        src = sparse.levels[self.cfg.source]
        centres = sparse.centers(self.cfg.source)
        m = points.shape[0]
        if m == 0:
            return points.new_zeros(0, self.out_channels), torch.zeros(0, dtype=torch.bool, device=points.device)
        lo = sparse.point_cloud_range[:3]
        coords = voxel_coords_of_points(points, lo, sparse.voxel_size, self.stride)
        qc = torch.cat([batch_index[:, None], coords], dim=1)
        nb = voxel_query(
            points,
            qc,
            centres,
            src.indices,
            src.spatial_shape,
            src.batch_size,
            radius=self.cfg.radius,
            nsample=self.cfg.nsample,
            query_range=self.cfg.query_range,
            voxel_size_xyz=self.voxel_size,
        )
        feats = self.mlp_in(src.features) if src.features.shape[0] else src.features.new_zeros(0, self.cfg.mlp[0])
        keep = (~nb.empty).to(points.dtype)[:, None, None]
        if feats.shape[0]:
            rel = (centres[nb.idx] - points[:, None, :]) * keep  # (M, ns, 3); zero for empty balls
        else:
            rel = points.new_zeros(m, self.cfg.nsample, 3)
        # h = max_s ReLU(feats[idx] + BN(W·rel)) with BN(W·rel) = W'·rel + b' (an affine map of the 3-d offsets, with
        # the batch statistics of W·rel obtained from those of rel): the max runs over a per-voxel table
        # feats + W'·centre, and W'·point + b' is added per query, so no (M, nsample, C) tensor is built.
        w_eff, b_eff = _linear_bn_affine(self.mlp_pos[0], self.mlp_pos[1], rel.reshape(-1, 3))
        if feats.shape[0]:
            best = max_over_neighbors(feats + centres @ w_eff.T, nb.idx)
            h = torch.where(nb.empty[:, None], b_eff, best - points @ w_eff.T + b_eff)
        else:
            h = b_eff.expand(m, -1)
        h = torch.relu(h)
        return self.mlp_out(h), nb.empty


class BevBilinearPool(nn.Module):
    """Bilinear sampling of a BEV map at points' (x, y), then Linear + BN + ReLU (PV-RCNN's BEV interpolation)."""

    def __init__(self, cfg: PoolLevelConfig, in_channels: int, voxel_size: tuple[float, float, float], stride: int):
        super().__init__()
        self.cell = (voxel_size[0] * stride, voxel_size[1] * stride)
        c = cfg.mlp[-1]
        self.proj = nn.Sequential(nn.Linear(in_channels, c, bias=False), _bn1d(c), nn.ReLU())
        self.out_channels = c

    def sample(self, bev: Tensor, points: Tensor, batch_index: Tensor, range_min: tuple[float, ...]) -> Tensor:
        """(B, C, H, W) map at (M, 3) points -> (M, C), corners clamped to the map."""
        _, _, h, w = bev.shape
        u = (points[:, 0] - range_min[0]) / self.cell[0]
        v = (points[:, 1] - range_min[1]) / self.cell[1]
        u0, v0 = torch.floor(u), torch.floor(v)
        u0c, u1c = u0.clamp(0, w - 1).long(), (u0 + 1).clamp(0, w - 1).long()
        v0c, v1c = v0.clamp(0, h - 1).long(), (v0 + 1).clamp(0, h - 1).long()
        wa = (u0 + 1 - u) * (v0 + 1 - v)
        wb = (u0 + 1 - u) * (v - v0)
        wc = (u - u0) * (v0 + 1 - v)
        wd = (u - u0) * (v - v0)
        m = bev.permute(0, 2, 3, 1)  # (B, H, W, C)
        b = batch_index
        return (
            m[b, v0c, u0c] * wa[:, None]
            + m[b, v1c, u0c] * wb[:, None]
            + m[b, v0c, u1c] * wc[:, None]
            + m[b, v1c, u1c] * wd[:, None]
        )

    def forward(self, bev: Tensor, points: Tensor, batch_index: Tensor, range_min: tuple[float, ...]) -> Tensor:
        """Sampled and projected features (M, C_out)."""
        if points.shape[0] == 0:
            return points.new_zeros(0, self.out_channels)
        return self.proj(self.sample(bev, points, batch_index, range_min))


class RoiGridPyramidPool(nn.Module):
    """The RoI grid pyramid pooling of all three modes (see the module docstring).

    Args:
        cfg: pooling config.
        source_channels: channels of every source (``x_conv1..4`` and ``bev``).
        voxel_size: input voxel size (x, y, z).
        bev_stride: BEV map stride.
    """

    def __init__(
        self,
        cfg: RoiPoolConfig,
        source_channels: dict[str, int],
        voxel_size: tuple[float, float, float],
        bev_stride: int = 8,
    ) -> None:
        super().__init__()
        self.cfg = cfg
        self.poolers = nn.ModuleList()
        self.level_sources: list[tuple[str, ...]] = []
        by_source = {lv.source: lv for lv in cfg.levels}
        for lv in cfg.levels:
            sources = tuple(by_source) if cfg.mode == "pyramid" else (lv.source,)
            mods = nn.ModuleDict()
            for s in sources:
                # A level pools its own source with its own radius/range/MLP, also when another level pools the same
                # source (Voxel R-CNN's 3-class config pools x_conv3 and x_conv4 at two radii each); only the pyramid
                # mode, where every level pools every source, takes each source's settings from its own level.
                scfg = by_source[s] if cfg.mode == "pyramid" else lv
                if s == "bev":
                    mods[s] = BevBilinearPool(scfg, source_channels["bev"], voxel_size, bev_stride)
                else:
                    mods[s] = NeighborVoxelPool(scfg, source_channels[s], voxel_size)
            self.poolers.append(mods)
            self.level_sources.append(sources)
        grids = [cfg.levels[0].grid] * len(cfg.levels) if cfg.mode == "shared_grid" else [lv.grid for lv in cfg.levels]
        self.grids = grids
        self.out_channels = [sum(m.out_channels for m in mods.values()) for mods in self.poolers]

    def forward(self, rois: Tensor, roi_batch_index: Tensor, sparse: SparseLevels, bev: BevFeatures) -> GridPyramid:
        """Pool (R, 7) RoIs of frames ``roi_batch_index`` (R,)."""
        bev_map = bev.features if self.cfg.bev_map == "rpn_features" else bev.spatial
        if not self.cfg.bev_grad:
            bev_map = bev_map.detach()
        levels = []
        cache: dict[int, tuple[Tensor, Tensor]] = {}
        for mods, sources, n in zip(self.poolers, self.level_sources, self.grids, strict=True):
            if n not in cache:
                cache[n] = roi_grid_points(rois, n)
            local, pts = cache[n]
            r, g, _ = pts.shape
            flat = pts.reshape(-1, 3)
            bidx = roi_batch_index[:, None].expand(r, g).reshape(-1)
            feats: list[Tensor] = []
            empty = torch.ones(r * g, dtype=torch.bool, device=rois.device)  # empty = no source found anything
            for s in sources:
                if s == "bev":
                    feats.append(mods[s](bev_map, flat, bidx, sparse.point_cloud_range[:3]))
                    empty = torch.zeros_like(empty)
                else:
                    f, e = mods[s](flat, bidx, sparse)
                    feats.append(f)
                    empty = empty & e
            f = torch.cat(feats, dim=1) if len(feats) > 1 else feats[0]
            levels.append(
                GridLevel(
                    source="+".join(sources),
                    grid_shape=(n, n, n),
                    points=pts,
                    local_points=local,
                    features=f.reshape(r, g, f.shape[1]),
                    empty=empty.reshape(r, g),
                )
            )
        return GridPyramid(tuple(levels), roi_batch_index, rois)
