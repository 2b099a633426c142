"""3D box geometry: corners, rotated IoU, rotated NMS, points in boxes, residual coder, converters.

One convention inside the project (`../shared/design/ARCHITECTURE.md` §1.6): a box is a row
``(x, y, z, dx, dy, dz, heading)`` in the LiDAR frame (x forward, y left, z up) with ``(x, y, z)`` the **gravity
centre**, ``dx`` the length along the heading, ``dy`` the width, ``dz`` the height and ``heading`` counter-clockwise
from +x about +z. Everything else (KITTI camera labels, Rerun, viser) is converted here, in exactly one function each.

All functions are pure torch, batched (no Python loops over boxes), and run on whatever device their inputs live on.
Rotated overlaps are exact polygon intersections (not sampling): the intersection of two convex quadrilaterals is the
convex polygon spanned by the corners of each box inside the other plus the edge-edge crossings (the construction of
OpenPCDet's ``box_overlap``, `../shared/reference/DETECTOR.md` §3), computed in float64 about the first box's centre,
with invalid candidates zeroed before any reduction so that parallel edges, identical boxes and zero-size boxes never
produce NaN.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Protocol

import numpy as np
import torch
from torch import Tensor

if TYPE_CHECKING:
    from collections.abc import Sequence

__all__ = [
    "ResidualCoder",
    "boxes_camera_to_lidar",
    "boxes_lidar_to_camera",
    "boxes_to_rerun",
    "boxes_to_viser",
    "corners",
    "corners_bev",
    "count_points_in_boxes",
    "iou_3d",
    "iou_bev",
    "limit_period",
    "nms_bev",
    "points_in_boxes",
    "ray_box_distances",
    "rotate_points_z",
]

#: Corner order of :func:`corners` in the box frame (unit half sizes): bottom face 0-3, then top face 4-7, each
#: counter-clockwise seen from above, starting at the front-left corner (+dx/2, +dy/2).
CORNER_SIGNS = torch.tensor(
    [
        [1, 1, -1],
        [-1, 1, -1],
        [-1, -1, -1],
        [1, -1, -1],
        [1, 1, 1],
        [-1, 1, 1],
        [-1, -1, 1],
        [1, -1, 1],
    ],
    dtype=torch.float32,
)

_PAIR_CHUNK = 1 << 16  # pairs per chunk in the exact-overlap kernel (bounds memory at ~40 MB)
_INSIDE_EPS = 1e-6  # relative tolerance of the corner-inside test (keeps shared corners of identical boxes)


def _check_boxes(boxes: Tensor, name: str = "boxes") -> None:
    if boxes.ndim != 2 or boxes.shape[1] < 7:
        raise ValueError(f"{name} must have shape (N, 7+), got {tuple(boxes.shape)}")


def limit_period(angle: Tensor, offset: float = 0.5, period: float = 2 * math.pi) -> Tensor:
    """Wrap angles into ``[-offset * period, (1 - offset) * period)``.

    With the defaults the result lies in ``[-pi, pi)``; ``offset=0`` gives ``[0, 2 pi)``.
    """
    return angle - torch.floor(angle / period + offset) * period


def rotate_points_z(points: Tensor, angle: Tensor) -> Tensor:
    """Rotate points counter-clockwise about +z.

    Shape:
        points: (N, K, 3+) (columns past 3 are passed through); angle: (N,). Returns (N, K, 3+).
    """
    c, s = torch.cos(angle)[:, None], torch.sin(angle)[:, None]
    x, y = points[..., 0], points[..., 1]
    out = points.clone()
    out[..., 0] = c * x - s * y
    out[..., 1] = s * x + c * y
    return out


def corners(boxes: Tensor) -> Tensor:
    """The 8 corners of each box in the frame of the boxes.

    Order (see :data:`CORNER_SIGNS`): bottom face 0-3 then top face 4-7, each counter-clockwise seen from above
    starting at the front-left corner; so ``0-1-2-3`` is the bottom, ``0, 3, 7, 4`` the front face (+x of the box).

    Shape:
        boxes: (N, 7+). Returns (N, 8, 3).
    """
    _check_boxes(boxes)
    signs = CORNER_SIGNS.to(device=boxes.device, dtype=boxes.dtype)
    local = signs[None] * boxes[:, None, 3:6] / 2
    return rotate_points_z(local, boxes[:, 6]) + boxes[:, None, 0:3]


def corners_bev(boxes: Tensor) -> Tensor:
    """The 4 bird's-eye-view corners (x, y), counter-clockwise from the front-left corner: (N, 7+) -> (N, 4, 2)."""
    _check_boxes(boxes)
    signs = CORNER_SIGNS[:4, :2].to(device=boxes.device, dtype=boxes.dtype)
    local = signs[None] * boxes[:, None, 3:5] / 2
    c, s = torch.cos(boxes[:, 6])[:, None], torch.sin(boxes[:, 6])[:, None]
    x = c * local[..., 0] - s * local[..., 1] + boxes[:, None, 0]
    y = s * local[..., 0] + c * local[..., 1] + boxes[:, None, 1]
    return torch.stack([x, y], dim=-1)


