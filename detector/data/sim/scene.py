"""The scene model: what a generated street scene holds, and its assembly into one mesh for ray casting.

* :class:`SceneConfig`: the parameters of the street generator (:func:`detector.data.sim.street.generate_scene`);
* :class:`SceneObject`: one labelled-class object (class, 7-DoF box, template variant, tint, how it was placed);
* :class:`LaneMarking` and :class:`Scene`: the static mesh with its per-triangle reflectance, the objects, and what
  the return model needs (markings, carriageway, storey height, ground height, curvature);
* :func:`assemble`: the static mesh and every object's template instance (:mod:`detector.data.sim.templates`, placed
  :data:`BOX_SLACK_M` inside its labelled box) in one :class:`RaySceneArrays`, with per-triangle owner, material and
  reflectance, as :mod:`detector.data.sim.raycast` casts it.

Scenes are drawn by :mod:`detector.data.sim.street` and built by hand by :mod:`detector.data.sim.scenario`.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from detector.data.sim.materials import MATERIAL_REFLECTANCE, TINTED
from detector.data.sim.meshes import TriMesh
from detector.data.sim.templates import instance, object_template

__all__ = [
    "BOX_SLACK_M",
    "LaneMarking",
    "RaySceneArrays",
    "Scene",
    "SceneConfig",
    "SceneObject",
    "assemble",
]

BOX_SLACK_M = 0.04
"""Gap between an object's mesh and its labelled box on the sides and the top (two sigma of the range noise)."""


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
    slope_bias: tuple[float, float] = (0.0, 0.0)
    """Added to the drawn slope along x and across y: a sensor mounted with a pitch and roll sees the ground tilted by
    them (KITTI's rises 0.25-0.79 deg ahead in the real scans)."""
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
    roadside_clutter_per_100m: float = 0.0
    """Mean number of roadside clutter groups per 100 m of each sidewalk (hedges and bushes, low walls and guard
    rails, bollard rows, parked bicycles, utility cabinets), at the curb or the sidewalk's outer edge, all unlabelled;
    0: none (the nominal scenes). Real KITTI scans hold 4-7 times more unlabelled points 0.3-4 m above the ground
    within 20 m in the camera's view than the nominal scenes (``benchmarks/sim_vs_real.py``)."""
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
    """Class name, one of :data:`~detector.data.sim.placement.CLASSES`."""
    box: np.ndarray
    """(7,) float64 box (x, y, z, dx, dy, dz, heading) in the LiDAR frame; z is the gravity centre."""
    variant: int
    """Template variant (see :data:`detector.data.sim.templates.OBJECT_TEMPLATES`)."""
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
    """Signed curvature (1/m, positive = bending left) of the street; see :mod:`detector.data.sim.layout`."""
    info: dict[str, object] = field(default_factory=dict)
    """Layout summary (lanes, sides) for the side files."""

    def with_objects(self, objects: tuple[SceneObject, ...] | list[SceneObject]) -> Scene:
        """A copy with another object list."""
        return replace(self, objects=tuple(objects))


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
    """(T,) uint8 :class:`~detector.data.sim.materials.Material`."""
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
