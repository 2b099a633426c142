"""Simulated HDL-64E scans next to a real KITTI scan: a statistics table and a figure.

``python benchmarks/sim_vs_real.py [--real PATH] [--frames 20] [--seed 0] [--cars 500] [--out PNG]``

Compares per-scan statistics of ``--frames`` simulated frames (``kitti`` preset; mean and standard deviation) with the
real KITTI scan ``../shared/data/kitti/training/velodyne/000001.bin`` (120,268 points; skipped, visibly, when it is
absent): points per scan (target: within +-25 % of the real one), points within +-45 deg in front, rings (scan lines,
counted from the azimuth wrap-arounds of the point order, which works on both), ground height (mode of z at 4-20 m),
elevation range, intensity mean and histogram, fraction of points beyond 50 m and the farthest point. It then fits the
exponent of the mean number of points in a Car's box against its distance on ``--cars`` labelled cars of street frames
(expected between -2.5 and -1.5, 1/r^2 being -2) and saves a figure (BEV of both scans, intensity, elevation and range
histograms, points per car against distance) to ``--out``.

The figure shows the real scan, so it inherits the KITTI licence (CC BY-NC-SA 3.0): it is written outside ``assets/``.
"""

from __future__ import annotations

import argparse
import itertools
import math
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from detector.data.io import read_points
from detector.data.sim.dataset import dataset_preset, simulate_frame

REPO = Path(__file__).resolve().parents[1]
REAL = REPO.parent / "shared" / "data" / "kitti" / "training" / "velodyne" / "000001.bin"


def scan_stats(points: np.ndarray) -> dict[str, float]:
    """Statistics of one (N, 4) scan in KITTI point order."""
    x, y, z, inten = (points[:, i].astype(np.float64) for i in range(4))
    r = np.hypot(x, y)
    az = np.degrees(np.arctan2(y, x))
    el = np.degrees(np.arctan2(z, r))
    near = (r > 4) & (r < 20)
    hist, edges = np.histogram(z[near], bins=np.arange(-3.0, 0.0, 0.02))
    return {
        "points": float(points.shape[0]),
        "points_front_45deg": float(np.sum((np.abs(az) <= 45) & (x > 0))),
        "rings": float(np.sum(np.diff(az) < -180) + 1),
        "ground_z_m": float(edges[np.argmax(hist)] + 0.01),
        "elevation_min_deg": float(el.min()),
        "elevation_max_deg": float(el.max()),
        "intensity_mean": float(inten.mean()),
        "fraction_beyond_50m": float(np.mean(r > 50)),
        "max_range_m": float(r.max()),
    }


def density_exponent(distance: np.ndarray, points: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Slope of log(mean points per object) against log(distance) over 5 m bins (5-80 m) with >= 5 objects."""
    edges = np.arange(5.0, 80.0 + 1e-9, 5.0)
    xs, ys = [], []
    for a, b in itertools.pairwise(edges):
        m = (distance >= a) & (distance < b)
        if m.sum() >= 5 and points[m].mean() > 0:
            xs.append(math.sqrt(a * b))
            ys.append(points[m].mean())
    k = float(np.polyfit(np.log(xs), np.log(ys), 1)[0])
    return k, np.array(xs), np.array(ys)


def main(argv: Sequence[str] | None = None) -> int:
    """Print the comparison and save the figure; returns the exit status."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--real", type=Path, default=REAL, help="real KITTI .bin scan")
    p.add_argument("--frames", type=int, default=20, help="simulated frames for the scan statistics")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cars", type=int, default=500, help="labelled cars for the density-exponent fit (0: skip)")
    p.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "sim_vs_real.png")
    args = p.parse_args(None if argv is None else list(argv))
    if args.frames < 1 or args.cars < 0:
        print("sim_vs_real: error: --frames must be >= 1 and --cars >= 0", file=sys.stderr)
        return 2

    cfg = dataset_preset("kitti")
    real = None
    if args.real.is_file():
        real = read_points(args.real, layout="kitti").points
    else:
        print(f"SKIPPED the real scan: {args.real} not found; showing simulated statistics only\n")
    sims = [simulate_frame(cfg, args.seed, i) for i in tqdm(range(args.frames), desc="sim frames", disable=None)]
    st = [scan_stats(f.points) for f in sims]
    real_st = scan_stats(real) if real is not None else None

    print(f"## Simulated (kitti preset, {args.frames} frames, seed {args.seed}) vs real KITTI scan\n")
    print("| statistic | real 000001 | sim mean | sim std | sim / real |")
    print("|---|---:|---:|---:|---:|")
    for key in st[0]:
        v = np.array([s[key] for s in st])
        rv = real_st[key] if real_st else float("nan")
        ratio = v.mean() / rv if real_st and rv != 0 else float("nan")
        print(f"| {key} | {rv:.4g} | {v.mean():.4g} | {v.std():.3g} | {ratio:.3f} |")
    known_rings = np.mean([len(np.unique(f.scan.ring)) for f in sims])
    print(f"\nsim rings with returns (from the simulator's own ring ids): {known_rings:.1f} of {cfg.sensor.num_rings}")
    if real_st:
        ratio = np.mean([s["points"] for s in st]) / real_st["points"]
        verdict = "PASS" if abs(ratio - 1) <= 0.25 else "FAIL"
        print(f"points per scan: sim/real = {ratio:.3f} -> {verdict} (target within +-25 %)")

    dist, pts = [], []
    if args.cars:
        i = 0
        bar = tqdm(total=args.cars, desc="cars", disable=None)
        while len(dist) < args.cars:
            for o in simulate_frame(cfg, args.seed + 1, i).info["objects"]:
                if o["type"] == "Car":
                    dist.append(o["distance_m"])
                    pts.append(o["num_points_in_box"])
                    bar.update(1)
            i += 1
        bar.close()
        k, _, _ = density_exponent(np.array(dist), np.array(pts, float))
        print(
            f"points-per-Car exponent: {k:.2f} on {len(dist)} labelled cars of {i} street frames "
            f"(1/r^2 = -2; expected -2.5 .. -1.5)"
        )

    _figure(args.out, real, sims, st, real_st, (dist, pts) if args.cars else None)
    print(f"\nfigure: {args.out}")
    return 0


