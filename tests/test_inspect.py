"""workbench.inspect and the Rerun logging: recordings written, read back and checked against the trace."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
import torch

from detector.checkpoint import save_checkpoint
from detector.config import NmsConfig, preset
from detector.data import io
from detector.model import PopRcnn
from workbench.inspect import main as inspect_main
from workbench.inspect import vulkan_available
from workbench.rerun_log import ENTITY_PATHS, log_static, log_trace
from workbench.rrd import entity_instance_counts

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small deterministic POP-RCNN-V lite checkpoint (8 RoIs at test time, every stage present)."""
    cfg = preset("pop_rcnn_v_lite")
    cfg = replace(cfg, rpn=replace(cfg.rpn, nms_test=NmsConfig(512, 8, 0.7)), head=replace(cfg.head, score_thresh=0.0))
    torch.manual_seed(0)
    return save_checkpoint(PopRcnn(cfg).eval(), tmp_path_factory.mktemp("ckpt") / "lite.safetensors")


@pytest.fixture(scope="module")
def kitti_frame(tmp_path_factory: pytest.TempPathFactory, scene) -> Path:
    """The synthetic scene stored as a KITTI-layout frame with labels and calibration."""
    from detector.boxes import boxes_lidar_to_camera

    points, boxes = scene
    root = tmp_path_factory.mktemp("kitti")
    cal = io.Calibration.kitti_like()
    frame = root / "training" / "velodyne" / "000007.bin"
    io.write_points(frame, points.numpy())
    io.write_calib(root / "training" / "calib" / "000007.txt", cal)
    loc, dims, ry = boxes_lidar_to_camera(boxes.double(), cal)
    objs = [
        io.KittiObject("Car", 0.0, 0, 0.0, (0.0, 0.0, 50.0, 50.0), tuple(d.tolist()), tuple(c.tolist()), float(r))
        for c, d, r in zip(loc, dims, ry, strict=True)
    ]
    io.write_label(root / "training" / "label_2" / "000007.txt", objs)
    return frame


def test_log_trace_read_back_matches_trace(tmp_path: Path, checkpoint: Path, scene) -> None:
    from detector.checkpoint import load_checkpoint

    points, _ = scene
    model = load_checkpoint(checkpoint)
    out = model.detect(points, trace=True)
    tr = out.trace
    rec = rr.RecordingStream("test", recording_id="t")
    path = tmp_path / "t.rrd"
    rec.save(str(path))
    log_static(rec, model.cfg.class_names)
    logged = log_trace(rec, tr, model.cfg.class_names, rois="all")
    rec.flush()
    rec.disconnect()
    back = entity_instance_counts(path)
    for p in ENTITY_PATHS:
        assert p in back, p
        assert back[p] == logged[p], p
    assert back["world/points"] == points.shape[0]
    assert back["world/voxels"] == tr.voxels.num_voxels
    assert back["world/sparse/2x"] == tr.sparse.levels["x_conv2"].num_sites
    assert back["world/proposals"] == int(tr.proposals.mask.sum()) == 8
    assert back["world/detections"] == len(out.detections)
    for k, lv in enumerate(tr.grid.levels):  # all 8 RoIs: (6³ + 4³ + 2³ + 2³) grid points each
        assert back[f"world/grid/L{k}"] == back[f"world/fused/L{k}"] == 8 * lv.points.shape[1]
    assert back["world/grid/L0"] == 8 * 216 and back["world/grid/L1"] == 8 * 64


def test_inspect_cli_with_labels(tmp_path: Path, checkpoint: Path, kitti_frame: Path) -> None:
    out = tmp_path / "frame.rrd"
    assert inspect_main([str(kitti_frame), "--checkpoint", str(checkpoint), "--rerun-save", str(out)]) == 0
    back = entity_instance_counts(out)
    assert back["world/points"] == io.read_points(kitti_frame).points.shape[0]
    assert back["world/gt"] == 6  # labels found next to the frame
    assert back["world/tp"] + back["world/fp"] == back["world/detections"]
    assert back["world/tp"] + back["world/fn"] <= 6
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frame.rrd"]  # no partial file left


