"""Simulated HDL-64E scans next to the real KITTI scans: where the simulator differs from real LiDAR (issue #19).

``python benchmarks/sim_vs_real.py [--real PATH ...] [--presets kitti kitti_measured] [--frames 20] [--seed 0]
[--cars 500] [--out PNG]``

Compares per-scan statistics of ``--frames`` simulated frames of each preset (mean and standard deviation; default
``kitti``, the nominal HDL-64E the demo models were trained on, and ``kitti_measured``, the HDL-64E fitted to the real
scans, :func:`detector.data.sim.sensor.hdl64e_kitti`) with the real KITTI scans (default: every ``.bin`` in
``../shared/data/kitti/training/velodyne``; skipped, visibly, when there are none; ``--real`` takes files and folders):
points per scan (target: within +-25 % of the real mean), points within +-45 deg in front, lasers, ground height,
elevation range, intensity, fraction of points beyond 50 m and the farthest point (:func:`scan_stats`), then the gaps
the issue names (:func:`gap_stats`): the sensor's height and tilt over the fitted ground, ground roughness, roadside
clutter in the camera's view by height and range and how far its points lie off the plane of their neighbours
(vegetation gives a volume of points, hard surfaces a sheet), intensity and its share of zeros by range on the ground
and off it, single-firing dropouts, missing azimuth bins and the hood's shadow ahead. The last column says which preset
is closer to the real mean. It then fits the exponent of the mean number of points in a Car's box against its distance
on ``--cars`` labelled cars of street frames of the first preset (expected between -2.5 and -1.5, 1/r^2 being -2) and
saves a figure (BEV of a real and a simulated scan, intensity by range, elevation and range histograms, points per car
against distance) to ``--out``.

The figure shows a real scan, so it inherits the KITTI licence (CC BY-NC-SA 3.0): it is written outside ``assets/``.
"""

from __future__ import annotations

import argparse
import itertools
import math
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from detector.boxes import points_in_boxes
from detector.data.io import read_calib, read_label, read_points
from detector.data.kitti import labels_to_lidar
from detector.data.sim.dataset import PRESETS, dataset_preset, simulate_frame

REPO = Path(__file__).resolve().parents[1]
REAL_DIR = REPO.parent / "shared" / "data" / "kitti" / "training" / "velodyne"


def laser_ids(points: np.ndarray) -> np.ndarray:
    """(N,) laser of each point of a scan in its sensor's point order, told apart by the azimuth wrap-arounds.

    Our simulator writes each laser from -180 deg up to +180 deg; KITTI's files start each laser near 0 deg, go up
    through +-180 deg and back to 0, so there a laser's points after the wrap still belong to it.
    """
    az = np.degrees(np.arctan2(points[:, 1], points[:, 0]))
    wraps = np.concatenate([[0], np.cumsum(np.diff(az) < -180)])
    if points.shape[0] and abs(az[0]) < 90:  # KITTI order
        wraps = wraps - (az < 0)
    return wraps - wraps.min()


def ground_mode(z: np.ndarray) -> float:
    """The most common height among ``z`` in 2 cm bins from -3 m to 0 m (the ground, seen from the sensor)."""
    hist, edges = np.histogram(z, bins=np.arange(-3.0, 0.0, 0.02))
    return float(edges[np.argmax(hist)] + 0.01)


def scan_stats(points: np.ndarray) -> dict[str, float]:
    """Statistics of one (N, 4) scan in KITTI point order."""
    x, y, z, inten = (points[:, i].astype(np.float64) for i in range(4))
    r = np.hypot(x, y)
    az = np.degrees(np.arctan2(y, x))
    el = np.degrees(np.arctan2(z, r))
    return {
        "points": float(points.shape[0]),
        "points_front_45deg": float(np.sum((np.abs(az) <= 45) & (x > 0))),
        "lasers": float(len(np.unique(laser_ids(points)))),
        "ground_z_m": ground_mode(z[(r > 4) & (r < 20)]),
        "elevation_min_deg": float(el.min()),
        "elevation_max_deg": float(el.max()),
        "intensity_mean": float(inten.mean()),
        "fraction_beyond_50m": float(np.mean(r > 50)),
        "max_range_m": float(r.max()),
    }


