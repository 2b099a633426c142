"""The labelled objects of a street scene: class size statistics, and where vehicles, cyclists and pedestrians go.

Sizes follow KITTI training-set statistics (:data:`SIZE_STATS`, drawn by :func:`sample_size`). :func:`place_objects`
puts, in this order: parked vehicles along the parking lanes, a group of pedestrians crossing the street (sometimes),
moving traffic lane by lane in both directions, cyclists near the kerb, cross traffic on the cross street, and
pedestrians on the sidewalks, alone or in small groups and mostly walking along the street. Each placement is a
footprint tested against the :class:`~detector.data.sim.footprints.Occupancy` with ``SceneConfig.margin_m`` and
dropped if it touches anything already there, so objects never intersect each other, the static clutter or the ego
vehicle; each stands on the ground (raised by the curb height on a sidewalk). Template variant and the reflectance of
the paint or clothing are drawn per object.
"""

from __future__ import annotations

import math

import numpy as np

from detector.data.sim.footprints import Occupancy, wrap_angle
from detector.data.sim.ground import Ground
from detector.data.sim.layout import StreetLayout, overlaps_cut
from detector.data.sim.scene import SceneConfig, SceneObject
from detector.data.sim.templates import template_count

__all__ = ["CLASSES", "SIZE_STATS", "place_objects", "sample_size"]

CLASSES = ("Car", "Van", "Truck", "Pedestrian", "Cyclist")
"""Object classes (KITTI names)."""

SIZE_STATS: dict[str, tuple[tuple[float, float], tuple[float, float], tuple[float, float]]] = {
    # class: ((mean, std) of length dx, width dy, height dz), metres; KITTI training-set statistics.
    "Car": ((3.89, 0.43), (1.63, 0.10), (1.53, 0.14)),
    "Van": ((5.08, 0.61), (1.90, 0.14), (2.21, 0.32)),
    "Truck": ((10.11, 2.85), (2.59, 0.24), (3.25, 0.45)),
    "Pedestrian": ((0.84, 0.23), (0.66, 0.14), (1.76, 0.11)),
    "Cyclist": ((1.76, 0.18), (0.60, 0.12), (1.74, 0.09)),
}
"""KITTI-like (mean, std) of (length, width, height) per class; samples are clipped to +-2.5 std."""

_SIZE_MIN = {
    "Car": (3.0, 1.35, 1.25),
    "Van": (3.9, 1.6, 1.7),
    "Truck": (5.5, 2.1, 2.3),
    "Pedestrian": (0.35, 0.35, 1.4),
    "Cyclist": (1.3, 0.4, 1.5),
}


def sample_size(cls: str, rng: np.random.Generator) -> tuple[float, float, float]:
    """Draw (dx, dy, dz) for a class from :data:`SIZE_STATS` (normal, clipped to +-2.5 std and to a sane minimum)."""
    out = []
    for (mean, std), lo in zip(SIZE_STATS[cls], _SIZE_MIN[cls], strict=True):
        v = mean + std * float(np.clip(rng.standard_normal(), -2.5, 2.5))
        out.append(max(v, lo))
    return out[0], out[1], out[2]


def _paint(cls: str, rng: np.random.Generator) -> float:
    if cls in ("Pedestrian", "Cyclist"):
        return float(rng.uniform(0.08, 0.45))
    # Car paints: a few dark, most mid grey/colour, some white.
    u = rng.random()
    if u < 0.2:
        return float(rng.uniform(0.04, 0.12))
    if u < 0.8:
        return float(rng.uniform(0.15, 0.45))
    return float(rng.uniform(0.5, 0.75))


def _vehicle_class(rng: np.random.Generator, p_van: float, p_truck: float) -> str:
    u = rng.random()
    return "Truck" if u < p_truck else ("Van" if u < p_truck + p_van else "Car")


