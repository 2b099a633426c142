"""Voxel query: the neighbour search of Voxel-RCNN's voxel RoI pooling and of POP-Pool's sparse levels.

POP-RCNN paper §3.2.1 (POP-Pool: each level of grid points aggregates one feature source with the function
S(F^l, P^l_key, G^l), eq. 4); for the voxel sources of POP-RCNN-V, S is Voxel-RCNN's voxel query + max-pool
(``../shared/reference/DETECTOR.md`` §1.10). Semantics are those of OpenPCDet's ``voxel_query_wrapper``
(``pcdet/ops/pointnet2/pointnet2_stack/src/voxel_query_gpu.cu``, DETECTOR.md §1.11):

* for a query with voxel coordinates ``(b, z, y, x)`` at the source's stride, visit the cells
  ``dz ∈ [−zr, zr]``, ``dy ∈ [−yr, yr]``, ``dx ∈ [−xr, xr]`` in loop order z, y, x (x fastest), skipping cells
  outside the grid and empty cells;
* keep a voxel when the squared distance from its centre to the query point is ``≤ radius²`` (float32 in OpenPCDet);
* take the **first** ``nsample`` hits in that window order; unused slots repeat the first hit;
* no hit → the query is an *empty ball*: ``empty`` is True and its indices are 0.

Returned indices are **rows of the voxel arrays** (batch-global, as the CUDA kernel writes them; OpenPCDet then
subtracts per-sample offsets for its grouping op, which :func:`gather_neighbors` does not need).

Implementation: a dense int32 index volume ``[B, D, H, W]`` (−1 = empty, as OpenPCDet's ``generate_voxel2pinds``;
on CPU one per thread, reused between queries with −1 put back only where voxels were written, :func:`clear_volumes`),
padded by the window's half-widths on every side so that a query whose own cell lies in the grid reads its whole
window at ``base + offset`` with no bounds test (queries outside the grid take the bounds-tested path), or, for very
large grids, a sorted-key table with ``searchsorted``; the window is evaluated for a chunk of queries at
once, only occupied cells get a distance, and the first ``nsample`` hits per query are picked by a rank within
the (query-major, window-ordered) hit list. With ``voxel_size_xyz`` given, window cells that cannot contain a
voxel centre within the radius are pruned beforehand (281 of 729 cells at x_conv2 with radius 0.4 m; the
prototype of DETECTOR.md §4.4 kept 369), which leaves the result bit-identical provided every query lies inside its
coordinates' cell (up to float rounding) and ``voxel_xyz`` are the cell centres — true for grid points whose
coordinates come from :func:`voxel_coords_of_points` and centres ``(idx + 0.5)·voxel·stride + range_min``.

Measured (``benchmarks/bench_sparse_conv.py``, real KITTI frame, 128 RoIs × 6³ = 27,648 queries, nsample 16,
range 4, 1 thread): 0.19–0.27 s per level with pruning, 0.40–0.54 s without (DETECTOR.md §4.4: 0.67–0.79 s). The
padded volume then halved the time of a training step's three voxel queries (0.48–0.53 of the bounds-tested version,
interleaved in one run, bit-identical results).
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import torch

__all__ = [
    "NeighborIndex",
    "clear_volumes",
    "gather_neighbors",
    "max_over_neighbors",
    "query_window",
    "voxel_coords_of_points",
    "voxel_query",
]


@dataclass(frozen=True, slots=True)
class NeighborIndex:
    """Result of a neighbour query (voxel query or ball query) for M queries."""

    idx: torch.Tensor
    """(M, nsample) int64 rows of the searched set (voxels / points); 0 for empty queries."""
    empty: torch.Tensor
    """(M,) bool, True where the query found no neighbour (OpenPCDet's ``empty_ball_mask``)."""


_VOLUMES = threading.local()


def _take_volume(numel: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """A flat ``(numel,)`` index volume of −1. On CPU it is this thread's reused one: the caller writes its voxels,
    and :func:`_give_back` puts −1 back in those cells only. A fresh volume per query (≈ 120 MB at x_conv2 for a batch
    of 2) cost its fill and page faults every time, about a quarter of the query. A volume not given back (an error
    or an interrupt in between) is refilled on its next use."""
    if device.type != "cpu":
        return torch.full((numel,), -1, dtype=dtype, device=device)
    store: dict[torch.dtype, list] = _VOLUMES.__dict__.setdefault("store", {})
    held = store.get(dtype)
    if held is None or held[0].numel() < numel:
        store[dtype] = held = [torch.full((numel,), -1, dtype=dtype), True]
    vol, clean = held
    if not clean:
        vol.fill_(-1)
    held[1] = False
    return vol[:numel]


def _give_back(volume: torch.Tensor, keys: torch.Tensor) -> None:
    """Mark the volume of :func:`_take_volume` clean again: −1 back in the cells that were written."""
    if volume.device.type != "cpu":
        return
    volume[keys] = -1
    held = _VOLUMES.__dict__.get("store", {}).get(volume.dtype)
    if held is not None and held[0].data_ptr() == volume.data_ptr():
        held[1] = True


def clear_volumes() -> None:
    """Release this thread's reused CPU index volumes (kept between queries otherwise)."""
    _VOLUMES.store = {}


def first_hits(
    rows: torch.Tensor, values: torch.Tensor, num_rows: int, nsample: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """First ``nsample`` values per row from a hit list sorted by row (and by priority within a row).

    Args:
        rows: (H,) int64 query row of each hit, non-decreasing.
        values: (H,) int64 neighbour index of each hit.
        num_rows: M.
        nsample: slots per query.

    Returns:
        ``(idx (M, nsample), empty (M,))`` with unused slots repeating the first hit and empty rows 0.
    """
    device = values.device
    counts = torch.bincount(rows, minlength=num_rows)
    start = torch.cumsum(counts, 0) - counts
    rank = torch.arange(rows.shape[0], device=device) - start.index_select(0, rows)
    keep = (rank < nsample).nonzero().squeeze(1)
    idx = torch.zeros(num_rows * nsample, dtype=torch.long, device=device)
    idx[rows.index_select(0, keep) * nsample + rank.index_select(0, keep)] = values.index_select(0, keep)
    idx = idx.view(num_rows, nsample)
    slot = torch.arange(nsample, device=device)
    idx = torch.where(slot.unsqueeze(0) < counts.unsqueeze(1), idx, idx[:, :1])
    return idx, counts == 0


def query_window(
    query_range: int | Sequence[int],
    radius: float | None = None,
    voxel_size_xyz: Sequence[float] | None = None,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Window cell offsets ``(dz, dy, dx)`` in visiting order (z slowest, x fastest), optionally pruned.

    Args:
        query_range: half-widths ``(zr, yr, xr)`` in cells (an int for all three).
        radius: query radius in metres (needed for pruning).
        voxel_size_xyz: voxel edge lengths ``(x, y, z)`` in metres at the source's stride; with ``radius``, drop
            offsets whose nearest possible centre distance ``‖max(0, |d| − 0.51)·v‖`` exceeds the radius (a query
            inside its cell is at least ``|d| − ½`` cells from the centre of the cell ``d`` away; the extra 0.01
            cell absorbs float rounding of the query's cell).
        device: device of the result.

    Returns:
        (W, 3) int64 offsets.
    """
    zr, yr, xr = (query_range,) * 3 if isinstance(query_range, int) else tuple(int(r) for r in query_range)
    axes = [torch.arange(-r, r + 1, device=device) for r in (zr, yr, xr)]
    offs = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 3)
    if radius is not None and voxel_size_xyz is not None:
        vx, vy, vz = (float(v) for v in voxel_size_xyz)
        v = torch.tensor([vz, vy, vx], dtype=torch.float64, device=device)
        gap = ((offs.abs().double() - 0.51).clamp(min=0) * v).square().sum(dim=1)
        offs = offs[gap <= float(radius) ** 2]
    return offs


def voxel_coords_of_points(
    xyz: torch.Tensor, point_cloud_range_min: Sequence[float], voxel_size_xyz: Sequence[float], stride: int = 1
) -> torch.Tensor:
    """Voxel coordinates ``(z, y, x)`` of points at a stride, as Voxel-RCNN computes its grid-point coords.

    ``⌊(p − range_min) / voxel_size⌋ // stride`` per axis (DETECTOR.md §1.10).

    Args:
        xyz: (M, 3) points ``(x, y, z)`` in metres.
        point_cloud_range_min: ``(x_min, y_min, z_min)``.
        voxel_size_xyz: voxel size at stride 1, ``(x, y, z)`` metres.
        stride: the source's stride (1, 2, 4, 8).

    Returns:
        (M, 3) int64 ``(z, y, x)``.
    """
    lo = xyz.new_tensor(list(point_cloud_range_min))
    vs = xyz.new_tensor(list(voxel_size_xyz))
    cells = torch.floor((xyz - lo) / vs).long()
    cells = torch.div(cells, stride, rounding_mode="floor")
    return cells[:, [2, 1, 0]]


def voxel_query(
    query_xyz: torch.Tensor,
    query_coords: torch.Tensor,
    voxel_xyz: torch.Tensor,
    voxel_coords: torch.Tensor,
    spatial_shape: Sequence[int],
    batch_size: int,
    *,
    radius: float,
    nsample: int,
    query_range: int | Sequence[int],
    voxel_size_xyz: Sequence[float] | None = None,
    method: Literal["auto", "dense", "sorted"] = "auto",
    chunk_cells: int = 1 << 20,
) -> NeighborIndex:
    """OpenPCDet voxel query (see module docstring for the exact rule).

    Args:
        query_xyz: (M, 3) query points ``(x, y, z)`` in metres.
        query_coords: (M, 4) integer ``(b, z, y, x)`` voxel coordinates of the queries at this stride; they may lie
            outside the grid (only in-grid window cells are visited).
        voxel_xyz: (N, 3) voxel centres ``(x, y, z)`` in metres.
        voxel_coords: (N, 4) integer ``(b, z, y, x)`` voxel coordinates (unique).
        spatial_shape: grid ``(D, H, W)``.
        batch_size: B.
        radius: ball radius in metres (kept: ``d² ≤ radius²``).
        nsample: neighbours per query.
        query_range: window half-widths ``(zr, yr, xr)`` in cells.
        voxel_size_xyz: voxel size at this stride, enables window pruning (results unchanged, see module doc).
        method: ``"dense"`` index volume, ``"sorted"`` key search, or ``"auto"`` (dense up to 2²⁷ cells).
        chunk_cells: queries × window cells processed at once (memory bound).

    Returns:
        Indices (M, nsample) into the voxel rows and the empty mask (M,).
    """
    if nsample < 1:
        raise ValueError("nsample must be ≥ 1")
    device = voxel_xyz.device
    m = query_xyz.shape[0]
    n = voxel_xyz.shape[0]
    d_, h_, w_ = (int(s) for s in spatial_shape)
    if m == 0 or n == 0:
        return NeighborIndex(
            torch.zeros((m, nsample), dtype=torch.long, device=device), torch.ones(m, dtype=torch.bool, device=device)
        )
    offs = query_window(query_range, radius, voxel_size_xyz, device)
    num_w = offs.shape[0]
    vc = voxel_coords.long()
    cells = batch_size * d_ * h_ * w_
    if method == "auto":
        method = "dense" if cells <= (1 << 27) else "sorted"
    # The dense volume has a margin of the window's half-widths on every side, so a query whose own cell is inside the
    # grid reads its whole window at base + offset with no bounds test; only queries outside the grid need one.
    zr, yr, xr = (int(v) for v in offs.abs().amax(dim=0).tolist()) if method == "dense" else (0, 0, 0)
    pd_, ph_, pw_ = d_ + 2 * zr, h_ + 2 * yr, w_ + 2 * xr
    if method == "dense":
        keys = ((vc[:, 0] * pd_ + vc[:, 1] + zr) * ph_ + vc[:, 2] + yr) * pw_ + vc[:, 3] + xr
        volume = _take_volume(batch_size * pd_ * ph_ * pw_, torch.int32 if n < 2**31 else torch.long, device)
        volume[keys] = torch.arange(n, dtype=volume.dtype, device=device)
        # int32 window indices where the volume allows: half the memory traffic of the largest tensors of the query
        lin_dtype = torch.int32 if volume.numel() < 2**31 else torch.long
        off_lin = ((offs[:, 0] * ph_ + offs[:, 1]) * pw_ + offs[:, 2]).to(lin_dtype)
        sorted_keys = perm = None
    elif method == "sorted":
        keys = ((vc[:, 0] * d_ + vc[:, 1]) * h_ + vc[:, 2]) * w_ + vc[:, 3]
        sorted_keys, perm = torch.sort(keys)
        volume = off_lin = None
    else:
        raise ValueError(f"unknown method {method!r}")

    def checked(q: torch.Tensor) -> torch.Tensor:
        """Window of each query with a bounds test: (q, W) voxel rows, -1 where empty or outside the grid."""
        z = q[:, 1:2] + offs[:, 0]
        y = q[:, 2:3] + offs[:, 1]
        x = q[:, 3:4] + offs[:, 2]
        inb = (z >= 0) & (z < d_) & (y >= 0) & (y < h_) & (x >= 0) & (x < w_)
        if volume is not None:
            lin = torch.where(inb, ((q[:, 0:1] * pd_ + z + zr) * ph_ + y + yr) * pw_ + x + xr, 0)
            return torch.where(inb, volume[lin], -1)
        lin = torch.where(inb, ((q[:, 0:1] * d_ + z) * h_ + y) * w_ + x, 0)
        pos = torch.searchsorted(sorted_keys, lin).clamp_(max=n - 1)
        return torch.where(inb & (sorted_keys[pos] == lin), perm[pos], -1)

    try:
        qc = query_coords.long()
        radius2 = torch.tensor(radius, dtype=voxel_xyz.dtype, device=device).square()
        chunk = max(1, chunk_cells // num_w)
        idx_parts, empty_parts = [], []
        for s in range(0, m, chunk):
            q = qc[s : s + chunk]
            mc = q.shape[0]
            if volume is not None and off_lin is not None:
                inside = (q[:, 1:] >= 0).all(dim=1) & (q[:, 1] < d_) & (q[:, 2] < h_) & (q[:, 3] < w_)
                base = ((q[:, 0] * pd_ + q[:, 1] + zr) * ph_ + q[:, 2] + yr) * pw_ + q[:, 3] + xr
                if bool(inside.all()):
                    found = volume.index_select(0, (base.to(lin_dtype)[:, None] + off_lin).view(-1)).view(mc, num_w)
                else:
                    found = volume.new_empty(mc, num_w)
                    b_in = base[inside].to(lin_dtype)
                    found[inside] = volume.index_select(0, (b_in[:, None] + off_lin).view(-1)).view(-1, num_w)
                    found[~inside] = checked(q[~inside])
            else:
                found = checked(q)
            flat = (found >= 0).view(-1).nonzero().squeeze(1)  # query-major, window order
            rows = torch.div(flat, num_w, rounding_mode="floor")
            vox = found.view(-1).index_select(0, flat).long()
            cxyz = voxel_xyz.index_select(0, vox)
            qxyz = query_xyz[s : s + chunk].index_select(0, rows)
            dx = cxyz[:, 0] - qxyz[:, 0]
            dy = cxyz[:, 1] - qxyz[:, 1]
            dz = cxyz[:, 2] - qxyz[:, 2]
            hit = ((dx * dx + dy * dy + dz * dz) <= radius2).nonzero().squeeze(1)
            idx, empty = first_hits(rows.index_select(0, hit), vox.index_select(0, hit), mc, nsample)
            idx_parts.append(idx)
            empty_parts.append(empty)
        return NeighborIndex(torch.cat(idx_parts), torch.cat(empty_parts))
    finally:
        if volume is not None:  # the reused volume back to all −1
            _give_back(volume, keys)


def gather_neighbors(features: torch.Tensor, neighbors: NeighborIndex) -> torch.Tensor:
    """Group features by a neighbour index: ``(N, C)`` → ``(M, nsample, C)``, zero for empty queries.

    Differentiable w.r.t. ``features`` (autograd's index_select backward scatters the gradient back).

    Args:
        features: (N, C) features of the searched set (voxels or points).
        neighbors: result of :func:`voxel_query` or :func:`~detector.ops.ball_query.ball_query`.

    Returns:
        (M, nsample, C) grouped features.
    """
    m, k = neighbors.idx.shape
    if features.shape[0] == 0:  # every query is empty
        return features.new_zeros((m, k, features.shape[1]))
    grouped = features.index_select(0, neighbors.idx.reshape(-1)).view(m, k, features.shape[1])
    return grouped.masked_fill(neighbors.empty.view(m, 1, 1), 0)


class _NeighborMax(torch.autograd.Function):
    """``out[m, c] = max_s table[idx[m, s], c]``; the gradient goes to the arg-max row of each (m, c)."""

    @staticmethod
    def forward(ctx, table: torch.Tensor, idx: torch.Tensor, chunk: int) -> torch.Tensor:  # type: ignore[override]
        m, c = idx.shape[0], table.shape[1]
        out = table.new_empty(m, c)
        arg = torch.empty(m, c, dtype=torch.long, device=table.device)
        for s in range(0, m, chunk):
            part = idx[s : s + chunk]
            val, slot = table.index_select(0, part.reshape(-1)).view(part.shape[0], part.shape[1], c).max(dim=1)
            out[s : s + chunk] = val
            arg[s : s + chunk] = part.gather(1, slot)
        ctx.save_for_backward(arg)
        ctx.num_rows = table.shape[0]
        return out

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor, None, None]:  # type: ignore[override]
        (arg,) = ctx.saved_tensors
        out = grad.new_zeros(ctx.num_rows, grad.shape[1])
        return out.scatter_add_(0, arg, grad), None, None


def max_over_neighbors(table: torch.Tensor, idx: torch.Tensor, chunk_rows: int = 1 << 16) -> torch.Tensor:
    """Channel-wise maximum of ``table``'s rows over each query's neighbours: ``(N, C)``, ``(M, nsample)`` → ``(M, C)``.

    Equal to ``table[idx].max(dim=1).values`` with the same gradient (to the row holding each maximum), without the
    ``(M, nsample, C)`` tensor in the autograd graph: the forward works through chunks of about ``chunk_rows`` gathered
    rows and keeps only the arg-max rows, and the backward scatters ``M × C`` values instead of ``M × nsample × C``.
    """
    if idx.shape[0] == 0 or idx.shape[1] == 0:
        return table.new_zeros(idx.shape[0], table.shape[1]) + table.sum() * 0
    return _NeighborMax.apply(table, idx, max(1, chunk_rows // idx.shape[1]))
