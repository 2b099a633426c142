"""Point-wise 3NN interpolation between two sets of grid points, per RoI (POP-Fuse resampling).

POP-RCNN paper §3.2.2: cross-scale connections between adjacent pyramid levels are resampled with "3NN interpolation
for both upsampling and downsampling", point-specific. The numerics follow OpenPCDet's ``pointnet2_stack``
``three_nn`` / ``three_interpolate`` (``pcdet/ops/pointnet2/pointnet2_stack/src/interpolate_gpu.cu``, DETECTOR.md
§2.5):

* ``three_nn``: for every destination point the three source points of smallest squared distance
  ``(ux − x)² + (uy − y)² + (uz − z)²``; ties go to the lower source index (the kernel's sequential scan with strict
  ``<``); the returned distance is the square root;
* weights ``w_i = (1 / (d_i + 1e-8)) / Σ_j (1 / (d_j + 1e-8))``;
* ``three_interpolate``: ``out = Σ_i w_i · f[idx_i]``.

Unlike the release (whose unused path searches all RoIs of a sample at once), the search here is **per RoI**:
inputs are batched as ``(R, G, ·)``, and neighbours never cross RoIs. Features are channel-last ``(R, G, C)``, as the
stage outputs. With fewer than 3 source points the missing neighbours get index 0 and distance ``inf``, hence weight
0 — as in OpenPCDet, whose initial distance 1e40 overflows to ``inf`` when stored as float32.
"""

from __future__ import annotations

import torch

__all__ = [
    "interpolation_matrix",
    "interpolation_weights",
    "three_interpolate",
    "three_nn",
    "three_nn_interpolate",
]


def three_nn(
    dst_xyz: torch.Tensor, src_xyz: torch.Tensor, chunk_elems: int = 1 << 22
) -> tuple[torch.Tensor, torch.Tensor]:
    """Three nearest source points of every destination point, per RoI.

    Args:
        dst_xyz: (R, Gd, 3) destination ("unknown") points.
        src_xyz: (R, Gs, 3) source ("known") points of the same RoIs.
        chunk_elems: RoIs are processed in chunks of about this many ``Gd × Gs`` distances.

    Returns:
        ``dist`` (R, Gd, 3) Euclidean distances (ascending) and ``idx`` (R, Gd, 3) int64 source indices in
        ``[0, Gs)``. Not differentiable (as OpenPCDet's); weights derived from ``dist`` carry no gradient.
    """
    if dst_xyz.dim() != 3 or src_xyz.dim() != 3 or dst_xyz.shape[-1] != 3 or src_xyz.shape[-1] != 3:
        raise ValueError(f"expected (R, G, 3) inputs, got {tuple(dst_xyz.shape)} and {tuple(src_xyz.shape)}")
    if dst_xyz.shape[0] != src_xyz.shape[0]:
        raise ValueError(f"RoI counts differ: {dst_xyz.shape[0]} vs {src_xyz.shape[0]}")
    r, gd, _ = dst_xyz.shape
    gs = src_xyz.shape[1]
    device = dst_xyz.device
    if r * gd == 0:
        return dst_xyz.new_zeros((r, gd, 3)), torch.zeros((r, gd, 3), dtype=torch.long, device=device)
    if gs == 0:
        raise ValueError("three_nn needs at least one source point per RoI")
    dists, idxs = [], []
    step = max(1, chunk_elems // max(gd * gs, 1))
    with torch.no_grad():
        for s in range(0, r, step):
            u = dst_xyz[s : s + step]
            k = src_xyz[s : s + step]
            dx = u[:, :, None, 0] - k[:, None, :, 0]
            dy = u[:, :, None, 1] - k[:, None, :, 1]
            dz = u[:, :, None, 2] - k[:, None, :, 2]
            d2 = dx * dx + dy * dy + dz * dz  # (r, Gd, Gs)
            best_d, best_i = [], []
            for _ in range(3):  # argmin returns the first minimum: ties go to the lower index
                i = d2.argmin(dim=2, keepdim=True)
                best_i.append(i)
                best_d.append(d2.gather(2, i))
                d2.scatter_(2, i, float("inf"))
            dists.append(torch.cat(best_d, 2))
            idxs.append(torch.cat(best_i, 2))
    return torch.cat(dists).sqrt(), torch.cat(idxs)


def interpolation_weights(dist: torch.Tensor) -> torch.Tensor:
    """Inverse-distance weights ``(1/(d + 1e-8)) / Σ (1/(d + 1e-8))`` over the last axis (OpenPCDet)."""
    recip = 1.0 / (dist + 1e-8)
    return recip / recip.sum(dim=-1, keepdim=True)


def three_interpolate(features: torch.Tensor, idx: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Weighted sum of three source features per destination point, per RoI.

    Args:
        features: (R, Gs, C) source features.
        idx: (R, Gd, 3) or (1, Gd, 3) (shared by all RoIs) source indices in ``[0, Gs)``.
        weight: same leading shape as ``idx``, the interpolation weights.

    Returns:
        (R, Gd, C) ``Σ_i weight_i · features[idx_i]``; differentiable w.r.t. ``features`` and ``weight``.
    """
    r, gs, c = features.shape
    if idx.shape != weight.shape or idx.dim() != 3 or idx.shape[-1] != 3:
        raise ValueError(f"idx and weight must both be (R, Gd, 3), got {tuple(idx.shape)}, {tuple(weight.shape)}")
    gd = idx.shape[1]
    idx = idx.expand(r, gd, 3)
    weight = weight.expand(r, gd, 3)
    if r * gd == 0:
        return features.new_zeros((r, gd, c))
    base = (torch.arange(r, device=idx.device) * gs).view(r, 1, 1)
    flat = (idx + base).reshape(-1)
    grouped = features.reshape(r * gs, c).index_select(0, flat).view(r, gd, 3, c)
    return (grouped * weight.unsqueeze(-1)).sum(dim=2)


def interpolation_matrix(idx: torch.Tensor, weight: torch.Tensor, num_src: int) -> torch.Tensor:
    """Dense ``(R, Gd, Gs)`` interpolation matrix A, so that ``A @ features`` equals :func:`three_interpolate`.

    Useful when ``Gd × Gs`` is small: one batched matmul instead of a gather, and with ``(1, Gd, 3)`` inputs a single
    matrix shared by all RoIs (e.g. grids in box-normalised coordinates). Differentiable w.r.t. ``weight``.
    """
    lead, gd, _ = idx.shape
    a = weight.new_zeros((lead, gd, num_src))
    return a.scatter_add(2, idx, weight)


def three_nn_interpolate(dst_xyz: torch.Tensor, src_xyz: torch.Tensor, src_features: torch.Tensor) -> torch.Tensor:
    """Resample ``(R, Gs, C)`` features from ``src_xyz`` to ``dst_xyz`` by 3NN inverse-distance interpolation."""
    dist, idx = three_nn(dst_xyz, src_xyz)
    return three_interpolate(src_features, idx, interpolation_weights(dist))
