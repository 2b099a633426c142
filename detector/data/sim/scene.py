"""Procedural street scenes: layout, ground, static clutter and traffic, all drawn from one random generator.

A scene is a street along the LiDAR's x axis, with the ego vehicle in a lane at the origin (so distances from the
sensor grow along the street, the situation of KITTI and Waymo frames, paper §IV-A). It is laid out straight in street
coordinates and then, half of the time, bent onto a gentle left or right curve (radius 150-800 m, :func:`bend`), which
also lets far objects show up beside the near ones instead of behind them; half of the streets have a cross street
15-80 m ahead with cross traffic.

* **ground**: a height field with a gentle slope (up to ``max_slope``), low-frequency undulation and small-scale
  roughness, meshed in strips; road (with lane markings: dashed between lanes of one direction, solid centre and edge
  lines), optional parking lanes, raised sidewalks behind vertical curbs, and a verge on each side;
* **static clutter**: building façades with gaps, setbacks and (through the return model) windows; walls or fences with
  trees behind them; open terrain with trees and bushes; street lights, sign poles and bins on the sidewalks;
* **objects** (:class:`SceneObject`): parked vehicles in the parking lanes, moving traffic in both directions, cyclists
  near the kerb, pedestrians on the sidewalks and on crossings. Sizes follow KITTI-like statistics
  (:data:`SIZE_STATS`); placements are rejected when their footprints (plus a margin) would touch anything already
  placed, so objects never intersect each other, the static clutter or the ego vehicle, and they stand on the ground.

Everything is a pure function of the random generator and the :class:`SceneConfig`, so a scene is reproducible from its
seed. Meshes are assembled by :func:`assemble`; ray casting lives in :mod:`detector.data.sim.raycast`.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, replace

import numpy as np

from detector.data.sim.meshes import (
    MATERIAL_REFLECTANCE,
    TINTED,
    Material,
    MeshBuilder,
    TriMesh,
    instance,
    object_template,
    template_count,
)

__all__ = [
    "BOX_SLACK_M",
    "CLASSES",
    "SIZE_STATS",
    "LaneMarking",
    "RaySceneArrays",
    "Scene",
    "SceneConfig",
    "SceneObject",
    "assemble",
    "bend",
    "flat_ground",
    "generate_scene",
    "sample_size",
    "unbend",
]

BOX_SLACK_M = 0.04
"""Gap between an object's mesh and its labelled box on the sides and the top (two sigma of the range noise)."""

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


@dataclass(frozen=True)
class SceneConfig:
    """Parameters of the procedural street scenes (all distances in metres, LiDAR frame)."""

    x_front_m: float = 105.0
    """How far ahead of the sensor the street (and its objects) extends."""
    x_back_m: float = 60.0
    """How far behind the sensor the street extends."""
    object_x_front_m: float = 98.0
    """Objects are placed up to this far ahead."""
    object_x_back_m: float = 45.0
    """... and this far behind."""
    lane_width_m: tuple[float, float] = (3.0, 3.7)
    """Range of lane widths."""
    max_slope: float = 0.012
    """Largest ground slope along and across the street (rise over run)."""
    undulation_m: float = 0.08
    """Amplitude of the low-frequency ground undulation."""
    roughness_m: float = 0.012
    """Amplitude of the small-scale ground roughness."""
    ground_cell_m: float = 2.0
    """Ground mesh cell size near the sensor (cells double beyond 40 m)."""
    parking_prob: float = 0.65
    """Probability of a parking lane on each side."""
    parking_occupancy: tuple[float, float] = (0.2, 0.7)
    """Range of the share of parking-lane length that is occupied."""
    traffic_gap_m: tuple[float, float] = (8.0, 35.0)
    """Range of gaps between consecutive moving vehicles in a lane."""
    traffic_lane_prob: float = 0.85
    """Probability that a lane carries traffic at all."""
    pedestrians_per_100m: tuple[float, float] = (2.0, 10.0)
    """Range of the mean number of pedestrians per 100 m of each sidewalk."""
    crossing_prob: float = 0.45
    """Probability of a group of pedestrians crossing the street."""
    cyclists: tuple[int, int] = (0, 4)
    """Range of the number of cyclists on the road."""
    building_prob: float = 0.6
    """Probability that a side of the street is lined with buildings (else wall/fence or open terrain)."""
    curve_prob: float = 0.5
    """Probability that the street curves (left or right) instead of running straight."""
    curve_radius_m: tuple[float, float] = (150.0, 800.0)
    """Range of the radius of a curved street."""
    cross_street_prob: float = 0.5
    """Probability of a cross street (an intersection 15-80 m ahead, with cross traffic)."""
    ego_box: tuple[float, float, float, float, float, float, float] = (-0.6, 0.0, -0.95, 4.8, 2.0, 1.6, 0.0)
    """The ego vehicle's box (LiDAR frame); nothing is placed on it."""
    margin_m: float = 0.3
    """Minimum clearance between object footprints."""

    def with_(self, **changes: object) -> SceneConfig:
        """A copy with some fields changed."""
        return replace(self, **changes)  # type: ignore[arg-type]