FOV_HALF_DEG = 40.0
"""Half-angle of the front camera's view used for the in-image statistics (KITTI's P2 sees about +-41 deg)."""
HEIGHT_BANDS = ((0.3, 1.0), (1.0, 2.0), (2.0, 4.0), (4.0, math.inf))
"""Bands of height above the fitted ground plane for the non-ground point counts, metres."""
RANGE_BANDS = ((0.0, 20.0), (20.0, 40.0), (40.0, 70.0))
"""Horizontal range bands of the clutter counts, metres."""
INTENSITY_BANDS = ((0.0, 10.0), (10.0, 20.0), (20.0, 30.0), (30.0, 40.0), (40.0, 50.0), (50.0, 70.0))
"""Horizontal range bands of the intensity statistics, metres."""


def fit_ground(points: np.ndarray, r_min: float = 4.0, r_max: float = 25.0) -> np.ndarray:
    """Robust plane ``z = a x + b y + c`` through the ground at ``r_min``..``r_max`` m: ``(a, b, c)``.

    Starts from the mode of z there (as :func:`scan_stats`) and refits three times by least squares on the points
    within 0.25, 0.15 and 0.10 m of the current plane.
    """
    x, y, z = (points[:, i].astype(np.float64) for i in range(3))
    r = np.hypot(x, y)
    near = (r > r_min) & (r < r_max)
    plane = np.array([0.0, 0.0, ground_mode(z[near])])
    a = np.stack([x, y, np.ones_like(x)], axis=1)
    for tol in (0.25, 0.15, 0.10):
        m = near & (np.abs(a @ plane - z) < tol)
        if m.sum() < 10:
            break
        plane = np.linalg.lstsq(a[m], z[m], rcond=None)[0]
    return plane


def gap_stats(points: np.ndarray, boxes: np.ndarray | None = None) -> dict[str, float]:
    """Where simulated and real scans differ (issue #19's sim-to-real list), for one (N, 4) scan in its point order.

    With the ground plane of :func:`fit_ground`, "in view" meaning x > 0 and azimuth within +-40 deg:

    * ``sensor_height_m``, ``sensor_pitch_deg``, ``sensor_roll_deg``: the plane's depth below the sensor and its
      tilt (positive pitch: the ground rises ahead);
    * ``ground_roughness_cm``: 1.4826 x the median absolute residual of the points within 0.3 m of the plane at
      5-25 m in view (range noise and uneven ground);
    * ``clutter_h{lo}-{hi}_r{lo}-{hi}``: points in view per band of height above the plane and of range, outside the
      labelled ``boxes`` (LiDAR frame, grown by 0.3 m; all points when None): the roadside clutter the detector must
      tell from objects;
    * ``intensity_{ground,off}_r{lo}-{hi}`` and ``zero_share_{ground,off}_r{lo}-{hi}``: mean intensity and share of
      exact zeros by range, on the ground (within 0.15 m of the plane) and off it (0.3 m or more above);
    * ``clutter_surface_cm_r8-25`` and ``clutter_surface_p75_cm_r8-25``: median and 75th percentile of how far the
      unlabelled points 0.3 m or more above the plane at 8-25 m in view lie off the plane through their 8 nearest
      neighbours (:func:`surface_offsets`): 1-2 cm on hard surfaces (range noise), more where a beam enters
      vegetation (bushes and crowns give a volume of points, a meshed shell does not);
    * ``single_dropout_share``: share of consecutive firings of a laser within 25 m in view with exactly one firing
      missing between them (isolated dropouts);
    * ``empty_bin_share``: share of 0.5 deg azimuth bins in view with no point, on the lasers whose points in view lie
      mostly within 25 m (the lower block, which sees the ground all around);
    * ``hood_shadow_deg``: mean half-width of the empty sector straight ahead on the five lowest lasers (the ego
      vehicle's hood).
    """
    x, y, z, inten = (points[:, i].astype(np.float64) for i in range(4))
    r = np.hypot(x, y)
    az = np.degrees(np.arctan2(y, x))
    a, b, c = fit_ground(points)
    h = z - (a * x + b * y + c)
    fov = (x > 0) & (np.abs(az) <= FOV_HALF_DEG)
    out = {
        "sensor_height_m": float(-c),
        "sensor_pitch_deg": float(np.degrees(np.arctan(a))),
        "sensor_roll_deg": float(np.degrees(np.arctan(b))),
    }
    band = fov & (r > 5) & (r < 25) & (np.abs(h) < 0.3)
    out["ground_roughness_cm"] = float(100 * 1.4826 * np.median(np.abs(h[band] - np.median(h[band]))))
    unlabelled = np.ones(len(points), bool)
    if boxes is not None and len(boxes):
        grown = torch.as_tensor(np.asarray(boxes, np.float32)[:, :7].copy())
        grown[:, 3:6] += 0.6
        unlabelled = points_in_boxes(torch.as_tensor(points[:, :3].copy()), grown).numpy() < 0
    for lo, hi in HEIGHT_BANDS:
        for rlo, rhi in RANGE_BANDS:
            m = fov & unlabelled & (h >= lo) & (h < hi) & (r >= rlo) & (r < rhi)
            out[f"clutter_h{lo:g}-{hi:g}_r{rlo:g}-{rhi:g}"] = float(m.sum())
    near = fov & (r > 6) & (r < 27)  # the neighbourhoods of the points at 8-25 m
    off = surface_offsets(points[near, :3])
    m = (unlabelled & (h >= 0.3) & (r >= 8) & (r < 25))[near]
    ok = m.sum() >= 20
    out["clutter_surface_cm_r8-25"] = float(100 * np.median(off[m])) if ok else math.nan
    out["clutter_surface_p75_cm_r8-25"] = float(100 * np.percentile(off[m], 75)) if ok else math.nan
    for kind, sel in (("ground", np.abs(h) < 0.15), ("off", h >= 0.3)):
        for rlo, rhi in INTENSITY_BANDS:
            m = fov & sel & (r >= rlo) & (r < rhi)
            ok = m.sum() >= 20
            out[f"intensity_{kind}_r{rlo:g}-{rhi:g}"] = float(inten[m].mean()) if ok else math.nan
            out[f"zero_share_{kind}_r{rlo:g}-{rhi:g}"] = float(np.mean(inten[m] == 0)) if ok else math.nan
    laser = laser_ids(points)
    order = np.lexsort((az, laser))  # by laser, then by azimuth
    lz, azs, rs, fs = laser[order], az[order], r[order], fov[order]
    step = float(np.median(np.diff(azs)[(np.diff(lz) == 0) & (np.diff(azs) > 0)]))
    d = np.diff(azs)
    pair = (np.diff(lz) == 0) & fs[1:] & fs[:-1] & (rs[1:] < 25) & (rs[:-1] < 25)
    out["single_dropout_share"] = float(np.mean((d[pair] > 1.5 * step) & (d[pair] < 2.5 * step)))
    gaps, bins = 0, 0
    n_bins = round(2 * FOV_HALF_DEG / 0.5)
    for k in np.unique(laser):
        m = fov & (laser == k)
        if m.sum() < 20 or np.median(r[m]) > 25:
            continue
        occupied = np.unique(np.floor((az[m] + FOV_HALF_DEG) / 0.5).astype(int))
        gaps += n_bins - np.sum((occupied >= 0) & (occupied < n_bins))
        bins += n_bins
    out["empty_bin_share"] = float(gaps / bins) if bins else math.nan
    shadows = []
    for k in range(int(laser.max()) - 4, int(laser.max()) + 1):
        m = (laser == k) & (x > 0) & (np.abs(az) < 60)
        lo, hi = az[m & (az < 0)], az[m & (az >= 0)]
        shadows.append(((hi.min() if hi.size else 60.0) - (lo.max() if lo.size else -60.0)) / 2)
    out["hood_shadow_deg"] = float(np.mean(shadows))
    return out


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


