"""Sparse 3D backbone: VoxelBackBone8x (paper §III-A, Voxel-RCNN) and VoxelResBackBone8x (the release).

Layer list and channel counts follow `../shared/reference/DETECTOR.md` §1.2: ``conv_input`` (subm 4→16), ``conv1``
(x_conv1, stride 1), ``conv2``..``conv4`` (a strided sparse conv then two submanifold convs; x_conv2/3/4 at strides
2/4/8) and ``conv_out`` (k(3,1,1) s(2,1,1), z-downsampling before height compression). Every conv is bias-free (the
residual blocks' convs carry a bias, as in OpenPCDet) and followed by BatchNorm1d + ReLU. Built on the pure-torch sparse
convolution of :mod:`detector.ops.sparse_conv`, so it runs on CPU and CUDA and trains with no compiled extension.
"""

from __future__ import annotations

import torch
from torch import nn

from detector.config import Backbone3dConfig
from detector.ops.sparse_conv import SparseConv3d, SparseSequential, SparseTensor, SubMConv3d
from detector.stages import SparseLevels
from detector.voxelize import Voxels

__all__ = ["SparseBackbone3d"]


def _block(
    cin: int,
    cout: int,
    cfg: Backbone3dConfig,
    *,
    subm: bool,
    key: str,
    stride: int | tuple = 1,
    padding: int | tuple = 1,
    kernel: int | tuple = 3,
) -> SparseSequential:
    conv: nn.Module
    if subm:
        conv = SubMConv3d(cin, cout, kernel, padding=padding, bias=False, indice_key=key)
    else:
        conv = SparseConv3d(cin, cout, kernel, stride=stride, padding=padding, bias=False, indice_key=key)
    return SparseSequential(conv, nn.BatchNorm1d(cout, eps=cfg.bn_eps, momentum=cfg.bn_momentum), nn.ReLU())


class SparseBasicBlock(nn.Module):
    """Residual block of VoxelResBackBone8x: two biased subm convs with BN, identity add, ReLU."""

    def __init__(self, channels: int, cfg: Backbone3dConfig, key: str) -> None:
        super().__init__()
        self.conv1 = SubMConv3d(channels, channels, 3, padding=1, bias=True, indice_key=key)
        self.bn1 = nn.BatchNorm1d(channels, eps=cfg.bn_eps, momentum=cfg.bn_momentum)
        self.conv2 = SubMConv3d(channels, channels, 3, padding=1, bias=True, indice_key=key)
        self.bn2 = nn.BatchNorm1d(channels, eps=cfg.bn_eps, momentum=cfg.bn_momentum)

    def forward(self, x: SparseTensor) -> SparseTensor:
        out = self.conv1(x)
        out = out.replace_feature(torch.relu(self.bn1(out.features)))
        out = self.conv2(out)
        return out.replace_feature(torch.relu(self.bn2(out.features) + x.features))


class SparseBackbone3d(nn.Module):
    """VoxelBackBone8x / VoxelResBackBone8x over MeanVFE voxels.

    Args:
        cfg: backbone config.
        in_channels: voxel feature width (4 for x, y, z, intensity).
    """

    def __init__(self, cfg: Backbone3dConfig, in_channels: int = 4) -> None:
        super().__init__()
        self.cfg = cfg
        c1, c2, c3, c4 = cfg.channels
        res = cfg.kind == "res"
        self.conv_input = _block(in_channels, c1, cfg, subm=True, key="subm1")

        def stage(cin: int, cout: int, k: int, stride_pad: tuple | int) -> nn.Module:
            down = _block(cin, cout, cfg, subm=False, key=f"spconv{k}", stride=2, padding=stride_pad)
            if res:
                # plain nn.Sequential: every member maps SparseTensor -> SparseTensor
                return nn.Sequential(
                    down, SparseBasicBlock(cout, cfg, f"res{k}"), SparseBasicBlock(cout, cfg, f"res{k}")
                )
            return SparseSequential(
                down,
                _block(cout, cout, cfg, subm=True, key=f"subm{k}"),
                _block(cout, cout, cfg, subm=True, key=f"subm{k}"),
            )

        if res:
            self.conv1: nn.Module = nn.Sequential(SparseBasicBlock(c1, cfg, "res1"), SparseBasicBlock(c1, cfg, "res1"))
        else:
            self.conv1 = _block(c1, c1, cfg, subm=True, key="subm1")
        self.conv2 = stage(c1, c2, 2, 1)
        self.conv3 = stage(c2, c3, 3, 1)
        self.conv4 = stage(c3, c4, 4, (0, 1, 1))
        self.conv_out = _block(
            c4, cfg.out_channels, cfg, subm=False, key="spconv_down2", stride=(2, 1, 1), padding=0, kernel=(3, 1, 1)
        )
        self.channels = {"x_conv1": c1, "x_conv2": c2, "x_conv3": c3, "x_conv4": c4, "conv_out": cfg.out_channels}
        self.strides = {"x_conv1": 1, "x_conv2": 2, "x_conv3": 4, "x_conv4": 8, "conv_out": 8}

    def forward(self, voxels: Voxels) -> SparseLevels:
        """Voxels -> the four sparse levels and conv_out. The z axis is padded by one cell (sparse shape 41 × H × W)."""
        d, h, w = voxels.spatial_shape
        x = SparseTensor(voxels.features, voxels.coords, (d + 1, h, w), voxels.batch_size)
        x = self.conv_input(x)
        x1 = self.conv1(x)
        x2 = self.conv2(x1)
        x3 = self.conv3(x2)
        x4 = self.conv4(x3)
        out = self.conv_out(x4)
        levels = {"x_conv1": x1, "x_conv2": x2, "x_conv3": x3, "x_conv4": x4, "conv_out": out}
        return SparseLevels(levels, dict(self.strides), voxels.voxel_size, voxels.point_cloud_range)