@dataclass(frozen=True, eq=False)
class SceneObject:
    """One labelled-class object of a scene."""

    cls: str
    """Class name, one of :data:`CLASSES`."""
    box: np.ndarray
    """(7,) float64 box (x, y, z, dx, dy, dz, heading) in the LiDAR frame; z is the gravity centre."""
    variant: int
    """Template variant (see :data:`detector.data.sim.meshes.OBJECT_TEMPLATES`)."""
    reflectance: float
    """Reflectance of the tinted material (car paint, clothing, cargo)."""
    role: str = "traffic"
    """How it was placed: ``parked``, ``traffic``, ``sidewalk``, ``crossing``, ``cyclist`` or ``scenario``."""

    def with_box(self, box: np.ndarray) -> SceneObject:
        """A copy with another box."""
        return replace(self, box=np.asarray(box, dtype=np.float64).copy())


@dataclass(frozen=True)
class LaneMarking:
    """A painted line along the street at ``y``; dashed when ``dash_on_m < dash_period_m``."""

    y: float
    """Lateral position of the line centre."""
    half_width_m: float = 0.075
    """Half of the line width."""
    dash_period_m: float = 0.0
    """Dash period (0 = solid)."""
    dash_on_m: float = 0.0
    """Painted length of each period."""
    dash_phase_m: float = 0.0
    """Shift of the dash pattern along x."""


@dataclass(frozen=True, eq=False)
class Scene:
    """A generated scene: the static mesh (with per-triangle reflectance), the objects, what the return model needs."""

    static: TriMesh
    """Ground, curbs, buildings, vegetation, poles (LiDAR frame)."""
    static_reflectance: np.ndarray
    """(T_static,) float32 reflectance per static triangle."""
    objects: tuple[SceneObject, ...]
    """The labelled-class objects."""
    markings: tuple[LaneMarking, ...] = ()
    """Road markings (applied to asphalt hits by the return model)."""
    road_y: tuple[float, float] = (-5.0, 5.0)
    """Lateral extent of the carriageway (markings only inside it)."""
    floor_height_m: float = 3.2
    """Storey height of the façades (window pattern)."""
    ground_z0: float = -1.73
    """Ground height at the sensor's foot (LiDAR frame)."""
    curvature: float = 0.0
    """Signed curvature (1/m, positive = bending left) of the street; see :func:`bend` and :func:`unbend`."""
    info: dict[str, object] = field(default_factory=dict)
    """Layout summary (lanes, sides) for the side files."""

    def with_objects(self, objects: tuple[SceneObject, ...] | list[SceneObject]) -> Scene:
        """A copy with another object list."""
        return replace(self, objects=tuple(objects))


# ----------------------------------------------------------------------------------------------------------------------
# Ground
# ----------------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Ground:
    z0: float
    sx: float
    sy: float
    waves: np.ndarray  # (K, 4): amplitude, kx, ky, phase (undulation + roughness)

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        x = np.asarray(x, np.float64)
        y = np.asarray(y, np.float64)
        z = self.z0 + self.sx * x + self.sy * y
        for a, kx, ky, ph in self.waves:
            z = z + a * (np.sin(kx * x + ky * y + ph) - math.sin(ph))
        return z

    def at(self, x: float, y: float) -> float:
        """Height at one point (fast scalar path of :meth:`height`)."""
        z = self.z0 + self.sx * x + self.sy * y
        for a, kx, ky, ph in self._waves_list:
            z += a * (math.sin(kx * x + ky * y + ph) - math.sin(ph))
        return z

    @functools.cached_property
    def _waves_list(self) -> list[tuple[float, ...]]:
        return [tuple(float(v) for v in w) for w in self.waves]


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


def _make_ground(cfg: SceneConfig, z0: float, rng: np.random.Generator) -> _Ground:
    sx, sy = rng.uniform(-cfg.max_slope, cfg.max_slope, 2)
    sy *= 0.5
    waves = []
    for _ in range(3):  # undulation, wavelengths 25-90 m
        lam = rng.uniform(25, 90)
        ang = rng.uniform(0, 2 * math.pi)
        waves.append(
            (
                cfg.undulation_m / 3 * rng.uniform(0.5, 1.5),
                2 * math.pi / lam * math.cos(ang),
                2 * math.pi / lam * math.sin(ang),
                rng.uniform(0, 2 * math.pi),
            )
        )
    for _ in range(4):  # roughness, wavelengths 1.3-5 m
        lam = rng.uniform(1.3, 5.0)
        ang = rng.uniform(0, 2 * math.pi)
        waves.append(
            (
                cfg.roughness_m / 4 * rng.uniform(0.5, 1.5),
                2 * math.pi / lam * math.cos(ang),
                2 * math.pi / lam * math.sin(ang),
                rng.uniform(0, 2 * math.pi),
            )
        )
    return _Ground(z0, float(sx), float(sy), np.array(waves))


