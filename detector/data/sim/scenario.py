"""Controlled scenes for experiments: chosen objects at chosen ranges and azimuths, optionally behind occluders.

The background is flat, slightly rough ground (no clutter), so that every point on an object comes from the object
itself and the only occlusion is the one asked for. Frames are labelled exactly like dataset frames
(:func:`detector.data.sim.dataset.simulate_scene`), so ``frame.info["objects"]`` gives points in box, distance and
occlusion for score-vs-range and DADCS-density-vs-range plots (paper §III-C: point density falls with the distance to
the sensor)::

    from detector.data.sim import ObjectSpec, Occluder, range_sweep, simulate_scenario

    frames = range_sweep("Car", distances=range(5, 80, 5))          # the same car from 5 m to 75 m
    f = simulate_scenario([ObjectSpec("Pedestrian", distance_m=20, azimuth_deg=10)],
                          occluders=[Occluder(distance_m=12, azimuth_deg=10, width_m=0.8)])
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from detector.data.sim.dataset import SimConfig, SimFrame, dataset_preset, simulate_scene
from detector.data.sim.footprints import Occupancy
from detector.data.sim.ground import flat_ground, ground_strip
from detector.data.sim.materials import MATERIAL_REFLECTANCE, Material
from detector.data.sim.meshes import MeshBuilder
from detector.data.sim.placement import SIZE_STATS
from detector.data.sim.scene import Scene, SceneObject
from detector.data.sim.templates import template_count

__all__ = ["ObjectSpec", "Occluder", "range_sweep", "scenario_scene", "simulate_scenario"]


@dataclass(frozen=True)
class ObjectSpec:
    """One object to place; its box centre is at ``distance_m`` and ``azimuth_deg`` from the sensor, on the ground."""

    cls: str = "Car"
    """Class: Car, Van, Truck, Pedestrian or Cyclist."""
    distance_m: float = 20.0
    """Horizontal distance of the box centre from the sensor."""
    azimuth_deg: float = 0.0
    """Direction of the box centre, counter-clockwise from the LiDAR's +x (forward)."""
    heading_deg: float = 0.0
    """Object heading, counter-clockwise from +x (0: driving away from the sensor, 90: crossing to the left)."""
    size: tuple[float, float, float] | None = None
    """(dx, dy, dz) metres; None: the class mean of :data:`~detector.data.sim.placement.SIZE_STATS`."""
    variant: int = 0
    """Template variant (shape or pose)."""
    reflectance: float = 0.3
    """Reflectance of the paint or clothing."""


@dataclass(frozen=True)
class Occluder:
    """A wall segment standing on the ground, facing the sensor, centred at ``distance_m`` and ``azimuth_deg``."""

    distance_m: float
    """Horizontal distance of the wall's centre."""
    azimuth_deg: float = 0.0
    """Direction of the wall's centre."""
    width_m: float = 1.5
    """Extent across the line of sight."""
    height_m: float = 1.2
    """Height above the ground."""
    thickness_m: float = 0.2
    """Extent along the line of sight."""
    reflectance: float = 0.3
    """Surface reflectance."""


