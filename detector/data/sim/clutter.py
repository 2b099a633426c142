"""Static clutter beside the street: façades, walls and fences, open terrain, street furniture and the street ends.

:func:`static_clutter` draws, for each side of the street as the layout chose it, either a row of buildings (façades
with gaps and setbacks, tinted per building; their windows come from the return model of
:mod:`detector.data.sim.raycast`), a wall or fence with gaps and trees behind it, or open terrain with scattered
trees and bushes; then the street furniture on that side's sidewalk (trees down the middle of a wide sidewalk, street
lights and sign poles near the curb, bins) and, with ``SceneConfig.roadside_clutter_per_100m`` > 0, unlabelled
roadside clutter along it (hedges, low walls and guard rails, bollards, parked bicycles, utility cabinets); and last
what closes the view at either end of the street (a row of buildings across it, a line of trees, or nothing).
Whatever an object could run into records its footprint in the :class:`~detector.data.sim.footprints.Occupancy`, so
the objects placed afterwards keep clear of it (the trees behind a wall and the street ends, beyond the objects'
range, do not need to), and nothing is put on the cross street.
"""

from __future__ import annotations

import math

import numpy as np

from detector.data.sim.footprints import Occupancy
from detector.data.sim.ground import Ground
from detector.data.sim.layout import StreetLayout, overlaps_cut
from detector.data.sim.materials import MATERIAL_REFLECTANCE, Material
from detector.data.sim.meshes import MeshBuilder
from detector.data.sim.scene import SceneConfig
from detector.data.sim.templates import parked_bicycle

__all__ = ["static_clutter"]


def static_clutter(
    mb: MeshBuilder,
    refl: list[np.ndarray],
    ground: Ground,
    cfg: SceneConfig,
    lay: StreetLayout,
    rng: np.random.Generator,
    occ: Occupancy,
    cut: tuple[float, float] | None,
) -> None:
    """Both sides of the street (module docstring), then the street ends; ``refl`` gets one array per primitive."""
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
        _street_furniture(mb, refl, ground, cfg, y_in, y_out, side, raise_m, rng, occ, cut)
        if cfg.roadside_clutter_per_100m > 0:  # (no draws otherwise: the nominal scenes stay bit-identical)
            _roadside_clutter(mb, refl, ground, cfg, y_in, y_out, side, raise_m, rng, occ, cut)
    _street_ends(mb, refl, ground, cfg, rng)