def _figure(
    out: Path, real: np.ndarray | None, sims: list, st: list[dict], real_st: dict | None, cars: tuple[list, list] | None
) -> None:
    import matplotlib  # optional heavy dependency: only the figure needs it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # after the backend is chosen

    fig, ax = plt.subplots(2, 3, figsize=(18, 11))
    sim = sims[0].points
    for a, pts, title in ((ax[0, 0], real, "real KITTI 000001"), (ax[0, 1], sim, "simulated (kitti preset) 000000")):
        if pts is None:
            a.text(0.5, 0.5, "real scan not available", ha="center", transform=a.transAxes)
            a.set_title(title)
            continue
        m = (np.abs(pts[:, 0]) < 60) & (np.abs(pts[:, 1]) < 40)
        a.scatter(pts[m, 0], pts[m, 1], s=0.05, c=pts[m, 2], cmap="viridis", vmin=-2.2, vmax=1.5, rasterized=True)
        a.set_aspect("equal")
        a.set_xlim(-60, 60)
        a.set_ylim(-40, 40)
        a.set_title(f"{title}: {pts.shape[0]:,} points (colour = z)")
        a.set_xlabel("x (m)")
        a.set_ylabel("y (m)")
    allsim = np.concatenate([f.points for f in sims[:5]])
    bins = np.linspace(0, 1, 41)
    a = ax[0, 2]
    if real is not None:
        a.hist(real[:, 3], bins=bins, density=True, histtype="step", lw=2, label="real")
    a.hist(allsim[:, 3], bins=bins, density=True, histtype="step", lw=2, label="sim (5 frames)")
    a.set_title("intensity")
    a.legend()
    a = ax[1, 0]
    eb = np.arange(-26, 4, 0.05)
    for pts, lab in ((real, "real"), (sims[0].points, "sim")):
        if pts is not None:
            el = np.degrees(np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1])))
            a.hist(el, bins=eb, histtype="step", label=lab)
    a.set_title("elevation of the points (deg): 64 rings")
    a.set_yscale("log")
    a.legend()
    a = ax[1, 1]
    rb = np.arange(0, 122, 2)
    for pts, lab in ((real, "real"), (allsim, "sim (5 frames)")):
        if pts is not None:
            a.hist(np.hypot(pts[:, 0], pts[:, 1]), bins=rb, density=True, histtype="step", lw=2, label=lab)
    a.set_yscale("log")
    a.set_title("horizontal range of the points (m)")
    a.legend()
    a = ax[1, 2]
    if cars is not None and cars[0]:
        d, n = np.array(cars[0]), np.array(cars[1], float)
        a.scatter(d, np.maximum(n, 0.8), s=4, alpha=0.3, label=f"{len(d)} labelled cars")
        k, bx, by = density_exponent(d, n)
        a.plot(bx, by, "o-", color="C1", label=f"mean per 5 m bin, exponent {k:.2f}")
        a.plot(bx, by[0] * (bx / bx[0]) ** -2.0, "k--", lw=1, label="1/r^2")
        a.set_xscale("log")
        a.set_yscale("log")
        a.set_xlabel("distance (m)")
        a.set_ylabel("points in box")
        a.legend()
    a.set_title("points per Car against distance (sim)")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp.png")
    fig.savefig(tmp, dpi=80)
    tmp.replace(out)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
