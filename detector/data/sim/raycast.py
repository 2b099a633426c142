"""Ray casting of a :class:`~detector.data.sim.scene.Scene` with Open3D (``open3d.t.geometry.RaycastingScene``).

:class:`RayCaster` puts every triangle of the scene in one Embree BVH; one ``cast_rays`` call traces a full revolution
of the sensor (first hits), and the hit's primitive id gives its owner (an object index or static geometry), material
and reflectance. The return model of :mod:`detector.data.sim.sensor` then turns hits into points, after two material
effects that depend on the hit position: painted road markings on asphalt, and windows on façades.

Occlusion is measured per object as the fraction of *its own rays* that something else intercepts first: its own rays
are the sensor rays that intersect the object's mesh at all (found with ``list_intersections`` on the rays of the
object's angular window), its visible rays those whose first hit is the object. Open3D is imported lazily here.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from detector.data.sim.layout import unbend
from detector.data.sim.materials import MATERIAL_DROPOUT, MATERIAL_REFLECTANCE, Material
from detector.data.sim.scene import RaySceneArrays, Scene, assemble
from detector.data.sim.sensor import SensorConfig, blocked_rays, ray_directions, simulate_returns

__all__ = ["MISS", "RayCaster", "Scan", "window_bounds", "window_rays"]

MISS = -2
"""First-hit owner of a ray that hits nothing."""

_RAY_CACHE: dict[tuple, object] = {}


@dataclass(frozen=True, eq=False)
class Scan:
    """One simulated revolution."""

    points: np.ndarray
    """(N, 4) float32 x, y, z, intensity in the LiDAR frame (KITTI ``.bin`` layout), in scan order."""
    ring: np.ndarray
    """(N,) int16 ring (beam) of each point, 0 = top beam."""
    ray_index: np.ndarray
    """(N,) int64 index of each point's ray in :func:`~detector.data.sim.sensor.ray_directions`."""
    owner: np.ndarray
    """(N,) int32 object index of each point (-1: static geometry)."""
    material: np.ndarray
    """(N,) uint8 :class:`~detector.data.sim.materials.Material` of each point."""
    first_hit_owner: np.ndarray
    """(R,) int32 owner of every ray's first hit before the return model (-1 static, -2 nothing hit)."""
    timings: dict[str, float] = field(default_factory=dict)
    """Wall time of the stages, seconds (``bvh``, ``cast``, ``post``)."""


def window_bounds(sensor: SensorConfig, boxes: np.ndarray, margin_deg: float = 0.3) -> np.ndarray:
    """Angular windows of 7-DoF boxes on the sensor's ray grid (plus a margin), vectorised.

    Every ray that can intersect anything inside a box lies in its window: the rings whose elevation is within the
    box's elevation extent (from its nearest and farthest horizontal distance) and the columns within its azimuth extent
    (from its corners). Boxes containing the sensor's vertical axis are not supported (nothing is placed there).

    Returns:
        (K, 4) int64: first ring, last ring, first column, last column (columns may run past the ends and wrap
        modulo ``num_columns``; an empty ring range has first > last).
    """
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
    hx, hy = b[:, 3] / 2, b[:, 4] / 2
    sx = np.array([1.0, -1.0, -1.0, 1.0])
    sy = np.array([1.0, 1.0, -1.0, -1.0])
    lx, ly = sx[None] * hx[:, None], sy[None] * hy[:, None]
    cx = c[:, None] * lx - s[:, None] * ly + b[:, 0:1]
    cy = s[:, None] * lx + c[:, None] * ly + b[:, 1:2]
    px = -(b[:, 0] * c + b[:, 1] * s)  # the sensor in each box frame
    py = -(-b[:, 0] * s + b[:, 1] * c)
    qx, qy = np.clip(px, -hx, hx), np.clip(py, -hy, hy)
    d_min = np.maximum(np.hypot(px - qx, py - qy), 1e-3)
    d_max = np.hypot(cx, cy).max(1)
    z_top, z_bot = b[:, 2] + b[:, 5] / 2, b[:, 2] - b[:, 5] / 2
    e_max = np.arctan2(z_top, np.where(z_top > 0, d_min, d_max))
    e_min = np.arctan2(z_bot, np.where(z_bot < 0, d_min, d_max))
    m = math.radians(margin_deg)
    neg = -np.radians(np.asarray(sensor.elevation_deg))  # increasing
    r0 = np.searchsorted(neg, -(e_max + m), side="left")
    r1 = np.searchsorted(neg, -(e_min - m), side="right") - 1
    az_c = np.arctan2(b[:, 1], b[:, 0])
    rel = _wrap(np.arctan2(cy, cx) - az_c[:, None])
    step = 2 * math.pi / sensor.num_columns
    j0 = np.floor((az_c + rel.min(1) - m + math.pi) / step).astype(np.int64)
    j1 = np.ceil((az_c + rel.max(1) + m + math.pi) / step).astype(np.int64)
    return np.stack([r0, r1, j0, j1], 1).astype(np.int64)


