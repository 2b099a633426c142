"""Simulator: sensor model, meshes, frames and labels checked against brute-force oracles."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from detector.boxes import corners, count_points_in_boxes, iou_bev, points_in_boxes
from detector.data.io import Calibration, read_label, write_label
from detector.data.kitti import labels_to_lidar
from detector.data.sim.dataset import SimFrame, dataset_preset, project_boxes, simulate_frame
from detector.data.sim.layout import bend, unbend
from detector.data.sim.materials import Material
from detector.data.sim.raycast import RayCaster, window_bounds, window_rays
from detector.data.sim.scene import Scene, SceneConfig
from detector.data.sim.sensor import hdl32e, hdl64e, ray_directions, simulate_returns, waymo_top
from detector.data.sim.street import generate_scene
from detector.data.sim.templates import OBJECT_TEMPLATES, instance, object_template

KITTI = dataset_preset("kitti")


@pytest.fixture(scope="module")
def frames() -> list[SimFrame]:
    """Three KITTI-preset frames of one seed (about a second)."""
    return [simulate_frame(KITTI, 3, i) for i in range(3)]


# ----------------------------------------------------------------------------------------------------------------------
# Sensor
# ----------------------------------------------------------------------------------------------------------------------


def test_hdl64e_beam_table() -> None:
    s = hdl64e()
    el = np.array(s.elevation_deg)
    assert s.num_rings == 64 and s.num_columns == 2118
    assert el[0] == pytest.approx(2.0) and el[-1] == pytest.approx(-24.33)
    assert np.all(np.diff(el) < 0)
    np.testing.assert_allclose(np.diff(el[:32]), -1 / 3, atol=1e-3)  # upper block, 1/3 deg
    np.testing.assert_allclose(np.diff(el[32:]), -0.5, atol=1e-3)  # lower block, 1/2 deg
    assert el[31] == pytest.approx(-8.33, abs=0.01) and el[32] == pytest.approx(-8.83, abs=0.01)
    assert s.mount_height_m == 1.73 and s.max_range_m == 120.0


def test_other_presets() -> None:
    h32, w = hdl32e(), waymo_top()
    assert h32.num_rings == 32 and np.diff(h32.elevation_deg).max() < 0
    assert w.num_rings == 64 and w.max_range_m == 75.0 and w.num_columns == 2650
    gaps = -np.diff(w.elevation_deg)
    assert gaps[0] < gaps[-1]  # finer near the horizon


def test_configs_round_trip_strictly() -> None:
    from detector.config import ConfigError
    from detector.data.sim.dataset import PRESETS, SimConfig

    for name, make in PRESETS.items():
        cfg = make()
        assert SimConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg, name
    d = KITTI.to_dict()
    d["scene"]["lane_count"] = 3
    with pytest.raises(ConfigError, match="unknown key 'lane_count'"):
        SimConfig.from_dict(d)
    d = KITTI.to_dict()
    d["sensor"]["max_range_m"] = "far"
    with pytest.raises(ConfigError, match="max_range_m"):
        SimConfig.from_dict(d)
    with pytest.raises(ValueError, match="strictly decreasing"):
        hdl64e().with_(elevation_deg=(1.0, 2.0))
    with pytest.raises(ValueError, match="unknown preset"):
        dataset_preset("nuscenes")


def test_ray_directions_unit_and_ring_major() -> None:
    s = hdl64e()
    d = ray_directions(s).astype(np.float64)
    assert d.shape == (s.num_rays, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-6)
    idx = np.array([0, 1, s.num_columns - 1, s.num_columns, 5 * s.num_columns + 17, s.num_rays - 1])
    elev = np.degrees(np.arcsin(d[idx, 2]))
    np.testing.assert_allclose(elev, np.array(s.elevation_deg)[idx // s.num_columns], atol=1e-4)
    az = np.degrees(np.arctan2(d[idx, 1], d[idx, 0]))
    expect = -180 + (idx % s.num_columns) * 360 / s.num_columns
    np.testing.assert_allclose(np.mod(az - expect + 180, 360) - 180, 0, atol=1e-4)


def test_return_model_statistics() -> None:
    s = hdl64e()
    rng = np.random.default_rng(0)
    n = 40_000
    rho = np.full(n, 0.3)
    cos = np.ones(n)
    keep10, meas10, inten10 = simulate_returns(np.full(n, 10.0), cos, rho, s, rng)
    keep100, _, _ = simulate_returns(np.full(n, 100.0), cos, rho, s, rng)
    keep_dark, _, _ = simulate_returns(np.full(n, 100.0), cos, np.full(n, 0.05), s, rng)
    keep_far, _, _ = simulate_returns(np.full(n, 125.0), cos, rho, s, rng)
    assert keep10.mean() == pytest.approx(1 - s.dropout_prob, abs=0.01)
    assert keep10.mean() > keep100.mean() > keep_dark.mean()
    assert not keep_far.any()  # beyond max range
    assert np.std(meas10 - 10.0) == pytest.approx(s.range_noise_std_m, rel=0.05)
    assert inten10.min() >= 0 and inten10.max() <= 1
    np.testing.assert_allclose(inten10 * 100, np.round(inten10 * 100), atol=1e-4)  # 0.01 steps
    assert (inten10 == 0).mean() == pytest.approx(s.zero_intensity_prob, abs=0.01)
    grazing, _, _ = simulate_returns(np.full(n, 40.0), np.full(n, 0.05), rho, s, rng)
    normal, _, _ = simulate_returns(np.full(n, 40.0), cos, rho, s, rng)
    assert grazing.mean() < normal.mean()


# ----------------------------------------------------------------------------------------------------------------------
# Meshes and geometry helpers
# ----------------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("cls", sorted(OBJECT_TEMPLATES))
def test_templates_fill_the_unit_box(cls: str) -> None:
    for v in range(len(OBJECT_TEMPLATES[cls])):
        t = object_template(cls, v)
        np.testing.assert_allclose(t.vertices.min(0), -0.5, atol=1e-12)
        np.testing.assert_allclose(t.vertices.max(0), 0.5, atol=1e-12)
        assert t.triangles.min() >= 0 and t.triangles.max() < t.vertices.shape[0]
        assert t.materials.shape == (t.num_triangles,)


def test_instance_respects_box_and_slack() -> None:
    box = np.array([10.0, -3.0, -0.9, 4.0, 1.7, 1.5, 0.7])
    v = instance(object_template("Car", 0), box, slack_m=0.04)
    c, s = math.cos(-box[6]), math.sin(-box[6])
    lx = c * (v[:, 0] - box[0]) - s * (v[:, 1] - box[1])
    ly = s * (v[:, 0] - box[0]) + c * (v[:, 1] - box[1])
    assert np.abs(lx).max() == pytest.approx(2.0 - 0.04) and np.abs(ly).max() == pytest.approx(0.85 - 0.04)
    assert v[:, 2].min() == pytest.approx(box[2] - 0.75) and v[:, 2].max() == pytest.approx(box[2] + 0.75 - 0.04)


def test_bend_unbend_round_trip() -> None:
    rng = np.random.default_rng(1)
    s, t = rng.uniform(-60, 100, 500), rng.uniform(-40, 40, 500)
    for kappa in (0.0, 1 / 150, -1 / 400):
        x, y, th = bend(s, t, kappa)
        s2, t2 = unbend(x, y, kappa)
        np.testing.assert_allclose(s2, s, atol=1e-9)
        np.testing.assert_allclose(t2, t, atol=1e-9)
        # the street frame is locally rigid: moving along t moves by |dt| in the LiDAR frame
        x1, y1, _ = bend(s, t + 1.0, kappa)
        np.testing.assert_allclose(np.hypot(x1 - x, y1 - y), 1.0, atol=1e-9)
        np.testing.assert_allclose(th, kappa * s)


def test_windows_contain_every_point_of_their_box(frames: list[SimFrame]) -> None:
    f = frames[0]
    boxes = torch.from_numpy(f.boxes_lidar)
    inside = points_in_boxes(torch.from_numpy(f.points), boxes).numpy()
    bounds = window_bounds(KITTI.sensor, f.boxes_lidar.astype(np.float64), margin_deg=0.0)
    for k in range(boxes.shape[0]):
        rays = set(window_rays(KITTI.sensor, bounds[k]).tolist())
        assert set(f.scan.ray_index[inside == k].tolist()) <= rays


# ----------------------------------------------------------------------------------------------------------------------
# Frames
# ----------------------------------------------------------------------------------------------------------------------


def test_points_look_like_a_kitti_scan(frames: list[SimFrame]) -> None:
    for f in frames:
        p = f.points
        assert p.dtype == np.float32 and p.ndim == 2 and p.shape[1] == 4
        assert 90_000 < p.shape[0] < 150_000
        assert p[:, 3].min() >= 0 and p[:, 3].max() <= 1
        r = np.linalg.norm(p[:, :3].astype(np.float64), axis=1)
        assert r.max() <= KITTI.sensor.max_range_m + 0.2
        assert len(np.unique(f.scan.ring)) == 64
        near_ground = p[(np.hypot(p[:, 0], p[:, 1]) < 12) & np.isin(f.scan.material, [Material.ASPHALT])]
        assert np.median(near_ground[:, 2]) == pytest.approx(-1.73, abs=0.12)


def test_counts_in_side_file_are_exact(frames: list[SimFrame]) -> None:
    """Every labelled object with n points has exactly n points inside its box (whole-cloud oracle)."""
    for f in frames:
        objs = f.info["objects"]
        assert len(objs) == f.boxes_lidar.shape[0] > 0
        full = count_points_in_boxes(torch.from_numpy(f.points), torch.from_numpy(f.boxes_lidar)).numpy()
        assert [o["num_points_in_box"] for o in objs] == full.tolist()
        # and the label lines give back exactly these boxes
        again = labels_to_lidar(list(f.labels), f.calib).boxes
        np.testing.assert_array_equal(again, f.boxes_lidar)
        np.testing.assert_array_equal(np.array([o["box_lidar"] for o in objs], np.float32), f.boxes_lidar)
        assert all(o["num_points_in_box"] >= KITTI.min_returns * 0.5 for o in objs)


def test_labels_round_trip_through_text(frames: list[SimFrame], tmp_path: Path) -> None:
    for f in frames:
        write_label(tmp_path / "l.txt", f.labels)
        assert read_label(tmp_path / "l.txt") == list(f.labels)  # every value survives the two-decimal text


def test_no_two_objects_overlap(frames: list[SimFrame]) -> None:
    for f in frames:
        boxes = torch.from_numpy(np.stack([o.box for o in f.scene.objects]))
        iou = iou_bev(boxes, boxes).numpy()
        np.fill_diagonal(iou, 0.0)
        assert iou.max() == 0.0
        ego = torch.tensor([list(SceneConfig().ego_box)], dtype=torch.float64)
        assert iou_bev(ego, boxes).max() == 0.0


def test_objects_stand_on_the_ground(frames: list[SimFrame]) -> None:
    checked = 0
    for f in frames:
        p = f.points[f.scan.owner < 0]
        mat = f.scan.material[f.scan.owner < 0]
        ground = p[np.isin(mat, [Material.ASPHALT, Material.CONCRETE, Material.TERRAIN])]
        for b in f.boxes_lidar.astype(np.float64):
            r = np.hypot(ground[:, 0] - b[0], ground[:, 1] - b[1])
            ring = ground[(r > np.hypot(b[3], b[4]) / 2 + 0.3) & (r < np.hypot(b[3], b[4]) / 2 + 2.0)]
            if ring.shape[0] >= 20:
                assert np.median(ring[:, 2]) == pytest.approx(b[2] - b[5] / 2, abs=0.2)
                checked += 1
    assert checked >= 10


def test_kitti_labels_are_in_the_camera_and_consistent(frames: list[SimFrame]) -> None:
    w, h = KITTI.image_size
    for f in frames:
        objects = [o for o in f.labels if not o.is_dontcare]
        for o in f.labels:
            assert 0 <= o.bbox[0] < o.bbox[2] <= w - 1 and 0 <= o.bbox[1] < o.bbox[3] <= h - 1
        for o in objects:
            assert 0 <= o.truncated < KITTI.max_truncation and o.occluded in (0, 1, 2, 3)
            x, _, z = o.location
            assert math.remainder(o.alpha - (o.rotation_y - math.atan2(x, z)), 2 * math.pi) == pytest.approx(
                0, abs=0.011
            )
        dc = [o for o in f.labels if o.is_dontcare]
        assert f.labels[len(objects) :] == tuple(dc)  # DontCare lines come last
        assert f.info["num_dontcare"] == len(dc)


def test_2d_boxes_match_projected_corners(frames: list[SimFrame]) -> None:
    """Oracle: for boxes wholly in front of the camera the 2D box is the clipped extent of the 8 projected corners."""
    checked = 0
    w, h = KITTI.image_size
    for f in frames:
        objects = [o for o in f.labels if not o.is_dontcare]
        cr = corners(torch.from_numpy(f.boxes_lidar.astype(np.float64))).numpy()
        for o, c in zip(objects, cr, strict=True):
            uv, depth = f.calib.lidar_to_image(c)
            if depth.min() <= 0.1:
                continue
            u0, v0 = uv.min(0)
            u1, v1 = uv.max(0)
            expect = (max(u0, 0), max(v0, 0), min(u1, w - 1), min(v1, h - 1))
            np.testing.assert_allclose(o.bbox, expect, atol=0.0051)
            area = (u1 - u0) * (v1 - v0)
            clipped = (expect[2] - expect[0]) * (expect[3] - expect[1])
            assert o.truncated == pytest.approx(1 - clipped / area, abs=0.0051)
            checked += 1
    assert checked >= 20


def test_project_boxes_behind_camera_and_straddling() -> None:
    calib = Calibration.kitti_like()
    behind = np.array([[-10.0, 0.0, -0.9, 4.0, 1.7, 1.5, 0.0]])
    bbox, trunc, inside = project_boxes(behind, calib, (1242, 375))
    assert not inside[0] and trunc[0] == 1.0
    beside = np.array([[1.5, -3.0, -0.9, 4.0, 1.7, 1.5, 0.0]])  # partly behind the image plane, at the right edge
    bbox, trunc, inside = project_boxes(beside, calib, (1242, 375))
    assert inside[0] and 0.0 < trunc[0] < 1.0 and bbox[0, 2] == pytest.approx(1241.0)


def test_occlusion_matches_brute_force(frames: list[SimFrame]) -> None:
    """Oracle: cast the whole revolution at each object alone; own rays = its first hits there."""
    from detector.data.sim.meshes import TriMesh

    f = frames[1]
    empty = TriMesh(np.zeros((0, 3)), np.zeros((0, 3), np.int32), np.zeros(0, np.uint8))
    checked = 0
    boxes = np.stack([o.box for o in f.scene.objects]).astype(np.float32)
    for e in f.info["objects"]:
        k = int(np.argmin(np.abs(boxes - np.array(e["box_lidar"], np.float32)).sum(1)))
        r0, r1, c0, c1 = window_bounds(KITTI.sensor, f.scene.objects[k].box)[0]
        if (r1 - r0 + 1) * (c1 - c0 + 1) > 1500:  # windows of more rays are sub-sampled: estimates
            continue
        alone = RayCaster(Scene(empty, np.zeros(0, np.float32), (f.scene.objects[k],)))
        own = alone.cast(KITTI.sensor, np.random.default_rng(0)).first_hit_owner == 0
        vis = f.scan.first_hit_owner == k
        assert e["own_rays"] == int(own.sum())
        expect = 1.0 - (own & vis).sum() / own.sum()
        assert e["occlusion_fraction"] == pytest.approx(expect, abs=1e-4)
        level = int(np.searchsorted(KITTI.occlusion_thresholds, e["occlusion_fraction"], side="right"))
        assert e["occluded"] == level
        checked += 1
        if checked == 6:
            break
    assert checked >= 4


def test_frames_are_deterministic_and_independent_of_order() -> None:
    a = simulate_frame(KITTI, 11, 4)
    simulate_frame(KITTI, 11, 2)  # something in between must not matter
    b = simulate_frame(KITTI, 11, 4)
    assert a.points.tobytes() == b.points.tobytes()
    assert [o.to_line() for o in a.labels] == [o.to_line() for o in b.labels]
    assert json.dumps(a.info) == json.dumps(b.info)
    c = simulate_frame(KITTI, 12, 4)
    assert c.points.shape != a.points.shape or c.points.tobytes() != a.points.tobytes()


def test_scene_has_the_advertised_parts() -> None:
    rng = np.random.default_rng(5)
    kinds: set[str] = set()
    classes: set[str] = set()
    curved = crossed = 0
    for _ in range(8):
        sc = generate_scene(SceneConfig(), rng)
        kinds |= set(sc.info["sides"])
        classes |= {o.cls for o in sc.objects}
        curved += sc.curvature != 0.0
        crossed += sc.info["cross_street_x"] is not None
        mats = set(np.unique(sc.static.materials).tolist())
        assert {Material.ASPHALT, Material.CONCRETE, Material.CURB, Material.METAL} <= mats
        x = np.array([o.box[0] for o in sc.objects])
        assert x.max() > 80 and x.min() < 0
    assert kinds == {"buildings", "wall", "open"}
    assert classes == {"Car", "Van", "Truck", "Pedestrian", "Cyclist"}
    assert curved and crossed


def test_waymo_preset_labels_all_around() -> None:
    f = simulate_frame(dataset_preset("waymo"), 0, 0)
    b = f.boxes_lidar
    assert (b[:, 0] < 0).any() and (b[:, 0] > 0).any()
    outside = [o for o in f.labels if o.bbox == (0.0, 0.0, 0.0, 0.0)]
    assert outside and all(o.truncated == 1.0 for o in outside)
    assert all(o["num_points_in_box"] >= 1 for o in f.info["objects"])
    assert not any(o.is_dontcare for o in f.labels)


def test_many_scenes_generate_without_overlaps() -> None:
    """Every placement loop terminates and keeps objects apart, over many seeds (straight, curved, crossed)."""
    cfg = SceneConfig()
    for seed in range(100):
        sc = generate_scene(cfg, np.random.default_rng([seed, 77]))
        assert len(sc.objects) > 10
        boxes = torch.from_numpy(np.stack([o.box for o in sc.objects]))
        iou = iou_bev(boxes, boxes).numpy()
        np.fill_diagonal(iou, 0.0)
        assert iou.max() == 0.0, seed
        assert np.isfinite(sc.static.vertices).all()
