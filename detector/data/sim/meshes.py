"""Triangle meshes for the simulator: :class:`TriMesh` (one material per triangle) and :class:`MeshBuilder`.

:class:`MeshBuilder` accumulates primitives into one mesh, offsetting vertex indices as it goes: raw geometry, boxes
(axis-aligned, tapered, or any hexahedron), prisms extruded from a side profile, (tapered) cylinders, UV ellipsoids
with optional radial jitter (lumpy tree crowns) and thin rings (bicycle tyres). The unit circles and sphere and cylinder
faces behind them are cached per resolution. The static scene (:mod:`detector.data.sim.ground`,
:mod:`detector.data.sim.clutter`) and the class templates (:mod:`detector.data.sim.templates`) are built with it;
materials are in :mod:`detector.data.sim.materials`.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

__all__ = ["MeshBuilder", "TriMesh"]


@dataclass(frozen=True)
class TriMesh:
    """A triangle mesh with one material per triangle."""

    vertices: np.ndarray
    """(V, 3) float64 vertex positions."""
    triangles: np.ndarray
    """(T, 3) int32 vertex indices."""
    materials: np.ndarray
    """(T,) uint8 :class:`~detector.data.sim.materials.Material` per triangle."""

    @property
    def num_triangles(self) -> int:
        """Number of triangles."""
        return int(self.triangles.shape[0])


class MeshBuilder:
    """Accumulates primitives into one :class:`TriMesh` (vertex indices are offset automatically)."""

    def __init__(self) -> None:
        self._v: list[np.ndarray] = []
        self._f: list[np.ndarray] = []
        self._m: list[np.ndarray] = []
        self._n = 0
        self._t = 0

    @property
    def num_triangles(self) -> int:
        """Triangles added so far."""
        return self._t

    def add(self, vertices: np.ndarray, triangles: np.ndarray, materials: np.ndarray | int) -> None:
        """Add raw geometry; ``materials`` is one value or one per triangle."""
        v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
        f = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
        m = np.broadcast_to(np.asarray(materials, dtype=np.uint8), (f.shape[0],))
        self._v.append(v)
        self._f.append(f + self._n)
        self._m.append(np.array(m))
        self._n += v.shape[0]
        self._t += f.shape[0]

    def add_mesh(self, mesh: TriMesh) -> None:
        """Add a whole mesh."""
        self.add(mesh.vertices, mesh.triangles, mesh.materials)

    # -- primitives ----------------------------------------------------------------------------------------------------

    def hexahedron(self, c: np.ndarray, mats: tuple[int, ...] | int) -> None:
        """Eight corners in :func:`detector.boxes.corners` order (bottom 0-3, top 4-7); ``mats`` per face or one value.

        Faces: bottom, top, front (+x), back (-x), left (+y), right (-y).
        """
        quads = np.array([[0, 1, 2, 3], [4, 5, 6, 7], [0, 3, 7, 4], [1, 2, 6, 5], [0, 1, 5, 4], [3, 2, 6, 7]])
        tri = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]], axis=0)
        m6 = np.broadcast_to(np.asarray(mats, dtype=np.uint8), (6,))
        self.add(c, tri, np.concatenate([m6, m6]))

    def box(self, lo: tuple[float, float, float], hi: tuple[float, float, float], mats: tuple[int, ...] | int) -> None:
        """Axis-aligned box from its min and max corners."""
        x0, y0, z0 = lo
        x1, y1, z1 = hi
        c = np.array(
            [
                [x1, y1, z0],
                [x0, y1, z0],
                [x0, y0, z0],
                [x1, y0, z0],
                [x1, y1, z1],
                [x0, y1, z1],
                [x0, y0, z1],
                [x1, y0, z1],
            ]
        )
        self.hexahedron(c, mats)

    def tapered_box(
        self,
        bottom: tuple[float, float, float, float],
        top: tuple[float, float, float, float],
        z0: float,
        z1: float,
        mats: tuple[int, ...] | int,
    ) -> None:
        """Hexahedron between two axis-aligned rectangles ``(x0, x1, y0, y1)`` at heights ``z0`` and ``z1``."""
        bx0, bx1, by0, by1 = bottom
        tx0, tx1, ty0, ty1 = top
        c = np.array(
            [
                [bx1, by1, z0],
                [bx0, by1, z0],
                [bx0, by0, z0],
                [bx1, by0, z0],
                [tx1, ty1, z1],
                [tx0, ty1, z1],
                [tx0, ty0, z1],
                [tx1, ty0, z1],
            ]
        )
        self.hexahedron(c, mats)

    def prism_y(self, profile_xz: np.ndarray, y0: float, y1: float, side_mats: list[int] | int, cap_mat: int) -> None:
        """Extrude a convex polygon given in the x-z plane (in order around it) from ``y = y0`` to ``y = y1``.

        ``side_mats`` gives the material of the side quad of edge ``i -> i+1`` (one value for all).
        """
        p = np.asarray(profile_xz, dtype=np.float64)
        n = p.shape[0]
        v = np.concatenate(
            [np.stack([p[:, 0], np.full(n, y0), p[:, 1]], 1), np.stack([p[:, 0], np.full(n, y1), p[:, 1]], 1)]
        )
        caps = [[0, i, i + 1] for i in range(1, n - 1)] + [[n, n + i + 1, n + i] for i in range(1, n - 1)]
        sides = []
        for i in range(n):
            j = (i + 1) % n
            sides += [[i, j, n + j], [i, n + j, n + i]]
        sm = np.broadcast_to(np.asarray(side_mats, dtype=np.uint8), (n,))
        mats = np.concatenate([np.full(len(caps), cap_mat, np.uint8), np.repeat(sm, 2)])
        self.add(v, np.array(caps + sides), mats)

    def cylinder(
        self,
        p0: tuple[float, float, float],
        p1: tuple[float, float, float],
        r0: float,
        r1: float | None = None,
        *,
        segments: int = 10,
        mat: int,
        caps: bool = True,
    ) -> None:
        """A (possibly tapered) cylinder from ``p0`` (radius ``r0``) to ``p1`` (radius ``r1``, default ``r0``)."""
        a, b = np.asarray(p0, np.float64), np.asarray(p1, np.float64)
        axis = b - a
        length = math.sqrt(float(axis @ axis))
        if length < 1e-9:
            return
        w = axis / length
        # An orthonormal frame (u, v, w) without np.cross (hot path for trees and poles).
        if abs(w[2]) > 0.9:
            u = np.array([1.0, 0.0, 0.0]) - w[0] * w
        else:
            u = np.array([0.0, 0.0, 1.0]) - w[2] * w
        u /= math.sqrt(float(u @ u))
        v = np.array([w[1] * u[2] - w[2] * u[1], w[2] * u[0] - w[0] * u[2], w[0] * u[1] - w[1] * u[0]])
        cs = _unit_circle(segments)
        ring = cs[:, 0:1] * u + cs[:, 1:2] * v
        r1 = r0 if r1 is None else r1
        verts = np.concatenate([a + r0 * ring, b + r1 * ring, a[None], b[None]])
        self.add(verts, _cylinder_faces(segments, caps), mat)

    def ellipsoid(
        self,
        centre: tuple[float, float, float],
        radii: tuple[float, float, float],
        *,
        n_lat: int = 5,
        n_lon: int = 8,
        mat: int,
        jitter: np.ndarray | None = None,
    ) -> None:
        """A UV ellipsoid; ``jitter`` ((n_lat - 1) * n_lon + 2,) scales the vertices radially (lumpy tree crowns)."""
        unit, faces = _sphere_unit(n_lat, n_lon)
        if jitter is not None:
            unit = unit * jitter[:, None]
        self.add(np.asarray(centre, np.float64) + unit * np.asarray(radii, np.float64), faces, mat)

    def tyre(
        self,
        centre: tuple[float, float, float],
        radius: float,
        section: float,
        width: float,
        *,
        segments: int = 16,
        mat: int,
    ) -> None:
        """A thin ring (bicycle tyre) in the x-z plane: outer and inner bands plus the two annular sides."""
        c = np.asarray(centre, np.float64)
        ang = np.arange(segments) * (2 * math.pi / segments)
        dirs = np.stack([np.cos(ang), np.zeros_like(ang), np.sin(ang)], 1)
        y = np.array([0, width / 2, 0])
        ro, ri = radius, radius - section
        verts = np.concatenate([c + ro * dirs - y, c + ro * dirs + y, c + ri * dirs - y, c + ri * dirs + y])
        n = segments
        tri = []
        for i in range(n):
            j = (i + 1) % n
            for a0, a1 in ((0, n), (2 * n, 3 * n), (0, 2 * n), (n, 3 * n)):
                tri += [[a0 + i, a0 + j, a1 + j], [a0 + i, a1 + j, a1 + i]]
        self.add(verts, np.array(tri), mat)

    def build(self) -> TriMesh:
        """The accumulated mesh."""
        if not self._v:
            return TriMesh(np.zeros((0, 3)), np.zeros((0, 3), np.int32), np.zeros(0, np.uint8))
        return TriMesh(
            np.concatenate(self._v), np.concatenate(self._f).astype(np.int32), np.concatenate(self._m).astype(np.uint8)
        )


@functools.lru_cache(maxsize=32)
def _unit_circle(segments: int) -> np.ndarray:
    ang = np.arange(segments) * (2 * math.pi / segments)
    return np.stack([np.cos(ang), np.sin(ang)], 1)


@functools.lru_cache(maxsize=32)
def _cylinder_faces(n: int, caps: bool) -> np.ndarray:
    tri = []
    for i in range(n):
        j = (i + 1) % n
        tri += [[i, j, n + j], [i, n + j, n + i]]
        if caps:
            tri += [[2 * n, j, i], [2 * n + 1, n + i, n + j]]
    out = np.array(tri, dtype=np.int64)
    out.setflags(write=False)
    return out


@functools.lru_cache(maxsize=16)
def _sphere_unit(n_lat: int, n_lon: int) -> tuple[np.ndarray, np.ndarray]:
    lat = np.linspace(0, math.pi, n_lat + 1)[1:-1]
    lon = np.arange(n_lon) * (2 * math.pi / n_lon)
    sl, cl = np.sin(lat)[:, None], np.cos(lat)[:, None]
    ring = np.stack(
        [sl * np.cos(lon)[None], sl * np.sin(lon)[None], np.broadcast_to(cl, (len(lat), n_lon))], -1
    ).reshape(-1, 3)
    unit = np.concatenate([np.array([[0, 0, 1.0]]), ring, np.array([[0, 0, -1.0]])])
    tri = []
    top, bot = 0, unit.shape[0] - 1
    nr = len(lat)
    for j in range(n_lon):
        k = (j + 1) % n_lon
        tri.append([top, 1 + j, 1 + k])
        tri.append([bot, 1 + (nr - 1) * n_lon + k, 1 + (nr - 1) * n_lon + j])
    for i in range(nr - 1):
        for j in range(n_lon):
            k = (j + 1) % n_lon
            a, b = 1 + i * n_lon + j, 1 + i * n_lon + k
            c, d = 1 + (i + 1) * n_lon + j, 1 + (i + 1) * n_lon + k
            tri += [[a, c, d], [a, d, b]]
    unit.setflags(write=False)
    faces = np.array(tri, dtype=np.int64)
    faces.setflags(write=False)
    return unit, faces
