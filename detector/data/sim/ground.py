"""The ground of a street scene: a height field, and its mesh of road, curbs, sidewalks, verges and cross street.

:class:`Ground` is a plane with a gentle slope plus a sum of sine waves: :func:`make_ground` draws a slope of up to
``SceneConfig.max_slope`` (half of it across the street), three low-frequency undulation waves (wavelengths 25-90 m)
and four roughness waves (1.3-5 m), all zero at the sensor's foot; :func:`flat_ground` is level ground with only the
roughness (controlled scenarios). Objects and clutter stand on :meth:`Ground.at`.

:func:`ground_mesh` meshes the :class:`~detector.data.sim.layout.StreetLayout` in strips along x (cells of
``ground_cell_m`` near the sensor, doubled beyond 40 m): the asphalt carriageway, raised concrete sidewalks behind
vertical curb faces and 60 m of terrain beyond them, and, where a cross street cuts through, its asphalt with curb faces
across the sidewalks. Static meshes are built with a :class:`~detector.data.sim.meshes.MeshBuilder` and a parallel
list ``reflect`` of per-triangle reflectance arrays, one per primitive added.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from detector.data.sim.layout import StreetLayout
from detector.data.sim.materials import MATERIAL_REFLECTANCE, Material
from detector.data.sim.meshes import MeshBuilder
from detector.data.sim.scene import SceneConfig

__all__ = ["Ground", "flat_ground", "ground_mesh", "ground_strip", "make_ground"]


@dataclass(frozen=True)
class Ground:
    """Ground height ``z0 + sx * x + sy * y + sum_k a_k (sin(kx_k x + ky_k y + ph_k) - sin(ph_k))`` (LiDAR frame)."""

    z0: float
    sx: float
    sy: float
    waves: np.ndarray  # (K, 4): amplitude, kx, ky, phase (undulation + roughness)

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Height at points (``x`` and ``y`` broadcast together)."""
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


def _waves(
    rng: np.random.Generator, n: int, wavelength_m: tuple[float, float], amplitude_m: float
) -> list[tuple[float, float, float, float]]:
    """``n`` plane waves (amplitude, kx, ky, phase) of random direction, wavelength in ``wavelength_m`` and amplitude
    ``amplitude_m`` x U(0.5, 1.5)."""
    waves = []
    for _ in range(n):
        lam = rng.uniform(*wavelength_m)
        ang = rng.uniform(0, 2 * math.pi)
        k = 2 * math.pi / lam
        waves.append(
            (amplitude_m * rng.uniform(0.5, 1.5), k * math.cos(ang), k * math.sin(ang), rng.uniform(0, 2 * math.pi))
        )
    return waves


def make_ground(cfg: SceneConfig, z0: float, rng: np.random.Generator) -> Ground:
    """Draw sloped, undulating, rough ground with height ``z0`` at the sensor's foot (module docstring)."""
    sx, sy = rng.uniform(-cfg.max_slope, cfg.max_slope, 2)
    sy *= 0.5
    sx, sy = sx + cfg.slope_bias[0], sy + cfg.slope_bias[1]
    waves = _waves(rng, 3, (25.0, 90.0), cfg.undulation_m / 3)  # undulation
    waves += _waves(rng, 4, (1.3, 5.0), cfg.roughness_m / 4)  # roughness
    return Ground(z0, float(sx), float(sy), np.array(waves))


def flat_ground(z0: float, rng: np.random.Generator, roughness_m: float = 0.01) -> Ground:
    """Level ground at height ``z0`` with only small-scale roughness (for controlled scenarios)."""
    return Ground(z0, 0.0, 0.0, np.array(_waves(rng, 4, (1.3, 5.0), roughness_m / 4)))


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


def ground_strip(
    mb: MeshBuilder,
    reflect: list[np.ndarray],
    ground: Ground,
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
    mb: MeshBuilder, reflect: list[np.ndarray], ground: Ground, xk: np.ndarray, y: float, r0: float, r1: float
) -> None:
    z = ground.height(xk, np.full_like(xk, y))
    n = len(xk)
    v = np.concatenate([np.stack([xk, np.full(n, y), z + r0], 1), np.stack([xk, np.full(n, y), z + r1], 1)])
    i = np.arange(n - 1)
    tri = np.concatenate([np.stack([i, i + 1, n + i + 1], 1), np.stack([i, n + i + 1, n + i], 1)])
    mb.add(v, tri, Material.CURB)
    reflect.append(np.full(tri.shape[0], MATERIAL_REFLECTANCE[Material.CURB], np.float32))


def _sub_knots(xk: np.ndarray, a: float, b: float) -> np.ndarray:
    """The knots strictly inside (a, b) plus both ends."""
    inner = xk[(xk > a + 0.2) & (xk < b - 0.2)]
    return np.concatenate([[a], inner, [b]])


def _curb_face_y(
    mb: MeshBuilder,
    reflect: list[np.ndarray],
    ground: Ground,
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


def ground_mesh(
    mb: MeshBuilder,
    refl: list[np.ndarray],
    ground: Ground,
    cfg: SceneConfig,
    lay: StreetLayout,
    cut: tuple[float, float] | None,
) -> None:
    """Road, sidewalks and verges as strips along x, curbs between them, and the cross street (if any)."""
    xk = _knots(-cfg.x_back_m, cfg.x_front_m, cfg.ground_cell_m)
    cell = cfg.ground_cell_m
    far = 60.0
    r_lo, r_hi = lay.curb_h
    asphalt = float(MATERIAL_REFLECTANCE[Material.ASPHALT])
    ground_strip(mb, refl, ground, xk, lay.road_lo, lay.road_hi, 0.0, Material.ASPHALT, cell, asphalt)
    spans = [(-cfg.x_back_m, cfg.x_front_m)] if cut is None else [(-cfg.x_back_m, cut[0]), (cut[1], cfg.x_front_m)]
    for a, b in spans:
        k = _sub_knots(xk, a, b)
        for y0, y1, lift, mat in (  # terrain, sidewalk | road | sidewalk, terrain
            (lay.walk_lo[1] - far, lay.walk_lo[1], r_lo, Material.TERRAIN),
            (lay.walk_lo[1], lay.road_lo, r_lo, Material.CONCRETE),
            (lay.road_hi, lay.walk_hi[1], r_hi, Material.CONCRETE),
            (lay.walk_hi[1], lay.walk_hi[1] + far, r_hi, Material.TERRAIN),
        ):
            ground_strip(mb, refl, ground, k, y0, y1, lift, mat, cell, float(MATERIAL_REFLECTANCE[mat]))
        _curb_face(mb, refl, ground, k, lay.road_lo, 0.0, r_lo)
        _curb_face(mb, refl, ground, k, lay.road_hi, 0.0, r_hi)
    if cut is not None:
        k = np.linspace(cut[0], cut[1], max(2, math.ceil((cut[1] - cut[0]) / cell) + 1))
        ground_strip(mb, refl, ground, k, lay.walk_lo[1] - far, lay.road_lo, 0.0, Material.ASPHALT, cell, asphalt)
        ground_strip(mb, refl, ground, k, lay.road_hi, lay.walk_hi[1] + far, 0.0, Material.ASPHALT, cell, asphalt)
        for x in cut:
            _curb_face_y(mb, refl, ground, x, lay.walk_lo[1] - far, lay.road_lo, 0.0, r_lo, cell)
            _curb_face_y(mb, refl, ground, x, lay.road_hi, lay.walk_hi[1] + far, 0.0, r_hi, cell)