def _roadside_clutter(
    mb: MeshBuilder,
    refl: list[np.ndarray],
    ground: Ground,
    cfg: SceneConfig,
    y_in: float,
    y_out: float,
    side: int,
    raise_m: float,
    rng: np.random.Generator,
    occ: Occupancy,
    cut: tuple[float, float] | None,
) -> None:
    """Unlabelled clutter along one sidewalk (``SceneConfig.roadside_clutter_per_100m`` groups per 100 m).

    Each group is, by chance: a hedge or a row of bushes, a low wall or a guard rail, a row of bollards, a few
    parked bicycles, or a utility cabinet; at the curb (``y_in``) or at the sidewalk's outer edge (``y_out``).
    Groups that would touch anything placed are skipped.
    """
    gap = 100.0 / cfg.roadside_clutter_per_100m
    x = -cfg.x_back_m + float(rng.exponential(gap))
    while x < cfg.x_front_m:
        kind = int(rng.choice(5, p=[0.3, 0.2, 0.15, 0.2, 0.15]))
        at_curb = rng.random() < (0.2, 0.5, 0.8, 0.3, 0.3)[kind]
        length = float(
            (rng.uniform(2, 12), rng.uniform(3, 20), rng.uniform(3, 12), rng.uniform(0.8, 4), rng.uniform(0.5, 1.2))[
                kind
            ]
        )
        depth = float((rng.uniform(0.5, 1.2), rng.uniform(0.1, 0.3), 0.2, 1.8, rng.uniform(0.3, 0.6))[kind])
        inner = y_in + side * 0.35 if at_curb else y_out - side * (depth / 2 + 0.35)
        yc = inner + side * depth / 2 if at_curb else inner
        x0, x1 = x, min(x + length, cfg.x_front_m)
        xc = (x0 + x1) / 2
        if overlaps_cut(x0, x1, cut, 1.0) or not occ.free(xc, yc, x1 - x0, depth, 0.0, 0.05):
            x = x1 + float(rng.exponential(gap))
            continue
        zg = ground.at(xc, yc) + raise_m
        t0 = mb.num_triangles
        if kind == 0:  # hedge or bushes: a chain of jittered foliage blobs
            h = float(rng.uniform(0.6, 1.8))
            n = max(1, round((x1 - x0) / 1.2))
            for k in range(n):
                cx = x0 + (k + 0.5) * (x1 - x0) / n
                jit = 1.0 + rng.uniform(-0.2, 0.2, 3 * 6 + 2)
                radii = ((x1 - x0) / n * 0.65, depth / 2, h / 2 * float(rng.uniform(0.8, 1.1)))
                mb.ellipsoid((cx, yc, zg + radii[2] * 0.9), radii, n_lat=4, n_lon=6, mat=Material.FOLIAGE, jitter=jit)
            _tag(mb, refl, t0, float(rng.uniform(0.25, 0.45)))
        elif kind == 1:  # low wall (concrete) or guard rail (metal, on posts)
            h = float(rng.uniform(0.4, 1.1))
            y0, y1 = yc - depth / 2, yc + depth / 2
            if rng.random() < 0.5:
                mb.box((x0, y0, zg - 0.1), (x1, y1, zg + h), Material.WALL)
                _tag(mb, refl, t0, float(rng.uniform(0.2, 0.45)))
            else:
                mb.box((x0, yc - 0.02, zg + h - 0.35), (x1, yc + 0.02, zg + h), Material.METAL)
                for px in np.arange(x0 + 0.1, x1, 2.0):
                    mb.box((px - 0.05, yc - 0.05, zg - 0.05), (px + 0.05, yc + 0.05, zg + h - 0.1), Material.METAL)
                _tag(mb, refl, t0, MATERIAL_REFLECTANCE[Material.METAL])
        elif kind == 2:  # bollards
            h, r, step = float(rng.uniform(0.7, 1.1)), float(rng.uniform(0.05, 0.1)), float(rng.uniform(1.2, 2.0))
            for px in np.arange(x0, x1, step):
                mb.cylinder((px, yc, zg - 0.05), (px, yc, zg + h), r, segments=8, mat=Material.METAL)
            _tag(mb, refl, t0, MATERIAL_REFLECTANCE[Material.METAL])
        elif kind == 3:  # parked bicycles, side by side across the sidewalk's edge
            bike = parked_bicycle()
            heading = float(rng.uniform(-0.3, 0.3)) + math.pi / 2
            c, s_ = math.cos(heading), math.sin(heading)
            for px in np.arange(x0 + 0.3, x1, float(rng.uniform(0.6, 0.9))):
                v = bike.vertices
                world = np.stack([c * v[:, 0] - s_ * v[:, 1] + px, s_ * v[:, 0] + c * v[:, 1] + yc, v[:, 2] + zg], 1)
                mb.add(world, bike.triangles, bike.materials)
            _tag(mb, refl, t0, MATERIAL_REFLECTANCE[Material.BIKE])
        else:  # utility cabinet
            h = float(rng.uniform(0.8, 1.5))
            mb.box((x0, yc - depth / 2, zg - 0.02), (x1, yc + depth / 2, zg + h), Material.METAL)
            _tag(mb, refl, t0, float(rng.uniform(0.15, 0.5)))
        occ.add(xc, yc, x1 - x0, depth, 0.0)
        x = x1 + float(rng.exponential(gap))


