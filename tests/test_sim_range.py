"""Simulator range realism: range-bucket shares, point density against distance, controlled scenarios."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from detector.data.sim import ObjectSpec, Occluder, range_sweep, simulate_scenario
from detector.data.sim.dataset import SimConfig, dataset_preset, simulate_frame

KITTI = dataset_preset("kitti")
ALL_AROUND = SimConfig(name="kitti-all", sensor=KITTI.sensor, label_fov="all", min_returns=1)


def density_exponent(distance: np.ndarray, points: np.ndarray, lo: float = 5.0, hi: float = 80.0) -> float:
    """Least-squares slope of log(mean points per object) against log(distance) over 5 m bins with >= 5 objects."""
    edges = np.arange(lo, hi + 1e-9, 5.0)
    xs, ys = [], []
    for a, b in itertools.pairwise(edges):
        m = (distance >= a) & (distance < b)
        if m.sum() >= 5 and points[m].mean() > 0:
            xs.append(math.log(math.sqrt(a * b)))
            ys.append(math.log(points[m].mean()))
    assert len(xs) >= 8, "too few populated distance bins"
    return float(np.polyfit(xs, ys, 1)[0])


@pytest.fixture(scope="module")
def kitti_objects() -> list[dict]:
    """Labelled objects of 24 KITTI-preset frames (a few seconds)."""
    out = []
    for i in range(24):
        out += simulate_frame(KITTI, 2024, i).info["objects"]
    return out


def test_every_range_bucket_holds_a_fifth_of_the_labels(kitti_objects: list[dict]) -> None:
    d = np.array([o["distance_m"] for o in kitti_objects])
    share = np.histogram(d, [0, 30, 50, np.inf])[0] / d.size
    assert d.size > 300
    assert share.min() >= 0.2, share
    assert d.min() < 8 and np.quantile(d, 0.95) > 60
    classes = {o["type"] for o in kitti_objects}
    assert classes == {"Car", "Van", "Truck", "Pedestrian", "Cyclist"}


def test_occlusion_levels_all_occur(kitti_objects: list[dict]) -> None:
    levels = np.bincount([o["occluded"] for o in kitti_objects], minlength=4)
    assert (levels > 0).all()
    d = np.array([o["distance_m"] for o in kitti_objects])
    f = np.array([o["occlusion_fraction"] for o in kitti_objects])
    assert f[d > 50].mean() > f[d < 20].mean()  # farther objects are hidden more often


def test_points_per_car_fall_like_inverse_square_controlled() -> None:
    """>= 500 cars, 20 per frame on open ground, random range (5-80 m), azimuth and heading; fit the exponent."""
    rng = np.random.default_rng(7)
    dist, pts = [], []
    for frame in range(26):
        specs, placed = [], []
        while len(specs) < 20:
            d, az = float(rng.uniform(5, 80)), float(rng.uniform(-180, 180))
            xy = np.array([d * math.cos(math.radians(az)), d * math.sin(math.radians(az))])
            if any(np.linalg.norm(xy - q) < 7.0 for q in placed):
                continue
            placed.append(xy)
            specs.append(
                ObjectSpec(
                    "Car",
                    d,
                    az,
                    float(rng.uniform(-180, 180)),
                    variant=int(rng.integers(4)),
                    reflectance=float(rng.uniform(0.1, 0.6)),
                )
            )
        f = simulate_scenario(specs, preset=ALL_AROUND, seed=frame)
        for o in f.info["objects"]:
            dist.append(o["distance_m"])
            pts.append(o["num_points_in_box"])
    assert len(dist) >= 500
    k = density_exponent(np.array(dist), np.array(pts, float))
    print(f"controlled points-per-car exponent {k:.2f} on {len(dist)} cars")
    assert -2.5 <= k <= -1.5


@pytest.mark.slow
def test_points_per_car_fall_like_inverse_square_in_street_scenes() -> None:
    """The same fit on >= 500 labelled cars of ordinary KITTI-preset street frames (occlusion included)."""
    dist, pts = [], []
    i = 0
    while len(dist) < 500:
        for o in simulate_frame(KITTI, 99, i).info["objects"]:
            if o["type"] == "Car":
                dist.append(o["distance_m"])
                pts.append(o["num_points_in_box"])
        i += 1
    k = density_exponent(np.array(dist), np.array(pts, float))
    print(f"street-scene points-per-car exponent {k:.2f} on {len(dist)} cars in {i} frames")
    assert -2.5 <= k <= -1.5


def test_range_sweep_same_car_loses_points_with_distance() -> None:
    frames = range_sweep("Car", distances=range(5, 80, 10), heading_deg=30.0)
    n = [f.info["objects"][0]["num_points_in_box"] if f.info["objects"] else 0 for f in frames]
    d = [f.info["objects"][0]["distance_m"] for f in frames if f.info["objects"]]
    assert len(d) == len(frames) == 8
    assert all(a > b for a, b in itertools.pairwise(n)), n
    dims = {tuple(np.round(f.boxes_lidar[0, 3:6], 2)) for f in frames}
    assert len(dims) == 1  # the same car in every frame
    bev = [math.hypot(*f.boxes_lidar[0, :2]) for f in frames]
    np.testing.assert_allclose(bev, np.arange(5, 80, 10), atol=0.02)


def test_occluder_hides_the_object() -> None:
    car = ObjectSpec("Car", 25.0, 0.0, 90.0)
    free = simulate_scenario([car]).info["objects"][0]
    wall = Occluder(distance_m=12.0, azimuth_deg=0.0, width_m=1.2, height_m=2.5)  # hides the middle of the car
    hidden = simulate_scenario([car], occluders=[wall]).info["objects"][0]
    assert free["occlusion_fraction"] < 0.05 and free["occluded"] == 0
    assert hidden["occlusion_fraction"] > 0.4 and hidden["occluded"] >= 1
    assert hidden["num_points_in_box"] < 0.7 * free["num_points_in_box"]
    assert hidden["own_rays"] == free["own_rays"]  # the occluder does not change the car's own rays


def test_scenario_rejects_overlaps_and_unknown_classes() -> None:
    with pytest.raises(ValueError, match="overlaps"):
        simulate_scenario([ObjectSpec("Car", 20.0), ObjectSpec("Van", 21.0)])
    with pytest.raises(ValueError, match="overlaps"):
        simulate_scenario([ObjectSpec("Car", 1.0)])  # on the ego vehicle
    with pytest.raises(ValueError, match="unknown class"):
        simulate_scenario([ObjectSpec("Tram", 20.0)])
    with pytest.raises(ValueError, match="variants"):
        simulate_scenario([ObjectSpec("Van", 20.0, variant=3)])


def test_scenario_places_what_was_asked() -> None:
    spec = ObjectSpec("Pedestrian", 14.0, 20.0, -45.0, size=(0.7, 0.6, 1.8), variant=3)
    f = simulate_scenario([spec])
    b = f.boxes_lidar[0].astype(np.float64)
    assert math.hypot(b[0], b[1]) == pytest.approx(14.0, abs=0.01)
    assert math.degrees(math.atan2(b[1], b[0])) == pytest.approx(20.0, abs=0.05)
    assert math.degrees(b[6]) == pytest.approx(-45.0, abs=0.6)
    np.testing.assert_allclose(b[3:6], (0.7, 0.6, 1.8), atol=0.006)
    assert b[2] - b[5] / 2 == pytest.approx(-1.73, abs=0.02)
    assert f.info["objects"][0]["type"] == "Pedestrian"
    assert (f.scan.owner == 0).sum() > 100