def window_rays(sensor: SensorConfig, bounds: np.ndarray, stride: int = 1) -> np.ndarray:
    """Ray indices of one window from :func:`window_bounds` (every ``stride``-th ring and column)."""
    r0, r1, j0, j1 = (int(v) for v in bounds)
    if r1 < r0:
        return np.zeros(0, np.int64)
    n = sensor.num_columns
    rings = np.arange(r0, r1 + 1, stride, dtype=np.int64)
    cols = np.arange(j0, min(j1, j0 + n - 1) + 1, stride, dtype=np.int64) % n
    return (rings[:, None] * n + cols[None, :]).ravel()


def _ring_of_ray(sensor: SensorConfig) -> np.ndarray:
    key = ("ring", sensor.num_rings, sensor.num_columns)
    if key not in _RAY_CACHE:
        _RAY_CACHE[key] = np.repeat(np.arange(sensor.num_rings, dtype=np.int64), sensor.num_columns)
    return _RAY_CACHE[key]  # type: ignore[return-value]


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


class RayCaster:
    """An Open3D ray-casting scene built from a :class:`Scene` (all triangles in one geometry)."""

    def __init__(self, scene: Scene, arrays: RaySceneArrays | None = None) -> None:
        import open3d as o3d  # lazy: heavy, and only the simulator needs it

        self._o3c = o3d.core
        t0 = time.perf_counter()
        self.scene = scene
        self.arrays = assemble(scene) if arrays is None else arrays
        self._rc = o3d.t.geometry.RaycastingScene()
        self._rc.add_triangles(
            o3d.core.Tensor(np.ascontiguousarray(self.arrays.vertices)),
            o3d.core.Tensor(np.ascontiguousarray(self.arrays.triangles)),
        )
        self.assemble_s = time.perf_counter() - t0

    def _rays(self, dirs: np.ndarray) -> object:
        rays = np.zeros((dirs.shape[0], 6), np.float32)
        rays[:, 3:] = dirs
        return self._o3c.Tensor(rays)

    def _sensor_rays(self, sensor: SensorConfig) -> object:
        key = (tuple(sensor.elevation_deg), sensor.num_columns)
        if key not in _RAY_CACHE:
            if len(_RAY_CACHE) > 4:
                _RAY_CACHE.clear()
            _RAY_CACHE[key] = self._rays(ray_directions(sensor))
        return _RAY_CACHE[key]

    def cast(self, sensor: SensorConfig, rng: np.random.Generator) -> Scan:
        """Trace one revolution of ``sensor`` and apply the return model; ``rng`` drives noise and dropout."""
        dirs = ray_directions(sensor)
        t0 = time.perf_counter()
        ans = self._rc.cast_rays(self._sensor_rays(sensor))
        t_hit = ans["t_hit"].numpy()
        prim = ans["primitive_ids"].numpy()
        normals = ans["primitive_normals"].numpy()
        t1 = time.perf_counter()
        # Work on every ray (misses get t = 0 and are dropped at the end): cheaper than gathering the hits first.
        hit = np.isfinite(t_hit)
        blocked = blocked_rays(sensor)
        if blocked is not None:
            hit &= ~blocked  # the vehicle's own body (SensorConfig.ego_occluder) stops these rays
        tri = np.where(hit, prim, 0).astype(np.int64)
        owner_all = np.where(hit, self.arrays.owner[tri], MISS).astype(np.int32)
        t = np.where(hit, t_hit, 0.0).astype(np.float32)
        mat = self.arrays.material[tri]
        refl = self.arrays.reflectance[tri]
        refl, glassy = self._material_effects(dirs * t[:, None], normals, mat, refl)
        cos_inc = np.abs(dirs[:, 0] * normals[:, 0] + dirs[:, 1] * normals[:, 1] + dirs[:, 2] * normals[:, 2])
        ring = _ring_of_ray(sensor)
        keep, measured, inten = simulate_returns(t, cos_inc, refl, sensor, rng, ring, MATERIAL_DROPOUT[glassy])
        if sensor.foliage_depth_m > 0:  # returns from inside bushes and crowns (no draw otherwise: bit-identical)
            leaf = np.nonzero(keep & hit & (mat == Material.FOLIAGE))[0]
            measured[leaf] += rng.exponential(sensor.foliage_depth_m, leaf.size)
            keep[leaf] &= measured[leaf] <= sensor.max_range_m
        k = np.nonzero(keep & hit)[0]
        pts = np.empty((k.shape[0], 4), np.float32)
        pts[:, :3] = np.take(dirs, k, axis=0) * measured[k, None]  # np.take: much faster than fancy indexing
        pts[:, 3] = inten[k]
        mat = mat[k]
        t2 = time.perf_counter()
        return Scan(
            points=pts,
            ring=ring[k].astype(np.int16),
            ray_index=k,
            owner=owner_all[k],
            material=mat,
            first_hit_owner=owner_all,
            timings={"cast": t1 - t0, "post": t2 - t1},
        )

    def _material_effects(
        self, p: np.ndarray, n: np.ndarray, mat: np.ndarray, refl: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Road markings on asphalt and windows on façades: returns (reflectance, effective material) per hit.

        Both patterns live in street coordinates (:func:`~detector.data.sim.layout.unbend` for curved streets).
        """
        sc = self.scene
        refl = refl.copy()
        eff = mat.copy()
        asphalt = np.nonzero(mat == Material.ASPHALT)[0]
        if asphalt.size and sc.markings:
            pa = np.take(p, asphalt, axis=0)
            x, y = unbend(pa[:, 0], pa[:, 1], sc.curvature)
            ys = np.sort(np.array([m.y for m in sc.markings]))
            lines = sorted(sc.markings, key=lambda m: m.y)
            j = np.clip(np.searchsorted(ys, y), 1, len(ys) - 1) if len(ys) > 1 else np.zeros(y.size, np.int64)
            # nearest line of the two neighbours (lines are >= 0.24 m apart, wider than twice any half width)
            pick = np.where(np.abs(y - ys[j]) < np.abs(y - ys[j - 1]), j, j - 1) if len(ys) > 1 else j
            cand = np.nonzero(np.abs(y - ys[pick]) < 0.2)[0]
            if cand.size:
                painted = np.zeros(cand.size, bool)
                x_c, y_c, l_c = x[cand], y[cand], pick[cand]
                for li, m in enumerate(lines):
                    on = (l_c == li) & (np.abs(y_c - m.y) < m.half_width_m)
                    if m.dash_period_m > 0:
                        on &= np.mod(x_c - m.dash_phase_m, m.dash_period_m) < m.dash_on_m
                    painted |= on
                refl[asphalt[cand[painted]]] = MATERIAL_REFLECTANCE[Material.MARKING]
        facade = np.nonzero(mat == Material.FACADE)[0]
        if facade.size:
            pf = np.take(p, facade, axis=0)
            nf = np.take(n, facade, axis=0)
            s_, t_ = unbend(pf[:, 0], pf[:, 1], sc.curvature)
            if sc.curvature != 0.0:  # the normal in street coordinates
                th = sc.curvature * s_
                c, s = np.cos(th), np.sin(th)
                nx, ny = c * nf[:, 0] + s * nf[:, 1], -s * nf[:, 0] + c * nf[:, 1]
            else:
                nx, ny = nf[:, 0], nf[:, 1]
            along = np.where(np.abs(ny) >= np.abs(nx), s_, t_)
            zr = pf[:, 2] - sc.ground_z0
            fh = sc.floor_height_m
            frac = np.mod(zr, fh) / fh
            a3 = np.mod(along, 3.0)
            win = (frac > 0.3) & (frac < 0.82) & (a3 > 0.7) & (a3 < 2.4) & (zr > 0.5)
            refl[facade[win]] = MATERIAL_REFLECTANCE[Material.WINDOW]
            eff[facade[win]] = Material.WINDOW
        return refl, eff

    def occlusion(
        self, sensor: SensorConfig, first_hit_owner: np.ndarray, object_ids: np.ndarray, max_rays: int = 1500
    ) -> tuple[np.ndarray, np.ndarray]:
        """Fraction of each listed object's own rays that something else intercepts first.

        An object's own rays are the sensor rays that intersect its mesh when nothing else is there
        (``list_intersections``); the visible ones are those whose first hit (``first_hit_owner``) is the object.
        Windows larger than ``max_rays`` are sampled on a regular sub-grid (every ``s``-th ring and column), which
        leaves the fraction unbiased and keeps near objects cheap; far objects, whose windows are small, are exact.

        Args:
            sensor: the sensor of the scan.
            first_hit_owner: (R,) :attr:`Scan.first_hit_owner` of the scan.
            object_ids: (K,) indices into ``scene.objects``.
            max_rays: window size above which the window is sub-sampled.

        Returns:
            ``(blocked_fraction (K,) float64 in [0, 1] (1 where the object has no own ray), own_rays (K,) int64)``, the
            own-ray count scaled back to the full grid where the window was sub-sampled.
        """
        object_ids = np.asarray(object_ids, dtype=np.int64)
        k = object_ids.size
        if k == 0:
            return np.zeros(0), np.zeros(0, np.int64)
        boxes = np.stack([self.scene.objects[i].box for i in object_ids])
        bounds = window_bounds(sensor, boxes)
        sizes = np.maximum(bounds[:, 1] - bounds[:, 0] + 1, 0) * (bounds[:, 3] - bounds[:, 2] + 1)
        strides = np.maximum(1, np.ceil(np.sqrt(sizes / max_rays))).astype(np.int64)
        rays, tags = [], []
        for j in range(k):
            r = window_rays(sensor, bounds[j], int(strides[j]))
            rays.append(r)
            tags.append(np.full(r.size, j, np.int64))
        ray_idx, tag = np.concatenate(rays), np.concatenate(tags)
        if ray_idx.size == 0:
            return np.ones(k), np.zeros(k, np.int64)
        li = self._rc.list_intersections(self._rays(ray_directions(sensor)[ray_idx]))
        hit_ray = li["ray_ids"].numpy().astype(np.int64)
        hit_owner = self.arrays.owner[li["primitive_ids"].numpy().astype(np.int64)]
        own_hit = hit_owner == object_ids[tag[hit_ray]]
        own_rays = np.unique(hit_ray[own_hit])
        own = np.bincount(tag[own_rays], minlength=k)
        visible = first_hit_owner[ray_idx[own_rays]] == object_ids[tag[own_rays]]
        vis = np.bincount(tag[own_rays][visible], minlength=k)
        with np.errstate(invalid="ignore", divide="ignore"):
            frac = np.where(own > 0, 1.0 - vis / np.maximum(own, 1), 1.0)
        return np.clip(frac, 0.0, 1.0), (own * strides**2).astype(np.int64)