def _cross2(a: Tensor, b: Tensor) -> Tensor:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _local_xy(points: Tensor, boxes: Tensor) -> Tensor:
    """Points (P, K, 2) expressed in the BEV frame of their paired boxes (P, 7)."""
    c, s = torch.cos(boxes[:, 6])[:, None], torch.sin(boxes[:, 6])[:, None]
    d = points - boxes[:, None, 0:2]
    return torch.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], dim=-1)


def _work_dtype(x: Tensor) -> torch.dtype:
    return torch.float64 if x.dtype == torch.float64 else torch.float32


def _overlap_bev_pairs(a: Tensor, b: Tensor) -> Tensor:
    """Exact BEV intersection area of paired boxes ``a[i]``, ``b[i]``, shape (P,).

    Computed about each pair's first centre, in float64 for float64 inputs and float32 otherwise (the error stays
    below 1e-5 IoU either way; see the shapely test).
    """
    dt = _work_dtype(a)
    out = torch.zeros(a.shape[0], dtype=dt, device=a.device)
    for start in range(0, a.shape[0], _PAIR_CHUNK):
        sl = slice(start, start + _PAIR_CHUNK)
        out[sl] = _overlap_bev_chunk(a[sl].to(dt), b[sl].to(dt))
    return out


def _overlap_bev_chunk(a: Tensor, b: Tensor) -> Tensor:
    # Work about a's centre: large absolute coordinates must not eat the precision of the crossings.
    origin = a[:, 0:2]
    b = torch.cat([b[:, 0:2] - origin, b[:, 2:]], dim=1)
    a = torch.cat([torch.zeros_like(origin), a[:, 2:]], dim=1)
    ca, cb = corners_bev(a), corners_bev(b)  # (P, 4, 2)

    # Corners of one box inside the other (inclusive, with a relative tolerance).
    def inside(pts: Tensor, box: Tensor) -> Tensor:
        loc = _local_xy(pts, box)
        half = box[:, None, 3:5] / 2
        tol = _INSIDE_EPS * (1.0 + half)
        return (loc.abs() <= half + tol).all(dim=-1)

    in_a = inside(cb, a)  # corners of b inside a
    in_b = inside(ca, b)

    # Edge-edge crossings: 4 edges of a x 4 edges of b.
    p1, p2 = ca, ca.roll(-1, dims=1)
    q1, q2 = cb, cb.roll(-1, dims=1)
    d1 = (p2 - p1)[:, :, None, :]  # (P, 4, 1, 2)
    d2 = (q2 - q1)[:, None, :, :]  # (P, 1, 4, 2)
    w = q1[:, None, :, :] - p1[:, :, None, :]  # (P, 4, 4, 2)
    denom = _cross2(d1, d2)  # (P, 4, 4)
    tiny = 1e-12 if a.dtype == torch.float64 else 1e-6
    scale = d1.norm(dim=-1) * d2.norm(dim=-1)
    ok = denom.abs() > tiny * scale
    safe = torch.where(ok, denom, torch.ones_like(denom))
    t = _cross2(w, d2.expand_as(w)) / safe
    u = _cross2(w, d1.expand_as(w)) / safe
    ok = ok & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
    cross_pts = p1[:, :, None, :] + t[..., None] * d1

    cand = torch.cat([ca, cb, cross_pts.reshape(-1, 16, 2)], dim=1)  # (P, 24, 2)
    valid = torch.cat([in_b, in_a, ok.reshape(-1, 16)], dim=1)  # (P, 24)
    cand = torch.where(valid[..., None], cand, torch.zeros_like(cand))  # zero before any reduction
    n_valid = valid.sum(dim=1)
    centre = cand.sum(dim=1) / n_valid.clamp_min(1)[:, None]
    rel = cand - centre[:, None, :]
    ang = torch.atan2(rel[..., 1], rel[..., 0])
    ang = torch.where(valid, ang, torch.full_like(ang, 10.0))  # invalid last
    order = ang.argsort(dim=1)
    rel = torch.gather(rel, 1, order[..., None].expand(-1, -1, 2))
    valid_sorted = torch.gather(valid, 1, order)
    first = rel[:, :1, :].expand_as(rel)
    rel = torch.where(valid_sorted[..., None], rel, first)  # invalid tail collapses onto the first vertex
    area = 0.5 * _cross2(rel, rel.roll(-1, dims=1)).sum(dim=1)
    return torch.where(n_valid >= 3, area.abs(), torch.zeros_like(area))