def scenario_scene(
    objects: Sequence[ObjectSpec],
    occluders: Sequence[Occluder] = (),
    ground_z0: float = -1.73,
    rng: np.random.Generator | None = None,
) -> Scene:
    """A :class:`~detector.data.sim.scene.Scene` with the given objects and occluders on flat ground.

    Raises:
        ValueError: unknown class, bad variant, or two footprints (objects, occluders, the ego vehicle) that overlap.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    mb = MeshBuilder()
    refl: list[np.ndarray] = []
    ground = flat_ground(ground_z0, rng)
    occ = Occupancy()
    occ.add(-0.6, 0.0, 4.8, 2.0, 0.0)  # the ego vehicle
    xk = np.arange(-80.0, 130.0 + 1e-9, 2.0)
    asphalt = float(MATERIAL_REFLECTANCE[Material.ASPHALT])
    ground_strip(mb, refl, ground, xk, -70.0, 70.0, 0.0, Material.ASPHALT, 2.0, asphalt)
    for o in occluders:
        a = math.radians(o.azimuth_deg)
        cx, cy = o.distance_m * math.cos(a), o.distance_m * math.sin(a)
        if not occ.free(cx, cy, o.thickness_m, o.width_m, a, 0.0):
            raise ValueError(f"occluder at {o.distance_m} m, {o.azimuth_deg} deg overlaps something already placed")
        occ.add(cx, cy, o.thickness_m, o.width_m, a)
        zg = ground.at(cx, cy)
        c, s = math.cos(a), math.sin(a)
        hx, hy = o.thickness_m / 2, o.width_m / 2
        xy = [(cx + c * lx - s * ly, cy + s * lx + c * ly) for lx, ly in ((hx, hy), (-hx, hy), (-hx, -hy), (hx, -hy))]
        corners8 = np.array([(x, y, zg - 0.05) for x, y in xy] + [(x, y, zg + o.height_m) for x, y in xy])
        t0 = mb.num_triangles
        mb.hexahedron(corners8, Material.WALL)
        refl.append(np.full(mb.num_triangles - t0, o.reflectance, np.float32))
    placed = []
    for spec in objects:
        if spec.cls not in SIZE_STATS:
            raise ValueError(f"unknown class {spec.cls!r}; known: {', '.join(SIZE_STATS)}")
        if not 0 <= spec.variant < template_count(spec.cls):
            raise ValueError(f"{spec.cls} has variants 0..{template_count(spec.cls) - 1}, got {spec.variant}")
        size = spec.size if spec.size is not None else tuple(m for m, _ in SIZE_STATS[spec.cls])
        a = math.radians(spec.azimuth_deg)
        cx, cy = spec.distance_m * math.cos(a), spec.distance_m * math.sin(a)
        h = math.radians(spec.heading_deg)
        if not occ.free(cx, cy, size[0], size[1], h, 0.0):
            raise ValueError(
                f"{spec.cls} at {spec.distance_m} m, {spec.azimuth_deg} deg overlaps something already "
                "placed (another object, an occluder or the ego vehicle)"
            )
        occ.add(cx, cy, size[0], size[1], h)
        box = np.array([cx, cy, ground.at(cx, cy) + size[2] / 2, *size, math.remainder(h, 2 * math.pi)])
        placed.append(SceneObject(spec.cls, box, spec.variant, float(spec.reflectance), "scenario"))
    static = mb.build()
    info = {
        "scenario": [spec.__dict__ | {"size": list(spec.size) if spec.size else None} for spec in objects],
        "occluders": [o.__dict__ for o in occluders],
    }
    return Scene(static, np.concatenate(refl), tuple(placed), (), (-70.0, 70.0), 3.2, ground_z0, info=info)


def _config(preset: str | SimConfig) -> SimConfig:
    return dataset_preset(preset) if isinstance(preset, str) else preset


def simulate_scenario(
    objects: Sequence[ObjectSpec],
    occluders: Sequence[Occluder] = (),
    *,
    preset: str | SimConfig = "kitti",
    seed: int = 0,
    frame_id: str = "000000",
) -> SimFrame:
    """Ray-cast and label a controlled scene (module docstring).

    Args:
        objects: what to place.
        occluders: walls to put in front of them.
        preset: dataset preset name or config (sensor and labelling rules; ``kitti`` labels only what the camera sees).
        seed: drives the ground roughness, range noise and dropout.
        frame_id: id written into the frame's side information.
    """
    config = _config(preset)
    rng = np.random.default_rng([int(seed), 0x5CE7A])
    scene = scenario_scene(objects, occluders, -config.sensor.mount_height_m, rng)
    return simulate_scene(config, scene, rng, frame_id, meta={"seed": int(seed)})


def range_sweep(
    cls: str = "Car",
    distances: Iterable[float] = tuple(range(5, 80, 5)),
    *,
    azimuth_deg: float = 0.0,
    heading_deg: float = 0.0,
    size: tuple[float, float, float] | None = None,
    variant: int = 0,
    reflectance: float = 0.3,
    occluder: Occluder | None = None,
    preset: str | SimConfig = "kitti",
    seed: int = 0,
) -> list[SimFrame]:
    """The same object at each distance (default 5, 10, ..., 75 m), one frame per distance.

    The object keeps its size, shape, paint and heading; each frame has its own noise (``seed`` + frame number). An
    ``occluder`` (if given) stays where it is in every frame.
    """
    frames = []
    for k, d in enumerate(distances):
        spec = ObjectSpec(cls, float(d), azimuth_deg, heading_deg, size, variant, reflectance)
        occ = (occluder,) if occluder is not None else ()
        frames.append(simulate_scenario([spec], occ, preset=preset, seed=seed + k, frame_id=f"{k:06d}"))
    return frames
