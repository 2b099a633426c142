"""Typed outputs of every detector stage, the :class:`Trace` that holds them all, and :class:`DetectorOutput`.

One batching convention (ARCHITECTURE.md §3): points and voxels carry a batch-index column / vector; RoIs are padded to
``(B, N, ...)`` with a validity mask; final detections are flat with a batch index. All boxes are LiDAR-frame
``(x, y, z, dx, dy, dz, heading)`` with the gravity centre. Shapes are documented once, here.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor

from detector.ops.sparse_conv import SparseTensor
from detector.voxelize import Voxels

__all__ = [
    "BevFeatures",
    "DensityScores",
    "Detections",
    "DetectorOutput",
    "FusedFeatures",
    "GridLevel",
    "GridPyramid",
    "GroundTruth",
    "PointBatch",
    "Proposals",
    "SparseLevels",
    "Trace",
    "Voxels",
]


@dataclass(frozen=True)
class PointBatch:
    """Input points of B frames."""

    points: Tensor
    """(N, 4+) x, y, z, intensity (+ extra) in the LiDAR frame."""
    batch_index: Tensor
    """(N,) int64 frame of each point in [0, B)."""
    batch_size: int
    """B."""
    sources: tuple[str, ...] = ()
    """Where each frame came from (paths), if known."""

    def frame_points(self, b: int) -> Tensor:
        """Points of frame ``b`` (M, 4+)."""
        return self.points[self.batch_index == b]

    def to(self, device: torch.device | str) -> PointBatch:
        """Same batch on another device."""
        return PointBatch(self.points.to(device), self.batch_index.to(device), self.batch_size, self.sources)

    @staticmethod
    def collate(frames: list[Tensor], sources: tuple[str, ...] = ()) -> PointBatch:
        """Concatenate per-frame (M_b, C) point tensors into one batch."""
        if not frames:
            raise ValueError("need at least one frame")
        cols = {f.shape[1] for f in frames}
        if len(cols) != 1:
            raise ValueError(f"frames have different column counts {sorted(cols)}")
        pts = torch.cat(frames, dim=0)
        idx = torch.cat([torch.full((f.shape[0],), b, dtype=torch.long, device=f.device) for b, f in enumerate(frames)])
        return PointBatch(pts, idx, len(frames), sources)


@dataclass(frozen=True)
class GroundTruth:
    """Training targets of B frames: boxes of the detected classes only."""

    boxes: tuple[Tensor, ...]
    """Per frame (M_b, 7) LiDAR boxes."""
    labels: tuple[Tensor, ...]
    """Per frame (M_b,) int64 1-based class labels into ``class_names``."""

    def to(self, device: torch.device | str) -> GroundTruth:
        """Same targets on another device."""
        return GroundTruth(tuple(b.to(device) for b in self.boxes), tuple(lb.to(device) for lb in self.labels))


@dataclass(frozen=True)
class SparseLevels:
    """Outputs of the sparse 3D backbone (paper §III-A: F_1x, F_2x, F_4x, F_8x)."""

    levels: dict[str, SparseTensor]
    """``x_conv1`` (stride 1), ``x_conv2`` (2), ``x_conv3`` (4), ``x_conv4`` (8) and ``conv_out`` (8, z-downsampled)."""
    strides: dict[str, int]
    """Stride of each level relative to the input voxel grid."""
    voxel_size: tuple[float, float, float]
    """Input voxel size (x, y, z) in metres; a level's voxel is this times its stride."""
    point_cloud_range: tuple[float, float, float, float, float, float]
    """Detection range."""

    def centers(self, name: str) -> Tensor:
        """(N, 3) voxel centres (x, y, z) in metres of a level's active sites."""
        st = self.levels[name]
        s = self.strides[name]
        idx = st.indices.long()
        vs = torch.tensor(self.voxel_size, dtype=st.features.dtype, device=idx.device) * s
        lo = torch.tensor(self.point_cloud_range[:3], dtype=st.features.dtype, device=idx.device)
        return (idx[:, [3, 2, 1]].to(st.features.dtype) + 0.5) * vs + lo


@dataclass(frozen=True)
class BevFeatures:
    """Bird's-eye-view maps (DETECTOR.md §1.2-1.3)."""

    spatial: Tensor
    """(B, C_h, H, W) height-compressed 3D features (y rows, x columns)."""
    features: Tensor
    """(B, C, H, W) BEV backbone output fed to the RPN."""
    stride: int
    """Map cell = ``stride`` input voxels."""


