"""Benchmark of the evaluation core: a KITTI-val-sized split, every metric.

3,769 synthetic frames with ~10 ground-truth boxes and ~20 predictions each (noisy copies of most ground truths, a
few duplicates, background false positives); every cell of KITTI AP (2D with DontCare and AOS, BEV, 3D; R40 and R11;
both IoU sets; Easy/Moderate/Hard; Car/Pedestrian/Cyclist) and of the Waymo-style AP/APH (LEVEL_1/2 x 4 range shards
x 3 classes), then the tidy table. Prints seconds per stage. Goal: <= 10 s in total on the 2-core development box.

    .venv/bin/python benchmarks/bench_eval.py [--frames 3769] [--seed 0]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import torch

from detector.boxes import boxes_lidar_to_camera
from detector.data.io import Calibration
from detector.data.predictions import project_boxes_to_image
from workbench.analysis.breakdown import metrics_table
from workbench.analysis.kitti_ap import evaluate_kitti
from workbench.analysis.matching import EvalInputs, ObjectTable
from workbench.analysis.waymo_ap import evaluate_waymo

SIZES = {"Car": (3.9, 1.6, 1.5), "Van": (5.0, 1.9, 2.1), "Pedestrian": (0.8, 0.6, 1.75), "Cyclist": (1.8, 0.6, 1.7)}


def _table(
    frame: np.ndarray,
    names: np.ndarray,
    boxes: np.ndarray,
    calib: Calibration,
    rng: np.random.Generator,
    scores: np.ndarray | None,
    num_points: np.ndarray | None,
) -> ObjectTable:
    loc, dims, ry = (t.numpy() for t in boxes_lidar_to_camera(torch.from_numpy(boxes), calib))
    bbox = project_boxes_to_image(boxes, calib)
    alpha = np.mod(ry - np.arctan2(loc[:, 0], loc[:, 2]) + math.pi, 2 * math.pi) - math.pi
    n = len(frame)
    return ObjectTable(
        frame=frame,
        name=names,
        truncated=rng.choice([0.0, 0.0, 0.0, 0.2, 0.4], n),
        occluded=rng.choice([0, 0, 1, 2, 3], n),
        alpha=alpha,
        bbox=bbox,
        dimensions=dims.astype(np.float64),
        location=loc.astype(np.float64),
        rotation_y=ry.astype(np.float64),
        score=np.full(n, np.nan) if scores is None else scores,
        boxes_lidar=boxes,
        num_points=num_points,
    )


def synthetic_split(num_frames: int, seed: int = 0) -> EvalInputs:
    """A split of ``num_frames`` frames, generated with numpy in a few hundred milliseconds."""
    rng = np.random.default_rng(seed)
    calib = Calibration.kitti_like()
    n_gt = rng.poisson(10, num_frames)
    g_frame = np.repeat(np.arange(num_frames), n_gt)
    g = len(g_frame)
    classes = np.array(list(SIZES))
    g_name = classes[rng.choice(4, g, p=[0.6, 0.05, 0.25, 0.1])]
    size = np.array([SIZES[c] for c in g_name]) * np.exp(rng.normal(0, 0.05, (g, 3)))
    dist = rng.uniform(4, 75, g)
    az = rng.uniform(-0.7, 0.7, g)
    g_boxes = np.column_stack(
        [dist * np.cos(az), dist * np.sin(az), -1.7 + size[:, 2] / 2, size, rng.uniform(-math.pi, math.pi, g)]
    )
    g_points = np.maximum(0, (4000 / dist**1.6 * size[:, 0] * size[:, 2] * rng.lognormal(0, 0.5, g)).astype(int))

    # Predictions: noisy copies of ~80 % of the ground truth (noise grows with range), 5 % duplicated, a few with the
    # heading flipped, wrong classes now and then, and background false positives up to ~20 per frame.
    hit = rng.random(g) < 0.8
    src = np.flatnonzero(hit)
    src = np.sort(np.concatenate([src, src[rng.random(len(src)) < 0.05]]))
    p_boxes = g_boxes[src].copy()
    sigma = 0.03 + 0.002 * dist[src]
    p_boxes[:, :3] += rng.normal(0, 1, (len(src), 3)) * sigma[:, None]
    p_boxes[:, 3:6] *= np.exp(rng.normal(0, 0.04, (len(src), 3)))
    p_boxes[:, 6] += rng.normal(0, 0.08, len(src)) + np.where(rng.random(len(src)) < 0.05, math.pi, 0.0)
    p_name = np.where(rng.random(len(src)) < 0.05, classes[rng.integers(0, 4, len(src))], g_name[src])
    p_frame = g_frame[src]
    p_score = np.clip(rng.normal(0.85 - 0.005 * dist[src], 0.12), 0.01, 1.0)
    n_fp = np.maximum(0, 20 - np.bincount(p_frame, minlength=num_frames) + rng.integers(-3, 4, num_frames))
    f_frame = np.repeat(np.arange(num_frames), n_fp)
    f = len(f_frame)
    f_name = classes[rng.choice(4, f, p=[0.6, 0.05, 0.25, 0.1])]
    f_size = np.array([SIZES[c] for c in f_name])
    f_dist, f_az = rng.uniform(4, 75, f), rng.uniform(-0.7, 0.7, f)
    f_boxes = np.column_stack(
        [
            f_dist * np.cos(f_az),
            f_dist * np.sin(f_az),
            -1.7 + f_size[:, 2] / 2,
            f_size,
            rng.uniform(-math.pi, math.pi, f),
        ]
    )
    f_score = rng.uniform(0.0, 0.7, f)
    order = np.argsort(np.concatenate([p_frame, f_frame]), kind="stable")
    pred = _table(
        np.concatenate([p_frame, f_frame])[order],
        np.concatenate([p_name, f_name])[order],
        np.concatenate([p_boxes, f_boxes])[order],
        calib,
        rng,
        np.concatenate([p_score, f_score])[order],
        None,
    )
    gt = _table(g_frame, g_name, g_boxes, calib, rng, None, g_points)
    return EvalInputs(tuple(f"{i:06d}" for i in range(num_frames)), gt, pred)


def main() -> None:
    """Time every stage and print the seconds."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=3769)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(max(1, torch.get_num_threads()))
    t0 = time.perf_counter()
    inputs = synthetic_split(args.frames, args.seed)
    t1 = time.perf_counter()
    kitti = evaluate_kitti(inputs, metrics=("bbox", "bev", "3d"), compute_aos=True)
    t2 = time.perf_counter()
    waymo = evaluate_waymo(inputs)
    t3 = time.perf_counter()
    table = metrics_table(kitti, waymo, include_2d=True)
    t4 = time.perf_counter()
    print(f"frames {inputs.num_frames}, ground truth {len(inputs.gt)}, predictions {len(inputs.pred)}")
    print(f"generate      {t1 - t0:6.2f} s (not part of the goal)")
    print(f"KITTI AP      {t2 - t1:6.2f} s  ({len(kitti.curves)} curves: 2D+AOS, BEV, 3D x 2 IoU sets x 3 x 3)")
    print(f"Waymo AP/APH  {t3 - t2:6.2f} s  ({len(waymo.curves)} curves: 3 classes x 4 range shards x 2 levels)")
    print(f"table         {t4 - t3:6.2f} s  ({len(table)} rows)")
    print(f"total         {t4 - t1:6.2f} s  (goal <= 10 s)")
    sel = table[(table["range"] == "all") & table["difficulty"].isin(["Moderate", "LEVEL_2"])]
    sel = sel[sel["metric"].isin(["kitti_3d_r40", "waymo_ap", "waymo_aph"]) & (sel["overlap_set"] != "loose")]
    for row in sel.itertuples(index=False):
        print(f"  {row.metric:<13} {row.category:<10} {row.difficulty:<8} {row.value:6.2f}  n={row.num_gt}")


if __name__ == "__main__":
    main()
