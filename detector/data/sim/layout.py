"""The street's layout in street coordinates, and the bend that carries street coordinates into the LiDAR frame.

Street coordinates are ``s`` along the street (the LiDAR's +x before bending) and ``t`` to its left, with the ego
lane centred on ``t = 0`` and the sensor at the origin. :func:`draw_layout` draws the cross-section of the street
(:class:`StreetLayout`): the lanes (count, width, direction of travel), the lane markings (dashed between lanes of one
direction, a doubled solid line between opposite directions, solid edge lines), optional parking lanes, the curb
heights, the sidewalk widths and what lines each side (buildings, a wall or open terrain). :func:`draw_cross_street`
draws the x range of an intersecting street, if any; :func:`overlaps_cut` keeps things off it.

:func:`bend` lays a straight street onto a circular arc through the origin, tangent to +x (the street's curve), and
:func:`unbend` maps LiDAR points back to street coordinates (for the road markings of the return model).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from detector.data.sim.scene import LaneMarking, SceneConfig

__all__ = ["StreetLayout", "bend", "draw_cross_street", "draw_layout", "overlaps_cut", "unbend"]


@dataclass
class StreetLayout:
    """The cross-section of a street (``y`` here is the street coordinate ``t``), drawn by :func:`draw_layout`."""

    lane_w: float
    lane_centres: list[float]  # y of each driving lane
    lane_dirs: list[int]  # +1 along +x, -1 against
    road_lo: float  # carriageway edges (parking lanes included)
    road_hi: float
    park_lo: float | None  # y centre of the right/left parking lane, if any
    park_hi: float | None
    curb_h: tuple[float, float]
    walk_lo: tuple[float, float]  # sidewalk (y_inner, y_outer) on the right (y_outer < y_inner)
    walk_hi: tuple[float, float]
    side_kind: tuple[str, str]  # right, left: "buildings", "wall", "open"
    markings: list[LaneMarking]
    cross: tuple[float, float] | None = None  # x range of the cross street, if any


def draw_layout(cfg: SceneConfig, rng: np.random.Generator) -> StreetLayout:
    """Draw the lanes, markings, parking lanes, curbs, sidewalks and side kinds (module docstring); no cross street."""
    lw = float(rng.uniform(*cfg.lane_width_m))
    n_left = int(rng.choice([0, 1, 1, 1, 2, 2]))  # lanes left of the ego lane
    n_right = int(rng.choice([0, 0, 0, 1]))
    n_same_left = int(rng.integers(0, n_left + 1)) if n_left else 0
    n_same_left = min(n_same_left, 1)
    centres, dirs = [], []
    for k in range(-n_right, n_left + 1):
        centres.append(k * lw)
        dirs.append(1 if k <= n_same_left else -1)
    lo = -n_right * lw - lw / 2
    hi = n_left * lw + lw / 2
    markings = []
    for k in range(-n_right, n_left):
        y = k * lw + lw / 2
        same = dirs[k + n_right] == dirs[k + n_right + 1]
        if same:
            markings.append(LaneMarking(y, 0.075, 9.0, 3.0, float(rng.uniform(0, 9))))
        else:
            markings.append(LaneMarking(y - 0.12, 0.06))
            markings.append(LaneMarking(y + 0.12, 0.06))
    markings.append(LaneMarking(lo + 0.15, 0.075))
    markings.append(LaneMarking(hi - 0.15, 0.075))
    park_lo = park_hi = None
    pw = float(rng.uniform(2.1, 2.5))
    if rng.random() < cfg.parking_prob:
        park_lo = lo - pw / 2
        lo -= pw
    if rng.random() < cfg.parking_prob:
        park_hi = hi + pw / 2
        hi += pw
    curb = (float(rng.uniform(0.1, 0.17)), float(rng.uniform(0.1, 0.17)))
    wl, wr = float(rng.uniform(1.8, 5.0)), float(rng.uniform(1.8, 5.0))
    kinds = []
    for _ in range(2):
        u = rng.random()
        kinds.append("buildings" if u < cfg.building_prob else ("wall" if u < cfg.building_prob + 0.2 else "open"))
    return StreetLayout(
        lw, centres, dirs, lo, hi, park_lo, park_hi, curb, (lo, lo - wr), (hi, hi + wl), (kinds[0], kinds[1]), markings
    )


def draw_cross_street(cfg: SceneConfig, rng: np.random.Generator) -> tuple[float, float] | None:
    """With probability ``cfg.cross_street_prob``, the x range of a cross street 7-12 m wide, centred 15-80 m ahead."""
    if rng.random() < cfg.cross_street_prob:
        xc = float(rng.uniform(15.0, max(16.0, min(80.0, cfg.x_front_m - 20.0))))
        wc = float(rng.uniform(7.0, 12.0))
        return (xc - wc / 2, xc + wc / 2)
    return None


def overlaps_cut(a: float, b: float, cut: tuple[float, float] | None, margin: float = 0.5) -> bool:
    """Whether the x range [a, b] (grown by ``margin``) overlaps the cross street's x range ``cut``."""
    return cut is not None and b + margin > cut[0] and a - margin < cut[1]


def bend(s: np.ndarray, t: np.ndarray, kappa: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Street coordinates (s along the street, t to its left) -> LiDAR (x, y) and the street's direction there.

    The street follows a circular arc of signed curvature ``kappa`` through the origin, tangent to +x (a straight
    street for ``kappa = 0``). Returns ``(x, y, theta)`` with ``theta`` the street's heading at ``s``.
    """
    s = np.asarray(s, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if kappa == 0.0:
        return s.copy(), t.copy(), np.zeros_like(s)
    th = kappa * s
    sn, cs = np.sin(th), np.cos(th)
    return sn / kappa - t * sn, (1.0 - cs) / kappa + t * cs, th


def unbend(x: np.ndarray, y: np.ndarray, kappa: float) -> tuple[np.ndarray, np.ndarray]:
    """The inverse of :func:`bend`: LiDAR (x, y) -> street (s, t), valid for |t| < 1 / |kappa|."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if kappa == 0.0:
        return x.copy(), y.copy()
    a, b = kappa * x, 1.0 - kappa * y
    return np.arctan2(a, b) / kappa, (1.0 - np.hypot(a, b)) / kappa
