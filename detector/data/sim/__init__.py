"""LiDAR scene simulator: ray-cast street scenes with exact labels, written as KITTI-format datasets.

``python -m detector.data.sim --out DIR --frames N --seed S [--split-val 0.2] [--preset kitti|waymo|hdl32]``
(see :mod:`detector.data.sim.cli`). Modules:

* sensor and surfaces: :mod:`~detector.data.sim.sensor` (beam tables, return model), :mod:`~detector.data.sim.materials`
  (reflectance, dropout), :mod:`~detector.data.sim.meshes` (triangle meshes, primitives),
  :mod:`~detector.data.sim.templates` (class meshes);
* scenes: :mod:`~detector.data.sim.scene` (the scene model, assembly for ray casting), :mod:`~detector.data.sim.street`
  (procedural streets, drawn with :mod:`~detector.data.sim.layout`, :mod:`~detector.data.sim.ground`,
  :mod:`~detector.data.sim.clutter`, :mod:`~detector.data.sim.placement` and :mod:`~detector.data.sim.footprints`) and
  :mod:`~detector.data.sim.scenario` (controlled experiments, range sweeps);
* frames and datasets: :mod:`~detector.data.sim.raycast` (Open3D ray casting), :mod:`~detector.data.sim.dataset`
  (presets, labels, side files) and :mod:`~detector.data.sim.writer` (dataset folders, resuming, splits).

Only numpy and torch are imported with this package; Open3D is imported when a scene is first ray-cast.
"""

from __future__ import annotations

from detector.data.sim.cli import main
from detector.data.sim.dataset import PRESETS, SimConfig, SimFrame, dataset_preset, simulate_frame, simulate_scene
from detector.data.sim.scenario import ObjectSpec, Occluder, range_sweep, simulate_scenario
from detector.data.sim.scene import SceneConfig
from detector.data.sim.sensor import SENSOR_PRESETS, SensorConfig, sensor_preset
from detector.data.sim.street import generate_scene
from detector.data.sim.writer import write_dataset

__all__ = [
    "PRESETS",
    "SENSOR_PRESETS",
    "ObjectSpec",
    "Occluder",
    "SceneConfig",
    "SensorConfig",
    "SimConfig",
    "SimFrame",
    "dataset_preset",
    "generate_scene",
    "main",
    "range_sweep",
    "sensor_preset",
    "simulate_frame",
    "simulate_scenario",
    "simulate_scene",
    "write_dataset",
]