def real_scans(paths: Sequence[Path]) -> list[Path]:
    """The ``.bin`` files named by ``paths`` (files, or folders searched for ``*.bin``), sorted per folder.

    Raises:
        FileNotFoundError: a path that does not exist, or a folder without ``.bin`` files.
    """
    out: list[Path] = []
    for p in paths:
        if p.is_dir():
            found = sorted(p.glob("*.bin"))
            if not found:
                raise FileNotFoundError(f"{p}: no .bin scans in this folder")
            out += found
        elif p.is_file():
            out.append(p)
        else:
            raise FileNotFoundError(f"{p}: no such file or folder")
    return out


def real_boxes(scan: Path) -> np.ndarray | None:
    """(M, 7) LiDAR boxes of a real scan's labels (``../label_2``, ``../calib`` beside its ``velodyne`` folder), or
    None when it has none."""
    label, calib = (scan.parent.parent / d / f"{scan.stem}.txt" for d in ("label_2", "calib"))
    if not (label.is_file() and calib.is_file()):
        return None
    return labels_to_lidar(read_label(label), read_calib(calib), where=str(label)).boxes


def surface_offsets(xyz: np.ndarray, k: int = 8) -> np.ndarray:
    """(N,) distance of each point from the least-squares plane through it and its ``k`` nearest neighbours (the
    plane's RMS residual: the smallest singular value of the centred neighbourhood over sqrt(k + 1))."""
    p = torch.as_tensor(np.asarray(xyz, np.float32))
    if len(p) <= k:
        return np.full(len(p), np.nan)
    out = []
    for s in range(0, len(p), 2048):  # bounded (2048, N) distance blocks
        nn = torch.cdist(p[s : s + 2048], p).topk(k + 1, largest=False).indices
        q = p[nn] - p[nn].mean(dim=1, keepdim=True)
        out.append(torch.linalg.svdvals(q)[:, -1] / (k + 1) ** 0.5)
    return torch.cat(out).numpy()