def _street_furniture(
    mb: MeshBuilder,
    refl: list[np.ndarray],
    ground: Ground,
    cfg: SceneConfig,
    y_in: float,
    y_out: float,
    side: int,
    raise_m: float,
    rng: np.random.Generator,
    occ: Occupancy,
    cut: tuple[float, float] | None,
) -> None:
    """Street furniture on the sidewalk from ``y_in`` (curb) to ``y_out``: trees (sometimes), lights, signs, bins."""
    y_furn = y_in + side * 0.6
    width = abs(y_out - y_in)
    if rng.random() < 0.5 and width > 2.5:
        # Trees down the middle of the sidewalk; crowns stay over it (never over the road or into a façade).
        x = -cfg.x_back_m + float(rng.uniform(0, 10))
        while x < cfg.x_front_m:
            yt = y_in + side * width / 2
            if not overlaps_cut(x, x, cut, width / 2 + 0.5):
                r = _tree(mb, refl, x, yt, ground.at(x, yt) + raise_m, rng, width / 2 - 0.1)
                occ.add(x, yt, 2 * r + 0.1, 2 * r + 0.1, 0.0)
            x += float(rng.uniform(7, 16))
    x = -cfg.x_back_m + float(rng.uniform(0, 20))
    while x < cfg.x_front_m:
        if occ.free(x, y_furn, 0.3, 0.9, 0.0, 0.2) and not overlaps_cut(x, x, cut, 0.5):
            r, half_plate = _pole(mb, refl, x, y_furn, ground.at(x, y_furn) + raise_m, -side, rng)
            occ.add(x, y_furn, 2 * r + 0.05, max(2 * r, 2 * half_plate) + 0.05, 0.0)
        x += float(rng.uniform(12, 40))
    for _ in range(int(rng.integers(0, 5))):
        x = float(rng.uniform(-cfg.x_back_m, cfg.x_front_m))
        if occ.free(x, y_furn, 0.7, 0.7, 0.0, 0.2) and not overlaps_cut(x, x, cut, 0.8):
            zt = ground.at(x, y_furn) + raise_m
            t0 = mb.num_triangles
            mb.box((x - 0.3, y_furn - 0.3, zt - 0.02), (x + 0.3, y_furn + 0.3, zt + 1.0), Material.WALL)
            _tag(mb, refl, t0, float(rng.uniform(0.1, 0.4)))
            occ.add(x, y_furn, 0.6, 0.6, 0.0)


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
    ground: Ground,
    cfg: SceneConfig,
    y_front: float,
    side: int,
    raise_m: float,
    rng: np.random.Generator,
    occ: Occupancy,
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
        if overlaps_cut(x0, x1, cut, 1.0):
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
    mb: MeshBuilder, reflect: list[np.ndarray], ground: Ground, cfg: SceneConfig, rng: np.random.Generator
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
    ground: Ground,
    cfg: SceneConfig,
    y: float,
    side: int,
    raise_m: float,
    rng: np.random.Generator,
    occ: Occupancy,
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
        if cut is not None and overlaps_cut(x, x1, cut, 1.0):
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
        if not overlaps_cut(xt, xt, cut, 4.0):
            zt = ground.at(xt, yt) + raise_m
            _tree(mb, reflect, xt, yt, zt, rng, abs(yt - y) - 0.4)
        xt += float(rng.uniform(5, 14))


def _open_side(
    mb: MeshBuilder,
    reflect: list[np.ndarray],
    ground: Ground,
    cfg: SceneConfig,
    y: float,
    side: int,
    raise_m: float,
    rng: np.random.Generator,
    occ: Occupancy,
    cut: tuple[float, float] | None = None,
) -> None:
    """Open terrain: scattered trees and bushes beyond ``y``."""
    n = int(rng.integers(8, 22))
    for _ in range(n):
        xt = float(rng.uniform(-cfg.x_back_m, cfg.x_front_m))
        yt = y + side * float(rng.uniform(1.5, 25))
        zt = ground.at(xt, yt) + raise_m
        if overlaps_cut(xt, xt, cut, 4.0):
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