def _pair_index(a: Tensor, b: Tensor, *, upper: bool = False) -> tuple[Tensor, Tensor]:
    """Index pairs (i, j) whose circumscribed BEV circles overlap (the only pairs that can intersect).

    A uniform grid over the centres with cells as wide as the largest centre distance of an overlapping pair, so each
    box needs only the 3x3 cells around its own: no dense (N, M) distance matrix. Boxes are visited in cell order so
    that the gathers stay cache-friendly. With ``upper=True`` (``a`` is ``b``) each pair is returned once, as ``i < j``.
    """
    device = a.device
    empty = torch.zeros(0, dtype=torch.long, device=device)
    if a.shape[0] == 0 or b.shape[0] == 0:
        return empty, empty

    def pack(x: Tensor, origin: Tensor) -> Tensor:  # x, y about a common origin, circumradius; float32 is plenty
        return torch.cat([x[:, 0:2].double() - origin, x[:, 3:5].double().norm(dim=1, keepdim=True) / 2], dim=1).float()

    origin = b[:, 0:2].double().mean(dim=0)
    pa = pack(a, origin)
    pb = pa if upper else pack(b, origin)
    cell = float(pa[:, 2].max() + pb[:, 2].max()) * (1 + 1e-5) + 1e-4
    lo = torch.minimum(pa[:, :2].min(dim=0).values, pb[:, :2].min(dim=0).values) - cell
    cell_a = torch.floor((pa[:, :2] - lo) / cell).long()
    cell_b = cell_a if upper else torch.floor((pb[:, :2] - lo) / cell).long()
    ny = int(max(cell_a[:, 1].max(), cell_b[:, 1].max())) + 2
    key_b, perm_b = torch.sort(cell_b[:, 0] * ny + cell_b[:, 1])
    pb = pb.index_select(0, perm_b)
    if upper:
        key_a, perm_a, pa = key_b, perm_b, pb
    else:
        key_a, perm_a = torch.sort(cell_a[:, 0] * ny + cell_a[:, 1])
        pa = pa.index_select(0, perm_a)
    arange_a = torch.arange(a.shape[0], device=device)
    ii, jj = [], []
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            key = key_a + (dx * ny + dy)
            start = torch.searchsorted(key_b, key)
            cnt = torch.searchsorted(key_b, key, right=True) - start
            total = int(cnt.sum())
            if total == 0:
                continue
            i = torch.repeat_interleave(arange_a, cnt, output_size=total)
            first = torch.repeat_interleave(start - (cnt.cumsum(0) - cnt), cnt, output_size=total)
            j = first + torch.arange(total, device=device)
            if upper:
                keep = i < j
                i, j = i[keep], j[keep]
            qa, qb = pa.index_select(0, i), pb.index_select(0, j)
            d2 = (qa[:, 0] - qb[:, 0]) ** 2 + (qa[:, 1] - qb[:, 1]) ** 2
            hit = d2 <= ((qa[:, 2] + qb[:, 2]) * (1 + 1e-5) + 1e-4) ** 2
            ii.append(i[hit])
            jj.append(j[hit])
    if not ii:
        return empty, empty
    i, j = perm_a.index_select(0, torch.cat(ii)), perm_b.index_select(0, torch.cat(jj))
    if upper:
        i, j = torch.minimum(i, j), torch.maximum(i, j)
    return i, j


_NMS_BLOCK = 128
"""Boxes per step of :func:`nms_bev`'s greedy scan: the pairs of a block's live boxes are found and tested together."""

_DENSE_PAIRS_MAX = 8192
"""Up to this many boxes, :func:`nms_bev` finds a block's pairs by a dense distance test against the boxes still
unsuppressed; above it, all pairs come up front from the grid of :func:`_pair_index`, linear in the pairs found."""


def _circle_table(boxes: Tensor) -> tuple[Tensor, Tensor]:
    """BEV centres about their mean and circumscribed radii, float32 (the pair test of :func:`_pair_index`)."""
    xy = boxes[:, 0:2].double()
    return (xy - xy.mean(dim=0)).float(), (boxes[:, 3:5].double().norm(dim=1) / 2).float()


def _live_pairs(xy: Tensor, r: Tensor, live: Tensor, rest: Tensor) -> tuple[Tensor, Tensor]:
    """Pairs ``(i, j)``, ``i`` in ``live``, ``j`` in ``rest`` with ``j > i``, whose circumscribed BEV circles overlap
    (the float32 test and margin of :func:`_pair_index`); grouped by ``i`` in the order of ``live``."""
    d2 = torch.cdist(xy[live], xy[rest], compute_mode="donot_use_mm_for_euclid_dist").square_()
    lim = (r[live, None] + r[None, rest]).mul_(1 + 1e-5).add_(1e-4).square_()
    li, rj = ((d2 <= lim) & (rest[None, :] > live[:, None])).nonzero(as_tuple=True)
    return live[li], rest[rj]


