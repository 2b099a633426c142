"""Box-op timings on this machine, measured side by side with shapely loops on the same inputs.

Run: ``python benchmarks/bench_boxes.py``. Prints one row per op: our time, shapely's, and the speed-up. The NMS target
is <= 0.3 s for 9000 clustered boxes at IoU 0.8 on the 2-core development machine.
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable

import numpy as np
import shapely
import torch

from detector import boxes as B


def scene_boxes(n: int, rng: np.random.Generator, clusters: int | None = None) -> torch.Tensor:
    """KITTI-like car boxes; ``clusters`` groups them around that many objects (like RPN proposals)."""
    if clusters:
        centres = rng.uniform([0, -40], [70.4, 40], (clusters, 2))
        xy = centres[rng.integers(0, clusters, n)] + rng.normal(0, 0.5, (n, 2))
        yaw = rng.normal(0, 0.2, n) + rng.uniform(-math.pi, math.pi, clusters)[rng.integers(0, clusters, n)]
    else:
        xy = rng.uniform([0, -40], [70.4, 40], (n, 2))
        yaw = rng.uniform(-math.pi, math.pi, n)
    return torch.from_numpy(
        np.column_stack(
            [
                xy,
                rng.normal(-1, 0.2, n),
                rng.normal(3.9, 0.4, (n, 1)),
                rng.normal(1.6, 0.1, n),
                rng.normal(1.56, 0.1, n),
                yaw,
            ]
        )
    ).float()


def polys(boxes: torch.Tensor) -> np.ndarray:
    return shapely.polygons(B.corners_bev(boxes.double()).numpy())


def shapely_iou_matrix(a: torch.Tensor, b: torch.Tensor, three_d: bool) -> np.ndarray:
    pa, pb = polys(a), polys(b)
    out = np.zeros((len(pa), len(pb)))
    an, bn = a.double().numpy(), b.double().numpy()
    for i, p in enumerate(pa):
        for j, q in enumerate(pb):
            inter = p.intersection(q).area
            if three_d:
                zo = max(
                    0.0,
                    min(an[i, 2] + an[i, 5] / 2, bn[j, 2] + bn[j, 5] / 2)
                    - max(an[i, 2] - an[i, 5] / 2, bn[j, 2] - bn[j, 5] / 2),
                )
                inter *= zo
                union = an[i, 3:6].prod() + bn[j, 3:6].prod() - inter
            else:
                union = p.area + q.area - inter
            out[i, j] = inter / max(union, 1e-8)
    return out


def shapely_nms(boxes: torch.Tensor, scores: torch.Tensor, thresh: float) -> list[int]:
    """Greedy NMS with shapely polygons; an STRtree limits each test to the kept boxes that touch the candidate."""
    ps = polys(boxes)
    tree = shapely.STRtree(ps)
    order = np.argsort(-scores.numpy(), kind="stable")
    kept: list[int] = []
    is_kept = np.zeros(len(ps), dtype=bool)
    for i in order:
        ok = True
        for k in tree.query(ps[i]):
            if is_kept[k]:
                inter = ps[i].intersection(ps[k]).area
                if inter / (ps[i].area + ps[k].area - inter) > thresh:
                    ok = False
                    break
        if ok:
            kept.append(int(i))
            is_kept[i] = True
    return kept


def best_of(fn: Callable[[], object], repeat: int) -> tuple[float, object]:
    best, out = math.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}")
    print(f"{'op':<34}{'ours s':>10}{'shapely s':>11}{'speed-up':>10}  check")
    a512, b512 = scene_boxes(512, rng, clusters=40), scene_boxes(512, rng, clusters=40)
    b30 = scene_boxes(30, rng)
    boxes9k = scene_boxes(9000, rng, clusters=120)
    scores9k = torch.rand(9000, generator=torch.Generator().manual_seed(0))
    cases = [
        ("BEV IoU 512x512", lambda: B.iou_bev(a512, b512), lambda: shapely_iou_matrix(a512, b512, False)),
        ("3D IoU 512x30", lambda: B.iou_3d(a512, b30), lambda: shapely_iou_matrix(a512, b30, True)),
        ("NMS 9000 boxes @0.8", lambda: B.nms_bev(boxes9k, scores9k, 0.8), lambda: shapely_nms(boxes9k, scores9k, 0.8)),
    ]
    for name, ours, ref in cases:
        t_ours, r_ours = best_of(ours, args.repeat)
        t_ref, r_ref = best_of(ref, 1)
        if isinstance(r_ours, torch.Tensor) and r_ours.ndim == 2:
            check = f"max |diff| {np.abs(r_ours.double().numpy() - r_ref).max():.1e}"
        else:
            check = "same kept set" if r_ours.tolist() == r_ref else "DIFFERENT kept set"
        print(f"{name:<34}{t_ours:>10.4f}{t_ref:>11.3f}{t_ref / t_ours:>9.0f}x  {check}")


if __name__ == "__main__":
    main()
