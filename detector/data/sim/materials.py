"""Surface materials of the simulated scenes and what they do to a LiDAR return.

Every triangle of a scene carries a :class:`Material`. Its reflectance (:data:`MATERIAL_REFLECTANCE`, in [0, 1]) sets
the intensity of a return through the return model of :mod:`detector.data.sim.sensor`, except for the :data:`TINTED`
materials (paint, clothing, façades, cargo, walls), whose reflectance is drawn per object or building; specular and
transmissive surfaces (glass, windows, foliage) lose some returns on top of the sensor's own dropout
(:data:`MATERIAL_DROPOUT`). Road markings and windows are not meshed: by the hit's position,
:mod:`detector.data.sim.raycast` gives asphalt hits on a marking the reflectance of :attr:`Material.MARKING` and
turns façade hits on a window into :attr:`Material.WINDOW`.
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np

__all__ = ["MATERIAL_DROPOUT", "MATERIAL_REFLECTANCE", "TINTED", "Material"]


class Material(IntEnum):
    """Surface materials; their reflectance is in :data:`MATERIAL_REFLECTANCE`."""

    ASPHALT = 0
    MARKING = 1
    CONCRETE = 2
    CURB = 3
    TERRAIN = 4
    FACADE = 5
    WINDOW = 6
    FOLIAGE = 7
    BARK = 8
    METAL = 9
    SIGN = 10
    PAINT = 11
    CAR_GLASS = 12
    TIRE = 13
    RETRO = 14
    CLOTH = 15
    SKIN = 16
    BIKE = 17
    CARGO = 18
    WALL = 19


MATERIAL_REFLECTANCE = np.array(
    [
        0.30,  # ASPHALT
        0.65,  # MARKING (road paint, retro-reflective beads)
        0.36,  # CONCRETE (sidewalk)
        0.38,  # CURB
        0.30,  # TERRAIN (grass, soil)
        0.30,  # FACADE (tinted per building)
        0.06,  # WINDOW
        0.34,  # FOLIAGE
        0.24,  # BARK
        0.32,  # METAL (poles)
        0.90,  # SIGN (retro-reflective)
        0.30,  # PAINT (tinted per vehicle)
        0.15,  # CAR_GLASS (returns mostly come from the cabin behind the glass)
        0.06,  # TIRE
        0.95,  # RETRO (plates, lights)
        0.25,  # CLOTH (tinted per person)
        0.36,  # SKIN
        0.28,  # BIKE
        0.45,  # CARGO (tinted per truck)
        0.30,  # WALL
    ],
    dtype=np.float32,
)
"""Reflectance in [0, 1] of each :class:`Material` (index = material value)."""

MATERIAL_DROPOUT = np.zeros(len(Material), dtype=np.float32)
"""Extra probability, per :class:`Material`, that a return is lost (specular or transmissive surfaces)."""
MATERIAL_DROPOUT[Material.CAR_GLASS] = 0.5
MATERIAL_DROPOUT[Material.WINDOW] = 0.7
MATERIAL_DROPOUT[Material.FOLIAGE] = 0.15

TINTED = (Material.PAINT, Material.CLOTH, Material.FACADE, Material.CARGO, Material.WALL)
"""Materials whose reflectance is replaced by a per-instance value."""