def flat_ground(z0: float, rng: np.random.Generator, roughness_m: float = 0.01) -> _Ground:
    """Level ground at height ``z0`` with only small-scale roughness (for controlled scenarios)."""
    waves = []
    for _ in range(4):
        lam = rng.uniform(1.3, 5.0)
        ang = rng.uniform(0, 2 * math.pi)
        waves.append(
            (
                roughness_m / 4 * rng.uniform(0.5, 1.5),
                2 * math.pi / lam * math.cos(ang),
                2 * math.pi / lam * math.sin(ang),
                rng.uniform(0, 2 * math.pi),
            )
        )
    return _Ground(z0, 0.0, 0.0, np.array(waves))


def _knots(lo: float, hi: float, cell: float, origin_fine: float = 40.0) -> np.ndarray:
    """Knots from lo to hi: spacing ``cell`` within ``origin_fine`` of 0, doubled beyond (ends always included)."""
    out = [lo]
    x = lo
    while x < hi - 1e-9:
        step = cell if abs(x) < origin_fine else 2 * cell
        x = min(x + step, hi)
        if hi - x < 0.3 * step and x < hi:
            x = hi
        out.append(x)
    return np.array(out)


def _strip(
    mb: MeshBuilder,
    reflect: list[np.ndarray],
    ground: _Ground,
    xk: np.ndarray,
    y0: float,
    y1: float,
    raise_m: float,
    mat: int,
    cell: float,
    refl: float,
) -> None:
    """A ground strip y0..y1 on the x knots, at ground height + raise."""
    ny = max(1, math.ceil((y1 - y0) / (cell if max(abs(y0), abs(y1)) < 25 else 2 * cell)))
    yk = np.linspace(y0, y1, ny + 1)
    X, Y = np.meshgrid(xk, yk, indexing="ij")
    Z = ground.height(X, Y) + raise_m
    v = np.stack([X, Y, Z], -1).reshape(-1, 3)
    nx_, ny_ = len(xk), len(yk)
    i = (np.arange(nx_ - 1)[:, None] * ny_ + np.arange(ny_ - 1)[None, :]).ravel()
    tri = np.concatenate([np.stack([i, i + ny_, i + 1], 1), np.stack([i + 1, i + ny_, i + ny_ + 1], 1)])
    mb.add(v, tri, mat)
    reflect.append(np.full(tri.shape[0], refl, np.float32))


def _curb_face(
    mb: MeshBuilder, reflect: list[np.ndarray], ground: _Ground, xk: np.ndarray, y: float, r0: float, r1: float
) -> None:
    z = ground.height(xk, np.full_like(xk, y))
    n = len(xk)
    v = np.concatenate([np.stack([xk, np.full(n, y), z + r0], 1), np.stack([xk, np.full(n, y), z + r1], 1)])
    i = np.arange(n - 1)
    tri = np.concatenate([np.stack([i, i + 1, n + i + 1], 1), np.stack([i, n + i + 1, n + i], 1)])
    mb.add(v, tri, Material.CURB)
    reflect.append(np.full(tri.shape[0], MATERIAL_REFLECTANCE[Material.CURB], np.float32))


# ----------------------------------------------------------------------------------------------------------------------
# Footprints (rotated rectangles) for the no-overlap rule
# ----------------------------------------------------------------------------------------------------------------------


class _Occupancy:
    """Placed footprints (cx, cy, dx, dy, heading) with a fast separating-axis overlap test."""

    def __init__(self) -> None:
        self._rects = np.zeros((64, 5))
        self._rad = np.zeros(64)
        self._n = 0

    @property
    def rects(self) -> np.ndarray:
        """(K, 5) placed rectangles."""
        return self._rects[: self._n]

    def add(self, cx: float, cy: float, dx: float, dy: float, heading: float) -> None:
        """Record a footprint."""
        if self._n == self._rects.shape[0]:
            self._rects = np.concatenate([self._rects, np.zeros_like(self._rects)])
            self._rad = np.concatenate([self._rad, np.zeros_like(self._rad)])
        self._rects[self._n] = (cx, cy, dx, dy, heading)
        self._rad[self._n] = 0.5 * math.hypot(dx, dy)
        self._n += 1

    def free(self, cx: float, cy: float, dx: float, dy: float, heading: float, margin: float) -> bool:
        """True when the rectangle, grown by ``margin`` (and each placed one too), touches nothing placed."""
        n = self._n
        if n == 0:
            return True
        r = self._rects[:n]
        lim = self._rad[:n] + (0.5 * math.hypot(dx, dy) + 2 * margin)
        ddx, ddy = r[:, 0] - cx, r[:, 1] - cy
        near = np.nonzero(ddx * ddx + ddy * ddy < lim * lim)[0]
        a = (cx, cy, dx + margin, dy + margin, heading)
        for i in near.tolist():
            b = r[i]
            if _sat_overlap(a, (float(b[0]), float(b[1]), float(b[2]) + margin, float(b[3]) + margin, float(b[4]))):
                return False
        return True


def _rect_corners(r: tuple[float, ...]) -> list[tuple[float, float]]:
    c, s = math.cos(r[4]), math.sin(r[4])
    hx, hy = r[2] / 2, r[3] / 2
    return [(r[0] + c * lx - s * ly, r[1] + s * lx + c * ly) for lx, ly in ((hx, hy), (-hx, hy), (-hx, -hy), (hx, -hy))]


