"""Procedural street scenes: layout, ground, static clutter and traffic, all drawn from one random generator.

A scene is a street along the LiDAR's x axis, with the ego vehicle in a lane at the origin (so distances from the
sensor grow along the street, the situation of KITTI and Waymo frames, paper §IV-A). It is laid out straight in street
coordinates and then, half of the time, bent onto a gentle left or right curve (radius 150-800 m,
:func:`~detector.data.sim.layout.bend`), which also lets far objects show up beside the near ones instead of behind
them; half of the streets have a cross street 15-80 m ahead with cross traffic. :func:`generate_scene` draws, in order:

* **layout** (:mod:`detector.data.sim.layout`): lanes, markings, parking lanes, curbs, sidewalks, what lines each
  side, the cross street;
* **ground** (:mod:`detector.data.sim.ground`): a height field with a gentle slope (up to ``max_slope``),
  low-frequency undulation and small-scale roughness, meshed in strips; road (with lane markings: dashed between lanes
  of one direction, solid centre and edge lines), optional parking lanes, raised sidewalks behind vertical curbs, and a
  verge on each side;
* **static clutter** (:mod:`detector.data.sim.clutter`): building façades with gaps, setbacks and (through the return
  model) windows; walls or fences with trees behind them; open terrain with trees and bushes; street lights, sign
  poles and bins on the sidewalks;
* **objects** (:mod:`detector.data.sim.placement`, :class:`~detector.data.sim.scene.SceneObject`): parked vehicles in
  the parking lanes, moving traffic in both directions, cyclists near the kerb, pedestrians on the sidewalks and on
  crossings. Sizes follow KITTI-like statistics (:data:`~detector.data.sim.placement.SIZE_STATS`); placements are
  rejected when their footprints (plus a margin, :mod:`detector.data.sim.footprints`) would touch anything already
  placed, so objects never intersect each other, the static clutter or the ego vehicle, and they stand on the ground.

Everything is a pure function of the random generator and the :class:`~detector.data.sim.scene.SceneConfig`, so a
scene is reproducible from its seed. Meshes are assembled by :func:`detector.data.sim.scene.assemble`; ray casting
lives in :mod:`detector.data.sim.raycast`.
"""

from __future__ import annotations

import numpy as np

from detector.data.sim.clutter import static_clutter
from detector.data.sim.footprints import Occupancy, wrap_angle
from detector.data.sim.ground import ground_mesh, make_ground
from detector.data.sim.layout import bend, draw_cross_street, draw_layout
from detector.data.sim.meshes import MeshBuilder, TriMesh
from detector.data.sim.placement import place_objects
from detector.data.sim.scene import Scene, SceneConfig, SceneObject

__all__ = ["generate_scene"]


def generate_scene(cfg: SceneConfig, rng: np.random.Generator, ground_z0: float = -1.73) -> Scene:
    """Draw one street scene (module docstring) from ``rng``.

    Args:
        cfg: scene parameters.
        rng: the random generator (consumed; the scene is a pure function of its state and ``cfg``).
        ground_z0: ground height below the sensor (minus the sensor's mount height).
    """
    lay = draw_layout(cfg, rng)
    ground = make_ground(cfg, ground_z0, rng)
    lay.cross = cut = draw_cross_street(cfg, rng)
    mb = MeshBuilder()
    refl: list[np.ndarray] = []
    occ = Occupancy()
    e = cfg.ego_box
    occ.add(e[0], e[1], e[3], e[4], e[6])
    ground_mesh(mb, refl, ground, cfg, lay, cut)
    static_clutter(mb, refl, ground, cfg, lay, rng, occ, cut)
    static = mb.build()
    static_refl = np.concatenate(refl).astype(np.float32)
    if static_refl.shape[0] != static.num_triangles:  # pragma: no cover - internal consistency
        raise AssertionError(f"reflectance table {static_refl.shape[0]} != triangles {static.num_triangles}")
    objects = place_objects(cfg, lay, ground, occ, rng)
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
    """Bend a straight street onto an arc (:func:`~detector.data.sim.layout.bend`); objects move rigidly, turning too.

    Boxes stay rigid while the space between them is bent slightly, so the footprints are checked again in the LiDAR
    frame and any object that would now come closer than half the margin to an earlier one is dropped.
    """
    v = static.vertices
    x, y, _ = bend(v[:, 0], v[:, 1], kappa)
    static = TriMesh(np.stack([x, y, v[:, 2]], 1), static.triangles, static.materials)
    out: list[SceneObject] = []
    occ = Occupancy()
    for o in objects:
        b = o.box.copy()
        bx, by, th = bend(b[0:1], b[1:2], kappa)
        b[0], b[1] = float(bx[0]), float(by[0])
        b[6] = wrap_angle(float(b[6] + th[0]))
        if occ.free(b[0], b[1], b[3], b[4], b[6], margin / 2):
            occ.add(b[0], b[1], b[3], b[4], b[6])
            out.append(o.with_box(b))
    return static, out
