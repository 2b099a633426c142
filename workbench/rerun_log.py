"""Trace → Rerun: every stage of a detector forward pass as Rerun entities, plus the default blueprint.

Entity paths (stable; ARCHITECTURE.md §4, checked by the tests):

=========================  =====================================================================================
``world``                  ``ViewCoordinates.RIGHT_HAND_Z_UP`` and the class ``AnnotationContext`` (static)
``world/points``           input points, coloured by intensity or height
``world/voxels``           non-empty voxel centres (MeanVFE input), coloured by points per voxel
``world/sparse/{1x..8x}``  active sites of x_conv1..x_conv4, coloured by a PCA→RGB of their features or feature norm
``world/proposals``        RPN proposals (boxes, score labels)
``world/grid/L{k}``        POP-Pool grid points of the selected RoIs, level k (0 = finest), coloured by the norm of the
                           pooled features or by level; grey where the voxel query found nothing
``world/fused/L{k}``       the same points coloured by the norm of POP-Fuse's output (or the pooled features)
``world/detections``       final boxes by class, labels ``"Car 0.91 n=123 18.2m"`` (DADCS numbers)
``world/gt``               ground truth by class (when labels are given)
``world/tp|fp|fn``         detections matched / unmatched and missed ground truth (when labels are given)
``bev/features``           BEV feature map as an RGB image (PCA of channels); x forward = up, y left = left
``bev/rpn_scores``         RPN best-anchor score heat map, same orientation
``dadcs``                  markdown table: per final box points inside, distance, density feature, score
``stats/time/<stage>``     per-stage wall time (s) as scalars; ``stats/count/<what>`` counts
``summary``                markdown summary of the frame
=========================  =====================================================================================

All logging goes through an explicit ``rerun.RecordingStream`` (never the global one); one batched ``Boxes3D`` per set;
frames sit on the ``frame`` sequence timeline. Rerun is imported lazily, inside these functions.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np
import torch

from detector.boxes import boxes_to_rerun
from detector.stages import Trace

if TYPE_CHECKING:
    import rerun as rr
    import rerun.blueprint as rrb

__all__ = [
    "CLASS_COLORS",
    "ENTITY_PATHS",
    "FrameLabels",
    "bev_image",
    "boxes3d",
    "colormap",
    "default_blueprint",
    "log_static",
    "log_trace",
    "pca_rgb",
    "select_rois",
]

CLASS_COLORS = {
    "Car": (255, 158, 0),
    "Pedestrian": (0, 180, 255),
    "Cyclist": (220, 40, 220),
    "Van": (160, 120, 60),
    "Truck": (120, 90, 40),
}
STATUS_COLORS = {"tp": (40, 220, 70), "fp": (240, 40, 40), "fn": (255, 200, 0)}
LEVEL_COLORS = ((230, 25, 75), (60, 180, 75), (0, 130, 200), (245, 130, 48), (145, 30, 180))
SPARSE_NAMES = {"x_conv1": "1x", "x_conv2": "2x", "x_conv3": "4x", "x_conv4": "8x"}

#: Paths always logged for a frame (grid/fused levels and label-dependent sets come on top).
ENTITY_PATHS = (
    "world/points",
    "world/voxels",
    "world/sparse/1x",
    "world/sparse/2x",
    "world/sparse/4x",
    "world/sparse/8x",
    "world/proposals",
    "world/detections",
    "bev/features",
    "bev/rpn_scores",
    "dadcs",
    "summary",
)


@dataclass(frozen=True)
class FrameLabels:
    """Ground truth of one frame in the LiDAR frame, with the match of the detections to it."""

    boxes: np.ndarray
    """(M, 7) ground-truth boxes."""
    names: tuple[str, ...]
    """Class name of each box."""
    pred_status: np.ndarray | None = None
    """(K,) per detection: index of its matched GT, -1 for a false positive."""
    gt_status: np.ndarray | None = None
    """(M,) per GT: index of its matched detection, -1 for a miss; -2 for GT of classes the model does not detect."""


def colormap(values: np.ndarray, name: str = "turbo", lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """Values -> (N, 3) uint8 colours of a matplotlib colormap over [lo, hi] (default: the values' range)."""
    from matplotlib import colormaps

    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        return np.zeros((0, 3), np.uint8)
    lo = float(np.nanmin(v)) if lo is None else lo
    hi = float(np.nanmax(v)) if hi is None else hi
    t = np.clip((v - lo) / (hi - lo), 0, 1) if hi > lo else np.zeros_like(v)
    return (colormaps[name](t)[..., :3] * 255).astype(np.uint8)


def pca_rgb(features: torch.Tensor | np.ndarray) -> np.ndarray:
    """(N, C) features -> (N, 3) uint8 colours: the first three principal components, each stretched to [0, 255]."""
    f = torch.as_tensor(features).detach().float().cpu()
    n = f.shape[0]
    if n == 0:
        return np.zeros((0, 3), np.uint8)
    f = f - f.mean(dim=0, keepdim=True)
    q = min(3, f.shape[1], n)
    if q == 0 or float(f.abs().max()) == 0.0:
        return np.full((n, 3), 128, np.uint8)
    _, _, v = torch.linalg.svd(
        f if n <= 20000 else f[torch.randperm(n, generator=torch.Generator().manual_seed(0))[:20000]],
        full_matrices=False,
    )
    proj = f @ v[:q].T
    lo = torch.quantile(proj, 0.02, dim=0) if n > 1 else proj.min(dim=0).values
    hi = torch.quantile(proj, 0.98, dim=0) if n > 1 else proj.max(dim=0).values
    rgb = ((proj - lo) / (hi - lo).clamp_min(1e-9)).clamp(0, 1)
    out = np.full((n, 3), 128, np.uint8)
    out[:, :q] = (rgb.numpy() * 255).astype(np.uint8)
    return out


def bev_image(map_hw: np.ndarray) -> np.ndarray:
    """(H=y, W=x, ...) map -> image with x forward pointing up and +y (left) to the left."""
    return np.ascontiguousarray(np.swapaxes(map_hw, 0, 1)[::-1, ::-1])


def select_rois(trace: Trace, rois: str | Sequence[int] = "top-5") -> np.ndarray:
    """Rows of the grid pyramid to show: ``all``, ``top-K`` (the RoIs of the K best final detections; if none, the K
    best-scoring RoIs), or explicit row ids."""
    n = trace.grid.rois.shape[0]
    if isinstance(rois, str):
        if rois == "all":
            return np.arange(n)
        if rois.startswith("top-"):
            k = int(rois[4:])
            det_rows = trace.detections.roi_index.cpu().numpy()[:k]
            if det_rows.size:
                return det_rows
            return np.argsort(-trace.density.scores.cpu().numpy(), kind="stable")[:k]
        raise ValueError(f"rois must be 'all', 'top-K' or a list of ids, got {rois!r}")
    ids = np.asarray(list(rois), dtype=np.int64)
    if ids.size and (ids.min() < 0 or ids.max() >= n):
        raise ValueError(f"RoI ids must lie in [0, {n}), got {ids.tolist()}")
    return ids


def log_static(rec: rr.RecordingStream, class_names: Sequence[str]) -> None:
    """Coordinate convention and class annotation context, once per recording."""
    import rerun as rr

    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    infos = [
        rr.AnnotationInfo(id=i + 1, label=name, color=CLASS_COLORS.get(name, (200, 200, 200)))
        for i, name in enumerate(class_names)
    ]
    rec.log("world", rr.AnnotationContext(infos), static=True)


def boxes3d(
    boxes: torch.Tensor | np.ndarray,
    *,
    labels: Sequence[str] | None = None,
    class_ids: np.ndarray | None = None,
    colors: np.ndarray | tuple | None = None,
    radius: float = 0.03,
    show_labels: bool | None = None,
) -> rr.Boxes3D:
    """One batched Rerun ``Boxes3D`` (major wireframe) of (N, 7) boxes, via :func:`detector.boxes.boxes_to_rerun`."""
    import rerun as rr

    b = torch.as_tensor(np.asarray(boxes) if not isinstance(boxes, torch.Tensor) else boxes).reshape(-1, 7)
    centers, half, quat = boxes_to_rerun(b)
    return rr.Boxes3D(
        centers=centers,
        half_sizes=half,
        quaternions=quat,
        labels=list(labels) if labels is not None else None,
        class_ids=class_ids,
        colors=colors,
        radii=radius,
        fill_mode="MajorWireframe",
        show_labels=show_labels,
    )


def log_trace(
    rec: rr.RecordingStream,
    trace: Trace,
    class_names: Sequence[str],
    *,
    frame: int = 0,
    labels: FrameLabels | None = None,
    rois: str | Sequence[int] = "top-5",
    color_points_by: Literal["intensity", "height"] = "intensity",
    color_sparse_by: Literal["pca", "norm"] = "pca",
    color_grid_by: Literal["norm", "level"] = "norm",
    score_thresh: float = 0.0,
    title: str = "",
) -> dict[str, int]:
    """Log one frame (batch element 0 of ``trace``) at ``frame`` on the ``frame`` timeline.

    Returns:
        Instances logged per entity path (points/boxes per set, 1 per image or document): what a read-back of the
        recording with :func:`workbench.rrd.entity_instance_counts` must find.
    """
    import rerun as rr

    counts: dict[str, int] = {}
    rec.set_time("frame", sequence=frame)

    def log(path: str, archetype: object, n: int) -> None:
        rec.log(path, archetype)
        counts[path] = n

    # -- points
    pts = trace.points.frame_points(0).detach().cpu().numpy()
    if color_points_by == "height":
        colors = colormap(pts[:, 2], "viridis", -2.5, 1.5)
    else:
        inten = pts[:, 3] if pts.shape[1] > 3 else np.zeros(len(pts))
        hi = float(np.percentile(inten, 98)) if len(inten) else 1.0
        colors = colormap(inten, "plasma", 0.0, max(hi, 1e-3))  # stretched: most LiDAR returns are dark
    log("world/points", rr.Points3D(pts[:, :3], colors=colors, radii=0.03), len(pts))

    # -- voxels
    vx = trace.voxels
    sel = vx.coords[:, 0] == 0
    centres = vx.centers()[sel].cpu().numpy()
    npv = vx.num_points[sel].cpu().numpy()
    log(
        "world/voxels",
        rr.Points3D(centres, colors=colormap(npv, "viridis", 1, 5), radii=vx.voxel_size[0] / 2),
        len(centres),
    )

    # -- sparse levels
    for name, short in SPARSE_NAMES.items():
        st = trace.sparse.levels[name]
        m = st.indices[:, 0] == 0
        xyz = trace.sparse.centers(name)[m].detach().cpu().numpy()
        feats = st.features[m].detach()
        col = pca_rgb(feats) if color_sparse_by == "pca" else colormap(feats.norm(dim=1).cpu().numpy())
        radius = trace.sparse.voxel_size[0] * trace.sparse.strides[name] / 2
        log(f"world/sparse/{short}", rr.Points3D(xyz, colors=col, radii=radius), len(xyz))

    # -- BEV images
    bev = trace.bev.features[0].detach().float().cpu()  # (C, H, W)
    c, h, w = bev.shape
    rgb = pca_rgb(bev.reshape(c, -1).T).reshape(h, w, 3)
    log("bev/features", rr.Image(bev_image(rgb)), 1)
    score = trace.proposals.score_map[0].detach().cpu().numpy()
    score_max = float(score.max()) if score.size else 0.0
    score_min = float(score.min()) if score.size else 0.0
    heat = colormap(score, "magma", score_min, max(score_max, score_min + 1e-6)).reshape(h, w, 3)  # [min, max]
    log("bev/rpn_scores", rr.Image(bev_image(heat)), 1)

    # -- proposals
    pm = trace.proposals.mask[0]
    prop = trace.proposals.rois[0][pm].detach()
    pscore = torch.sigmoid(trace.proposals.roi_scores[0][pm]).detach().cpu().numpy()
    log(
        "world/proposals",
        boxes3d(prop, labels=[f"{s:.2f}" for s in pscore], colors=(150, 150, 150), radius=0.015, show_labels=False),
        len(prop),
    )

    # -- grid pyramid and fused features of the selected RoIs
    ids = select_rois(trace, rois)
    ids = ids[trace.grid.roi_batch_index.cpu().numpy()[ids] == 0] if ids.size else ids
    idx_t = torch.as_tensor(ids, dtype=torch.long)
    for k, lv in enumerate(trace.grid.levels):
        # (RoIs, grid points, C) -> one row per grid point; flatten, not reshape(n, -1): a frame may have no RoIs
        p = lv.points[idx_t].reshape(-1, 3).detach().cpu().numpy()
        pooled = lv.features[idx_t].flatten(0, 1).detach().norm(dim=1).cpu().numpy()
        empty = lv.empty[idx_t].reshape(-1).cpu().numpy()
        if color_grid_by == "level":
            col = np.tile(np.array(LEVEL_COLORS[k % len(LEVEL_COLORS)], np.uint8), (len(p), 1))
        else:
            col = colormap(pooled, "turbo")
        col[empty] = (90, 90, 90)  # no source voxel within the radius
        log(f"world/grid/L{k}", rr.Points3D(p, colors=col, radii=0.04 + 0.02 * k, labels=None, class_ids=None), len(p))
        fused = trace.fused.levels[k][idx_t].flatten(0, 1).detach().norm(dim=1).cpu().numpy()
        log(f"world/fused/L{k}", rr.Points3D(p, colors=colormap(fused, "plasma"), radii=0.04 + 0.02 * k), len(p))

    # -- detections with DADCS numbers
    det = trace.detections.frame(0)
    keep = det.scores >= score_thresh
    dboxes = det.boxes[keep].cpu()
    dlabels = det.labels[keep].cpu().numpy()
    dscores = det.scores[keep].cpu().numpy()
    rows = det.roi_index[keep].cpu().numpy()
    dens = trace.density
    npts = dens.num_points[rows].cpu().numpy()
    dist = dens.distance[rows].cpu().numpy()
    dfeat = dens.density[rows].cpu().numpy()
    names = [class_names[int(lb) - 1] for lb in dlabels]
    text = [f"{n} {s:.2f} n={int(c)} {d:.1f}m" for n, s, c, d in zip(names, dscores, npts, dist, strict=True)]
    # labels on screen only while they stay readable; with more boxes they show on hover and in the DADCS table
    show = len(dboxes) <= 12
    log(
        "world/detections",
        boxes3d(dboxes, labels=text, class_ids=dlabels.astype(np.int64), radius=0.04, show_labels=show),
        len(dboxes),
    )

    table = [
        "| # | class | score | points in box | distance (m) | density feature | RoI |",
        "|---|---|---|---|---|---|---|",
    ]
    for i, (n, s, c, d, f, r) in enumerate(zip(names, dscores, npts, dist, dfeat, rows, strict=True)):
        fstr = ", ".join(f"{v:.2f}" for v in np.atleast_1d(f)) if np.size(f) else "-"
        table.append(f"| {i} | {n} | {s:.3f} | {int(c)} | {d:.1f} | {fstr} | {int(r)} |")
    log("dadcs", rr.TextDocument("\n".join(table), media_type=rr.MediaType.MARKDOWN), 1)

    # -- ground truth and TP / FP / FN
    if labels is not None:
        gt_ids = np.array([class_names.index(n) + 1 if n in class_names else 0 for n in labels.names], dtype=np.int64)
        log(
            "world/gt",
            boxes3d(labels.boxes, labels=list(labels.names), class_ids=gt_ids, radius=0.02, show_labels=False),
            len(labels.boxes),
        )
        if labels.pred_status is not None and labels.gt_status is not None:
            st = labels.pred_status[keep.cpu().numpy()]
            tp, fp = st >= 0, st < 0
            fn = labels.gt_status == -1
            log(
                "world/tp", boxes3d(dboxes[torch.as_tensor(tp)], colors=STATUS_COLORS["tp"], radius=0.06), int(tp.sum())
            )
            log(
                "world/fp", boxes3d(dboxes[torch.as_tensor(fp)], colors=STATUS_COLORS["fp"], radius=0.06), int(fp.sum())
            )
            log("world/fn", boxes3d(labels.boxes[fn], colors=STATUS_COLORS["fn"], radius=0.06), int(fn.sum()))

    # -- stats and summary
    for stage, sec in trace.timings.items():
        rec.log(f"stats/time/{stage}", rr.Scalars(sec))
    for what, n in (
        ("points", len(pts)),
        ("voxels", len(centres)),
        ("proposals", len(prop)),
        ("detections", len(dboxes)),
    ):
        rec.log(f"stats/count/{what}", rr.Scalars(n))
    total = sum(trace.timings.values())
    lines = [
        f"# {title or 'Frame'} (frame {frame})",
        "",
        f"- points: **{len(pts):,}**, non-empty voxels: **{len(centres):,}**",
        "- active sites: "
        + ", ".join(
            f"{short} {int((trace.sparse.levels[n].indices[:, 0] == 0).sum()):,}" for n, short in SPARSE_NAMES.items()
        ),
        f"- proposals: **{len(prop)}**, detections: **{len(dboxes)}**"
        + (f" (score ≥ {score_thresh:.2f})" if score_thresh > 0 else ""),
        f"- RoIs shown in the grid pyramid: {', '.join(str(int(i)) for i in ids) or 'none'}",
        f"- RPN heat map scaled from its minimum to its maximum score, [{score_min:.3f}, {score_max:.3f}]",
    ]
    if labels is not None and labels.pred_status is not None:
        st = labels.pred_status[keep.cpu().numpy()]
        lines.append(
            f"- vs ground truth ({len(labels.boxes)} boxes): TP {int((st >= 0).sum())}, FP {int((st < 0).sum())}, "
            f"FN {int((labels.gt_status == -1).sum())}"
        )
    lines += ["", "| stage | time (s) |", "|---|---|"]
    lines += [f"| {s} | {t:.3f} |" for s, t in trace.timings.items()]
    lines.append(f"| **total** | **{total:.3f}** |")
    log("summary", rr.TextDocument("\n".join(lines), media_type=rr.MediaType.MARKDOWN), 1)
    return counts


def default_blueprint() -> rrb.Blueprint:
    """Tabs of 3D views (detections with the grid pyramid, backbone levels, proposals, everything) on the left; BEV
    images, the DADCS table / summary and the stage times on the right."""
    import rerun.blueprint as rrb

    detections = [
        "+ world/points",
        "+ world/detections",
        "+ world/gt",
        "+ world/tp",
        "+ world/fp",
        "+ world/fn",
        "+ world/grid/**",
    ]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Tabs(
                rrb.Spatial3DView(name="Detections + RoI grids", origin="world", contents=detections),
                rrb.Spatial3DView(
                    name="Voxels + sparse levels", origin="world", contents=["+ world/voxels", "+ world/sparse/**"]
                ),
                rrb.Spatial3DView(name="Proposals", origin="world", contents=["+ world/points", "+ world/proposals"]),
                rrb.Spatial3DView(
                    name="POP-Fuse outputs",
                    origin="world",
                    contents=["+ world/points", "+ world/detections", "+ world/fused/**"],
                ),
                rrb.Spatial3DView(name="Everything", origin="world"),
            ),
            rrb.Vertical(
                rrb.Horizontal(
                    rrb.Spatial2DView(name="BEV features", origin="bev/features"),
                    rrb.Spatial2DView(name="RPN scores", origin="bev/rpn_scores"),
                ),
                rrb.Tabs(
                    rrb.TextDocumentView(name="DADCS", origin="dadcs"),
                    rrb.TextDocumentView(name="Summary", origin="summary"),
                ),
                rrb.TimeSeriesView(name="Stage times (s)", origin="stats/time"),
                row_shares=[2, 2, 1],
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )
