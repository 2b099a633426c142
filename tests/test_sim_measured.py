"""The ``kitti_measured`` simulator preset (issue #19, sim-to-real) and the gap statistics of benchmarks/sim_vs_real.py.

The new sensor and scene options (intensity fade, ego occluder, slope bias, roadside clutter) are checked against
brute-force oracles; the nominal ``kitti`` preset, which the parked demo-model training regenerates from its seeds, is
pinned to its labels before those options existed.
"""

from __future__ import annotations

import hashlib
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from detector.boxes import points_in_boxes
from detector.data.sim.dataset import dataset_preset, simulate_frame
from detector.data.sim.materials import Material
from detector.data.sim.scene import assemble
from detector.data.sim.sensor import blocked_rays, hdl64e, hdl64e_kitti, ray_directions, simulate_returns
from detector.data.sim.street import generate_scene

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import sim_vs_real  # noqa: E402  (a benchmark script, imported for its statistics)

REAL = ROOT.parent / "shared" / "data" / "kitti" / "training" / "velodyne"
KITTI_LABELS_SHA256 = "855e2bfdd56a822a67b918219b8791e713f64a20413deb443fc4a0a5c50efc29"
"""Label lines of ``kitti`` frames 0-2 of seed 2026 (the demo models' training seed), computed before the options of
``kitti_measured`` existed."""


def test_the_nominal_kitti_preset_is_unchanged() -> None:
    h = hashlib.sha256()
    for i in range(3):
        for obj in simulate_frame(dataset_preset("kitti"), 2026, i).labels:
            h.update(obj.to_line().encode())
    assert h.hexdigest() == KITTI_LABELS_SHA256


def _inside_brute_force(dirs: np.ndarray, box: tuple[float, ...]) -> np.ndarray:
    """Whether a point every 2 mm along each ray (to 4 m, past both test boxes) lies in the box; in chunks of rays."""
    t = np.arange(0.0, 4.0, 0.002)
    lo, hi = np.array(box[0::2]), np.array(box[1::2])
    out = np.zeros(len(dirs), bool)
    for i in range(0, len(dirs), 512):
        p = dirs[i : i + 512, None, :] * t[None, :, None]
        out[i : i + 512] = np.all((p >= lo) & (p <= hi), axis=2).any(axis=1)
    return out


def test_blocked_rays_match_marching_along_each_ray() -> None:
    s = hdl64e().with_(
        azimuth_step_deg=2.0, ego_occluder=((0.3, 2.6, -0.7, 0.7, -1.73, -1.0), (-3.0, -2.0, 1.0, 1.5, -0.4, 0.2))
    )
    got = blocked_rays(s)
    dirs = ray_directions(s).astype(np.float64)
    want = _inside_brute_force(dirs, s.ego_occluder[0]) | _inside_brute_force(dirs, s.ego_occluder[1])
    # marching in 2 mm steps can miss only rays that graze an edge: allow a handful
    assert got.shape == (s.num_rays,) and 50 < want.sum()
    assert np.sum(got != want) <= 3, np.sum(got != want)
    assert blocked_rays(hdl64e()) is None


def test_ego_occluder_is_validated() -> None:
    with pytest.raises(ValueError, match="ego_occluder"):
        hdl64e().with_(ego_occluder=((1.0, 0.0, -1.0, 1.0, -1.0, 0.0),))
    with pytest.raises(ValueError, match="intensity_fade_width"):
        hdl64e().with_(intensity_fade_width=-1.0)
    with pytest.raises(ValueError, match="foliage_depth_m"):
        hdl64e().with_(foliage_depth_m=-0.1)


def test_intensity_fade_against_the_formula() -> None:
    n = 4000
    gen = np.random.default_rng(0)
    t = gen.uniform(2, 90, n).astype(np.float32)
    cos_i = gen.uniform(0.05, 1, n).astype(np.float32)
    rho = gen.uniform(0.05, 0.9, n).astype(np.float32)
    base = hdl64e().with_(zero_intensity_prob=0.0, ring_gain_std=0.0)
    faded = base.with_(intensity_fade_margin=1.5, intensity_fade_width=1.0)
    k0, r0, i0 = simulate_returns(t, cos_i, rho, base, np.random.default_rng(1))
    k1, r1, i1 = simulate_returns(t, cos_i, rho, faded, np.random.default_rng(1))
    assert np.array_equal(k0, k1) and np.array_equal(r0, r1)  # the fade touches the intensity only
    p = rho * cos_i.astype(np.float64) ** base.incidence_exponent / t.astype(np.float64) ** 2
    margin = np.log(p / (base.reference_reflectance / base.detection_range_m**2))
    factor = np.clip(margin - 1.5, 0, 1)
    assert np.all(i1[margin < 1.5] == 0)
    unclipped = i0 < 0.99  # (where the unfaded intensity saturated, the faded one may still read 1)
    want = np.round(i0 * factor * 100) / 100
    np.testing.assert_allclose(i1[unclipped], want[unclipped], atol=0.0101)
    assert np.array_equal(i1[margin > 2.5], i0[margin > 2.5])


