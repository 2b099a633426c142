"""How the demo models hold up on real labelled scans (issue #19): recall and confident unmatched detections.

For every labelled frame of each dataset (default: the real KITTI scans in ``../shared/data/kitti``; any KITTI-layout
folder may be added) and every model (default: both demo models; any checkpoint or demo name), counted in the
detection range x 0–70.4 m, |y| < 40 m:

* per class (Car, Pedestrian, Cyclist), the share of labelled objects found by a detection of the same class at
  BEV IoU ≥ 0.5, and at the KITTI 3D IoU (Car 0.7, Pedestrian and Cyclist 0.5) — each detection used once, best
  score first;
* confident unmatched detections per frame: score ≥ 0.5, inside the camera image (mmdetection3d's rule,
  :func:`detector.data.predictions.in_image_mask`), overlapping no label of their class at BEV IoU ≥ 0.5 and not in a
  ``DontCare`` region (more than half of the detection's projected 2D box inside one, the official KITTI rule; those
  are counted apart: KITTI leaves objects there unlabelled on purpose).

Each model sees a frame as every tool shows it to it (:func:`workbench.session.detect_points`: its camera-FOV crop).
Goal of #19: Car recall at 3D IoU 0.7 ≥ 50 %, ≤ 2 confident unmatched detections per frame.

``--figure PATH.png`` draws what the numbers count: one panel per frame and model, the camera image (black where a
frame has none) with the LiDAR points by depth (coloured as :mod:`workbench.camera_view` colours them) and the 3D
boxes projected through ``P2`` in the workbench's colours (:mod:`workbench.scene`): labels found at BEV IoU 0.5 grey,
missed yellow; confident detections matching a label green, unmatched red, in a DontCare region red and dashed. The
figure holds the scans' camera images: keep it out of the repository when they are licensed for non-commercial use
(the KITTI scans of ``../shared/data`` are).

Run: ``python benchmarks/real_scans.py [--data DIR ...] [--models [LABEL=]NAME_OR_CHECKPOINT ...] [--out report.md]
[--figure frames.png]``.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from detector.boxes import iou_3d, iou_bev
from detector.cli import UsageError, run_guarded
from detector.data.files import atomic_write
from detector.data.fov import find_image, image_size_of
from detector.data.io import read_calib, read_label, read_points
from detector.data.kitti import labels_to_lidar
from detector.data.predictions import in_image_mask, project_boxes_to_image
from detector.model import PopRcnn
from workbench.camera_view import DEPTH_RANGE, clip_segments, project_edges
from workbench.scene import GT_COLOR, STATUS_COLORS, colormap
from workbench.session import DEMO_MODELS, FrameInput, detect_points, open_model, resolve_frames

ROOT = Path(__file__).resolve().parents[1]
REAL_KITTI = ROOT.parent / "shared" / "data" / "kitti"
CLASSES = ("Car", "Pedestrian", "Cyclist")
IOU_3D = {"Car": 0.7, "Pedestrian": 0.5, "Cyclist": 0.5}
IOU_BEV = 0.5
CONFIDENT = 0.5
RANGE = (0.0, 70.4, -40.0, 40.0)


@dataclass
class Tally:
    """Counts of one model over all frames."""

    gt: dict[str, int] = field(default_factory=lambda: dict.fromkeys(CLASSES, 0))
    found_bev: dict[str, int] = field(default_factory=lambda: dict.fromkeys(CLASSES, 0))
    found_3d: dict[str, int] = field(default_factory=lambda: dict.fromkeys(CLASSES, 0))
    confident_unmatched: int = 0
    confident_dontcare: int = 0
    confident: int = 0
    frames: int = 0

    def row(self) -> dict[str, float]:
        """The report's numbers."""
        out: dict[str, float] = {}
        for c in CLASSES:
            n = max(self.gt[c], 1)
            out[f"{c} recall BEV 0.5 (%)"] = 100.0 * self.found_bev[c] / n
            out[f"{c} recall 3D {IOU_3D[c]} (%)"] = 100.0 * self.found_3d[c] / n
            out[f"{c} labels"] = self.gt[c]
        out["confident unmatched / frame"] = self.confident_unmatched / max(self.frames, 1)
        out["confident in DontCare / frame"] = self.confident_dontcare / max(self.frames, 1)
        out["confident / frame"] = self.confident / max(self.frames, 1)
        return out


