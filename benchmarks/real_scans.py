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

Run: ``python benchmarks/real_scans.py [--data DIR ...] [--models [LABEL=]NAME_OR_CHECKPOINT ...] [--out report.md]``.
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
from detector.data.fov import image_size_of
from detector.data.io import read_calib, read_label, read_points
from detector.data.kitti import labels_to_lidar
from detector.data.predictions import in_image_mask, project_boxes_to_image
from detector.model import PopRcnn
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


def found(gt: np.ndarray, det: np.ndarray, scores: np.ndarray, thresh: float, kind: str) -> int:
    """Labels found by a detection at ``thresh`` IoU, each detection used once, best score first."""
    if len(gt) == 0 or len(det) == 0:
        return 0
    fn = iou_3d if kind == "3d" else iou_bev
    ov = fn(torch.from_numpy(det).double(), torch.from_numpy(gt).double()).numpy()
    free = np.ones(len(gt), bool)
    for i in np.argsort(-scores, kind="stable"):
        cand = np.where(free & (ov[i] >= thresh))[0]
        if len(cand):
            free[cand[np.argmax(ov[i, cand])]] = False
    return int((~free).sum())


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


def score_frame(tally: Tally, model: PopRcnn, frame: FrameInput) -> None:
    """Add one frame's counts to ``tally``."""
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
    for c in CLASSES:
        g, m = gboxes[gnames == c], names == c
        tally.gt[c] += len(g)
        tally.found_bev[c] += found(g, boxes[m], scores[m], IOU_BEV, "bev")
        tally.found_3d[c] += found(g, boxes[m], scores[m], IOU_3D[c], "3d")
    size = image_size_of(frame.points, frame.name)
    conf = (scores >= CONFIDENT) & in_image_mask(boxes, calib, size) & in_range(boxes) if len(boxes) else scores > 1
    tally.confident += int(conf.sum())
    in_dc = dontcare_cover(project_boxes_to_image(boxes, calib, size), dontcare) > 0.5 if len(boxes) else conf
    tally.confident_dontcare += int((conf & in_dc).sum())
    for i in np.where(conf & ~in_dc)[0]:
        g = gboxes[gnames == names[i]]
        hit = len(g) and iou_bev(torch.from_numpy(boxes[i : i + 1]), torch.from_numpy(g)).max().item() >= IOU_BEV
        tally.confident_unmatched += int(not hit)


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
    args = p.parse_args(argv)

    def body() -> int:
        frames = [f for root in args.data for f in resolve_frames(root, split="all") if f.label and f.calib]
        if not frames:
            raise UsageError(f"no labelled frames with calibration in {', '.join(map(str, args.data))}")
        results: dict[str, Tally] = {}
        for entry in args.models:
            # LABEL=CHECKPOINT, split at the first "=" (a file whose own path holds "=" is taken whole)
            name, _, source = entry.partition("=")
            if Path(entry).is_file() or not source:
                name = source = entry
            model = open_model(str(DEMO_MODELS.get(source, source)), warn_prefix="")  # a demo name or a checkpoint
            results[name] = tally = Tally()
            for fr in frames:
                score_frame(tally, model, fr)
        table = report(results)
        print(f"{len(frames)} labelled frames from {', '.join(map(str, args.data))}; range x 0-70.4 m, |y| < 40 m\n")
        print(table)
        if args.out is not None:
            args.out.write_text(table + "\n")
            args.out.with_suffix(".json").write_text(json.dumps({n: t.row() for n, t in results.items()}, indent=1))
        return 0

    return run_guarded(p.prog, body)


if __name__ == "__main__":
    raise SystemExit(main())
