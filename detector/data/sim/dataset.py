"""Simulated frames with exact KITTI labels: the dataset presets, the labelling rules and the side information.

Each frame is a pure function of ``(preset, seed, frame index)``: its random generator is
``numpy.random.default_rng([seed, index])``, so frames can be generated in any order, resumed or produced in parallel
and still come out byte-identical. Writing frames as a KITTI-layout dataset folder is :mod:`detector.data.sim.writer`.

Labels (one ``label_2`` line per labelled object, camera frame through the fixed calibration
:meth:`detector.data.calibration.Calibration.kitti_like`, written to every ``calib/*.txt``):

* **3D box**: the object's box is first rounded the way the label file stores it (location, dimensions and
  ``rotation_y`` to 0.01) and converted back with :func:`detector.data.kitti.labels_to_lidar`; the mesh is placed in
  that box. So the box a reader recovers from the label file is *bit for bit* the box the object was simulated in,
  and the point counts of the side file are exactly what :func:`detector.boxes.count_points_in_boxes` finds for it.
* **2D box**: the 3D box clipped to the camera's near plane (0.1 m), projected with ``P2``; ``bbox`` is its extent
  clipped to the 1242 x 375 image, and ``truncated`` the fraction of the unclipped extent's area outside the image.
* **occluded**: from the fraction ``f`` of the object's own LiDAR rays (rays that would hit it if it were alone) that
  something else intercepts first: 0 if ``f < 0.1``, 1 if ``f < 0.5``, 2 if ``f < 0.9``, else 3.
* **which objects**: those with at least ``min_returns`` LiDAR returns on their own surface (5 for the ``kitti``
  presets, 1 for ``waymo``); the ``kitti`` presets further require the object to appear in the camera image
  (``truncated < max_truncation``), like KITTI, and write the image regions of objects with 1-4 returns as
  ``DontCare`` lines (after the objects, as KITTI does); the ``waymo`` preset labels all around (objects outside the
  image get ``bbox = (0, 0, 0, 0)`` and ``truncated = 1``).

Side file ``training/sim_info/<id>.json`` (one per frame, :attr:`SimFrame.info`; written last, so its presence marks
a complete frame)::

    {
      "format": "pop-rcnn-sim-info/1",
      "frame_id": "000000", "preset": "kitti", "seed": 0, "frame_index": 0, "sensor": "hdl64e",
      "num_points": 121003,
      "image_size": [1242, 375],
      "scene": {"lanes": 3, "lane_width_m": 3.4, "parking": [true, false], "sides": [...], "slope": [...]},
      "objects": [                               # one entry per non-DontCare label line, same order
        {"label_index": 0, "type": "Car", "role": "parked",
         "box_lidar": [x, y, z, dx, dy, dz, heading],   # float32 values of labels_to_lidar(label line)
         "distance_m": 23.41,                   # 3D distance of the box centre from the sensor (Waymo's range)
         "distance_bev_m": 23.37,               # horizontal distance
         "num_points_in_box": 412,              # count_points_in_boxes(points of the .bin, box_lidar)
         "num_returns": 405,                    # points that lie on the object's own surface
         "own_rays": 430,                       # rays that would hit it if it were alone (see RayCaster.occlusion)
         "occlusion_fraction": 0.06, "occluded": 0, "truncation": 0.0, "in_camera": true}
      ],
      "num_dontcare": 3,                         # DontCare lines (at the end of the label file)
      "num_unlabelled_objects": 17               # placed but not labelled (outside the FOV, hidden, ...)
    }

With it, KITTI Easy/Moderate/Hard (bbox height, occlusion, truncation) and Waymo LEVEL_1/LEVEL_2 (points in box <= 5)
are well defined, and the range breakdowns (``[0, 30)``, ``[30, 50)``, ``[50, inf)`` m) use ``distance_m``, the 3D
distance of the box centre as in Waymo's RANGE breakdown (`../shared/reference/EVALUATION.md` §1, §2.2, §2.6).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
import torch

from detector.boxes import boxes_lidar_to_camera, corners, count_points_in_boxes
from detector.config import from_dict, to_dict
from detector.data.calibration import Calibration
from detector.data.kitti import labels_to_lidar
from detector.data.labels import KittiObject
from detector.data.sim.raycast import RayCaster, Scan, window_bounds, window_rays
from detector.data.sim.scene import Scene, SceneConfig, SceneObject
from detector.data.sim.sensor import SensorConfig, hdl32e, hdl64e, hdl64e_kitti, waymo_top
from detector.data.sim.street import generate_scene

__all__ = [
    "PRESETS",
    "SimConfig",
    "SimFrame",
    "count_points_per_box",
    "dataset_preset",
    "frame_rng",
    "project_boxes",
    "simulate_frame",
    "simulate_scene",
    "with_sensor",
]

INFO_FORMAT = "pop-rcnn-sim-info/1"
NEAR_PLANE_M = 0.1


@dataclass(frozen=True)
class SimConfig:
    """A dataset preset: the sensor, the scene generator and the labelling rules."""

    name: str
    """Preset name (``kitti``, ``kitti_measured``, ``waymo``, ``hdl32``), written to the side files."""
    sensor: SensorConfig
    """The LiDAR."""
    scene: SceneConfig = field(default_factory=SceneConfig)
    """Scene-generator parameters."""
    label_fov: Literal["camera", "all"] = "camera"
    """``camera``: label only objects that appear in the front camera image (KITTI); ``all``: all around (Waymo)."""
    image_size: tuple[int, int] = (1242, 375)
    """Width and height of the virtual camera image, pixels."""
    max_truncation: float = 0.95
    """``camera`` labelling keeps objects with ``truncated`` below this."""
    min_returns: int = 1
    """Objects with fewer LiDAR returns on their own surface are not labelled; with ``camera`` labelling, those in the
    image with at least one return become ``DontCare`` regions (KITTI leaves objects "too far away from the laser
    scanner" unlabelled and marks them DontCare)."""
    occlusion_thresholds: tuple[float, float, float] = (0.1, 0.5, 0.9)
    """Blocked-ray fractions separating occlusion levels 0/1, 1/2 and 2/3."""

    def to_dict(self) -> dict[str, object]:
        """Plain-JSON form (for ``sim_config.json``); :meth:`from_dict` is its strict inverse."""
        return to_dict(self)

    @classmethod
    def from_dict(cls, data: dict[str, object]) -> SimConfig:
        """Build a config from :meth:`to_dict` output.

        Raises:
            detector.config.ConfigError: an unknown key or a value of the wrong type (the message names it).
        """
        return from_dict(cls, data)


def _kitti() -> SimConfig:
    return SimConfig(name="kitti", sensor=hdl64e(), min_returns=5)


def _kitti_measured() -> SimConfig:
    # the real scans' ground rises 0.56 deg ahead on average (0.25-0.79), the nominal scenes' 0.06 deg
    # and hold more unlabelled roadside clutter near the road (benchmarks/sim_vs_real.py)
    scene = SceneConfig(slope_bias=(round(math.tan(math.radians(0.5)), 5), 0.0), roadside_clutter_per_100m=20.0)
    return SimConfig(name="kitti_measured", sensor=hdl64e_kitti(), scene=scene, min_returns=5)


def _waymo() -> SimConfig:
    scene = SceneConfig(x_front_m=90.0, x_back_m=90.0, object_x_front_m=80.0, object_x_back_m=80.0)
    return SimConfig(name="waymo", sensor=waymo_top(), scene=scene, label_fov="all")


def _hdl32() -> SimConfig:
    return SimConfig(name="hdl32", sensor=hdl32e(), min_returns=5)


PRESETS: dict[str, Callable[[], SimConfig]] = {
    "kitti": _kitti,
    "kitti_measured": _kitti_measured,
    "waymo": _waymo,
    "hdl32": _hdl32,
}
"""Dataset presets by name: ``kitti`` (HDL-64E, camera-FOV labels), ``kitti_measured`` (``kitti`` with the HDL-64E
as the real KITTI scans show it, :func:`~detector.data.sim.sensor.hdl64e_kitti`), ``waymo`` (Waymo-like top LiDAR,
labels all around, scenes extending 90 m both ways), ``hdl32`` (a 32-beam HDL-32E with KITTI labelling)."""


def dataset_preset(name: str) -> SimConfig:
    """A dataset preset by name.

    Raises:
        ValueError: unknown name (the message lists the known ones).
    """
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}")
    return PRESETS[name]()