def in_range(boxes: np.ndarray) -> np.ndarray:
    """Boxes whose centre lies in the counted range."""
    x, y = boxes[:, 0], boxes[:, 1]
    return (x >= RANGE[0]) & (x <= RANGE[1]) & (y >= RANGE[2]) & (y <= RANGE[3])


def found_mask(gt: np.ndarray, det: np.ndarray, scores: np.ndarray, thresh: float, kind: str) -> np.ndarray:
    """(M,) which labels a detection finds at ``thresh`` IoU, each detection used once, best score first."""
    free = np.ones(len(gt), bool)
    if len(gt) == 0 or len(det) == 0:
        return ~free
    fn = iou_3d if kind == "3d" else iou_bev
    ov = fn(torch.from_numpy(det).double(), torch.from_numpy(gt).double()).numpy()
    for i in np.argsort(-scores, kind="stable"):
        cand = np.where(free & (ov[i] >= thresh))[0]
        if len(cand):
            free[cand[np.argmax(ov[i, cand])]] = False
    return ~free


def found(gt: np.ndarray, det: np.ndarray, scores: np.ndarray, thresh: float, kind: str) -> int:
    """Labels found by a detection at ``thresh`` IoU (:func:`found_mask`)."""
    return int(found_mask(gt, det, scores, thresh, kind).sum())


@dataclass(frozen=True)
class FrameResult:
    """One frame as one model saw it, for the figure: the counted labels and the confident detections by kind."""

    name: str
    image: Path | None
    calib: object
    size: tuple[int, int]
    points: np.ndarray
    """(N, >=3) the frame's points."""
    gt_boxes: np.ndarray
    """(M, 7) labels of the counted classes in range."""
    gt_names: np.ndarray
    gt_found: np.ndarray
    """(M,) bool: found at BEV IoU 0.5."""
    boxes: np.ndarray
    """(K, 7) confident detections in the camera image and in range."""
    names: np.ndarray
    scores: np.ndarray
    kind: np.ndarray
    """(K,) ``"matched"``, ``"unmatched"`` or ``"dontcare"``."""


def dontcare_cover(det_2d: np.ndarray, dontcare_2d: np.ndarray) -> np.ndarray:
    """(N,) largest share of each detection's 2D box (left, top, right, bottom) inside a DontCare box (KITTI's
    ``boxoverlap`` with criterion 0: intersection over the detection's area; 0 for an empty box)."""
    if len(det_2d) == 0 or len(dontcare_2d) == 0:
        return np.zeros(len(det_2d))
    d, c = det_2d[:, None, :], dontcare_2d[None, :, :]
    w = np.clip(np.minimum(d[..., 2], c[..., 2]) - np.maximum(d[..., 0], c[..., 0]), 0, None)
    h = np.clip(np.minimum(d[..., 3], c[..., 3]) - np.maximum(d[..., 1], c[..., 1]), 0, None)
    area = (det_2d[:, 2] - det_2d[:, 0]) * (det_2d[:, 3] - det_2d[:, 1])
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(area > 0, (w * h).max(axis=1) / np.maximum(area, 1e-12), 0.0)