def _sat_overlap(a: tuple[float, ...], b: tuple[float, ...]) -> bool:
    """Separating-axis test of two rectangles (cx, cy, dx, dy, heading); touching counts as separated."""
    ca, cb = _rect_corners(a), _rect_corners(b)
    for ang in (a[4], a[4] + math.pi / 2, b[4], b[4] + math.pi / 2):
        ux, uy = math.cos(ang), math.sin(ang)
        pa = [x * ux + y * uy for x, y in ca]
        pb = [x * ux + y * uy for x, y in cb]
        if max(pa) <= min(pb) or max(pb) <= min(pa):
            return False
    return True


# ----------------------------------------------------------------------------------------------------------------------
# Layout
# ----------------------------------------------------------------------------------------------------------------------


@dataclass
class _Layout:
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


def _layout(cfg: SceneConfig, rng: np.random.Generator) -> _Layout:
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
    return _Layout(
        lw, centres, dirs, lo, hi, park_lo, park_hi, curb, (lo, lo - wr), (hi, hi + wl), (kinds[0], kinds[1]), markings
    )


# ----------------------------------------------------------------------------------------------------------------------
# Static clutter
# ----------------------------------------------------------------------------------------------------------------------


def _overlaps_cut(a: float, b: float, cut: tuple[float, float] | None, margin: float = 0.5) -> bool:
    """Whether the x range [a, b] (grown by ``margin``) overlaps the cross street's x range ``cut``."""
    return cut is not None and b + margin > cut[0] and a - margin < cut[1]


def _tag(mb: MeshBuilder, reflect: list[np.ndarray], start: int, value: float) -> None:
    """Give the triangles added since ``start`` the reflectance ``value``."""
    reflect.append(np.full(mb.num_triangles - start, value, np.float32))


def _tree(
    mb: MeshBuilder,
    reflect: list[np.ndarray],
    x: float,
    y: float,
    zg: float,
    rng: np.random.Generator,
    max_crown_r: float,
) -> float:
    """A tree at (x, y) on ground height zg; returns its trunk radius."""
    trunk_r = float(rng.uniform(0.1, 0.25))
    trunk_h = float(rng.uniform(2.3, 3.8))
    crown_r = float(min(rng.uniform(1.2, 3.5), max(max_crown_r, 0.8)))
    crown_h = crown_r * float(rng.uniform(0.8, 1.4))
    t0 = mb.num_triangles
    mb.cylinder(
        (x, y, zg - 0.05), (x, y, zg + trunk_h + 0.3), trunk_r, trunk_r * 0.7, segments=8, mat=Material.BARK, caps=False
    )
    _tag(mb, reflect, t0, MATERIAL_REFLECTANCE[Material.BARK])
    t0 = mb.num_triangles
    jit = 1.0 + rng.uniform(-0.18, 0.18, 4 * 8 + 2)
    mb.ellipsoid(
        (x, y, zg + trunk_h + crown_h), (crown_r, crown_r, crown_h), n_lat=5, n_lon=8, mat=Material.FOLIAGE, jitter=jit
    )
    _tag(mb, reflect, t0, float(rng.uniform(0.25, 0.45)))
    return trunk_r


def _pole(
    mb: MeshBuilder,
    reflect: list[np.ndarray],
    x: float,
    y: float,
    zg: float,
    toward_road: float,
    rng: np.random.Generator,
) -> tuple[float, float]:
    """A street light (tall, with an arm over the road) or a sign pole; returns (radius, half width of its sign)."""
    t0 = mb.num_triangles
    if rng.random() < 0.55:
        r, h = float(rng.uniform(0.08, 0.13)), float(rng.uniform(6.0, 9.0))
        mb.cylinder((x, y, zg - 0.05), (x, y, zg + h), r, r * 0.6, segments=8, mat=Material.METAL, caps=False)
        arm = float(rng.uniform(1.0, 2.5))
        mb.cylinder((x, y, zg + h - 0.2), (x, y + toward_road * arm, zg + h), 0.05, segments=5, mat=Material.METAL)
        ye = y + toward_road * arm
        mb.box((x - 0.3, ye - 0.15, zg + h - 0.15), (x + 0.3, ye + 0.15, zg + h + 0.05), Material.METAL)
        _tag(mb, reflect, t0, MATERIAL_REFLECTANCE[Material.METAL])
        return r, 0.0
    r, h = 0.04, float(rng.uniform(2.2, 3.2))
    mb.cylinder((x, y, zg - 0.05), (x, y, zg + h), r, segments=6, mat=Material.METAL, caps=False)
    _tag(mb, reflect, t0, MATERIAL_REFLECTANCE[Material.METAL])
    t0 = mb.num_triangles
    s = float(rng.uniform(0.3, 0.45))
    mb.box((x - 0.01, y - s, zg + h - 2 * s), (x + 0.01, y + s, zg + h), Material.SIGN)
    _tag(mb, reflect, t0, MATERIAL_REFLECTANCE[Material.SIGN])
    return r, s