def with_sensor(config: SimConfig, sensor: SensorConfig) -> SimConfig:
    """A copy of a preset with another sensor."""
    return replace(config, sensor=sensor)


@dataclass(frozen=True, eq=False)
class SimFrame:
    """One simulated frame with its labels and side information."""

    frame_id: str
    """Six-digit id (the file stem)."""
    points: np.ndarray
    """(N, 4) float32 x, y, z, intensity (LiDAR frame), as written to the ``.bin``."""
    labels: tuple[KittiObject, ...]
    """Label lines (camera frame)."""
    boxes_lidar: np.ndarray
    """(M, 7) float32 LiDAR boxes of the labels, exactly :func:`detector.data.kitti.labels_to_lidar` of them."""
    info: dict[str, object]
    """Side-file content (module docstring)."""
    calib: Calibration
    """The calibration the labels are expressed in."""
    scene: Scene
    """The simulated scene (objects with their label-exact boxes)."""
    scan: Scan
    """The raw scan (rings, owners, materials)."""
    timings: dict[str, float] = field(default_factory=dict)
    """Seconds per stage: ``scene`` (build), ``raycast`` (BVH + cast), ``post`` (return model, labels, counts)."""


# ----------------------------------------------------------------------------------------------------------------------
# Labels
# ----------------------------------------------------------------------------------------------------------------------