def score_frame(tally: Tally, model: PopRcnn, frame: FrameInput) -> FrameResult:
    """Add one frame's counts to ``tally``; returns what was counted, for the figure."""
    calib = read_calib(frame.calib)
    objects = read_label(frame.label)
    gt = labels_to_lidar(objects, calib, where=str(frame.label))
    dontcare = np.array([o.bbox for o in objects if o.type == "DontCare"], np.float64).reshape(-1, 4)
    points = read_points(frame.points).points
    d = detect_points(model, points, calib, frame.points, name=frame.name)
    boxes = d.detections.boxes.cpu().numpy().astype(np.float64)
    scores = d.detections.scores.cpu().numpy()
    names = np.array(d.names)
    gboxes, gnames = np.asarray(gt.boxes, np.float64).reshape(-1, 7), np.array(gt.names)
    keep = in_range(gboxes)
    gboxes, gnames = gboxes[keep], gnames[keep]
    tally.frames += 1
    counted = np.isin(gnames, CLASSES)
    gt_found = np.zeros(len(gboxes), bool)
    for c in CLASSES:
        sel, m = gnames == c, names == c
        g = gboxes[sel]
        tally.gt[c] += len(g)
        gt_found[sel] = hit = found_mask(g, boxes[m], scores[m], IOU_BEV, "bev")
        tally.found_bev[c] += int(hit.sum())
        tally.found_3d[c] += found(g, boxes[m], scores[m], IOU_3D[c], "3d")
    size = image_size_of(frame.points, frame.name)
    conf = (scores >= CONFIDENT) & in_image_mask(boxes, calib, size) & in_range(boxes) if len(boxes) else scores > 1
    tally.confident += int(conf.sum())
    in_dc = dontcare_cover(project_boxes_to_image(boxes, calib, size), dontcare) > 0.5 if len(boxes) else conf
    tally.confident_dontcare += int((conf & in_dc).sum())
    kind = np.where(in_dc, "dontcare", "matched").astype(object)
    for i in np.where(conf & ~in_dc)[0]:
        g = gboxes[gnames == names[i]]
        hit = len(g) and iou_bev(torch.from_numpy(boxes[i : i + 1]), torch.from_numpy(g)).max().item() >= IOU_BEV
        tally.confident_unmatched += int(not hit)
        kind[i] = "matched" if hit else "unmatched"
    return FrameResult(
        frame.name, find_image(frame.points, frame.name), calib, size, points,
        gboxes[counted], gnames[counted], gt_found[counted], boxes[conf], names[conf], scores[conf], kind[conf],
    )  # fmt: skip


#: Colours of the figure (0-1 RGB), from the workbench's palette.
_RGB = {k: tuple(c / 255 for c in v) for k, v in {**STATUS_COLORS, "gt": GT_COLOR}.items()}
_SHORT = {"Car": "Car", "Pedestrian": "Ped", "Cyclist": "Cyc"}


def _panel(ax, r: FrameResult, title: str) -> None:
    """One frame and model: the image, the points by depth, the boxes (module docstring)."""
    from PIL import Image

    w, h = r.size
    if r.image is not None:
        with Image.open(r.image) as im:
            ax.imshow(np.asarray(im.convert("RGB")))
    else:
        ax.imshow(np.zeros((h, w, 3), np.uint8))
    uv, depth = r.calib.lidar_to_image(np.asarray(r.points[:, :3], np.float64))
    ok = (depth > 0.1) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    ax.scatter(uv[ok, 0], uv[ok, 1], s=0.3, c=colormap(depth[ok], "viridis_r", *DEPTH_RANGE) / 255, alpha=0.6, lw=0)

    def boxes(b: np.ndarray, color: tuple, style: str, width: float, texts: list[str]) -> None:
        for seg, text in zip(project_edges(b, r.calib), texts, strict=True):
            seg, _ = clip_segments(seg, (w, h))
            for (u0, v0), (u1, v1) in seg:
                ax.plot([u0, u1], [v0, v1], color=color, ls=style, lw=width)
            if len(seg):
                top = seg.reshape(-1, 2)
                ax.text(top[:, 0].min(), top[:, 1].min() - 3, text, color=color, fontsize=6, va="bottom")

    for found_, color in ((True, _RGB["gt"]), (False, _RGB["fn"])):
        m = r.gt_found == found_
        boxes(r.gt_boxes[m], color, "-", 1.0, [""] * int(m.sum()))
    for kind, color, style in (
        ("matched", _RGB["tp"], "-"),
        ("unmatched", _RGB["fp"], "-"),
        ("dontcare", _RGB["fp"], "--"),
    ):
        m = r.kind == kind
        texts = [f"{_SHORT.get(n, n)} {s:.2f}" for n, s in zip(r.names[m], r.scores[m], strict=True)]
        boxes(r.boxes[m], color, style, 1.2, texts)
    ax.set_title(title, fontsize=8)
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.axis("off")