@pytest.fixture(scope="module")
def measured_frames() -> list:
    return [simulate_frame(dataset_preset("kitti_measured"), 5, i) for i in range(2)]


def test_measured_frames_follow_the_sensor(measured_frames: list) -> None:
    sensor = dataset_preset("kitti_measured").sensor
    assert sensor == hdl64e_kitti() and sensor.num_columns == 2000
    blocked = blocked_rays(sensor)
    for f in measured_frames:
        r = np.linalg.norm(f.points[:, :3], axis=1)
        assert r.max() <= sensor.max_range_m + 0.1
        assert not blocked[f.scan.ray_index].any()  # nothing returns through the hood
        x, y = f.points[:, 0], f.points[:, 1]
        ahead = (x > 0) & (np.abs(np.degrees(np.arctan2(y, x))) < 8) & (np.hypot(x, y) < 4.3)
        assert not (ahead & (f.scan.owner < 0)).any()  # no ground or clutter right ahead (objects may stand there)
        far = (np.hypot(x, y) > 50) & (f.points[:, 2] > -1.0)
        assert far.sum() > 20 and np.mean(f.points[far, 3] == 0) > 0.3  # far returns read mostly 0, as in KITTI
        # labelled boxes hold exactly the points the side file says (the KITTI labelling rules are unchanged)
        counts = [o["num_points_in_box"] for o in f.info["objects"]]
        idx = points_in_boxes(torch.from_numpy(f.points[:, :3].copy()), torch.from_numpy(f.boxes_lidar.copy()))
        assert np.array_equal(np.bincount(idx[idx >= 0].numpy(), minlength=len(counts)), counts)


def test_foliage_returns_come_from_inside_the_foliage() -> None:
    """With ``foliage_depth_m`` the foliage returns move out along their rays by an exponential draw of that mean; every
    other return of the frame is the one without it, bit for bit."""
    from dataclasses import replace

    cfg = dataset_preset("kitti_measured")
    assert cfg.sensor.foliage_depth_m == 0.25
    shell = replace(cfg, sensor=cfg.sensor.with_(foliage_depth_m=0.0))
    deep, flat = simulate_frame(cfg, 3, 3), simulate_frame(shell, 3, 3)  # a frame with 4,000 foliage returns
    common, i_deep, i_flat = np.intersect1d(deep.scan.ray_index, flat.scan.ray_index, return_indices=True)
    assert len(common) == len(deep.scan.ray_index)  # no return gained
    lost = np.setdiff1d(np.arange(len(flat.scan.ray_index)), i_flat)  # only foliage pushed past the 80 m range
    assert np.all(flat.scan.material[lost] == Material.FOLIAGE)
    assert np.all(np.linalg.norm(flat.points[lost, :3], axis=1) > cfg.sensor.max_range_m - 5)
    leaf = flat.scan.material[i_flat] == Material.FOLIAGE
    assert leaf.sum() > 2000
    a, b = deep.points[i_deep].astype(np.float64), flat.points[i_flat].astype(np.float64)
    assert np.array_equal(a[~leaf], b[~leaf])
    ra, rb = np.linalg.norm(a[leaf, :3], axis=1), np.linalg.norm(b[leaf, :3], axis=1)
    np.testing.assert_allclose(a[leaf, :3] / ra[:, None], b[leaf, :3] / rb[:, None], atol=1e-5)  # same rays
    extra = ra - rb
    assert extra.min() > -1e-4
    assert extra.mean() == pytest.approx(0.25, rel=0.1)
    assert np.median(extra) == pytest.approx(0.25 * math.log(2), rel=0.1)  # an exponential's median


def test_surface_offsets_against_a_brute_force_plane_fit() -> None:
    gen = np.random.default_rng(4)
    plane = np.c_[gen.uniform(0, 2, (300, 2)), np.zeros(300)]
    blob = gen.normal(0, 0.2, (200, 3)) + np.array([5.0, 0.0, 0.0])
    pts = np.concatenate([plane, blob]).astype(np.float32)
    got = sim_vs_real.surface_offsets(pts)
    d = ((pts[:, None, :].astype(np.float64) - pts[None, :, :]) ** 2).sum(-1)
    want = []
    for i in range(len(pts)):
        q = pts[np.argsort(d[i], kind="stable")[:9]].astype(np.float64)
        q -= q.mean(0)
        normal = np.linalg.eigh(q.T @ q)[1][:, 0]  # the least-squares plane's normal
        want.append(np.sqrt(np.mean((q @ normal) ** 2)))
    np.testing.assert_allclose(got, want, atol=2e-5)
    assert got[:300].max() < 1e-5 and np.median(got[300:]) > 0.02  # a plane is flat, a volume of points is not
    assert np.isnan(sim_vs_real.surface_offsets(pts[:5])).all()


def test_slope_bias_tilts_the_ground() -> None:
    cfg = dataset_preset("kitti").scene
    a = generate_scene(cfg, np.random.default_rng(3))
    b = generate_scene(cfg.with_(slope_bias=(0.01, -0.004)), np.random.default_rng(3))
    assert b.info["slope"][0] == pytest.approx(a.info["slope"][0] + 0.01, abs=2e-5)
    assert b.info["slope"][1] == pytest.approx(a.info["slope"][1] - 0.004, abs=2e-5)


def test_roadside_clutter_adds_unlabelled_geometry_clear_of_the_objects() -> None:
    cfg = dataset_preset("kitti").scene
    for seed in range(3):
        plain = assemble(generate_scene(cfg, np.random.default_rng(seed)))
        scene = generate_scene(cfg.with_(roadside_clutter_per_100m=30.0), np.random.default_rng(seed))
        busy = assemble(scene)
        static = busy.owner < 0
        assert static.sum() > (plain.owner < 0).sum() + 200  # hundreds of clutter triangles
        assert np.isin(busy.material[static], [Material.BIKE, Material.FOLIAGE, Material.METAL]).any()
        # no static vertex (clutter, walls, trees) inside an object's box shrunk by 5 cm
        tri = busy.triangles[static & (busy.material != Material.ASPHALT)]
        verts = torch.from_numpy(busy.vertices[np.unique(tri)].astype(np.float32))
        boxes = torch.tensor(np.stack([o.box for o in scene.objects]), dtype=torch.float32)
        boxes[:, 3:6] -= 0.1
        assert (points_in_boxes(verts, boxes) < 0).all()


# ----------------------------------------------------------------------------------------------------------------------
# benchmarks/sim_vs_real.py
# ----------------------------------------------------------------------------------------------------------------------


def _synthetic_scan(kitti_order: bool, pitch_deg: float = 0.6, height: float = 1.7) -> np.ndarray:
    """A 16-laser scan of a tilted plane, in KITTI's or our simulator's point order."""
    pts = []
    for el in np.linspace(-8, -24, 16):
        az = np.radians(np.arange(0, 360, 0.2) if kitti_order else np.arange(-180, 180, 0.2))
        az = (az + np.pi) % (2 * np.pi) - np.pi
        d = np.stack([np.cos(az), np.sin(az), np.full_like(az, math.tan(math.radians(el)))], 1)
        a = math.tan(math.radians(pitch_deg))  # ground z = a x - height
        t = -height / (d[:, 2] - a * d[:, 0])
        p = d * t[:, None]
        pts.append(np.c_[p, np.full(len(p), 0.3)])
    return np.concatenate(pts).astype(np.float32)


@pytest.mark.parametrize("kitti_order", [True, False])
def test_laser_ids_and_ground_fit_on_a_synthetic_scan(kitti_order: bool) -> None:
    scan = _synthetic_scan(kitti_order)
    ids = sim_vs_real.laser_ids(scan)
    assert np.array_equal(np.bincount(ids), np.full(16, 1800))
    el = np.degrees(np.arctan2(scan[:, 2], np.hypot(scan[:, 0], scan[:, 1])))
    per_laser = np.array([np.ptp(el[ids == k]) for k in range(16)])
    assert per_laser.max() < 1.5  # each laser is one ring (the tilt spreads it a little)
    g = sim_vs_real.gap_stats(scan)
    assert g["sensor_pitch_deg"] == pytest.approx(0.6, abs=0.02)
    assert g["sensor_height_m"] == pytest.approx(1.7, abs=0.01)
    assert g["ground_roughness_cm"] < 0.1 and g["single_dropout_share"] == 0.0
    assert g["hood_shadow_deg"] < 0.2 and g["zero_share_ground_r0-10"] == 0.0


