"""Ball query (PointNet++ / OpenPCDet ``pointnet2_stack`` semantics), brute force in chunks.

Not used by POP-RCNN-V itself (its sparse levels use :func:`~detector.ops.voxel_query.voxel_query`); provided for
point-based pooling variants (POP-RCNN-PV, paper §4.2.2). Semantics of OpenPCDet's stacked ``ball_query``
(``pcdet/ops/pointnet2/pointnet2_stack/src/ball_query_gpu.cu``, DETECTOR.md §3): for each query, scan the points of
the same sample in row order and keep the first ``nsample`` with squared distance **strictly** below ``radius²``;
unused slots repeat the first hit; no hit → empty (index 0). Indices are rows of ``xyz`` (batch-global; OpenPCDet
returns them relative to the sample's first row).
"""

from __future__ import annotations

import torch

from detector.ops.voxel_query import NeighborIndex, first_hits

__all__ = ["ball_query"]


def ball_query(
    query_xyz: torch.Tensor,
    query_batch: torch.Tensor,
    xyz: torch.Tensor,
    xyz_batch: torch.Tensor,
    *,
    radius: float,
    nsample: int,
    chunk_pairs: int = 1 << 22,
) -> NeighborIndex:
    """First ``nsample`` points of the same sample within ``radius`` of each query.

    Args:
        query_xyz: (M, 3) query points.
        query_batch: (M,) sample index of each query.
        xyz: (N, 3) points searched.
        xyz_batch: (N,) sample index of each point.
        radius: ball radius (kept: ``d² < radius²``).
        nsample: neighbours per query.
        chunk_pairs: query × point pairs evaluated at once (memory bound).

    Returns:
        Indices (M, nsample) into the rows of ``xyz`` and the empty mask (M,).
    """
    if nsample < 1:
        raise ValueError("nsample must be ≥ 1")
    device = xyz.device
    m = query_xyz.shape[0]
    idx = torch.zeros((m, nsample), dtype=torch.long, device=device)
    empty = torch.ones(m, dtype=torch.bool, device=device)
    if m == 0 or xyz.shape[0] == 0:
        return NeighborIndex(idx, empty)
    radius2 = torch.tensor(radius, dtype=xyz.dtype, device=device).square()
    qb = query_batch.long()
    pb = xyz_batch.long()
    order = torch.argsort(pb, stable=True)  # rows grouped by sample, row order kept inside a sample
    sorted_b = pb[order]
    for b in torch.unique(qb).tolist():
        qrows = (qb == b).nonzero().squeeze(1)
        lo = int(torch.searchsorted(sorted_b, torch.tensor(b, device=device)))
        hi = int(torch.searchsorted(sorted_b, torch.tensor(b, device=device), right=True))
        if hi == lo:
            continue
        prow = order[lo:hi]
        pts = xyz.index_select(0, prow)
        chunk = max(1, chunk_pairs // pts.shape[0])
        for s in range(0, qrows.shape[0], chunk):
            qr = qrows[s : s + chunk]
            q = query_xyz.index_select(0, qr)
            dx = q[:, None, 0] - pts[None, :, 0]
            dy = q[:, None, 1] - pts[None, :, 1]
            dz = q[:, None, 2] - pts[None, :, 2]
            hit = (dx * dx + dy * dy + dz * dz) < radius2
            rows, cols = hit.nonzero(as_tuple=True)
            i, e = first_hits(rows, prow.index_select(0, cols), qr.shape[0], nsample)
            idx[qr] = i
            empty[qr] = e
    return NeighborIndex(idx, empty)