def _overlap_upper_bound(boxes: Tensor, i: Tensor, j: Tensor) -> Tensor:
    """Cheap upper bound of the BEV intersection of the pairs ``(boxes[i], boxes[j])`` (float32, (P,)).

    In each box's own frame the other box lies inside its axis-aligned bounds, so the intersection is at most the area
    of the box clipped to those bounds; the smaller of the two directions is returned.
    """
    b = boxes.double()
    table = torch.stack(
        [b[:, 0], b[:, 1], b[:, 3] / 2, b[:, 4] / 2, torch.cos(b[:, 6]), torch.sin(b[:, 6])], dim=1
    ).float()
    p, q = table.index_select(0, i), table.index_select(0, j)
    dx, dy = q[:, 0] - p[:, 0], q[:, 1] - p[:, 1]
    c = (p[:, 4] * q[:, 4] + p[:, 5] * q[:, 5]).abs()  # |cos| and |sin| of the relative heading
    s = (p[:, 4] * q[:, 5] - p[:, 5] * q[:, 4]).abs()
    out = None
    for u, v, sign in ((p, q, 1.0), (q, p, -1.0)):
        ox = sign * (u[:, 4] * dx + u[:, 5] * dy)
        oy = sign * (-u[:, 5] * dx + u[:, 4] * dy)
        ex = c * v[:, 2] + s * v[:, 3]
        ey = s * v[:, 2] + c * v[:, 3]
        wx = (torch.minimum(ox + ex, u[:, 2]) - torch.maximum(ox - ex, -u[:, 2])).clamp_min(0)
        wy = (torch.minimum(oy + ey, u[:, 3]) - torch.maximum(oy - ey, -u[:, 3])).clamp_min(0)
        out = wx * wy if out is None else torch.minimum(out, wx * wy)
    assert out is not None
    return out


def _areas(boxes: Tensor) -> Tensor:
    return boxes[:, 3].double() * boxes[:, 4].double()


def _z_overlap(a: Tensor, b: Tensor) -> Tensor:
    top = torch.minimum(a[:, 2] + a[:, 5] / 2, b[:, 2] + b[:, 5] / 2)
    bottom = torch.maximum(a[:, 2] - a[:, 5] / 2, b[:, 2] - b[:, 5] / 2)
    return (top - bottom).double().clamp_min(0)


def _iou_pairs(a: Tensor, b: Tensor, three_d: bool) -> Tensor:
    inter = _overlap_bev_pairs(a, b).double()
    if three_d:
        inter = inter * _z_overlap(a, b)
        vol_a = _areas(a) * a[:, 5].double()
        vol_b = _areas(b) * b[:, 5].double()
        union = vol_a + vol_b - inter
    else:
        union = _areas(a) + _areas(b) - inter
    return (inter / union.clamp_min(1e-8)).clamp(0, 1)


def _iou(a: Tensor, b: Tensor, aligned: bool, three_d: bool) -> Tensor:
    _check_boxes(a, "a")
    _check_boxes(b, "b")
    if aligned:
        if a.shape[0] != b.shape[0]:
            raise ValueError(f"aligned IoU needs the same number of boxes, got {a.shape[0]} and {b.shape[0]}")
        return _iou_pairs(a, b, three_d).to(a.dtype)
    out = torch.zeros(a.shape[0], b.shape[0], dtype=torch.float64, device=a.device)
    if a.shape[0] and b.shape[0]:
        i, j = _pair_index(a, b)
        if i.numel():
            out[i, j] = _iou_pairs(a[i], b[j], three_d)
    return out.to(a.dtype)


def iou_bev(a: Tensor, b: Tensor, *, aligned: bool = False) -> Tensor:
    """Rotated bird's-eye-view IoU.

    Args:
        a: boxes (N, 7+).
        b: boxes (M, 7+).
        aligned: pair ``a[i]`` with ``b[i]`` (needs N == M) instead of all pairs.

    Returns:
        (N, M) IoU matrix, or (N,) when ``aligned``; dtype of ``a``. Zero-area boxes give 0, never NaN.
    """
    return _iou(a, b, aligned, three_d=False)


def iou_3d(a: Tensor, b: Tensor, *, aligned: bool = False) -> Tensor:
    """Rotated 3D IoU: exact BEV intersection area times the vertical overlap, over the union of volumes.

    Same shapes and options as :func:`iou_bev`.
    """
    return _iou(a, b, aligned, three_d=True)