def test_gap_stats_count_the_clutter_outside_labels() -> None:
    scan = _synthetic_scan(True, pitch_deg=0.0)  # level ground at z = -1.7; a post 0.005-0.995 m above it
    post = np.array([[8 + 0.01 * i, 1, -1.695 + 0.01 * j, 0.5] for i in range(10) for j in range(100)], np.float32)
    scan = np.concatenate([scan, post])
    assert sim_vs_real.gap_stats(scan)["clutter_h0.3-1_r0-20"] == 10 * 70
    box = np.array([[8.05, 1.0, -1.2, 0.3, 0.3, 1.0, 0.0]], np.float32)
    g = sim_vs_real.gap_stats(scan, box)
    assert g["clutter_h0.3-1_r0-20"] == 0 and g["clutter_h1-2_r0-20"] == 0


def test_sim_vs_real_bad_arguments_exit_2(tmp_path: Path) -> None:
    script = ROOT / "benchmarks" / "sim_vs_real.py"
    for args, msg in (
        (["--real", str(tmp_path / "missing.bin")], "no such file or folder"),
        (["--real", str(tmp_path)], "no .bin scans"),
        (["--presets", "nuscenes"], "unknown preset 'nuscenes'"),
        (["--frames", "0"], "--frames must be >= 1"),
    ):
        r = subprocess.run([sys.executable, str(script), *args], capture_output=True, text=True, cwd=ROOT)
        assert r.returncode == 2, (args, r.stderr)
        assert msg in r.stderr and "Traceback" not in r.stderr
        assert len(r.stderr.strip().splitlines()) == 1


@pytest.mark.skipif(not REAL.is_dir(), reason="the real KITTI scans of ../shared/data are not here")
def test_sim_vs_real_report_on_the_real_scans(tmp_path: Path) -> None:
    out = tmp_path / "fig.png"
    script = ROOT / "benchmarks" / "sim_vs_real.py"
    r = subprocess.run(
        [sys.executable, str(script), "--frames", "1", "--cars", "0", "--out", str(out)],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert r.returncode == 0, r.stderr
    rows = {line.split("|")[1].strip(): line for line in r.stdout.splitlines() if line.startswith("| ")}
    assert "000000.bin, 000001.bin, 000002.bin" in r.stdout
    cells = [c.strip() for c in rows["hood_shadow_deg"].split("|")[1:-1]]
    real, kitti, measured = float(cells[1]), float(cells[3]), float(cells[5])
    assert real > 15 and kitti < 1 and abs(measured - real) < 2 and cells[-1] == "kitti_measured"
    cells = [c.strip() for c in rows["max_range_m"].split("|")[1:-1]]
    assert float(cells[1]) < 81 and float(cells[5]) <= 80.1 < float(cells[3])
    assert out.stat().st_size > 10_000


def test_datasets_written_before_the_new_settings_still_resume(tmp_path: Path) -> None:
    import json

    from detector.data.sim.writer import check_config

    root = tmp_path / "old"
    root.mkdir()
    record = json.loads((ROOT / "assets" / "kitti_sim" / "sim_config.json").read_text())
    for key in ("intensity_fade_margin", "intensity_fade_width", "ego_occluder"):
        del record["config"]["sensor"][key]
    for key in ("slope_bias", "roadside_clutter_per_100m"):
        del record["config"]["scene"][key]
    (root / "sim_config.json").write_text(json.dumps(record))
    check_config(root, dataset_preset("kitti"), record["seed"])  # the settings added since take their defaults
    with pytest.raises(ValueError, match="preset"):
        check_config(root, dataset_preset("kitti_measured"), record["seed"])
    record["config"]["scene"]["roadside_clutter_per_100m"] = 5.0
    record["preset"] = "kitti"
    (root / "sim_config.json").write_text(json.dumps(record))
    with pytest.raises(ValueError, match="other settings"):
        check_config(root, dataset_preset("kitti"), record["seed"])