def compare(real: dict[str, list[float]], sims: dict[str, dict[str, list[float]]]) -> list[str]:
    """Markdown rows: statistic, real mean and range, each preset's mean and std, and the preset closest to real."""
    names = list(sims)
    head = "| statistic | real mean | real min-max | " + " | ".join(f"{n} mean | {n} std" for n in names)
    rows = [head + " | closer |", "|---|" + "---:|" * (2 + 2 * len(names)) + "---|"]
    for key in next(iter(sims.values())):
        rv = np.array(real.get(key, []), float)
        rm = float(np.nanmean(rv)) if rv.size and np.isfinite(rv).any() else math.nan
        cells = [key, f"{rm:.4g}", f"{np.nanmin(rv):.4g}-{np.nanmax(rv):.4g}" if np.isfinite(rm) else "-"]
        dist = {}
        for n in names:
            v = np.array(sims[n][key], float)
            mean = float(np.nanmean(v)) if np.isfinite(v).any() else math.nan
            cells += [f"{mean:.4g}", f"{np.nanstd(v):.3g}" if np.isfinite(v).any() else "-"]
            dist[n] = abs(mean - rm)
        ok = {n: d for n, d in dist.items() if np.isfinite(d)}
        cells.append(min(ok, key=ok.get) if len(ok) > 1 and len(set(ok.values())) > 1 else "-")
        rows.append("| " + " | ".join(cells) + " |")
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    """Print the comparison and save the figure; returns the exit status (2 on bad arguments)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--real", type=Path, nargs="+", default=None, help=f"real scans or folders (default {REAL_DIR})")
    p.add_argument("--presets", nargs="+", default=["kitti", "kitti_measured"], help=f"of: {', '.join(PRESETS)}")
    p.add_argument("--frames", type=int, default=20, help="simulated frames per preset for the scan statistics")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cars", type=int, default=500, help="labelled cars for the density-exponent fit (0: skip)")
    p.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "sim_vs_real.png")
    args = p.parse_args(None if argv is None else list(argv))
    if args.frames < 1 or args.cars < 0:
        print("sim_vs_real: error: --frames must be >= 1 and --cars >= 0", file=sys.stderr)
        return 2
    unknown = [n for n in args.presets if n not in PRESETS]
    if unknown:
        print(f"sim_vs_real: error: unknown preset {unknown[0]!r} (known: {', '.join(PRESETS)})", file=sys.stderr)
        return 2
    try:
        paths = real_scans(args.real) if args.real else (real_scans([REAL_DIR]) if REAL_DIR.is_dir() else [])
        reals = [read_points(f, layout="kitti").points for f in paths]
        for f in paths:
            real_boxes(f)  # a broken label or calibration file fails here, before the simulation
    except (OSError, ValueError) as e:
        print(f"sim_vs_real: error: {e}", file=sys.stderr)
        return 2
    if not reals:
        print(f"SKIPPED the real scans: {REAL_DIR} not found; showing simulated statistics only\n")

    def stats(pts: np.ndarray, boxes: np.ndarray | None) -> dict[str, float]:
        return scan_stats(pts) | gap_stats(pts, boxes)

    real_st: dict[str, list[float]] = {}
    for pts, path in zip(reals, paths, strict=True):
        for k, v in stats(pts, real_boxes(path)).items():
            real_st.setdefault(k, []).append(v)
    frames: dict[str, list] = {}
    sim_st: dict[str, dict[str, list[float]]] = {}
    for name in args.presets:
        cfg = dataset_preset(name)
        frames[name] = [
            simulate_frame(cfg, args.seed, i) for i in tqdm(range(args.frames), desc=f"sim {name}", disable=None)
        ]
        sim_st[name] = {}
        for f in frames[name]:
            for k, v in stats(f.points, f.boxes_lidar).items():
                sim_st[name].setdefault(k, []).append(v)

    print(f"## Simulated ({', '.join(args.presets)}; {args.frames} frames each, seed {args.seed}) vs real KITTI scans")
    print(f"\nreal: {', '.join(f.name for f in paths) or 'none'}\n")
    print("\n".join(compare(real_st, sim_st)))
    if reals:
        print()
        for name in args.presets:
            ratio = np.mean(sim_st[name]["points"]) / np.mean(real_st["points"])
            verdict = "PASS" if abs(ratio - 1) <= 0.25 else "FAIL"
            print(f"points per scan, {name}: sim/real = {ratio:.3f} -> {verdict} (target within +-25 %)")

    dist, pts_in_box = [], []
    if args.cars:
        cfg = dataset_preset(args.presets[0])
        i = 0
        bar = tqdm(total=args.cars, desc="cars", disable=None)
        while len(dist) < args.cars:
            for o in simulate_frame(cfg, args.seed + 1, i).info["objects"]:
                if o["type"] == "Car":
                    dist.append(o["distance_m"])
                    pts_in_box.append(o["num_points_in_box"])
                    bar.update(1)
            i += 1
        bar.close()
        k, _, _ = density_exponent(np.array(dist), np.array(pts_in_box, float))
        print(
            f"points-per-Car exponent ({args.presets[0]}): {k:.2f} on {len(dist)} labelled cars of {i} street frames "
            f"(1/r^2 = -2; expected -2.5 .. -1.5)"
        )

    _figure(args.out, reals, frames, (dist, pts_in_box) if args.cars else None)
    print(f"\nfigure: {args.out}")
    return 0


def _intensity_profile(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Share of exact-zero intensities in view per 5 m of range (centres, shares) for the figure."""
    x, y = points[:, 0], points[:, 1]
    r = np.hypot(x, y)
    view = (x > 0) & (np.abs(np.degrees(np.arctan2(y, x))) <= FOV_HALF_DEG)
    edges = np.arange(0.0, 75.0, 5.0)
    idx = np.digitize(r[view], edges) - 1
    zero = points[view, 3] == 0
    n = np.bincount(idx, minlength=len(edges))[: len(edges) - 1]
    z = np.bincount(idx, weights=zero, minlength=len(edges))[: len(edges) - 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        return (edges[:-1] + 2.5), np.where(n >= 20, z / np.maximum(n, 1), np.nan)


def _figure(out: Path, reals: list[np.ndarray], frames: dict[str, list], cars: tuple[list, list] | None) -> None:
    import matplotlib  # optional heavy dependency: only the figure needs it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # after the backend is chosen

    fig, ax = plt.subplots(2, 3, figsize=(18, 11))
    last = list(frames)[-1]
    real = reals[0] if reals else None
    panels = ((ax[0, 0], real, "real KITTI scan"), (ax[0, 1], frames[last][0].points, f"simulated ({last})"))
    for a, pts, title in panels:
        if pts is None:
            a.text(0.5, 0.5, "real scan not available", ha="center", transform=a.transAxes)
            a.set_title(title)
            continue
        m = (np.abs(pts[:, 0]) < 60) & (np.abs(pts[:, 1]) < 40)
        sc = a.scatter(pts[m, 0], pts[m, 1], s=0.05, c=pts[m, 3], cmap="viridis", vmin=0, vmax=0.6, rasterized=True)
        a.set_aspect("equal")
        a.set_xlim(-60, 60)
        a.set_ylim(-40, 40)
        a.set_title(f"{title}: {pts.shape[0]:,} points (colour = intensity)")
        a.set_xlabel("x (m)")
        a.set_ylabel("y (m)")
        fig.colorbar(sc, ax=a, shrink=0.7, label="intensity")
    series = [("real", r) for r in reals[:1]] + [(n, f[0].points) for n, f in frames.items()]
    a = ax[0, 2]
    for i, (lab, _) in enumerate(series):
        pts = reals if lab == "real" else [f.points for f in frames[lab][:5]]
        prof = np.nanmean([_intensity_profile(q)[1] for q in pts], axis=0)
        a.plot(_intensity_profile(pts[0])[0], prof, "o-", color=f"C{i}", label=lab)
    a.set_xlabel("range (m)")
    a.set_ylabel("share of points with intensity 0")
    a.set_title("intensity 0 by range, in the camera's view")
    a.legend()
    a = ax[1, 0]
    eb = np.arange(-26, 4, 0.05)
    for lab, pts in series:
        el = np.degrees(np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1])))
        a.hist(el, bins=eb, histtype="step", label=lab)
    a.set_title("elevation of the points (deg): 64 lasers")
    a.set_yscale("log")
    a.legend()
    a = ax[1, 1]
    rb = np.arange(0, 122, 2)
    for lab, pts in series:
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
    a.set_title(f"points per Car against distance (sim, {next(iter(frames))})")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp.png")
    fig.savefig(tmp, dpi=80)
    tmp.replace(out)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
