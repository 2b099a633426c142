"""Voxelisation and MeanVFE: the input stage of POP-RCNN-V and Voxel-RCNN.

POP-RCNN paper §3.1 ("The point set P is first voxelised into a regularised representation"), with the settings of
the Voxel-RCNN KITTI config that POP-RCNN-V keeps (``../shared/reference/DETECTOR.md`` §1.1): range
``[0, -40, -3, 70.4, 40, 1]``, voxel ``[0.05, 0.05, 0.1]`` m, ≤ 5 points per voxel, 16,000 voxels per sample in
training and 40,000 at test time, and MeanVFE (the voxel feature is the mean of its kept points).

Semantics follow spconv's ``Point2VoxelCPU3d`` (which OpenPCDet uses), vectorised in torch:

* a point's voxel is ``⌊(p − range_min) / voxel_size⌋`` per axis, computed in the points' dtype; points whose voxel
  falls outside the grid ``[0, grid_size)`` (grid_size = round(extent / voxel)) are dropped, so a point exactly on
  the upper bound is dropped; points with any non-finite value (NaN, ±inf) are dropped too;
* voxels are created in the order in which their first (valid) point appears in the input, and only the first
  ``max_voxels`` voxels *of each sample* are kept; points of the other voxels are dropped;
* each voxel keeps its first ``max_points_per_voxel`` points in input order (training shuffles the points first,
  which is the dataset's job, not this module's);
* output rows are sample-major, then in voxel-creation order; coordinates are ``(b, z, y, x)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

__all__ = ["VoxelConfig", "Voxelizer", "Voxels", "mean_vfe", "voxelize"]


@dataclass(frozen=True, slots=True)
class VoxelConfig:
    """Voxel grid and caps (DETECTOR.md §1.1, KITTI Voxel-RCNN / POP-RCNN-V settings)."""

    point_cloud_range: tuple[float, float, float, float, float, float] = (0.0, -40.0, -3.0, 70.4, 40.0, 1.0)
    """``(x_min, y_min, z_min, x_max, y_max, z_max)`` in metres, LiDAR frame (x forward, y left, z up)."""
    voxel_size: tuple[float, float, float] = (0.05, 0.05, 0.1)
    """Voxel edge lengths ``(x, y, z)`` in metres."""
    max_points_per_voxel: int = 5
    """Points kept per voxel (the first ones in input order)."""
    max_voxels_train: int = 16000
    """Voxels kept per sample in training (the first created)."""
    max_voxels_test: int = 40000
    """Voxels kept per sample at test time."""

    def __post_init__(self) -> None:
        rng = tuple(float(v) for v in self.point_cloud_range)
        vs = tuple(float(v) for v in self.voxel_size)
        if len(rng) != 6 or len(vs) != 3:
            raise ValueError("point_cloud_range needs 6 values and voxel_size 3")
        if any(v <= 0 or not np.isfinite(v) for v in vs):
            raise ValueError(f"voxel_size must be positive and finite, got {vs}")
        if any(rng[i + 3] <= rng[i] for i in range(3)) or not all(np.isfinite(rng)):
            raise ValueError(f"point_cloud_range must have max > min on every axis, got {rng}")
        if self.max_points_per_voxel < 1 or self.max_voxels_train < 1 or self.max_voxels_test < 1:
            raise ValueError("caps must be ≥ 1")
        object.__setattr__(self, "point_cloud_range", rng)
        object.__setattr__(self, "voxel_size", vs)

    @property
    def grid_size(self) -> tuple[int, int, int]:
        """Grid cells ``(x, y, z)`` = round(extent / voxel_size); ``(1408, 1600, 40)`` for the defaults."""
        r, v = self.point_cloud_range, self.voxel_size
        return tuple(int(np.round((r[i + 3] - r[i]) / v[i])) for i in range(3))  # type: ignore[return-value]

    @property
    def spatial_shape(self) -> tuple[int, int, int]:
        """Grid cells in index order ``(z, y, x)``; ``(40, 1600, 1408)`` for the defaults.

        VoxelBackBone8x pads z by one more cell (sparse_shape ``(41, 1600, 1408)``, DETECTOR.md §1.2).
        """
        gx, gy, gz = self.grid_size
        return (gz, gy, gx)

    def max_voxels(self, training: bool) -> int:
        """The per-sample voxel cap for training or test."""
        return self.max_voxels_train if training else self.max_voxels_test


@dataclass(frozen=True, slots=True)
class Voxels:
    """Output of the voxelisation stage (ARCHITECTURE.md §3); V voxels over a batch, C point columns."""

    features: torch.Tensor
    """(V, C) MeanVFE feature: mean of the kept points' columns (x, y, z, intensity, ...)."""
    coords: torch.Tensor
    """(V, 4) int64 voxel coordinates ``(b, z, y, x)``."""
    num_points: torch.Tensor
    """(V,) int64 points kept in each voxel, in ``[1, max_points_per_voxel]``."""
    point_buffer: torch.Tensor
    """(V, max_points_per_voxel, C) the kept points in input order, zero-padded (spconv's ``voxels``)."""
    point_voxel_index: torch.Tensor
    """(N,) int64 voxel row of every input point, −1 for points that were dropped."""
    voxel_size: tuple[float, float, float]
    """Voxel edge lengths ``(x, y, z)`` in metres."""
    point_cloud_range: tuple[float, float, float, float, float, float]
    """Range ``(x_min, y_min, z_min, x_max, y_max, z_max)`` in metres."""
    spatial_shape: tuple[int, int, int]
    """Grid ``(z, y, x)`` in cells."""
    batch_size: int
    """Number of samples B."""

    @property
    def num_voxels(self) -> int:
        """V."""
        return int(self.coords.shape[0])

    def centers(self) -> torch.Tensor:
        """(V, 3) voxel centres ``(x, y, z)`` in metres: ``(idx + 0.5)·voxel_size + range_min``."""
        vs = self.coords.new_tensor(self.voxel_size, dtype=self.features.dtype)
        lo = self.coords.new_tensor(self.point_cloud_range[:3], dtype=self.features.dtype)
        xyz = self.coords[:, [3, 2, 1]].to(self.features.dtype)
        return (xyz + 0.5) * vs + lo