def nms_bev(
    boxes: Tensor,
    scores: Tensor,
    iou_thresh: float,
    pre_max: int | None = None,
    post_max: int | None = None,
) -> Tensor:
    """Greedy rotated NMS in bird's-eye view.

    Boxes are visited by descending score (ties by index); a box is kept unless a kept box overlaps it with
    IoU > ``iou_thresh``. Only the ``pre_max`` best-scoring boxes take part; at most ``post_max`` are returned.
    Same result as the brute-force definition. The scan goes a block of boxes at a time and looks only at the pairs of
    boxes not yet suppressed (neither a suppressed box nor its pairs can change the kept list): whose circumscribed
    circles overlap, then whose cheap overlap bound allows an IoU above the threshold, then their exact IoU.

    Returns:
        LongTensor of kept indices into ``boxes``, ordered by descending score.
    """
    _check_boxes(boxes)
    if scores.shape != (boxes.shape[0],):
        raise ValueError(f"scores must have shape ({boxes.shape[0]},), got {tuple(scores.shape)}")
    device = boxes.device
    if boxes.shape[0] == 0:
        return torch.zeros(0, dtype=torch.long, device=device)
    order = torch.sort(scores, descending=True, stable=True).indices
    if pre_max is not None:
        order = order[:pre_max]
    cand = boxes[order]
    n = cand.shape[0]
    area = _areas(cand).float()
    dense = n <= _DENSE_PAIRS_MAX
    if dense:
        xy, r = _circle_table(cand)
    else:  # every pair up front (grid search), as a CSR list of edges i -> j, i < j
        pi, pj = _pair_index(cand, cand, upper=True)
        srt = np.lexsort((pj.cpu().numpy(), pi.cpu().numpy()))
        pi_np, pj_np = pi.cpu().numpy()[srt], pj.cpu().numpy()[srt]
        starts = np.searchsorted(pi_np, np.arange(n + 1))
    # Greedy scan a block of boxes at a time. Only the boxes of the block not yet suppressed ("live") matter, and only
    # their pairs with boxes not yet suppressed: those are found (circle test), thinned by a cheap overlap bound (with
    # a margin for its float32 rounding) and given their exact IoU; every kept box is live, so the kept list is the
    # brute-force one. The scan stops at post_max.
    suppressed = np.zeros(n, dtype=bool)
    kept: list[int] = []
    limit = n if post_max is None else post_max
    for b0 in range(0, n, _NMS_BLOCK):
        b1 = min(n, b0 + _NMS_BLOCK)
        live = np.flatnonzero(~suppressed[b0:b1]) + b0
        if live.size == 0:
            continue
        if dense:
            rest = np.flatnonzero(~suppressed[b0:]) + b0
            ei, ej = _live_pairs(xy, r, torch.as_tensor(live, device=device), torch.as_tensor(rest, device=device))
        else:
            counts = starts[live + 1] - starts[live]
            rows = np.repeat(starts[live] - (np.cumsum(counts) - counts), counts) + np.arange(int(counts.sum()))
            ei, ej = torch.as_tensor(pi_np[rows], device=device), torch.as_tensor(pj_np[rows], device=device)
        if ei.numel():
            inter_ub = _overlap_upper_bound(cand, ei, ej)
            maybe = inter_ub / (area[ei] + area[ej] - inter_ub).clamp_min(1e-8) > iou_thresh - 1e-3
            ei, ej = ei[maybe], ej[maybe]
        if ei.numel():
            hit = _iou_pairs(cand[ei], cand[ej], three_d=False) > iou_thresh
            ei_np, ej_np = ei[hit].cpu().numpy(), ej[hit].cpu().numpy()  # grouped by i in the order of live
        else:
            ei_np = ej_np = np.zeros(0, dtype=np.int64)
        bounds = np.searchsorted(ei_np, live, side="left"), np.searchsorted(ei_np, live, side="right")
        for k, lo, hi in zip(live.tolist(), *bounds, strict=True):
            if suppressed[k]:
                continue
            kept.append(k)
            if len(kept) >= limit:
                return order[torch.as_tensor(kept, dtype=torch.long, device=device)]
            suppressed[ej_np[lo:hi]] = True
    return order[torch.as_tensor(kept, dtype=torch.long, device=device)]


def _inside_mask(points: Tensor, boxes: Tensor) -> Tensor:
    """(P, B) mask of points inside boxes, with the CUDA rule of OpenPCDet (DETECTOR.md §3)."""
    d = points[:, None, 0:3] - boxes[None, :, 0:3]
    c, s = torch.cos(boxes[:, 6]), torch.sin(boxes[:, 6])
    lx = d[..., 0] * c + d[..., 1] * s
    ly = -d[..., 0] * s + d[..., 1] * c
    return (
        (d[..., 2].abs() <= boxes[:, 5] / 2) & (lx.abs() < boxes[:, 3] / 2 + 1e-5) & (ly.abs() < boxes[:, 4] / 2 + 1e-5)
    )


