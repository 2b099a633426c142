"""Sparse 3D convolution in pure PyTorch (CPU and CUDA, no compiled extension).

The 3D backbone of POP-RCNN-V (paper §3.1, "sparse and sub-manifold convolutions", after SECOND) and of its
Voxel-RCNN baseline is OpenPCDet's ``VoxelBackBone8x`` (``../shared/reference/DETECTOR.md`` §1.2), written for
``spconv``. This module re-implements the two layer types it needs with spconv 2.x semantics:

* :class:`SubMConv3d` (submanifold): the output sites are exactly the input sites; each output row is the
  cross-correlation of the kernel with the active inputs around it (inactive sites count as zero).
* :class:`SparseConv3d` (regular sparse conv, usually strided): the output sites are every output position whose
  receptive field contains at least one active input, i.e. the non-zero set of a dense ``conv3d`` of the occupancy.

Both equal a dense ``torch.nn.functional.conv3d`` of the densified input, sampled at the output sites (tested).

Algorithm (DETECTOR.md §4.3, the "pairs" variant):

1. **Rulebook**: for every kernel offset ``k`` the list of (input row, output row) pairs. Sites are hashed to a
   linear key ``((b·D + z)·H + y)·W + x`` on a grid padded by the kernel reach, so that shifted keys never wrap into
   another row or sample and need no bounds test. Submanifold neighbours: the active keys of one kernel row
   ``(tz, ty)`` around a site are consecutive in the sorted key array, so one ``searchsorted`` per kernel row
   (≤ 5 for a 3³ kernel) plus ``kx`` consecutive candidates finds them; only the lower half of the kernel is
   searched, the upper half is its mirror (offset ``k`` pair ``s → p`` is offset ``K−1−k`` pair ``p → s``), and a
   dense ``(K/2, N)`` table groups the pairs by offset without a sort. Strided outputs are
   ``o = (p + pad − t·dil) / stride`` where that divides exactly and lies inside the output grid, made unique with
   ``torch.unique``; they are listed in increasing key order, i.e. sorted by ``(b, z, y, x)``. There is no Python
   loop over points; the only loops run over kernel offsets.
2. **Gather–matmul–scatter**: gather the input rows of a group of offsets' pairs into a buffer, one ``mm`` per
   offset, one ``index_add_`` into the output per group (groups bound the buffers to ``CHUNK_ELEMENTS``). The centre
   offset of a submanifold conv is the identity pairing, done as one dense ``mm`` without any gather.
3. **Backward** (a custom :class:`torch.autograd.Function`, not autograd through index ops) uses the same rulebook:
   ``dX[in] += dY[out] · W_kᵀ`` and ``dW_k = X[in]ᵀ · dY[out]``.

Rulebooks are cached per ``indice_key`` in a dictionary that every :class:`SparseTensor` derived from the same input
shares, so submanifold layers with the same key reuse it within one forward pass (as spconv does) and a new input
(a new :class:`SparseTensor`) starts a fresh cache.

On CPU the gather/matmul buffers come from a thread-local workspace that is reused between calls (about
``2 × CHUNK_ELEMENTS`` elements per dtype and thread unless one offset alone has more pairs; :func:`clear_workspace`
frees it): fresh multi-megabyte
allocations are returned to the OS by glibc and page-faulted in again on every call, which measured about as slow as
the gather itself (≈ 20 ms for 38 MB on the 2-core development VM).

Measured (``benchmarks/bench_sparse_conv.py``, real KITTI frame, 16,000 voxels, VoxelBackBone8x stack, 1 thread):
rulebooks ≈ 0.07 s, forward ≈ 0.35–0.45 s, forward + backward ≈ 1.0 s, the same as spconv 2.3.8's CPU build
(ratio 0.7–1.3 between runs on a loaded machine) with outputs equal to 5e-6.

**Weight layout**: ``weight`` has shape ``(kz, ky, kx, Cin, Cout)`` (spconv 1.x "RSCK", which OpenPCDet checkpoints
trained with spconv 1.x store); the kernel axes follow the ``(z, y, x)`` order of the indices and of
``spatial_shape``. spconv ≥ 2.2 stores ``(Cout, kz, ky, kx, Cin)`` ("KRSC"); :func:`weight_from_spconv` converts
either, and :func:`weight_to_conv3d` gives the equivalent ``F.conv3d`` weight ``(Cout, Cin, kz, ky, kx)``. Like torch
and spconv this is a cross-correlation (no kernel flip).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Literal

import torch
from torch import nn

__all__ = [
    "Rulebook",
    "SparseConv3d",
    "SparseModule",
    "SparseSequential",
    "SparseTensor",
    "SubMConv3d",
    "apply_rulebook",
    "build_strided_rulebook",
    "build_subm_rulebook",
    "clear_workspace",
    "weight_from_conv3d",
    "weight_from_spconv",
    "weight_to_conv3d",
]

Triple = tuple[int, int, int]


def _triple(value: int | Sequence[int], name: str) -> Triple:
    if isinstance(value, int):
        return (value, value, value)
    out = tuple(int(v) for v in value)
    if len(out) != 3:
        raise ValueError(f"{name} must be an int or 3 ints (z, y, x), got {value!r}")
    return out  # type: ignore[return-value]


# ----------------------------------------------------------------------------------------------------------------
# Sparse tensor
# ----------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True, eq=False)
class SparseTensor:
    """Active sites of a batch of 3D grids and their features (spconv's ``SparseConvTensor``).

    The dataclass is frozen; ``rulebooks`` is a mutable dictionary deliberately shared (not copied) by every tensor
    derived with :meth:`replace_feature` or produced by a convolution, which is what makes the per-``indice_key``
    rulebook cache work within one forward pass.
    """

    features: torch.Tensor
    """(N, C) features of the N active sites."""
    indices: torch.Tensor
    """(N, 4) integer (int32 or int64) site coordinates ``(batch, z, y, x)``; rows must be unique."""
    spatial_shape: Triple
    """Grid size ``(D, H, W)`` = ``(z, y, x)`` cells."""
    batch_size: int
    """Number of samples B; batch indices lie in ``[0, B)``."""
    rulebooks: dict[str, Rulebook] = field(default_factory=dict, repr=False)
    """Rulebook cache keyed by ``indice_key``, shared by all tensors derived from the same input."""

    def __post_init__(self) -> None:
        if self.features.dim() != 2 or self.indices.dim() != 2 or self.indices.shape[1] != 4:
            raise ValueError(
                f"features must be (N, C) and indices (N, 4); got {tuple(self.features.shape)} and "
                f"{tuple(self.indices.shape)}"
            )
        if self.features.shape[0] != self.indices.shape[0]:
            raise ValueError(f"{self.features.shape[0]} feature rows but {self.indices.shape[0]} index rows")
        if self.indices.dtype not in (torch.int32, torch.int64):
            raise TypeError(f"indices must be int32 or int64, got {self.indices.dtype}")
        if self.indices.device != self.features.device:
            raise ValueError(f"features on {self.features.device} but indices on {self.indices.device}")
        object.__setattr__(self, "spatial_shape", tuple(int(s) for s in self.spatial_shape))

    @property
    def num_sites(self) -> int:
        """Number of active sites N."""
        return int(self.indices.shape[0])

    def replace_feature(self, features: torch.Tensor) -> SparseTensor:
        """Same sites (and rulebook cache) with new ``(N, C')`` features."""
        return replace(self, features=features)

    def dense(self, channels_first: bool = True) -> torch.Tensor:
        """Densify to ``(B, C, D, H, W)`` (or ``(B, D, H, W, C)`` with ``channels_first=False``); inactive = 0."""
        d, h, w = self.spatial_shape
        c = self.features.shape[1]
        out = self.features.new_zeros((self.batch_size, d, h, w, c))
        idx = self.indices.long()
        out[idx[:, 0], idx[:, 1], idx[:, 2], idx[:, 3]] = self.features
        return out.permute(0, 4, 1, 2, 3).contiguous() if channels_first else out

    @staticmethod
    def from_dense(dense: torch.Tensor) -> SparseTensor:
        """Sites where any channel of a ``(B, C, D, H, W)`` tensor is non-zero."""
        b, _, d, h, w = dense.shape
        occupied = (dense != 0).any(dim=1)
        indices = occupied.nonzero()
        features = dense.permute(0, 2, 3, 4, 1)[occupied]
        return SparseTensor(features, indices, (d, h, w), b)


# ----------------------------------------------------------------------------------------------------------------
# Rulebook
# ----------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True, eq=False)
class Rulebook:
    """Input→output row pairs of one sparse convolution, grouped by kernel offset.

    Kernel offsets are numbered ``k = (tz·ky + ty)·kx + tx`` (z slowest), matching the flattened weight
    ``weight.reshape(K, Cin, Cout)``.
    """

    in_idx: torch.Tensor
    """(P,) int64 input rows of all pairs, offset-major (the identity centre of a subm conv is not listed)."""
    out_idx: torch.Tensor
    """(P,) int64 output rows, aligned with ``in_idx``."""
    segments: tuple[tuple[int, int, int], ...]
    """``(k, start, end)`` for every kernel offset with pairs: ``in_idx[start:end]`` belong to offset k."""
    out_indices: torch.Tensor
    """(N_out, 4) output site coordinates ``(b, z, y, x)``."""
    out_spatial_shape: Triple
    """Output grid ``(D, H, W)``."""
    subm: bool
    """Submanifold rulebook: output sites = input sites, centre offset applied as identity pairing."""
    kernel_size: Triple
    """Kernel ``(kz, ky, kx)``."""
    stride: Triple
    """Stride ``(z, y, x)`` (ones for subm)."""
    padding: Triple
    """Padding ``(z, y, x)`` (the centring reach for subm)."""
    dilation: Triple
    """Dilation ``(z, y, x)``."""
    in_indices: torch.Tensor = field(repr=False)
    """The input ``indices`` tensor it was built for (for cache validation)."""

    @property
    def num_out(self) -> int:
        """Number of output sites."""
        return int(self.out_indices.shape[0])

    @property
    def num_pairs(self) -> int:
        """Number of listed (non-identity) pairs."""
        return int(self.in_idx.shape[0])

    @property
    def center(self) -> int | None:
        """Index of the centre offset applied as identity (subm only), else None."""
        if not self.subm:
            return None
        kz, ky, kx = self.kernel_size
        return ((kz // 2) * ky + ky // 2) * kx + kx // 2

    def geometry(self) -> tuple[bool, Triple, Triple, Triple, Triple]:
        """``(subm, kernel_size, stride, padding, dilation)``, compared when a cached rulebook is reused."""
        return (self.subm, self.kernel_size, self.stride, self.padding, self.dilation)


def _segments(k_of_pair: torch.Tensor, num_offsets: int) -> tuple[tuple[int, int, int], ...]:
    counts = torch.bincount(k_of_pair, minlength=num_offsets).tolist()
    segs = []
    start = 0
    for k, c in enumerate(counts):
        if c:
            segs.append((k, start, start + c))
        start += c
    return tuple(segs)


def _check_indices(indices: torch.Tensor, spatial_shape: Triple, batch_size: int) -> None:
    if indices.shape[0] == 0:
        return
    lo = indices.amin(dim=0).tolist()
    hi = indices.amax(dim=0).tolist()
    bounds = (batch_size, *spatial_shape)
    if min(lo) < 0 or any(h >= b for h, b in zip(hi, bounds, strict=True)):
        raise ValueError(f"indices out of range: min {lo}, max {hi}, (batch_size, D, H, W) = {bounds}")


def build_subm_rulebook(
    indices: torch.Tensor,
    spatial_shape: Sequence[int],
    batch_size: int,
    kernel_size: int | Sequence[int] = 3,
    dilation: int | Sequence[int] = 1,
) -> Rulebook:
    """Rulebook of a submanifold convolution (output sites = input sites).

    Output row ``i`` receives input row ``j`` through offset ``k`` when ``coord_j = coord_i + (t_k − c)·dil``
    with ``c = kernel // 2`` per axis (odd kernels only, as spconv's submanifold conv is centred).

    Args:
        indices: (N, 4) unique ``(b, z, y, x)`` site coordinates.
        spatial_shape: grid ``(D, H, W)``.
        batch_size: B.
        kernel_size: odd kernel size(s) ``(kz, ky, kx)``.
        dilation: dilation(s).

    Returns:
        The rulebook; the centre offset is implicit (identity).
    """
    ks = _triple(kernel_size, "kernel_size")
    dil = _triple(dilation, "dilation")
    shape = _triple(spatial_shape, "spatial_shape")
    if any(k % 2 == 0 for k in ks):
        raise ValueError(f"submanifold convolution needs odd kernel sizes, got {ks}")
    _check_indices(indices, shape, batch_size)
    device = indices.device
    reach = tuple((k // 2) * d for k, d in zip(ks, dil, strict=True))
    # Linear keys on the grid padded by the kernel reach: neighbour keys never alias another cell or sample.
    pd, ph, pw = (s + 2 * r for s, r in zip(shape, reach, strict=True))
    idx = indices.long()
    keys = ((idx[:, 0] * pd + (idx[:, 1] + reach[0])) * ph + (idx[:, 2] + reach[1])) * pw + (idx[:, 3] + reach[2])
    n = keys.shape[0]
    if n > 1 and bool((keys[1:] > keys[:-1]).all()):
        sorted_keys, perm = keys, None
    else:
        sorted_keys, perm = torch.sort(keys)
        if n > 1 and bool((sorted_keys[1:] == sorted_keys[:-1]).any()):
            raise ValueError("indices contain duplicate sites")
    kz, ky, kx = ks
    num_k = kz * ky * kx
    if n == 0 or num_k == 1:
        empty = torch.zeros(0, dtype=torch.long, device=device)
        return Rulebook(empty, empty, (), indices, shape, True, ks, (1, 1, 1), reach, dil, indices)
    # Neighbour search row by row. For a kernel row (tz, ty) the neighbours of site s lie in the padded-key
    # window [key_s + row_delta − hx, key_s + row_delta + hx]; the active keys of that window are consecutive
    # in the sorted key array, so one searchsorted for the window start plus ≤ 2·hx + 1 consecutive candidates
    # find all of them. Only the lower half of the kernel is searched (rows before the centre row, and the
    # left half of the centre row): offset k pairs (out s, in p) mirror to offset K−1−k pairs (out p, in s).
    hx = reach[2]
    num_j = 2 * hx + 1
    center_row = (kz // 2) * ky + ky // 2
    num_low = num_k // 2  # offsets before the centre
    rows = torch.arange(center_row + 1, device=device)
    row_delta = ((rows // ky - kz // 2) * dil[0] * ph + (rows % ky - ky // 2) * dil[1]) * pw
    q_lo = sorted_keys.unsqueeze(0) + (row_delta - hx).unsqueeze(1)  # (R, N)
    p_lo = torch.searchsorted(sorted_keys, q_lo)
    cand = (p_lo.unsqueeze(2) + torch.arange(num_j, device=device)).view(-1)  # (R·N·J,) sorted positions
    diff = sorted_keys.index_select(0, cand.clamp(max=n - 1)) - q_lo.unsqueeze(2).expand(-1, -1, num_j).reshape(-1)
    ok = (cand < n) & (diff < num_j)  # diff ≥ 0 by construction of searchsorted
    if dil[2] > 1:
        ok &= diff % dil[2] == 0
    ok.view(-1, n * num_j)[-1] &= diff.view(-1, n * num_j)[-1] < hx  # centre row: left half (diff = hx is s)
    flat = ok.nonzero().squeeze(1)
    r_i = torch.div(flat, n * num_j, rounding_mode="floor")
    s_i = torch.div(flat, num_j, rounding_mode="floor") % n
    k_i = r_i * kx + torch.div(diff.index_select(0, flat), dil[2], rounding_mode="floor")
    # Counting sort of the lower-half pairs by offset through a dense (K_low, N) table.
    table = torch.full((num_low * n,), -1, dtype=torch.long, device=device)
    table.index_put_((k_i * n + s_i,), cand.index_select(0, flat))
    pos = (table >= 0).nonzero().squeeze(1)
    p_s = table.index_select(0, pos)
    out_s = pos % n
    k_low = torch.div(pos, n, rounding_mode="floor")
    counts = torch.bincount(k_low, minlength=num_low).tolist()
    segs, start, total = [], 0, len(pos)
    for k, c in enumerate(counts):
        if c:
            segs.append((k, start, start + c))
            segs.append((num_k - 1 - k, total + start, total + start + c))  # mirrored offset
        start += c
    in_s = torch.cat([p_s, out_s])
    out_s = torch.cat([out_s, p_s])
    if perm is not None:
        in_idx, out_idx = perm.index_select(0, in_s), perm.index_select(0, out_s)
    else:
        in_idx, out_idx = in_s, out_s
    return Rulebook(in_idx, out_idx, tuple(sorted(segs)), indices, shape, True, ks, (1, 1, 1), reach, dil, indices)


def _conv_out_shape(shape: Triple, ks: Triple, stride: Triple, pad: Triple, dil: Triple) -> Triple:
    out = tuple(
        (s + 2 * p - d * (k - 1) - 1) // st + 1 for s, k, st, p, d in zip(shape, ks, stride, pad, dil, strict=True)
    )
    return out  # type: ignore[return-value]


def build_strided_rulebook(
    indices: torch.Tensor,
    spatial_shape: Sequence[int],
    batch_size: int,
    kernel_size: int | Sequence[int] = 3,
    stride: int | Sequence[int] = 1,
    padding: int | Sequence[int] = 0,
    dilation: int | Sequence[int] = 1,
) -> Rulebook:
    """Rulebook of a regular sparse convolution (spconv ``SparseConv3d``).

    Input site ``p`` reaches output ``o`` through kernel tap ``t`` when ``o·stride − pad + t·dil = p`` per axis and
    ``0 ≤ o < out_shape``, with ``out_shape = ⌊(s + 2·pad − dil·(k − 1) − 1) / stride⌋ + 1`` (as ``conv3d``). The
    output sites are all such ``o``, listed in increasing ``(b, z, y, x)`` order.

    Args:
        indices: (N, 4) unique ``(b, z, y, x)`` site coordinates.
        spatial_shape: input grid ``(D, H, W)``.
        batch_size: B.
        kernel_size: kernel size(s) ``(kz, ky, kx)``.
        stride: stride(s).
        padding: zero padding per axis.
        dilation: dilation(s).

    Returns:
        The rulebook, with the output indices and output spatial shape.
    """
    ks = _triple(kernel_size, "kernel_size")
    st = _triple(stride, "stride")
    pad = _triple(padding, "padding")
    dil = _triple(dilation, "dilation")
    shape = _triple(spatial_shape, "spatial_shape")
    if min(st) < 1 or min(ks) < 1 or min(dil) < 1 or min(pad) < 0:
        raise ValueError(f"invalid conv geometry: kernel {ks}, stride {st}, padding {pad}, dilation {dil}")
    out_shape = _conv_out_shape(shape, ks, st, pad, dil)
    if min(out_shape) < 1:
        raise ValueError(f"output grid {out_shape} is empty for input {shape}, kernel {ks}, padding {pad}")
    _check_indices(indices, shape, batch_size)
    device = indices.device
    idx = indices.long()
    n = idx.shape[0]
    num_k = ks[0] * ks[1] * ks[2]
    if n == 0:
        empty = torch.zeros(0, dtype=torch.long, device=device)
        return Rulebook(empty, empty, (), indices.new_zeros((0, 4)), out_shape, False, ks, st, pad, dil, indices)
    # Per axis: the output coordinate reached through each kernel tap, and whether it exists. (k_axis, N)
    outs, oks = [], []
    for axis in range(3):
        taps = torch.arange(ks[axis], device=device) * dil[axis]
        num = idx[:, axis + 1].unsqueeze(0) + pad[axis] - taps.unsqueeze(1)
        o = torch.div(num, st[axis], rounding_mode="floor")
        outs.append(o.view(-1))
        oks.append((num >= 0) & (o * st[axis] == num) & (o < out_shape[axis]))
    do, ho, wo = out_shape
    _, ky, kx = ks
    valid = oks[0][:, None, None, :] & oks[1][None, :, None, :] & oks[2][None, None, :, :]  # (kz, ky, kx, N)
    flat = valid.view(-1).nonzero().squeeze(1)  # offset-major, then input row
    in_idx = flat % n
    k_sel = torch.div(flat, n, rounding_mode="floor")
    tx = k_sel % kx
    ty = torch.div(k_sel, kx, rounding_mode="floor") % ky
    tz = torch.div(k_sel, kx * ky, rounding_mode="floor")
    oz = outs[0].index_select(0, tz * n + in_idx)
    oy = outs[1].index_select(0, ty * n + in_idx)
    ox = outs[2].index_select(0, tx * n + in_idx)
    pair_keys = ((idx[:, 0].index_select(0, in_idx) * do + oz) * ho + oy) * wo + ox
    out_keys, out_idx = torch.unique(pair_keys, sorted=True, return_inverse=True)
    x = out_keys % wo
    rest = out_keys // wo
    y = rest % ho
    rest = rest // ho
    z = rest % do
    b = rest // do
    out_indices = torch.stack([b, z, y, x], dim=1).to(indices.dtype)
    return Rulebook(in_idx, out_idx, _segments(k_sel, num_k), out_indices, out_shape, False, ks, st, pad, dil, indices)


# ----------------------------------------------------------------------------------------------------------------
# Gather–matmul–scatter with a hand-written backward
# ----------------------------------------------------------------------------------------------------------------
_WORKSPACE = threading.local()


def _buffer(slot: int, rows: int, cols: int, like: torch.Tensor) -> torch.Tensor:
    """A reusable ``(rows, cols)`` scratch buffer on CPU (plain allocation elsewhere)."""
    if like.device.type != "cpu":
        return torch.empty((rows, cols), dtype=like.dtype, device=like.device)
    store: dict[tuple[int, torch.dtype], torch.Tensor] | None = getattr(_WORKSPACE, "buffers", None)
    if store is None:
        store = {}
        _WORKSPACE.buffers = store
    key = (slot, like.dtype)
    numel = rows * cols
    buf = store.get(key)
    if buf is None or buf.numel() < numel:
        buf = torch.empty(max(numel, 1), dtype=like.dtype)
        store[key] = buf
    return buf[:numel].view(rows, cols)


def clear_workspace() -> None:
    """Release this thread's CPU scratch buffers (they are otherwise kept for reuse)."""
    _WORKSPACE.buffers = {}


#: Rows × channels of one gather/matmul buffer; larger rulebooks are processed in groups of offsets.
CHUNK_ELEMENTS = 1 << 22


def _groups(rb: Rulebook, width: int) -> list[tuple[int, int, list[tuple[int, int, int]]]]:
    """Consecutive runs of segments ``(start, end, [(k, s, e), ...])`` of at most ~CHUNK_ELEMENTS / width rows."""
    cap = max(1, CHUNK_ELEMENTS // max(width, 1))
    groups: list[tuple[int, int, list[tuple[int, int, int]]]] = []
    for k, s, e in sorted(rb.segments, key=lambda seg: seg[1]):
        if groups and e - groups[-1][0] <= cap and groups[-1][1] == s:
            start, _, segs = groups[-1]
            segs.append((k, s, e))
            groups[-1] = (start, e, segs)
        else:
            groups.append((s, e, [(k, s, e)]))
    return groups


def _forward_impl(features: torch.Tensor, weight: torch.Tensor, rb: Rulebook) -> torch.Tensor:
    """The gather-matmul-scatter. In a 16-bit dtype (autocast) the matmuls run in it and the sum over the kernel
    offsets in float32, and the sum is returned in float32: the BatchNorm that follows every conv of the backbone
    subtracts a per-channel mean that is large against the spread, and a bfloat16 rounding before it cancels most of
    the signal (measured on the demo models under ``--amp bf16``: 5.7 points of Car 3D AP Moderate lost with a
    bfloat16 output, 0.3 with this). The next conv casts the normalised features back to the autocast dtype."""
    cin, cout = weight.shape[1], weight.shape[2]
    center = rb.center
    low = features.dtype in (torch.bfloat16, torch.float16)
    if center is not None:
        out = torch.mm(features, weight[center])
        out = out.float() if low else out
    else:
        out = features.new_zeros((rb.num_out, cout), dtype=torch.float32 if low else None)
    for g0, g1, segs in _groups(rb, max(cin, cout)):
        gathered = _buffer(0, g1 - g0, cin, features)
        torch.index_select(features, 0, rb.in_idx[g0:g1], out=gathered)
        partial = _buffer(1, g1 - g0, cout, features)
        for k, s, e in segs:
            torch.mm(gathered[s - g0 : e - g0], weight[k], out=partial[s - g0 : e - g0])
        out.index_add_(0, rb.out_idx[g0:g1], partial.float() if low else partial)
    return out


class _SparseConvFunction(torch.autograd.Function):
    """``Y = Σ_k S_outᵏ · X[in_k] · W_k (+ b)`` with the backward written against the same rulebook."""

    @staticmethod
    def forward(ctx, features, weight, bias, rb):  # type: ignore[override]
        out = _forward_impl(features, weight, rb)
        if bias is not None:
            out.add_(bias)
        ctx.save_for_backward(features, weight)
        ctx.rb = rb
        ctx.has_bias = bias is not None
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):  # type: ignore[override]
        features, weight = ctx.saved_tensors
        rb: Rulebook = ctx.rb
        need_x, need_w, need_b = ctx.needs_input_grad[:3]
        grad_b = grad_out.sum(dim=0) if need_b and ctx.has_bias else None  # in the bias's (float32) dtype
        grad_out = grad_out.to(features.dtype).contiguous()  # float32 from a 16-bit forward's float32 output
        cin = features.shape[1]
        cout = weight.shape[2]
        center = rb.center
        grad_x = grad_w = None
        if need_w:
            grad_w = torch.zeros_like(weight)
            if center is not None:
                torch.mm(features.t(), grad_out, out=grad_w[center])
        if need_x:
            if center is not None:
                grad_x = torch.mm(grad_out, weight[center].t())
            else:
                grad_x = features.new_zeros(features.shape)
        if need_x or need_w:
            for g0, g1, segs in _groups(rb, max(cin, cout)):
                g_out = _buffer(1, g1 - g0, cout, grad_out)
                torch.index_select(grad_out, 0, rb.out_idx[g0:g1], out=g_out)
                g_in = _buffer(0, g1 - g0, cin, features)
                if need_w:  # dW_k = X[in_k]ᵀ · dY[out_k]
                    torch.index_select(features, 0, rb.in_idx[g0:g1], out=g_in)
                    for k, s, e in segs:
                        torch.mm(g_in[s - g0 : e - g0].t(), g_out[s - g0 : e - g0], out=grad_w[k])
                if need_x:  # dX[in_k] += dY[out_k] · W_kᵀ
                    for k, s, e in segs:
                        torch.mm(g_out[s - g0 : e - g0], weight[k].t(), out=g_in[s - g0 : e - g0])
                    grad_x.index_add_(0, rb.in_idx[g0:g1], g_in)
        return grad_x, grad_w, grad_b, None


def apply_rulebook(
    features: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, rulebook: Rulebook
) -> torch.Tensor:
    """Apply a rulebook: ``(N_in, Cin)`` features → ``(N_out, Cout)``.

    Args:
        features: (N_in, Cin) input features.
        weight: (kz, ky, kx, Cin, Cout) or (K, Cin, Cout) kernel.
        bias: (Cout,) or None.
        rulebook: from :func:`build_subm_rulebook` / :func:`build_strided_rulebook`.

    Returns:
        (N_out, Cout) output features, differentiable w.r.t. features, weight and bias.
    """
    k = math.prod(rulebook.kernel_size)
    w = weight.reshape(k, weight.shape[-2], weight.shape[-1])
    if features.shape[1] != w.shape[1]:
        raise ValueError(f"features have {features.shape[1]} channels, weight expects {w.shape[1]}")
    dev = features.device.type
    amp = torch.is_autocast_enabled(dev)
    if amp:  # the matmuls run in the autocast dtype, the sum and the bias in float32
        dt = torch.get_autocast_dtype(dev)
        features, w = features.to(dt), w.to(dt)
    elif features.dtype != w.dtype:
        raise TypeError(f"features are {features.dtype} but weight is {w.dtype}")
    out = _SparseConvFunction.apply(features.contiguous(), w.contiguous(), bias, rulebook)
    # under autocast the float32 sum goes on to the BatchNorm; a model converted to a 16-bit dtype keeps its dtype
    return out if amp else out.to(features.dtype)


# ----------------------------------------------------------------------------------------------------------------
# Weight layouts
# ----------------------------------------------------------------------------------------------------------------
def weight_from_spconv(weight: torch.Tensor, layout: Literal["KRSC", "RSCK", "RSKC"] = "KRSC") -> torch.Tensor:
    """Convert an spconv weight to this module's ``(kz, ky, kx, Cin, Cout)`` layout.

    Args:
        weight: spconv weight. ``"KRSC"`` = ``(Cout, kz, ky, kx, Cin)`` (spconv ≥ 2.2, all algorithms);
            ``"RSCK"`` = ``(kz, ky, kx, Cin, Cout)`` (spconv 1.x, older OpenPCDet checkpoints; returned as is);
            ``"RSKC"`` = ``(kz, ky, kx, Cout, Cin)`` (spconv 2.0/2.1 native).
        layout: which of the above ``weight`` is in.

    Returns:
        Contiguous ``(kz, ky, kx, Cin, Cout)`` tensor.
    """
    if weight.dim() != 5:
        raise ValueError(f"expected a 5-D spconv weight, got shape {tuple(weight.shape)}")
    if layout == "KRSC":
        return weight.permute(1, 2, 3, 4, 0).contiguous()
    if layout == "RSCK":
        return weight.contiguous()
    if layout == "RSKC":
        return weight.permute(0, 1, 2, 4, 3).contiguous()
    raise ValueError(f"unknown spconv weight layout {layout!r}")


def weight_to_conv3d(weight: torch.Tensor) -> torch.Tensor:
    """``(kz, ky, kx, Cin, Cout)`` → the ``F.conv3d`` weight ``(Cout, Cin, kz, ky, kx)`` for ``(B, C, D, H, W)``."""
    return weight.permute(4, 3, 0, 1, 2).contiguous()


def weight_from_conv3d(weight: torch.Tensor) -> torch.Tensor:
    """``F.conv3d`` weight ``(Cout, Cin, kz, ky, kx)`` → ``(kz, ky, kx, Cin, Cout)``."""
    return weight.permute(2, 3, 4, 1, 0).contiguous()


# ----------------------------------------------------------------------------------------------------------------
# Modules
# ----------------------------------------------------------------------------------------------------------------
class SparseModule(nn.Module):
    """Marker base of modules that map a :class:`SparseTensor` to a :class:`SparseTensor` (spconv ``SparseModule``);
    :class:`SparseSequential` passes the whole tensor to these and only the features to any other module."""


class _SparseConvBase(SparseModule):
    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int | Sequence[int],
        stride: int | Sequence[int],
        padding: int | Sequence[int],
        dilation: int | Sequence[int],
        bias: bool,
        indice_key: str | None,
        subm: bool,
    ) -> None:
        super().__init__()
        self.in_channels = int(in_channels)
        self.out_channels = int(out_channels)
        self.kernel_size = _triple(kernel_size, "kernel_size")
        self.stride = _triple(stride, "stride")
        self.padding = _triple(padding, "padding")
        self.dilation = _triple(dilation, "dilation")
        self.indice_key = indice_key
        self.subm = subm
        self.weight = nn.Parameter(torch.empty(*self.kernel_size, self.in_channels, self.out_channels))
        self.bias = nn.Parameter(torch.empty(self.out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Same distribution as ``nn.Conv3d`` / spconv: U(±1/√fan_in) for weight and bias."""
        fan_in = self.in_channels * math.prod(self.kernel_size)
        bound = 1.0 / math.sqrt(fan_in)
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def extra_repr(self) -> str:
        s = (
            f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, stride={self.stride}, "
            f"padding={self.padding}, dilation={self.dilation}, bias={self.bias is not None}"
        )
        return s + (f", indice_key={self.indice_key!r}" if self.indice_key else "")

    def _build(self, x: SparseTensor) -> Rulebook:
        if self.subm:
            return build_subm_rulebook(x.indices, x.spatial_shape, x.batch_size, self.kernel_size, self.dilation)
        return build_strided_rulebook(
            x.indices, x.spatial_shape, x.batch_size, self.kernel_size, self.stride, self.padding, self.dilation
        )

    def _geometry(self) -> tuple[bool, Triple, Triple, Triple, Triple]:
        if self.subm:
            reach = tuple((k // 2) * d for k, d in zip(self.kernel_size, self.dilation, strict=True))
            return (True, self.kernel_size, (1, 1, 1), reach, self.dilation)  # type: ignore[return-value]
        return (False, self.kernel_size, self.stride, self.padding, self.dilation)

    def rulebook_for(self, x: SparseTensor) -> Rulebook:
        """The rulebook for input ``x``: from its cache under ``indice_key`` when present, else built (and cached)."""
        key = self.indice_key
        if key is None:
            return self._build(x)
        cached = x.rulebooks.get(key)
        if cached is not None:
            if cached.geometry() != self._geometry():
                raise ValueError(
                    f"indice_key {key!r} is shared by convolutions of different geometry: cached "
                    f"{cached.geometry()}, this layer {self._geometry()}"
                )
            same_input = cached.in_indices is x.indices or (
                cached.in_indices.shape == x.indices.shape and torch.equal(cached.in_indices, x.indices)
            )
            if not same_input:
                raise ValueError(f"indice_key {key!r} was built for different input sites")
            return cached
        rb = self._build(x)
        x.rulebooks[key] = rb
        return rb

    def forward(self, x: SparseTensor) -> SparseTensor:
        if x.features.shape[1] != self.in_channels:
            raise ValueError(f"{type(self).__name__} expects {self.in_channels} channels, got {x.features.shape[1]}")
        rb = self.rulebook_for(x)
        out = apply_rulebook(x.features, self.weight, self.bias, rb)
        return SparseTensor(out, rb.out_indices, rb.out_spatial_shape, x.batch_size, x.rulebooks)


class SubMConv3d(_SparseConvBase):
    """Submanifold sparse convolution (spconv ``SubMConv3d``): output sites = input sites.

    Args:
        in_channels: Cin.
        out_channels: Cout.
        kernel_size: odd kernel size(s) ``(kz, ky, kx)``.
        stride: must be 1 (accepted for spconv signature compatibility).
        padding: ignored (accepted for spconv compatibility: OpenPCDet passes ``padding=1``); the kernel is centred.
        dilation: dilation(s).
        bias: add a learned bias.
        indice_key: rulebook cache key; layers with the same key on the same sites share one rulebook.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int | Sequence[int] = 3,
        stride: int | Sequence[int] = 1,
        padding: int | Sequence[int] = 0,
        dilation: int | Sequence[int] = 1,
        bias: bool = True,
        indice_key: str | None = None,
    ) -> None:
        if _triple(stride, "stride") != (1, 1, 1):
            raise ValueError("SubMConv3d has stride 1")
        if any(k % 2 == 0 for k in _triple(kernel_size, "kernel_size")):
            raise ValueError("SubMConv3d needs odd kernel sizes")
        super().__init__(in_channels, out_channels, kernel_size, 1, padding, dilation, bias, indice_key, subm=True)


class SparseConv3d(_SparseConvBase):
    """Regular sparse convolution (spconv ``SparseConv3d``): output sites = positions reached by any input.

    Args:
        in_channels: Cin.
        out_channels: Cout.
        kernel_size: kernel size(s) ``(kz, ky, kx)``.
        stride: stride(s).
        padding: zero padding(s).
        dilation: dilation(s).
        bias: add a learned bias.
        indice_key: key under which the rulebook is cached (reused only for the same input sites).
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int | Sequence[int] = 3,
        stride: int | Sequence[int] = 1,
        padding: int | Sequence[int] = 0,
        dilation: int | Sequence[int] = 1,
        bias: bool = True,
        indice_key: str | None = None,
    ) -> None:
        super().__init__(
            in_channels, out_channels, kernel_size, stride, padding, dilation, bias, indice_key, subm=False
        )


class SparseSequential(nn.Sequential, SparseModule):
    """``nn.Sequential`` over a :class:`SparseTensor`: sparse convs act on the tensor, any other module
    (``BatchNorm1d``, ``ReLU``, ...) on its ``(N, C)`` features (spconv ``SparseSequential``)."""

    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        for module in self:
            if isinstance(module, SparseModule):
                x = module(x)
            else:
                x = x.replace_feature(module(x.features))
        return x