def mean_vfe(point_buffer: torch.Tensor, num_points: torch.Tensor) -> torch.Tensor:
    """MeanVFE (OpenPCDet ``mean_vfe.py``): sum of the zero-padded point rows / max(num_points, 1).

    Args:
        point_buffer: (V, P, C) points per voxel, zero-padded.
        num_points: (V,) points per voxel.

    Returns:
        (V, C) mean point per voxel.
    """
    norm = num_points.clamp(min=1).to(point_buffer.dtype).unsqueeze(1)
    return point_buffer.sum(dim=1) / norm


def voxelize(
    points: torch.Tensor | np.ndarray,
    config: VoxelConfig,
    *,
    batch_index: torch.Tensor | np.ndarray | None = None,
    batch_size: int | None = None,
    training: bool = False,
) -> Voxels:
    """Voxelise a batch of point clouds (spconv ``Point2VoxelCPU3d`` semantics, see module docstring).

    Args:
        points: (N, C ≥ 3) points, columns ``x, y, z, features...`` (LiDAR frame, metres). All C columns are
            averaged into the voxel feature.
        config: grid and caps.
        batch_index: (N,) sample of each point in ``[0, batch_size)``; None = one sample.
        batch_size: B; default ``max(batch_index) + 1`` (1 without ``batch_index``).
        training: use ``config.max_voxels_train`` instead of ``max_voxels_test``.

    Returns:
        The voxels, sample-major, in voxel-creation order.
    """
    pts = torch.as_tensor(points)
    if pts.dim() != 2 or pts.shape[1] < 3:
        raise ValueError(f"points must be (N, C >= 3), got {tuple(pts.shape)}")
    if not pts.is_floating_point():
        pts = pts.float()
    device = pts.device
    n, c = pts.shape
    if batch_index is None:
        bidx = torch.zeros(n, dtype=torch.long, device=device)
    else:
        bidx = torch.as_tensor(batch_index, device=device).long()
        if bidx.shape != (n,):
            raise ValueError(f"batch_index must be ({n},), got {tuple(bidx.shape)}")
    if batch_size is None:
        batch_size = int(bidx.max()) + 1 if n and batch_index is not None else 1
    if n and (int(bidx.min()) < 0 or int(bidx.max()) >= batch_size):
        raise ValueError(f"batch_index outside [0, {batch_size})")
    gx, gy, gz = config.grid_size
    max_pts = config.max_points_per_voxel
    max_vox = config.max_voxels(training)

    lo = torch.tensor(config.point_cloud_range[:3], dtype=pts.dtype, device=device)
    vs = torch.tensor(config.voxel_size, dtype=pts.dtype, device=device)
    finite = torch.isfinite(pts).all(dim=1)
    cell = torch.floor((torch.where(finite.unsqueeze(1), pts[:, :3], lo) - lo) / vs)
    grid = torch.tensor([gx, gy, gz], dtype=pts.dtype, device=device)
    valid = finite & ((cell >= 0) & (cell < grid)).all(dim=1)
    vpos = valid.nonzero(as_tuple=True)[0]  # input positions of valid points, in input order
    cell = cell[vpos].long()
    vb = bidx[vpos]
    key = ((vb * gz + cell[:, 2]) * gy + cell[:, 1]) * gx + cell[:, 0]

    # One stable sort groups the valid points by voxel, keeping input order inside each voxel.
    m = key.shape[0]
    sorted_key, order = torch.sort(key, stable=True)
    new_group = torch.ones(m, dtype=torch.bool, device=device)
    new_group[1:] = sorted_key[1:] != sorted_key[:-1]
    group_start = new_group.nonzero(as_tuple=True)[0]  # (nu,) first sorted position of each voxel
    nu = group_start.shape[0]
    group = torch.cumsum(new_group, 0) - 1  # voxel (in key order) of each sorted point
    slot = torch.arange(m, device=device) - group_start[group]  # rank in the voxel, in input order
    counts_v = torch.diff(group_start, append=group_start.new_tensor([m]))
    ukeys = sorted_key[group_start]
    first = order[group_start]  # position (among valid points) of each voxel's first point
    # Creation order, sample-major; the rank within its sample decides the voxel cap.
    ubatch = ukeys // (gz * gy * gx)
    created = torch.argsort(ubatch * (m + 1) + first) if batch_size > 1 else torch.argsort(first)
    counts_b = torch.bincount(ubatch, minlength=batch_size)
    starts_b = torch.cumsum(counts_b, 0) - counts_b
    sorted_batch = ubatch[created]
    rank_in_batch = torch.arange(nu, device=device) - starts_b[sorted_batch]
    kept = created[rank_in_batch < max_vox]  # voxel ids (key order) in output order
    new_id = torch.full((nu,), -1, dtype=torch.long, device=device)
    new_id[kept] = torch.arange(kept.shape[0], device=device)

    vid = new_id[group]
    keep_point = (vid >= 0) & (slot < max_pts)
    src = vpos[order[keep_point]]  # input rows of the kept points
    vid = vid[keep_point]
    slot = slot[keep_point]

    nv = kept.shape[0]
    buffer = pts.new_zeros((nv, max_pts, c))
    buffer.view(nv * max_pts, c)[vid * max_pts + slot] = pts[src]
    num_points = counts_v[kept].clamp(max=max_pts)
    point_voxel_index = torch.full((n,), -1, dtype=torch.long, device=device)
    point_voxel_index[src] = vid

    k = ukeys[kept]
    x = k % gx
    rest = k // gx
    y = rest % gy
    rest = rest // gy
    z = rest % gz
    b = rest // gz
    coords = torch.stack([b, z, y, x], dim=1)
    return Voxels(
        features=mean_vfe(buffer, num_points),
        coords=coords,
        num_points=num_points,
        point_buffer=buffer,
        point_voxel_index=point_voxel_index,
        voxel_size=config.voxel_size,
        point_cloud_range=config.point_cloud_range,
        spatial_shape=config.spatial_shape,
        batch_size=int(batch_size),
    )


class Voxelizer(nn.Module):
    """Voxelisation + MeanVFE as a module; the voxel cap follows ``self.training``."""

    def __init__(self, config: VoxelConfig) -> None:
        super().__init__()
        self.config = config

    def forward(
        self, points: torch.Tensor, batch_index: torch.Tensor | None = None, batch_size: int | None = None
    ) -> Voxels:
        return voxelize(points, self.config, batch_index=batch_index, batch_size=batch_size, training=self.training)