def draw_figure(results: dict[str, list[FrameResult]], path: Path) -> None:
    """One row per frame, one column per model (module docstring); written atomically as a PNG."""
    import matplotlib  # only the figure needs it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # after the backend is chosen
    from matplotlib.lines import Line2D

    models = list(results)
    rows = len(next(iter(results.values())))
    ncol = 5 if len(models) > 1 else 3  # the legend's columns: one row of it under two panels, two under one
    foot = 0.3 * -(-5 // ncol) + 0.1  # inches under the panels for the legend
    height = 2.5 * rows + foot
    fig, axes = plt.subplots(rows, len(models), figsize=(7.5 * len(models), height), squeeze=False)
    for j, name in enumerate(models):
        for i, r in enumerate(results[name]):
            n = int((r.kind == "unmatched").sum())
            _panel(axes[i, j], r, f"{name} · {r.name}: {len(r.kind)} confident, {n} unmatched")
    legend = [
        ("label found (BEV IoU 0.5)", _RGB["gt"], "-"),
        ("label missed", _RGB["fn"], "-"),
        (f"score ≥ {CONFIDENT}: matches a label", _RGB["tp"], "-"),
        ("unmatched", _RGB["fp"], "-"),
        ("in a DontCare region", _RGB["fp"], "--"),
    ]
    handles = [Line2D([], [], color=c, ls=ls, lw=1.5) for _, c, ls in legend]
    fig.legend(handles, [t for t, _, _ in legend], loc="lower center", ncol=ncol, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, foot / height, 1, 1))
    with atomic_write(path, "wb") as f:
        fig.savefig(f, format="png", dpi=110)
    plt.close(fig)


def report(results: dict[str, Tally]) -> str:
    """A markdown table, one column per model."""
    rows = {name: t.row() for name, t in results.items()}
    keys = list(next(iter(rows.values())))
    lines = ["| | " + " | ".join(rows) + " |", "|---|" + "---|" * len(rows)]
    for k in keys:
        cells = [f"{r[k]:.0f}" if "labels" in k else f"{r[k]:.1f}" for r in rows.values()]
        lines.append(f"| {k} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Score the models on the frames and print the table; returns the exit status (2 on bad input, one line)."""
    p = argparse.ArgumentParser(prog="real_scans", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", nargs="+", type=Path, default=[REAL_KITTI], help="KITTI-layout folders with labels")
    p.add_argument("--models", nargs="+", default=list(DEMO_MODELS),
                   help="demo-model names or checkpoints, each optionally as LABEL=CHECKPOINT")  # fmt: skip
    p.add_argument("--out", type=Path, help="also write the table (markdown) and a .json beside it")
    p.add_argument("--figure", type=Path, metavar="PATH.png", help="also draw every frame and model (docstring)")
    args = p.parse_args(argv)

    def body() -> int:
        if args.figure is not None and (args.figure.suffix.lower() != ".png" or not args.figure.parent.is_dir()):
            raise UsageError(f"--figure {args.figure}: needs a .png path in an existing folder")
        frames = [f for root in args.data for f in resolve_frames(root, split="all") if f.label and f.calib]
        if not frames:
            raise UsageError(f"no labelled frames with calibration in {', '.join(map(str, args.data))}")
        results: dict[str, Tally] = {}
        drawn: dict[str, list[FrameResult]] = {}
        for entry in args.models:
            # LABEL=CHECKPOINT, split at the first "=" (a file whose own path holds "=" is taken whole)
            name, _, source = entry.partition("=")
            if Path(entry).is_file() or not source:
                name = source = entry
            model = open_model(str(DEMO_MODELS.get(source, source)), warn_prefix="")  # a demo name or a checkpoint
            results[name] = tally = Tally()
            drawn[name] = [score_frame(tally, model, fr) for fr in frames]
        table = report(results)
        print(f"{len(frames)} labelled frames from {', '.join(map(str, args.data))}; range x 0-70.4 m, |y| < 40 m\n")
        print(table)
        if args.out is not None:
            args.out.write_text(table + "\n")
            args.out.with_suffix(".json").write_text(json.dumps({n: t.row() for n, t in results.items()}, indent=1))
        if args.figure is not None:
            draw_figure(drawn, args.figure)
            print(f"wrote {args.figure}")
        return 0

    return run_guarded(p.prog, body)


if __name__ == "__main__":
    raise SystemExit(main())
