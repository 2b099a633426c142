"""Frame, label and calibration I/O: layouts, round trips, bad input, the real sample frames."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from detector.boxes import count_points_in_boxes
from detector.data import io
from detector.data.info import main as info_main
from detector.data.kitti import DatasetError, KittiDataset, find_frame_files, labels_to_lidar, load_frame

REPO = Path(__file__).resolve().parents[1]


def cloud(n: int, cols: int = 4, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    pts = np.column_stack([rng.uniform(-50, 50, (n, 3)), rng.uniform(0, 1, n)]).astype(np.float32)
    if cols > 4:  # a nuScenes ring index: a whole number 0-31
        pts = np.column_stack([pts, rng.integers(0, 32, (n, cols - 4))]).astype(np.float32)
    return pts


# ------------------------------------------------------------------------------------------------ point layouts


def test_kitti_bin_round_trip(tmp_path: Path) -> None:
    pts = cloud(1000)
    io.write_points(tmp_path / "f.bin", pts)
    pc = io.read_points(tmp_path / "f.bin")
    assert pc.source == "kitti" and pc.points.dtype == np.float32
    assert np.array_equal(pc.points, pts) and pc.extra.shape == (1000, 0)
    assert (tmp_path / "f.bin").read_bytes() == pts.tobytes()  # byte-compatible with KITTI


def test_nuscenes_layout_and_intensity_rule(tmp_path: Path) -> None:
    pts = cloud(400, cols=5)
    pts[:, 3] *= 255
    p = tmp_path / "x__LIDAR_TOP__1.pcd.bin"
    pts.tofile(p)
    pc = io.read_points(p)
    assert pc.source == "nuscenes" and pc.extra_names == ("ring",)
    assert np.allclose(pc.points[:, 3], pts[:, 3] / 255) and np.array_equal(pc.extra[:, 0], pts[:, 4])


def test_waymo_six_floats_detected_by_plausibility(tmp_path: Path) -> None:
    n = 800  # 800 * 24 bytes is also a multiple of 16: the size alone cannot tell
    pts = cloud(n, cols=4)
    pts[:, 3] *= 5
    six = np.column_stack([pts, np.full(n, 0.1), np.full(n, 1.55e15)]).astype(np.float32)
    p = tmp_path / "w.bin"
    six.tofile(p)
    pc = io.read_points(p)
    assert pc.source == "waymo" and len(pc) == n
    assert np.allclose(pc.points[:, :3], six[:, :3]) and np.allclose(pc.points[:, 3], np.tanh(six[:, 3]))
    # Forcing KITTI used to give n * 6 / 4 garbage points (timestamps as coordinates); the gate now refuses it.
    with pytest.raises(io.FrameFormatError, match=r"read as kitti \(4 floats\), as layout='kitti' says so: only 33%"):
        io.read_points(p, layout="kitti")


def test_npy_widths(tmp_path: Path) -> None:
    for cols in (3, 4, 6):
        arr = cloud(50, cols=max(cols, 4))[:, :cols]
        np.save(tmp_path / f"c{cols}.npy", arr)
        pc = io.read_points(tmp_path / f"c{cols}.npy")
        assert pc.points.shape == (50, 4) and np.allclose(pc.points[:, :3], arr[:, :3])
        if cols == 3:
            assert np.all(pc.points[:, 3] == 0)


@pytest.mark.parametrize("ext", ["pcd", "ply"])
def test_open3d_formats_keep_intensity(tmp_path: Path, ext: str) -> None:
    import open3d as o3d

    pts = cloud(300)
    pcd = o3d.t.geometry.PointCloud(o3d.core.Tensor(pts[:, :3]))
    pcd.point["intensity"] = o3d.core.Tensor(pts[:, 3:4])
    path = tmp_path / f"c.{ext}"
    assert o3d.t.io.write_point_cloud(str(path), pcd)
    pc = io.read_points(path)
    assert pc.points.shape == (300, 4)
    assert np.allclose(pc.points[:, :3], pts[:, :3], atol=1e-5) and np.allclose(pc.points[:, 3], pts[:, 3], atol=1e-6)


def test_truncated_file_error_names_size_and_fitting_layouts(tmp_path: Path) -> None:
    p = tmp_path / "t.bin"
    p.write_bytes(cloud(10).tobytes()[:-4])  # 156 bytes
    with pytest.raises(io.FrameFormatError) as e:
        io.read_points(p)
    msg = str(e.value)
    assert "156 bytes" in msg and "\n" not in msg and "4" in msg
    with pytest.raises(io.FrameFormatError, match=r"156 bytes is not a multiple of 16.*fit this size: 3"):
        io.read_points(p, layout="kitti")


def test_unknown_extension_and_missing_file(tmp_path: Path) -> None:
    p = tmp_path / "c.xyz"
    p.write_text("1 2 3")
    with pytest.raises(io.FrameFormatError, match=r"unknown point-file extension '\.xyz'"):
        io.read_points(p)
    with pytest.raises(io.FrameFormatError, match="no such file"):
        io.read_points(tmp_path / "missing.bin")
    with pytest.raises(ValueError, match="unknown layout"):
        io.read_points(p, layout="velodyne")


def test_nonfinite_points_dropped_and_counted(tmp_path: Path) -> None:
    pts = cloud(100)
    pts[[3, 50], 0] = np.nan
    pts[7, 2] = np.inf
    io.write_points(tmp_path / "n.bin", pts)
    pc = io.read_points(tmp_path / "n.bin")
    assert len(pc) == 97 and pc.num_nonfinite_dropped == 3 and np.isfinite(pc.points).all()


def test_empty_file_is_an_empty_cloud(tmp_path: Path) -> None:
    for name in ("e.bin", "e.pcd.bin"):
        (tmp_path / name).write_bytes(b"")
        pc = io.read_points(tmp_path / name)
        assert pc.points.shape == (0, 4) and pc.points.dtype == np.float32


def test_atomic_write_leaves_nothing_on_failure(tmp_path: Path) -> None:
    target = tmp_path / "out.txt"
    with pytest.raises(RuntimeError), io.atomic_write(target) as f:
        f.write("half")
        raise RuntimeError("boom")
    assert not target.exists() and list(tmp_path.iterdir()) == []
    with pytest.raises(ValueError):
        io.write_points(tmp_path / "bad.bin", np.zeros((3, 2)))
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------------------------------------ labels, calib

LINE = "Car 0.00 0 -1.58 587.01 173.33 614.12 200.12 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59"


def test_label_round_trip_with_score_and_dontcare(tmp_path: Path) -> None:
    p = tmp_path / "l.txt"
    p.write_text(LINE + "\n\nDontCare -1 -1 -10 503.89 169.71 590.61 190.13 -1 -1 -1 -1000 -1000 -1000 -10\n")
    objs = io.read_label(p)
    assert len(objs) == 2 and objs[1].is_dontcare and not objs[0].is_dontcare
    car = objs[0]
    assert car.dimensions == (1.65, 1.67, 3.64) and car.location == (-0.65, 1.71, 46.70) and car.score is None
    scored = io.KittiObject(**{**car.__dict__, "score": 0.8731})
    io.write_label(tmp_path / "r.txt", [scored, objs[1]])
    back = io.read_label(tmp_path / "r.txt")
    assert back[0] == scored and back[1].is_dontcare
    assert (tmp_path / "r.txt").read_text().splitlines()[0] == LINE + " 0.8731"


@pytest.mark.parametrize(
    ("text", "pattern"),
    [
        ("Car 0 0 0 1 2 3 4 1 1 1 0 0", r"l\.txt:2: expected 15 fields \(16 with a score\), got 13"),
        ("Car 0 0 0 1 2 3 4 1 1 1 0 0 x 0", r"l\.txt:2: field 'x' is not a number"),
        ("Car 0 7 0 1 2 3 4 1 1 1 0 0 1 0", r"l\.txt:2: occluded must be an integer 0-3"),
        ("Car 0 1.5 0 1 2 3 4 1 1 1 0 0 1 0", r"l\.txt:2: occluded must be an integer"),
        ("Car 0 0 0 1 2 3 4 1 1 1 0 0 nan 0", r"l\.txt:2: non-finite"),
    ],
)
def test_bad_label_lines_name_file_and_line(tmp_path: Path, text: str, pattern: str) -> None:
    p = tmp_path / "l.txt"
    p.write_text(LINE + "\n" + text + "\n")
    with pytest.raises(io.LabelError, match=pattern):
        io.read_label(p)


def test_calib_round_trip_and_errors(tmp_path: Path) -> None:
    cal = io.Calibration.kitti_like()
    io.write_calib(tmp_path / "c.txt", cal)
    back = io.read_calib(tmp_path / "c.txt")
    for key, mat in cal.matrices().items():
        assert np.allclose(back.matrices()[key], mat, rtol=1e-11, atol=1e-12), key
    pts = np.random.default_rng(0).uniform(-30, 30, (100, 3))
    assert np.allclose(cal.rect_to_lidar(cal.lidar_to_rect(pts)), pts, atol=1e-10)
    # the LiDAR's forward axis is the camera's optical axis (KITTI-like), and a point ahead projects into the image
    uv, depth = cal.lidar_to_image(np.array([[20.0, 0.0, 0.0]]))
    assert depth[0] > 19 and 0 < uv[0, 0] < 1242 and 0 < uv[0, 1] < 375
    lines = (tmp_path / "c.txt").read_text().splitlines()
    (tmp_path / "missing.txt").write_text("\n".join(ln for ln in lines if not ln.startswith("R0_rect")))
    with pytest.raises(io.CalibrationError, match="missing the key 'R0_rect'"):
        io.read_calib(tmp_path / "missing.txt")
    (tmp_path / "short.txt").write_text("\n".join(lines).replace("P2: ", "P2: 1 2 3 #"))
    with pytest.raises(io.CalibrationError, match="not a number"):
        io.read_calib(tmp_path / "short.txt")
    (tmp_path / "few.txt").write_text("P2: 1 2 3\nR0_rect: 1 0 0 0 1 0 0 0 1\n")
    with pytest.raises(io.CalibrationError, match=r"few\.txt:1: P2 needs 12 values, got 3"):
        io.read_calib(tmp_path / "few.txt")
    # keys are read by name, not by line position
    (tmp_path / "shuffled.txt").write_text("\n".join(reversed(lines)) + "\n")
    assert np.array_equal(io.read_calib(tmp_path / "shuffled.txt").P2, back.P2)


# ------------------------------------------------------------------------------------------------ dataset folder


def make_dataset(root: Path, n: int = 3) -> None:
    cal = io.Calibration.kitti_like()
    for i in range(n):
        fid = f"{i:06d}"
        io.write_points(root / "training" / "velodyne" / f"{fid}.bin", cloud(100, seed=i))
        (root / "training" / "label_2").mkdir(parents=True, exist_ok=True)
        (root / "training" / "label_2" / f"{fid}.txt").write_text(LINE + "\n")
        io.write_calib(root / "training" / "calib" / f"{fid}.txt", cal)
    (root / "ImageSets").mkdir(parents=True)
    (root / "ImageSets" / "train.txt").write_text("000000\n000002\n")


def test_kitti_dataset_index(tmp_path: Path) -> None:
    make_dataset(tmp_path)
    ds = KittiDataset(tmp_path)
    assert ds.ids == ["000000", "000001", "000002"]
    train = KittiDataset(tmp_path, split="train")
    assert train.ids == ["000000", "000002"] and len(train) == 2
    frame = train[1]
    assert frame.frame_id == "000002" and frame.points.shape == (100, 4) and frame.calib is not None
    gt = frame.gt()
    assert gt is not None and gt.names == ("Car",) and gt.boxes.shape == (1, 7)
    assert gt.boxes[0, 0] == pytest.approx(46.7 + 0.27, abs=0.5)  # 46.7 m ahead in the camera
    with pytest.raises(DatasetError, match=r"no split 'val'.*train"):
        KittiDataset(tmp_path, split="val")
    with pytest.raises(DatasetError, match="not a KITTI dataset folder"):
        KittiDataset(tmp_path / "training")
    with pytest.raises(DatasetError, match="frame '000009'"):
        ds.frame("000009")
    files = find_frame_files(tmp_path / "training" / "velodyne" / "000001.bin")
    assert files.label is not None and files.calib is not None and files.frame_id == "000001"


# ------------------------------------------------------------------------------------------------ real frames


def test_real_kitti_frame_objects_contain_points(kitti_real: Path) -> None:
    frame = load_frame(find_frame_files(kitti_real))
    assert frame.cloud.source == "kitti" and len(frame.cloud) == 120_268
    assert frame.objects is not None and frame.calib is not None
    assert sum(o.is_dontcare for o in frame.objects) == 4
    gt = labels_to_lidar(frame.objects, frame.calib)
    assert sorted(gt.names) == ["Car", "Cyclist", "Truck"]
    counts = count_points_in_boxes(torch.from_numpy(frame.points), torch.from_numpy(gt.boxes))
    assert (counts >= 1).all(), counts
    # the LiDAR boxes sit where the camera says: x_lidar ~ z_camera + 0.27 m
    for box, obj in zip(gt.boxes, gt.objects, strict=True):
        assert box[0] == pytest.approx(obj.location[2] + 0.27, abs=0.1)
        assert abs(math.remainder(box[6] + obj.rotation_y + math.pi / 2, 2 * math.pi)) < 0.05


def test_real_nuscenes_and_waymo_layouts(shared_data: Path) -> None:
    nus = next((shared_data / "nuscenes").glob("*.pcd.bin"))
    pc = io.read_points(nus)
    assert pc.source == "nuscenes" and len(pc) == 34_688 and pc.extra_names == ("ring",)
    assert set(np.unique(pc.extra[:, 0]).astype(int)) <= set(range(32)) and pc.points[:, 3].max() <= 1
    way = io.read_points(shared_data / "waymo" / "0000000_6floats.bin")
    assert way.source == "waymo" and len(way) == 800 and np.abs(way.points[:, :3]).max() < 200


# ------------------------------------------------------------------------------------------------ CLI


def test_info_cli_good_and_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    make_dataset(tmp_path)
    frame = tmp_path / "training" / "velodyne" / "000000.bin"
    assert info_main([str(frame)]) == 0
    out = capsys.readouterr().out
    assert "points                 100" in out and "Car" in out and "1 objects" in out
    bad = tmp_path / "bad.bin"
    bad.write_bytes(b"\0" * 18)
    badlabel = tmp_path / "bad.txt"
    badlabel.write_text("Car 1 2\n")
    for argv in (
        [str(bad)],
        [str(tmp_path / "x.las")],
        [str(frame), "--labels", str(badlabel)],
        [str(frame), "--layout", "9x"],
    ):
        assert info_main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and err.startswith("python -m detector.data.info: error:"), err
        assert "Traceback" not in err


def test_info_cli_subprocess_exit_code(tmp_path: Path) -> None:
    bad = tmp_path / "bad.bin"
    bad.write_bytes(b"\0" * 18)
    r = subprocess.run([sys.executable, "-m", "detector.data.info", str(bad)], capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 2 and "18 bytes" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