def _round2(a: np.ndarray) -> np.ndarray:
    """Round like the label file (``%.2f``); -0.0 is normalised to 0.0 so that the text and the value agree."""
    return np.round(np.asarray(a, dtype=np.float64), 2) + 0.0


def _label_exact(objects: Sequence[SceneObject], calib: Calibration) -> tuple[list[SceneObject], np.ndarray]:
    """Move every object into the box its (rounded) label line describes; returns (objects, (K, 7) camera params).

    The camera parameters are ``location (3), dimensions hwl (3), rotation_y`` as they will be written.
    """
    if not objects:
        return [], np.zeros((0, 7))
    boxes = torch.from_numpy(np.stack([o.box for o in objects]).astype(np.float64))
    loc, dims, ry = boxes_lidar_to_camera(boxes, calib)
    cam = np.concatenate([_round2(loc.numpy()), _round2(dims.numpy()), _round2(ry.numpy())[:, None]], axis=1)
    probes = [_label(o.cls, 0.0, 0, 0.0, (0.0, 0.0, 0.0, 0.0), c) for o, c in zip(objects, cam, strict=True)]
    exact = labels_to_lidar(probes, calib).boxes
    return [o.with_box(b.astype(np.float64)) for o, b in zip(objects, exact, strict=True)], cam


def _label(cls: str, trunc: float, occ: int, alpha: float, bbox: tuple[float, ...], cam: np.ndarray) -> KittiObject:
    return KittiObject(
        type=cls,
        truncated=float(trunc),
        occluded=int(occ),
        alpha=float(alpha),
        bbox=tuple(float(v) for v in bbox),  # type: ignore[arg-type]
        dimensions=(float(cam[3]), float(cam[4]), float(cam[5])),
        location=(float(cam[0]), float(cam[1]), float(cam[2])),
        rotation_y=float(cam[6]),
    )


def _dontcare(bbox: tuple[float, ...]) -> KittiObject:
    return KittiObject("DontCare", -1.0, -1, -10.0, bbox, (-1.0, -1.0, -1.0), (-1000.0, -1000.0, -1000.0), -10.0)  # type: ignore[arg-type]


_EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]])