def _building_row(
    mb: MeshBuilder,
    reflect: list[np.ndarray],
    ground: _Ground,
    cfg: SceneConfig,
    y_front: float,
    side: int,
    raise_m: float,
    rng: np.random.Generator,
    occ: _Occupancy,
    cut: tuple[float, float] | None = None,
) -> None:
    """Buildings with façades at ``y_front`` (plus setbacks), extending away from the road (side = +-1)."""
    x = -cfg.x_back_m - float(rng.uniform(0, 10))
    while x < cfg.x_front_m + 5:
        width = float(rng.uniform(6, 32))
        gap = float(rng.uniform(0, 4)) if rng.random() < 0.7 else float(rng.uniform(6, 16))
        setback = float(rng.uniform(0, 2.5)) if rng.random() < 0.5 else 0.0
        depth = float(rng.uniform(8, 20))
        height = float(rng.uniform(3.5, 22))
        x0, x1 = x, x + width
        if _overlaps_cut(x0, x1, cut, 1.0):
            x = max(x1, cut[1] + 1.1) + gap if cut is not None else x1 + gap
            continue
        y0 = y_front + side * setback
        y1 = y0 + side * depth
        zg = ground.at((x0 + x1) / 2, y0) + raise_m - 0.3
        lo = (x0, min(y0, y1), zg)
        hi = (x1, max(y0, y1), zg + height + 0.3)
        refl = float(rng.uniform(0.15, 0.5))
        mb.box(lo, hi, Material.FACADE)
        reflect.append(np.full(12, refl, np.float32))
        occ.add((x0 + x1) / 2, (y0 + y1) / 2, width, depth, 0.0)
        x = x1 + gap


def _street_ends(
    mb: MeshBuilder, reflect: list[np.ndarray], ground: _Ground, cfg: SceneConfig, rng: np.random.Generator
) -> None:
    """What closes the view at either end of the street: a row of buildings across it, a line of trees, or nothing."""
    for x_end, side in ((cfg.x_front_m, 1), (-cfg.x_back_m, -1)):
        x0 = x_end + side * float(rng.uniform(0.0, 8.0))
        u = rng.random()
        if u < 0.3:
            continue
        if u < 0.7:
            y = -60.0 + float(rng.uniform(-5, 5))
            while y < 60.0:
                width = float(rng.uniform(8, 30))
                depth = float(rng.uniform(8, 20))
                height = float(rng.uniform(5, 25))
                xa, xb = sorted((x0, x0 + side * depth))
                zg = ground.at(x0, y + width / 2) - 0.3
                t0 = mb.num_triangles
                mb.box((xa, y, zg), (xb, y + width, zg + height + 0.3), Material.FACADE)
                _tag(mb, reflect, t0, float(rng.uniform(0.15, 0.5)))
                y += width + (float(rng.uniform(0, 4)) if rng.random() < 0.8 else float(rng.uniform(8, 20)))
        else:
            y = -60.0 + float(rng.uniform(0, 6))
            while y < 60.0:
                xt = x0 + side * float(rng.uniform(0, 10))
                _tree(mb, reflect, xt, y, ground.at(xt, y), rng, 4.0)
                y += float(rng.uniform(4, 10))


def _wall_row(
    mb: MeshBuilder,
    reflect: list[np.ndarray],
    ground: _Ground,
    cfg: SceneConfig,
    y: float,
    side: int,
    raise_m: float,
    rng: np.random.Generator,
    occ: _Occupancy,
    cut: tuple[float, float] | None = None,
) -> None:
    """A wall or fence with gaps along ``y``, trees behind it."""
    x = -cfg.x_back_m
    h = float(rng.uniform(0.8, 2.4))
    thick = float(rng.uniform(0.15, 0.4))
    refl = float(rng.uniform(0.2, 0.45))
    while x < cfg.x_front_m:
        length = float(rng.uniform(10, 40))
        x1 = min(x + length, cfg.x_front_m)
        if cut is not None and _overlaps_cut(x, x1, cut, 1.0):
            if x < cut[0] - 1.0:
                x1 = cut[0] - 1.0
            else:
                x = cut[1] + 1.1  # (past the margin, so that rounding cannot bring it back)
                continue
        zg = ground.at((x + x1) / 2, y) + raise_m - 0.2
        y0, y1 = sorted((y, y + side * thick))
        mb.box((x, y0, zg), (x1, y1, zg + h + 0.2), Material.WALL)
        reflect.append(np.full(12, refl, np.float32))
        occ.add((x + x1) / 2, (y0 + y1) / 2, x1 - x, thick, 0.0)
        x = x1 + float(rng.uniform(2, 8))
    xt = -cfg.x_back_m + float(rng.uniform(0, 8))
    while xt < cfg.x_front_m:
        yt = y + side * float(rng.uniform(2.0, 9.0))
        if not _overlaps_cut(xt, xt, cut, 4.0):
            zt = ground.at(xt, yt) + raise_m
            _tree(mb, reflect, xt, yt, zt, rng, abs(yt - y) - 0.4)
        xt += float(rng.uniform(5, 14))