def _try_place(
    objs: list[SceneObject],
    occ: Occupancy,
    ground: Ground,
    cls: str,
    x: float,
    y: float,
    heading: float,
    size: tuple[float, float, float],
    raise_m: float,
    rng: np.random.Generator,
    margin: float,
    role: str,
) -> bool:
    dx, dy, dz = size
    if not occ.free(x, y, dx, dy, heading, margin):
        return False
    zg = ground.at(x, y) + raise_m
    box = np.array([x, y, zg + dz / 2, dx, dy, dz, heading], dtype=np.float64)
    objs.append(SceneObject(cls, box, int(rng.integers(template_count(cls))), _paint(cls, rng), role))
    occ.add(x, y, dx, dy, heading)
    return True


def place_objects(
    cfg: SceneConfig, lay: StreetLayout, ground: Ground, occ: Occupancy, rng: np.random.Generator
) -> list[SceneObject]:
    """Place the labelled objects on the laid-out street (module docstring), recording their footprints in ``occ``."""
    objs: list[SceneObject] = []
    m = cfg.margin_m
    xb, xf = -cfg.object_x_back_m, cfg.object_x_front_m
    # Parked vehicles: rows along each parking lane, facing the direction of the adjacent lane.
    for y_park, heading0 in ((lay.park_lo, 0.0), (lay.park_hi, math.pi if lay.lane_dirs[-1] < 0 else 0.0)):
        if y_park is None:
            continue
        occupancy = float(rng.uniform(*cfg.parking_occupancy))
        x = xb + float(rng.uniform(0, 6))
        while x < xf:
            if rng.random() > occupancy:
                x += float(rng.uniform(4, 12))
                continue
            cls = _vehicle_class(rng, 0.11, 0.04)
            size = sample_size(cls, rng)
            cx = x + size[0] / 2
            if cx + size[0] / 2 > xf:
                break
            if overlaps_cut(cx - size[0] / 2, cx + size[0] / 2, lay.cross, 1.5):
                x = max(x + 0.1, lay.cross[1] + 1.6) if lay.cross is not None else x + size[0]
                continue
            _try_place(
                objs,
                occ,
                ground,
                cls,
                cx,
                y_park + float(rng.normal(0, 0.12)),
                wrap_angle(heading0 + float(rng.normal(0, 0.03))),
                size,
                0.0,
                rng,
                m,
                "parked",
            )
            x = cx + size[0] / 2 + float(rng.uniform(0.6, 2.5))
    # Pedestrians crossing the street (before traffic, which then keeps clear of them).
    if rng.random() < cfg.crossing_prob:
        xc = float(rng.uniform(8, min(70.0, xf)))
        for _ in range(int(rng.integers(1, 5))):
            size = sample_size("Pedestrian", rng)
            yc = float(rng.uniform(lay.road_lo + 0.5, lay.road_hi - 0.5))
            h = (math.pi / 2 if rng.random() < 0.5 else -math.pi / 2) + float(rng.normal(0, 0.15))
            _try_place(
                objs,
                occ,
                ground,
                "Pedestrian",
                xc + float(rng.normal(0, 1.2)),
                yc,
                wrap_angle(h),
                size,
                0.0,
                rng,
                m,
                "crossing",
            )
    # Moving traffic, lane by lane.
    for yl, d in zip(lay.lane_centres, lay.lane_dirs, strict=True):
        if rng.random() > cfg.traffic_lane_prob:
            continue
        x = xb + float(rng.uniform(0, 15))
        while x < xf:
            cls = _vehicle_class(rng, 0.1, 0.07)
            size = sample_size(cls, rng)
            cx = x + size[0] / 2
            if cx + size[0] / 2 > xf:
                break
            heading = 0.0 if d > 0 else math.pi
            _try_place(
                objs,
                occ,
                ground,
                cls,
                cx,
                yl + float(rng.normal(0, 0.2)),
                wrap_angle(heading + float(rng.normal(0, 0.025))),
                size,
                0.0,
                rng,
                m,
                "traffic",
            )
            x = cx + size[0] / 2 + float(rng.uniform(*cfg.traffic_gap_m))
    # Cyclists near the right edge of the outer lanes (or the road edge), riding with the lane.
    for _ in range(int(rng.integers(cfg.cyclists[0], cfg.cyclists[1] + 1))):
        for _try in range(10):
            size = sample_size("Cyclist", rng)
            right_side = rng.random() < 0.6
            if right_side:
                y = lay.lane_centres[0] - lay.lane_w / 2 + 0.7
                h = 0.0
            else:
                y = lay.lane_centres[-1] + (lay.lane_w / 2 - 0.7) * lay.lane_dirs[-1] * -1
                h = 0.0 if lay.lane_dirs[-1] > 0 else math.pi
            x = float(rng.uniform(xb, xf))
            if _try_place(
                objs,
                occ,
                ground,
                "Cyclist",
                x,
                y + float(rng.normal(0, 0.15)),
                wrap_angle(h + float(rng.normal(0, 0.06))),
                size,
                0.0,
                rng,
                m,
                "cyclist",
            ):
                break
    # Cross traffic on the cross street: one lane each way, from the main road outwards.
    if lay.cross is not None:
        xc, wc = (lay.cross[0] + lay.cross[1]) / 2, lay.cross[1] - lay.cross[0]
        for x_lane, heading in ((xc + wc / 4, math.pi / 2), (xc - wc / 4, -math.pi / 2)):
            for y0, step in ((lay.road_hi + 1.0, 1.0), (lay.road_lo - 1.0, -1.0)):
                if rng.random() > cfg.traffic_lane_prob:
                    continue
                y = y0 + step * float(rng.uniform(0, 10))
                while abs(y) < 55.0:
                    cls = _vehicle_class(rng, 0.1, 0.06)
                    size = sample_size(cls, rng)
                    cy = y + step * size[0] / 2
                    _try_place(
                        objs,
                        occ,
                        ground,
                        cls,
                        x_lane + float(rng.normal(0, 0.15)),
                        cy,
                        wrap_angle(heading + float(rng.normal(0, 0.025))),
                        size,
                        0.0,
                        rng,
                        m,
                        "traffic",
                    )
                    y = cy + step * (size[0] / 2 + float(rng.uniform(*cfg.traffic_gap_m)))
    # Pedestrians on the sidewalks: singles and small groups, mostly walking along the street.
    for (y_in, y_out), raise_m in ((lay.walk_lo, lay.curb_h[0]), (lay.walk_hi, lay.curb_h[1])):
        ya, yb = sorted((y_in, y_out))
        per100 = float(rng.uniform(*cfg.pedestrians_per_100m))
        n = int(rng.poisson(per100 * (xf - xb) / 100))
        for _ in range(n):
            x0 = float(rng.uniform(xb, xf))
            group = 1 if rng.random() < 0.7 else int(rng.integers(2, 4))
            h0 = (0.0 if rng.random() < 0.5 else math.pi) if rng.random() < 0.75 else float(rng.uniform(-3.1, 3.1))
            for g in range(group):
                size = sample_size("Pedestrian", rng)
                for _try in range(4):
                    x = x0 + g * float(rng.uniform(0.7, 1.2)) + float(rng.normal(0, 0.2))
                    if overlaps_cut(x, x, lay.cross, 0.6):
                        continue
                    y = float(rng.uniform(ya + 0.45, yb - 0.45)) if yb - ya > 1.0 else (ya + yb) / 2
                    if _try_place(
                        objs,
                        occ,
                        ground,
                        "Pedestrian",
                        x,
                        y,
                        wrap_angle(h0 + float(rng.normal(0, 0.25))),
                        size,
                        raise_m,
                        rng,
                        m,
                        "sidewalk",
                    ):
                        break
    return objs