def project_boxes(
    boxes_lidar: np.ndarray, calib: Calibration, image_size: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """2D boxes of LiDAR boxes in the ``P2`` image: the 3D box cut at the near plane, projected, clipped to the image.

    Returns:
        ``(bbox (K, 4) left/top/right/bottom clipped to the image, truncation (K,), in_image (K,) bool)``; boxes
        wholly behind the camera or outside the image get ``in_image = False``, truncation 1 and a zero bbox.
    """
    k = boxes_lidar.shape[0]
    bbox = np.zeros((k, 4))
    trunc = np.ones(k)
    inside = np.zeros(k, bool)
    if k == 0:
        return bbox, trunc, inside
    cr = corners(torch.from_numpy(np.asarray(boxes_lidar, dtype=np.float64))).numpy()
    rect = calib.lidar_to_rect(cr.reshape(-1, 3)).reshape(k, 8, 3)
    w, h = image_size
    for i in range(k):
        c = rect[i]
        front = c[:, 2] >= NEAR_PLANE_M
        if not front.any():
            continue
        pts = [c[front]]
        a, b = c[_EDGES[:, 0]], c[_EDGES[:, 1]]
        cross = (a[:, 2] - NEAR_PLANE_M) * (b[:, 2] - NEAR_PLANE_M) < 0
        if cross.any():
            t = (NEAR_PLANE_M - a[cross, 2]) / (b[cross, 2] - a[cross, 2])
            pts.append(a[cross] + t[:, None] * (b[cross] - a[cross]))
        uv, _ = calib.rect_to_image(np.concatenate(pts))
        u0, v0 = uv.min(0)
        u1, v1 = uv.max(0)
        area = max(u1 - u0, 1e-9) * max(v1 - v0, 1e-9)
        cu0, cv0, cu1, cv1 = max(u0, 0.0), max(v0, 0.0), min(u1, w - 1.0), min(v1, h - 1.0)
        if cu1 <= cu0 or cv1 <= cv0:
            continue
        inside[i] = True
        bbox[i] = (cu0, cv0, cu1, cv1)
        trunc[i] = float(np.clip(1.0 - (cu1 - cu0) * (cv1 - cv0) / area, 0.0, 1.0))
    return bbox, trunc, inside


def count_points_per_box(scan: Scan, sensor: SensorConfig, boxes: np.ndarray) -> np.ndarray:
    """:func:`detector.boxes.count_points_in_boxes` of the scan's points, computed box by box on the candidate points.

    A point inside a box lies on a ray of the box's angular window (:func:`window_bounds`), so only the points of its
    window are tested; the rule and arithmetic are those of ``count_points_in_boxes`` itself, so the counts are
    identical to running it on the whole cloud (the tests check this).
    """
    boxes = np.asarray(boxes, dtype=np.float32).reshape(-1, 7)
    out = np.zeros(boxes.shape[0], np.int64)
    if boxes.shape[0] == 0 or scan.points.shape[0] == 0:
        return out
    point_of_ray = np.full(sensor.num_rays, -1, np.int64)
    point_of_ray[scan.ray_index] = np.arange(scan.points.shape[0])
    bounds = window_bounds(sensor, boxes.astype(np.float64), margin_deg=0.5)
    tb = torch.from_numpy(boxes)
    for i in range(boxes.shape[0]):  # box by box: the union of the windows is far larger than each window
        cand = point_of_ray[window_rays(sensor, bounds[i])]
        cand = cand[cand >= 0]
        if cand.size:  # (np.take: torch's advanced indexing is slow on CPU)
            out[i] = int(count_points_in_boxes(torch.from_numpy(np.take(scan.points, cand, axis=0)), tb[i : i + 1])[0])
    return out


def _occlusion_level(frac: float, thresholds: tuple[float, float, float]) -> int:
    return int(np.searchsorted(np.asarray(thresholds), frac, side="right"))


def simulate_scene(
    config: SimConfig,
    scene: Scene,
    rng: np.random.Generator,
    frame_id: str = "000000",
    calib: Calibration | None = None,
    meta: dict[str, object] | None = None,
    scene_time_s: float = 0.0,
) -> SimFrame:
    """Ray-cast a scene and label it (module docstring); objects are first moved into their label-exact boxes."""
    calib = Calibration.kitti_like() if calib is None else calib
    sensor = config.sensor
    t0 = time.perf_counter()
    objects, cam = _label_exact(scene.objects, calib)
    scene = scene.with_objects(objects)
    rc = RayCaster(scene)
    t_build = time.perf_counter() - t0
    scan = rc.cast(sensor, rng)
    t1 = time.perf_counter()
    n_obj = len(objects)
    returns = np.bincount(scan.owner[scan.owner >= 0], minlength=n_obj) if n_obj else np.zeros(0, np.int64)
    boxes = np.stack([o.box for o in objects]).astype(np.float32) if n_obj else np.zeros((0, 7), np.float32)
    bbox, trunc, in_img = project_boxes(boxes.astype(np.float64), calib, config.image_size)
    keep = returns >= config.min_returns
    dontcare = np.zeros_like(keep)
    if config.label_fov == "camera":
        seen = in_img & (_round2(trunc) < config.max_truncation)  # as written to the file
        dontcare = seen & (returns >= 1) & ~keep
        keep &= seen
    ids = np.nonzero(keep)[0]
    frac, own = rc.occlusion(sensor, scan.first_hit_owner, ids)
    labels = []
    for j, i in enumerate(ids):
        c = cam[i]
        alpha = float(_round2(math.remainder(c[6] - math.atan2(c[0], c[2]), 2 * math.pi)))
        level = _occlusion_level(float(frac[j]), config.occlusion_thresholds)
        labels.append(_label(objects[i].cls, float(_round2(trunc[i])), level, alpha, tuple(_round2(bbox[i])), c))
    gt = labels_to_lidar(labels, calib)
    dc_ids = np.nonzero(dontcare)[0]
    labels += [_dontcare(tuple(_round2(bbox[i]))) for i in dc_ids]
    counts = count_points_per_box(scan, sensor, gt.boxes)
    entries = []
    for j, i in enumerate(ids):
        b = gt.boxes[j]
        entries.append(
            {
                "label_index": j,
                "type": objects[i].cls,
                "role": objects[i].role,
                "box_lidar": [float(v) for v in b],
                "distance_m": round(float(np.linalg.norm(b[:3].astype(np.float64))), 4),
                "distance_bev_m": round(float(np.linalg.norm(b[:2].astype(np.float64))), 4),
                "num_points_in_box": int(counts[j]),
                "num_returns": int(returns[i]),
                "own_rays": int(own[j]),
                "occlusion_fraction": round(float(frac[j]), 4),
                "occluded": labels[j].occluded,
                "truncation": labels[j].truncated,
                "in_camera": bool(in_img[i]),
            }
        )
    info: dict[str, object] = {"format": INFO_FORMAT, "frame_id": frame_id, "preset": config.name}
    info.update(meta or {})
    info.update(
        {
            "sensor": sensor.name,
            "num_points": int(scan.points.shape[0]),
            "image_size": list(config.image_size),
            "scene": scene.info,
            "objects": entries,
            "num_dontcare": int(dc_ids.size),
            "num_unlabelled_objects": int(n_obj - ids.size - dc_ids.size),
        }
    )
    t2 = time.perf_counter()
    timings = {
        "scene": scene_time_s + t_build,
        "raycast": scan.timings["cast"],
        "post": scan.timings["post"] + (t2 - t1),
    }
    return SimFrame(frame_id, scan.points, tuple(labels), gt.boxes, info, calib, scene, scan, timings)


def frame_rng(seed: int, index: int) -> np.random.Generator:
    """The random generator of frame ``index`` of a dataset with ``seed``."""
    return np.random.default_rng([int(seed), int(index)])


def simulate_frame(config: SimConfig, seed: int, index: int, calib: Calibration | None = None) -> SimFrame:
    """Frame ``index`` of the dataset ``(config, seed)``: a generated street scene, ray-cast and labelled."""
    if seed < 0 or index < 0:
        raise ValueError("seed and index must be non-negative")
    rng = frame_rng(seed, index)
    t0 = time.perf_counter()
    scene = generate_scene(config.scene, rng, ground_z0=-config.sensor.mount_height_m)
    t_scene = time.perf_counter() - t0
    meta = {"seed": int(seed), "frame_index": int(index)}
    return simulate_scene(config, scene, rng, f"{index:06d}", calib, meta, t_scene)