@dataclass(frozen=True)
class Proposals:
    """RPN output after the proposal layer (DETECTOR.md §1.8)."""

    cls_preds: Tensor
    """(B, H, W, A·K) raw class logits per anchor."""
    box_preds: Tensor
    """(B, H, W, A·7) raw box residuals."""
    dir_preds: Tensor
    """(B, H, W, A·bins) raw direction logits."""
    score_map: Tensor
    """(B, H, W) sigmoid of the best class logit over the anchors of each BEV cell (for heat maps)."""
    rois: Tensor
    """(B, N, 7) proposals, zero-padded."""
    roi_scores: Tensor
    """(B, N) best class logit of each proposal."""
    roi_labels: Tensor
    """(B, N) int64 class label (1-based), 0 for padding."""
    mask: Tensor
    """(B, N) bool, True for real proposals."""


@dataclass(frozen=True)
class GridLevel:
    """One pyramid level of POP-Pool for R RoIs."""

    source: str
    """Feature source (``x_conv2`` ... ``bev``; ``+``-joined in pyramid mode)."""
    grid_shape: tuple[int, int, int]
    """Grid points per axis."""
    points: Tensor
    """(R, G, 3) grid points in the LiDAR frame (metres)."""
    local_points: Tensor
    """(R, G, 3) grid points in the RoI frame (metres)."""
    features: Tensor
    """(R, G, C) pooled features."""
    empty: Tensor
    """(R, G) bool, True where no source voxel lay within the radius (of any source; never for a BEV level)."""


@dataclass(frozen=True)
class GridPyramid:
    """POP-Pool output (paper eq. 4): one level per feature source."""

    levels: tuple[GridLevel, ...]
    """Finest first."""
    roi_batch_index: Tensor
    """(R,) frame of each RoI."""
    rois: Tensor
    """(R, 7) the RoIs the grids were built on."""


@dataclass(frozen=True)
class FusedFeatures:
    """POP-Fuse output (paper eq. 6-7)."""

    levels: tuple[Tensor, ...]
    """Per level (R, G_l, C_o) output features; when fusion is off, the pooled features themselves."""
    flat: Tensor
    """(R, F) the flattened concatenation fed to the shared FCs."""
    nodes: dict[tuple[int, int], Tensor] = field(default_factory=dict)
    """Optional per-node features keyed (column, level), kept only when probing is asked for."""


@dataclass(frozen=True)
class DensityScores:
    """DADCS numbers for the refined boxes of every RoI (paper eq. 8-9)."""

    boxes: Tensor
    """(R, 7) refined boxes (regression branch output, before scoring)."""
    num_points: Tensor
    """(R,) int64 raw points inside each refined box."""
    distance: Tensor
    """(R,) distance of each box centre to the sensor (m)."""
    density: Tensor
    """(R, k) density feature fed to the classifier (k = 0 when density scoring is off)."""
    scores: Tensor
    """(R,) sigmoid of the classification logit."""
    logits: Tensor
    """(R,) classification logit."""
    box_deltas: Tensor
    """(R, 7) raw regression output in the RoI frame."""


@dataclass(frozen=True)
class Detections:
    """Final boxes over a batch."""

    boxes: Tensor
    """(M, 7) boxes."""
    scores: Tensor
    """(M,) confidence in [0, 1]."""
    labels: Tensor
    """(M,) int64 class label (1-based into ``class_names``)."""
    batch_index: Tensor
    """(M,) int64 frame of each box."""
    roi_index: Tensor
    """(M,) int64 row of the RoI each box was refined from (into the :class:`GridPyramid` rows)."""

    def frame(self, b: int) -> Detections:
        """The detections of one frame."""
        m = self.batch_index == b
        return Detections(self.boxes[m], self.scores[m], self.labels[m], self.batch_index[m], self.roi_index[m])

    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    def names(self, class_names: Sequence[str]) -> list[str]:
        """The class name of each box (``labels`` are 1-based into ``class_names``)."""
        return [class_names[k - 1] for k in self.labels.tolist()]


@dataclass(frozen=True)
class Trace:
    """Every stage's output for one forward pass, plus wall time per stage (seconds)."""

    points: PointBatch
    voxels: Voxels
    sparse: SparseLevels
    bev: BevFeatures
    proposals: Proposals
    grid: GridPyramid
    fused: FusedFeatures
    density: DensityScores
    detections: Detections
    timings: dict[str, float]
    """Wall time of each stage in seconds, in execution order."""


@dataclass(frozen=True)
class DetectorOutput:
    """What the model returns, in training and at test time alike."""

    detections: Detections
    losses: dict[str, Tensor] | None = None
    """Loss terms in training (``total`` included)."""
    trace: Trace | None = None
    """Every stage's output when ``trace=True``."""