def _point_chunk(num_boxes: int) -> int:
    return max(1, (1 << 23) // max(1, num_boxes))  # bounds the (P, B) mask at ~8M entries


def points_in_boxes(points: Tensor, boxes: Tensor) -> Tensor:
    """Index of the first box that contains each point, or -1.

    A point is inside when ``|z - cz| <= dz/2`` and, in the box frame, ``|lx| < dx/2 + 1e-5`` and ``|ly| < dy/2 + 1e-5``
    (the rule of OpenPCDet's ``points_in_boxes_gpu``).

    Shape:
        points: (P, 3+) in the boxes' frame; boxes: (B, 7+). Returns LongTensor (P,).
    """
    _check_boxes(boxes)
    out = torch.full((points.shape[0],), -1, dtype=torch.long, device=points.device)
    if points.shape[0] == 0 or boxes.shape[0] == 0:
        return out
    step = _point_chunk(boxes.shape[0])
    for s in range(0, points.shape[0], step):
        m = _inside_mask(points[s : s + step], boxes)
        first = m.to(torch.uint8).argmax(dim=1)
        out[s : s + m.shape[0]] = torch.where(m.any(dim=1), first, torch.full_like(first, -1))
    return out


_PAIR_BUDGET = 1 << 23
"""Candidate (point, box) pairs tested at once by :func:`count_points_in_boxes` (bounds its memory)."""


def _inside_pairs(points: Tensor, boxes: Tensor) -> Tensor:
    """(K,) mask: point k inside box k, the arithmetic of :func:`_inside_mask` applied to aligned pairs."""
    d = points[:, 0:3] - boxes[:, 0:3]
    c, s = torch.cos(boxes[:, 6]), torch.sin(boxes[:, 6])
    lx = d[:, 0] * c + d[:, 1] * s
    ly = -d[:, 0] * s + d[:, 1] * c
    z_ok = d[:, 2].abs() <= boxes[:, 5] / 2
    return z_ok & (lx.abs() < boxes[:, 3] / 2 + 1e-5) & (ly.abs() < boxes[:, 4] / 2 + 1e-5)


def count_points_in_boxes(points: Tensor, boxes: Tensor) -> Tensor:
    """Number of points inside each box (a point counts for every box that holds it). Shape (P, 3+), (B, 7+) -> (B,).

    Points are sorted by x once; each box only tests the points of its x-slab (centre ± BEV half-diagonal, plus a
    margin far above float rounding) that also lie within that distance in y. The test of each remaining pair is
    :func:`points_in_boxes`'s own arithmetic, so the counts are exactly those of testing every point against every box
    (about 10x faster on a KITTI scan with a hundred boxes).
    """
    _check_boxes(boxes)
    out = torch.zeros(boxes.shape[0], dtype=torch.long, device=boxes.device)
    if points.shape[0] == 0 or boxes.shape[0] == 0:
        return out
    xs, order = torch.sort(points[:, 0].contiguous())
    reach = 0.5 * torch.hypot(boxes[:, 3], boxes[:, 4]) * (1 + 1e-4) + 1e-3
    lo = torch.searchsorted(xs, (boxes[:, 0] - reach).to(xs.dtype))
    hi = torch.searchsorted(xs, (boxes[:, 0] + reach).to(xs.dtype), right=True)
    n = (hi - lo).clamp_min(0)
    ends = torch.cumsum(n, 0)
    start = 0
    while start < boxes.shape[0]:
        base = int(ends[start - 1]) if start else 0
        limit = torch.tensor(base + _PAIR_BUDGET, device=ends.device)
        stop = min(max(start + 1, int(torch.searchsorted(ends, limit, right=True))), boxes.shape[0])
        nb = n[start:stop]
        box_id = torch.repeat_interleave(torch.arange(start, stop, device=boxes.device), nb)
        if box_id.numel():
            first = torch.repeat_interleave(lo[start:stop] - (torch.cumsum(nb, 0) - nb), nb)
            pid = order[first + torch.arange(box_id.numel(), device=boxes.device)]
            near = (points[pid, 1] - boxes[box_id, 1]).abs() <= reach[box_id].to(points.dtype)
            pid, box_id = pid[near], box_id[near]
            inside = _inside_pairs(points[pid], boxes[box_id])
            out += torch.bincount(box_id[inside], minlength=boxes.shape[0])
        start = stop
    return out


class ResidualCoder:
    """Box residual coder of SECOND / OpenPCDet (`../shared/reference/DETECTOR.md` §1.5).

    ``t_x = (x_g - x_a) / d_a``, ``t_y = (y_g - y_a) / d_a`` with ``d_a`` the anchor's BEV diagonal, ``t_z = (z_g -
    z_a) / dz_a``, log size ratios and the plain heading difference; sizes are clamped to >= 1e-5 first. Columns past 7
    are coded as plain differences. The RCNN stage reuses it with canonical RoIs (xyz and heading zeroed) as anchors.
    """

    code_size: int = 7

    @staticmethod
    def encode(boxes: Tensor, anchors: Tensor) -> Tensor:
        """Residuals of ``boxes`` against ``anchors`` (both (..., 7+)). Returns (..., 7+)."""
        ga, aa = boxes[..., 3:6].clamp_min(1e-5), anchors[..., 3:6].clamp_min(1e-5)
        diag = torch.sqrt(aa[..., 0] ** 2 + aa[..., 1] ** 2)
        tx = (boxes[..., 0] - anchors[..., 0]) / diag
        ty = (boxes[..., 1] - anchors[..., 1]) / diag
        tz = (boxes[..., 2] - anchors[..., 2]) / aa[..., 2]
        tsize = torch.log(ga / aa)
        tr = boxes[..., 6] - anchors[..., 6]
        extra = boxes[..., 7:] - anchors[..., 7:]
        return torch.cat([tx[..., None], ty[..., None], tz[..., None], tsize, tr[..., None], extra], dim=-1)

    @staticmethod
    def decode(deltas: Tensor, anchors: Tensor) -> Tensor:
        """Inverse of :meth:`encode`. Shapes (..., 7+)."""
        aa = anchors[..., 3:6].clamp_min(1e-5)
        diag = torch.sqrt(aa[..., 0] ** 2 + aa[..., 1] ** 2)
        x = deltas[..., 0] * diag + anchors[..., 0]
        y = deltas[..., 1] * diag + anchors[..., 1]
        z = deltas[..., 2] * aa[..., 2] + anchors[..., 2]
        size = torch.exp(deltas[..., 3:6]) * aa
        r = deltas[..., 6] + anchors[..., 6]
        extra = deltas[..., 7:] + anchors[..., 7:]
        return torch.cat([x[..., None], y[..., None], z[..., None], size, r[..., None], extra], dim=-1)


# ----------------------------------------------------------------------------------------------------------------------
# Converters (the one place each)
# ----------------------------------------------------------------------------------------------------------------------


class _Calib(Protocol):
    R0_rect: np.ndarray
    Tr_velo_to_cam: np.ndarray


def _rect_from_lidar(calib: _Calib) -> np.ndarray:
    """4x4 float64 transform from LiDAR to rectified camera: ``R0_rect_ext @ Tr_velo_to_cam_ext``."""
    r0 = np.eye(4)
    r0[:3, :3] = np.asarray(calib.R0_rect, dtype=np.float64).reshape(3, 3)
    v2c = np.eye(4)
    v2c[:3, :4] = np.asarray(calib.Tr_velo_to_cam, dtype=np.float64).reshape(3, 4)
    return r0 @ v2c


def _as_tensor(x: Tensor | np.ndarray | Sequence[float], like: Tensor | None = None) -> Tensor:
    if isinstance(x, Tensor):
        return x
    t = torch.as_tensor(np.asarray(x, dtype=np.float64))
    return t if like is None else t.to(like.device)


def boxes_lidar_to_camera(boxes: Tensor, calib: _Calib) -> tuple[Tensor, Tensor, Tensor]:
    """LiDAR boxes -> KITTI camera boxes, exactly through ``R0_rect`` and ``Tr_velo_to_cam``.

    The gravity centre is mapped through the full transform and moved down by ``h/2`` along the rectified camera's +y
    (KITTI's location is the bottom centre); ``rotation_y`` is the yaw, about camera y, of the mapped heading direction
    projected onto the camera x-z plane. This is exact, unlike the common ``-(ry + pi/2)`` shortcut, which ignores the
    small rotations of a real calibration (`../shared/reference/VISUALIZATION.md` §4). :func:`boxes_camera_to_lidar` is
    its exact inverse.

    Args:
        boxes: (N, 7) LiDAR boxes.
        calib: anything with ``R0_rect`` (3, 3) and ``Tr_velo_to_cam`` (3, 4), e.g.
        :class:`detector.data.io.Calibration`.

    Returns:
        ``(location (N, 3), dimensions_hwl (N, 3), rotation_y (N,))`` in the rectified camera frame, dtype of ``boxes``.
    """
    _check_boxes(boxes)
    t = torch.as_tensor(_rect_from_lidar(calib), device=boxes.device)
    b = boxes.double()
    centre = b[:, 0:3] @ t[:3, :3].T + t[:3, 3]
    loc = centre.clone()
    loc[:, 1] += b[:, 5] / 2
    heading_dir = torch.stack([torch.cos(b[:, 6]), torch.sin(b[:, 6]), torch.zeros_like(b[:, 6])], dim=1)
    d = heading_dir @ t[:3, :3].T
    ry = limit_period(torch.atan2(-d[:, 2], d[:, 0]))
    dims = torch.stack([b[:, 5], b[:, 4], b[:, 3]], dim=1)
    return loc.to(boxes.dtype), dims.to(boxes.dtype), ry.to(boxes.dtype)


def boxes_camera_to_lidar(
    location: Tensor | np.ndarray,
    dimensions_hwl: Tensor | np.ndarray,
    rotation_y: Tensor | np.ndarray,
    calib: _Calib,
) -> Tensor:
    """KITTI camera boxes -> LiDAR boxes (N, 7); the exact inverse of :func:`boxes_lidar_to_camera`.

    Args:
        location: (N, 3) bottom centres in the rectified camera frame.
        dimensions_hwl: (N, 3) height, width, length (the KITTI file order).
        rotation_y: (N,) yaw about camera y.
        calib: anything with ``R0_rect`` and ``Tr_velo_to_cam``.
    """
    loc = _as_tensor(location).double().reshape(-1, 3)
    dims = _as_tensor(dimensions_hwl).double().reshape(-1, 3).to(loc.device)
    ry = _as_tensor(rotation_y).double().reshape(-1).to(loc.device)
    t = torch.as_tensor(np.linalg.inv(_rect_from_lidar(calib)), device=loc.device)
    centre_rect = loc.clone()
    centre_rect[:, 1] -= dims[:, 0] / 2
    centre = centre_rect @ t[:3, :3].T + t[:3, 3]
    # Heading h such that the mapped direction (cos h, sin h, 0) projects onto (cos ry, 0, -sin ry): it is orthogonal to
    # the x-z-plane normal n = (sin ry, 0, cos ry) after mapping, i.e. (R^T n) . (cos h, sin h, 0) = 0.
    r_rect_lidar = torch.as_tensor(_rect_from_lidar(calib)[:3, :3], device=loc.device)
    n = torch.stack([torch.sin(ry), torch.zeros_like(ry), torch.cos(ry)], dim=1)
    m = n @ r_rect_lidar  # rows of R^T n
    h = torch.atan2(-m[:, 0], m[:, 1])
    d = torch.stack([torch.cos(h), torch.sin(h), torch.zeros_like(h)], dim=1) @ r_rect_lidar.T
    forward = d[:, 0] * torch.cos(ry) - d[:, 2] * torch.sin(ry)
    h = torch.where(forward < 0, h + math.pi, h)
    out = torch.cat([centre, dims[:, [2, 1, 0]], limit_period(h)[:, None]], dim=1)
    dtype = location.dtype if isinstance(location, Tensor) else torch.float32
    return out.to(dtype)


def boxes_to_rerun(boxes: Tensor) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Boxes -> Rerun ``Boxes3D`` arguments: ``(centers (N,3), half_sizes (N,3), quaternions xyzw (N,4))``, float32."""
    _check_boxes(boxes)
    b = boxes.detach().double().cpu()
    h = b[:, 6] / 2
    quat = torch.stack([torch.zeros_like(h), torch.zeros_like(h), torch.sin(h), torch.cos(h)], dim=1)
    return (
        b[:, 0:3].numpy().astype(np.float32),
        (b[:, 3:6] / 2).numpy().astype(np.float32),
        quat.numpy().astype(np.float32),
    )


def boxes_to_viser(boxes: Tensor) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Boxes -> viser ``add_box`` arguments: ``(positions (N,3), dimensions (N,3) full sizes, wxyz (N,4))``, float32."""
    _check_boxes(boxes)
    b = boxes.detach().double().cpu()
    h = b[:, 6] / 2
    wxyz = torch.stack([torch.cos(h), torch.zeros_like(h), torch.zeros_like(h), torch.sin(h)], dim=1)
    return b[:, 0:3].numpy().astype(np.float32), b[:, 3:6].numpy().astype(np.float32), wxyz.numpy().astype(np.float32)


def ray_box_distances(boxes: Tensor | np.ndarray, origin: Sequence[float], direction: Sequence[float]) -> np.ndarray:
    """Where a ray ``origin + t · direction`` (t ≥ 0) first meets each box: ``t`` in units of ``direction``, 0 when
    the origin lies inside, ``inf`` when it misses (the slab test in each box's frame). What a viewer needs to find
    the box under a click from the click's ray.

    Shape:
        boxes (N, 7+) -> (N,) float64.
    """
    b = np.asarray(boxes.detach().cpu().numpy() if isinstance(boxes, Tensor) else boxes, np.float64)
    if b.ndim != 2 or b.shape[1] < 7:
        raise ValueError(f"boxes must have shape (N, 7+), got {tuple(b.shape)}")
    o = np.asarray(origin, np.float64).reshape(3) - b[:, :3]
    d = np.broadcast_to(np.asarray(direction, np.float64).reshape(3), o.shape)
    c, s = np.cos(b[:, 6]), np.sin(b[:, 6])  # into the box frame: rotate by -heading about z
    o = np.stack([c * o[:, 0] + s * o[:, 1], -s * o[:, 0] + c * o[:, 1], o[:, 2]], axis=1)
    d = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)
    half = b[:, 3:6] / 2
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-half - o) / d, (half - o) / d
    parallel = d == 0  # inside the slab for every t, or never
    t_lo = np.where(parallel, np.where(np.abs(o) <= half, -np.inf, np.inf), np.minimum(t1, t2))
    t_hi = np.where(parallel, np.where(np.abs(o) <= half, np.inf, -np.inf), np.maximum(t1, t2))
    near, far = t_lo.max(axis=1), t_hi.min(axis=1)
    return np.where((near <= far) & (far >= 0), np.maximum(near, 0.0), np.inf)