def _open_side(
    mb: MeshBuilder,
    reflect: list[np.ndarray],
    ground: _Ground,
    cfg: SceneConfig,
    y: float,
    side: int,
    raise_m: float,
    rng: np.random.Generator,
    occ: _Occupancy,
    cut: tuple[float, float] | None = None,
) -> None:
    """Open terrain: scattered trees and bushes beyond ``y``."""
    n = int(rng.integers(8, 22))
    for _ in range(n):
        xt = float(rng.uniform(-cfg.x_back_m, cfg.x_front_m))
        yt = y + side * float(rng.uniform(1.5, 25))
        zt = ground.at(xt, yt) + raise_m
        if _overlaps_cut(xt, xt, cut, 4.0):
            continue
        if rng.random() < 0.6:
            r = _tree(mb, reflect, xt, yt, zt, rng, abs(yt - y) - 0.3)
            occ.add(xt, yt, 2 * r, 2 * r, 0.0)
        else:
            t0 = mb.num_triangles
            rb = float(rng.uniform(0.5, 1.5))
            jit = 1.0 + rng.uniform(-0.2, 0.2, 3 * 6 + 2)
            mb.ellipsoid(
                (xt, yt, zt + 0.4 * rb),
                (rb, rb * rng.uniform(0.7, 1.3), 0.7 * rb),
                n_lat=4,
                n_lon=6,
                mat=Material.FOLIAGE,
                jitter=jit,
            )
            _tag(mb, reflect, t0, float(rng.uniform(0.25, 0.45)))
            occ.add(xt, yt, 2 * rb, 2 * rb, 0.0)