def test_inspect_dataset_root_gives_one_step_per_frame(tmp_path: Path, checkpoint: Path, kitti_frame: Path) -> None:
    root = kitti_frame.parents[2]
    out = tmp_path / "ds.rrd"
    assert inspect_main([str(root), "--split", "all", "--checkpoint", str(checkpoint), "--rerun-save", str(out)]) == 0
    assert entity_instance_counts(out)["summary"] == 1


def test_inspect_real_kitti_scan(tmp_path: Path, checkpoint: Path, kitti_real: Path) -> None:
    out = tmp_path / "real.rrd"
    assert inspect_main([str(kitti_real), "--checkpoint", str(checkpoint), "--rerun-save", str(out)]) == 0
    back = entity_instance_counts(out)
    assert back["world/points"] == 120_268
    assert back["world/gt"] == 3  # Truck, Car, Cyclist (DontCare dropped)
    assert back["world/fn"] <= 2  # the Truck is not a class of the model, so it cannot be missed
    assert all(p in back for p in ENTITY_PATHS)


@pytest.mark.skipif(not vulkan_available(), reason="no Vulkan loader (libvulkan1 + mesa-vulkan-drivers) installed")
def test_screenshot_is_not_blank(tmp_path: Path, checkpoint: Path, kitti_frame: Path) -> None:
    from PIL import Image

    png = tmp_path / "shot.png"
    rc = inspect_main(
        [
            str(kitti_frame),
            "--checkpoint",
            str(checkpoint),
            "--rerun-save",
            str(tmp_path / "s.rrd"),
            "--screenshot",
            str(png),
        ]
    )
    assert rc == 0 and png.is_file()
    img = np.asarray(Image.open(png).convert("RGB"), dtype=np.float64)
    assert img.shape[0] > 500 and img.shape[1] > 800
    assert img.std() > 10  # not a blank frame
    assert len(np.unique(img.reshape(-1, 3)[::97], axis=0)) > 100  # many distinct colours: data was drawn


def _bad_runs(tmp_path: Path, checkpoint: Path, kitti_frame: Path) -> list[tuple[list[str], str]]:
    trunc = tmp_path / "trunc.bin"
    trunc.write_bytes(b"\0" * 30)
    lonely = tmp_path / "lonely.bin"
    io.write_points(lonely, np.zeros((10, 4), np.float32))
    label = tmp_path / "l.txt"
    label.write_text("Car 0 0 0 1 2 3 4 1.5 1.6 3.9 0 1.7 10 0\n")
    return [
        ([str(tmp_path / "missing.bin")], "no such file"),
        ([str(trunc)], "30 bytes"),
        ([str(lonely), "--labels", str(label)], "need a calibration"),
        ([str(kitti_frame), "--checkpoint", str(checkpoint), "--preset", "voxel_rcnn_lite"], "in the checkpoint but"),
        ([str(kitti_frame), "--preset", "no_such_preset"], "unknown preset"),
        ([str(kitti_frame), "--rois", "top-x"], "top-K needs a number"),
    ]


def test_bad_inputs_one_line_exit_2_no_rrd(
    tmp_path: Path, checkpoint: Path, kitti_frame: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    work = tmp_path / "work"
    work.mkdir()
    for argv, msg in _bad_runs(work, checkpoint, kitti_frame):
        rc = inspect_main([*argv, "--rerun-save", str(work / "out.rrd")])
        assert rc == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and msg in err[0] and "Traceback" not in err[0], (argv, err)
        assert not list(work.glob("*.rrd*")) and not list(work.glob(".*rrd*")), argv


def test_checkpoint_with_the_wrong_config_is_refused(tmp_path: Path, checkpoint: Path, kitti_frame: Path) -> None:
    other = tmp_path / "other.safetensors"
    torch.manual_seed(0)
    save_checkpoint(PopRcnn(preset("voxel_rcnn_lite")), other)
    other.with_suffix(".json").write_text(checkpoint.with_suffix(".json").read_text())  # a POP-RCNN-V config
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "workbench.inspect",
            str(kitti_frame),
            "--checkpoint",
            str(other),
            "--rerun-save",
            str(tmp_path / "y.rrd"),
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    assert r.returncode == 2, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "tensor" in r.stderr and "Traceback" not in r.stderr
    assert not list(tmp_path.glob("*.rrd*"))