# ----------------------------------------------------------------------------------------------------------------------
# Objects
# ----------------------------------------------------------------------------------------------------------------------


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
    occ: _Occupancy,
    ground: _Ground,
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


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _place_objects(
    cfg: SceneConfig, lay: _Layout, ground: _Ground, occ: _Occupancy, rng: np.random.Generator
) -> list[SceneObject]:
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
            if _overlaps_cut(cx - size[0] / 2, cx + size[0] / 2, lay.cross, 1.5):
                x = max(x + 0.1, lay.cross[1] + 1.6) if lay.cross is not None else x + size[0]
                continue
            _try_place(
                objs,
                occ,
                ground,
                cls,
                cx,
                y_park + float(rng.normal(0, 0.12)),
                _wrap(heading0 + float(rng.normal(0, 0.03))),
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
                _wrap(h),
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
                _wrap(heading + float(rng.normal(0, 0.025))),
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
                _wrap(h + float(rng.normal(0, 0.06))),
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
                        _wrap(heading + float(rng.normal(0, 0.025))),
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
                    if _overlaps_cut(x, x, lay.cross, 0.6):
                        continue
                    y = float(rng.uniform(ya + 0.45, yb - 0.45)) if yb - ya > 1.0 else (ya + yb) / 2
                    if _try_place(
                        objs,
                        occ,
                        ground,
                        "Pedestrian",
                        x,
                        y,
                        _wrap(h0 + float(rng.normal(0, 0.25))),
                        size,
                        raise_m,
                        rng,
                        m,
                        "sidewalk",
                    ):
                        break
    return objs


def _sub_knots(xk: np.ndarray, a: float, b: float) -> np.ndarray:
    """The knots strictly inside (a, b) plus both ends."""
    inner = xk[(xk > a + 0.2) & (xk < b - 0.2)]
    return np.concatenate([[a], inner, [b]])


def _curb_face_y(
    mb: MeshBuilder,
    reflect: list[np.ndarray],
    ground: _Ground,
    x: float,
    y0: float,
    y1: float,
    r0: float,
    r1: float,
    cell: float,
) -> None:
    """A vertical curb face along y at ``x`` (between raises r0 and r1)."""
    yk = np.linspace(y0, y1, max(2, math.ceil(abs(y1 - y0) / (2 * cell)) + 1))
    z = ground.height(np.full_like(yk, x), yk)
    n = len(yk)
    v = np.concatenate([np.stack([np.full(n, x), yk, z + r0], 1), np.stack([np.full(n, x), yk, z + r1], 1)])
    i = np.arange(n - 1)
    tri = np.concatenate([np.stack([i, i + 1, n + i + 1], 1), np.stack([i, n + i + 1, n + i], 1)])
    mb.add(v, tri, Material.CURB)
    reflect.append(np.full(tri.shape[0], MATERIAL_REFLECTANCE[Material.CURB], np.float32))


def _ground_mesh(
    mb: MeshBuilder,
    refl: list[np.ndarray],
    ground: _Ground,
    cfg: SceneConfig,
    lay: _Layout,
    cut: tuple[float, float] | None,
) -> None:
    """Road, sidewalks and verges as strips along x, curbs between them, and the cross street (if any)."""
    xk = _knots(-cfg.x_back_m, cfg.x_front_m, cfg.ground_cell_m)
    cell = cfg.ground_cell_m
    far = 60.0
    r_lo, r_hi = lay.curb_h
    asphalt = float(MATERIAL_REFLECTANCE[Material.ASPHALT])
    _strip(mb, refl, ground, xk, lay.road_lo, lay.road_hi, 0.0, Material.ASPHALT, cell, asphalt)
    spans = [(-cfg.x_back_m, cfg.x_front_m)] if cut is None else [(-cfg.x_back_m, cut[0]), (cut[1], cfg.x_front_m)]
    for a, b in spans:
        k = _sub_knots(xk, a, b)
        _strip(
            mb,
            refl,
            ground,
            k,
            lay.walk_lo[1] - far,
            lay.walk_lo[1],
            r_lo,
            Material.TERRAIN,
            cell,
            float(MATERIAL_REFLECTANCE[Material.TERRAIN]),
        )
        _strip(
            mb,
            refl,
            ground,
            k,
            lay.walk_lo[1],
            lay.road_lo,
            r_lo,
            Material.CONCRETE,
            cell,
            float(MATERIAL_REFLECTANCE[Material.CONCRETE]),
        )
        _strip(
            mb,
            refl,
            ground,
            k,
            lay.road_hi,
            lay.walk_hi[1],
            r_hi,
            Material.CONCRETE,
            cell,
            float(MATERIAL_REFLECTANCE[Material.CONCRETE]),
        )
        _strip(
            mb,
            refl,
            ground,
            k,
            lay.walk_hi[1],
            lay.walk_hi[1] + far,
            r_hi,
            Material.TERRAIN,
            cell,
            float(MATERIAL_REFLECTANCE[Material.TERRAIN]),
        )
        _curb_face(mb, refl, ground, k, lay.road_lo, 0.0, r_lo)
        _curb_face(mb, refl, ground, k, lay.road_hi, 0.0, r_hi)
    if cut is not None:
        k = np.linspace(cut[0], cut[1], max(2, math.ceil((cut[1] - cut[0]) / cell) + 1))
        _strip(mb, refl, ground, k, lay.walk_lo[1] - far, lay.road_lo, 0.0, Material.ASPHALT, cell, asphalt)
        _strip(mb, refl, ground, k, lay.road_hi, lay.walk_hi[1] + far, 0.0, Material.ASPHALT, cell, asphalt)
        for x in cut:
            _curb_face_y(mb, refl, ground, x, lay.walk_lo[1] - far, lay.road_lo, 0.0, r_lo, cell)
            _curb_face_y(mb, refl, ground, x, lay.road_hi, lay.walk_hi[1] + far, 0.0, r_hi, cell)


def generate_scene(cfg: SceneConfig, rng: np.random.Generator, ground_z0: float = -1.73) -> Scene:
    """Draw one street scene (module docstring) from ``rng``.

    Args:
        cfg: scene parameters.
        rng: the random generator (consumed; the scene is a pure function of its state and ``cfg``).
        ground_z0: ground height below the sensor (minus the sensor's mount height).
    """
    lay = _layout(cfg, rng)
    ground = _make_ground(cfg, ground_z0, rng)
    cut = None
    if rng.random() < cfg.cross_street_prob:
        xc = float(rng.uniform(15.0, max(16.0, min(80.0, cfg.x_front_m - 20.0))))
        wc = float(rng.uniform(7.0, 12.0))
        cut = (xc - wc / 2, xc + wc / 2)
    lay.cross = cut
    mb = MeshBuilder()
    refl: list[np.ndarray] = []
    occ = _Occupancy()
    e = cfg.ego_box
    occ.add(e[0], e[1], e[3], e[4], e[6])
    _ground_mesh(mb, refl, ground, cfg, lay, cut)
    r_lo, r_hi = lay.curb_h
    for side, (y_in, y_out), raise_m, kind in (
        (-1, lay.walk_lo, r_lo, lay.side_kind[0]),
        (1, lay.walk_hi, r_hi, lay.side_kind[1]),
    ):
        if kind == "buildings":
            _building_row(mb, refl, ground, cfg, y_out, side, raise_m, rng, occ, cut)
        elif kind == "wall":
            _wall_row(mb, refl, ground, cfg, y_out + side * 0.2, side, raise_m, rng, occ, cut)
        else:
            _open_side(mb, refl, ground, cfg, y_out, side, raise_m, rng, occ, cut)
        # Street furniture on the sidewalk, near the curb: trees (sometimes), lights, signs, bins.
        y_furn = y_in + side * 0.6
        width = abs(y_out - y_in)
        if rng.random() < 0.5 and width > 2.5:
            # Trees down the middle of the sidewalk; crowns stay over it (never over the road or into a façade).
            x = -cfg.x_back_m + float(rng.uniform(0, 10))
            while x < cfg.x_front_m:
                yt = y_in + side * width / 2
                if not _overlaps_cut(x, x, cut, width / 2 + 0.5):
                    r = _tree(mb, refl, x, yt, ground.at(x, yt) + raise_m, rng, width / 2 - 0.1)
                    occ.add(x, yt, 2 * r + 0.1, 2 * r + 0.1, 0.0)
                x += float(rng.uniform(7, 16))
        x = -cfg.x_back_m + float(rng.uniform(0, 20))
        while x < cfg.x_front_m:
            if occ.free(x, y_furn, 0.3, 0.9, 0.0, 0.2) and not _overlaps_cut(x, x, cut, 0.5):
                r, half_plate = _pole(mb, refl, x, y_furn, ground.at(x, y_furn) + raise_m, -side, rng)
                occ.add(x, y_furn, 2 * r + 0.05, max(2 * r, 2 * half_plate) + 0.05, 0.0)
            x += float(rng.uniform(12, 40))
        for _ in range(int(rng.integers(0, 5))):
            x = float(rng.uniform(-cfg.x_back_m, cfg.x_front_m))
            if occ.free(x, y_furn, 0.7, 0.7, 0.0, 0.2) and not _overlaps_cut(x, x, cut, 0.8):
                zt = ground.at(x, y_furn) + raise_m
                t0 = mb.num_triangles
                mb.box((x - 0.3, y_furn - 0.3, zt - 0.02), (x + 0.3, y_furn + 0.3, zt + 1.0), Material.WALL)
                _tag(mb, refl, t0, float(rng.uniform(0.1, 0.4)))
                occ.add(x, y_furn, 0.6, 0.6, 0.0)
    _street_ends(mb, refl, ground, cfg, rng)
    static = mb.build()
    static_refl = np.concatenate(refl).astype(np.float32)
    if static_refl.shape[0] != static.num_triangles:  # pragma: no cover - internal consistency
        raise AssertionError(f"reflectance table {static_refl.shape[0]} != triangles {static.num_triangles}")
    objects = _place_objects(cfg, lay, ground, occ, rng)
    kappa = 0.0
    if rng.random() < cfg.curve_prob:
        kappa = (1.0 if rng.random() < 0.5 else -1.0) / float(rng.uniform(*cfg.curve_radius_m))
        static, objects = _bend_scene(static, objects, kappa, cfg.margin_m)
    info = {
        "lanes": len(lay.lane_centres),
        "lane_width_m": round(lay.lane_w, 3),
        "parking": [lay.park_lo is not None, lay.park_hi is not None],
        "sides": list(lay.side_kind),
        "cross_street_x": None if cut is None else [round(cut[0], 3), round(cut[1], 3)],
        "slope": [round(ground.sx, 5), round(ground.sy, 5)],
        "curve_radius_m": None if kappa == 0.0 else round(1.0 / kappa, 2),
    }
    return Scene(
        static,
        static_refl,
        tuple(objects),
        tuple(lay.markings),
        (lay.road_lo, lay.road_hi),
        float(rng.uniform(2.9, 3.6)),
        ground_z0,
        kappa,
        info,
    )


def _bend_scene(
    static: TriMesh, objects: list[SceneObject], kappa: float, margin: float
) -> tuple[TriMesh, list[SceneObject]]:
    """Bend a straight street onto an arc (:func:`bend`); objects move rigidly and turn with the street.

    Boxes stay rigid while the space between them is bent slightly, so the footprints are checked again in the LiDAR
    frame and any object that would now come closer than half the margin to an earlier one is dropped.
    """
    v = static.vertices
    x, y, _ = bend(v[:, 0], v[:, 1], kappa)
    static = TriMesh(np.stack([x, y, v[:, 2]], 1), static.triangles, static.materials)
    out: list[SceneObject] = []
    occ = _Occupancy()
    for o in objects:
        b = o.box.copy()
        bx, by, th = bend(b[0:1], b[1:2], kappa)
        b[0], b[1] = float(bx[0]), float(by[0])
        b[6] = _wrap(float(b[6] + th[0]))
        if occ.free(b[0], b[1], b[3], b[4], b[6], margin / 2):
            occ.add(b[0], b[1], b[3], b[4], b[6])
            out.append(o.with_box(b))
    return static, out


# ----------------------------------------------------------------------------------------------------------------------
# Assembly
# ----------------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class RaySceneArrays:
    """All triangles of a scene in one mesh, with per-triangle owner, material and reflectance."""

    vertices: np.ndarray
    """(V, 3) float32."""
    triangles: np.ndarray
    """(T, 3) uint32."""
    owner: np.ndarray
    """(T,) int32 object index, -1 for static geometry."""
    material: np.ndarray
    """(T,) uint8 :class:`Material`."""
    reflectance: np.ndarray
    """(T,) float32."""


def assemble(scene: Scene) -> RaySceneArrays:
    """Concatenate the static mesh and every object's template instance into :class:`RaySceneArrays`."""
    vs = [scene.static.vertices]
    fs = [scene.static.triangles.astype(np.int64)]
    owner = [np.full(scene.static.num_triangles, -1, np.int32)]
    mats = [scene.static.materials]
    refl = [scene.static_reflectance]
    n = scene.static.vertices.shape[0]
    tinted = np.zeros(256, bool)
    tinted[list(TINTED)] = True
    for k, obj in enumerate(scene.objects):
        tpl = object_template(obj.cls, obj.variant)
        vs.append(instance(tpl, obj.box, BOX_SLACK_M))
        fs.append(tpl.triangles.astype(np.int64) + n)
        n += tpl.vertices.shape[0]
        owner.append(np.full(tpl.num_triangles, k, np.int32))
        mats.append(tpl.materials)
        r = MATERIAL_REFLECTANCE[tpl.materials].copy()
        r[tinted[tpl.materials]] = obj.reflectance
        refl.append(r)
    return RaySceneArrays(
        np.concatenate(vs).astype(np.float32),
        np.concatenate(fs).astype(np.uint32),
        np.concatenate(owner),
        np.concatenate(mats),
        np.concatenate(refl).astype(np.float32),
    )
