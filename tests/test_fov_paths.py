"""The camera-FOV crop (``data.fov_points_only``) used identically on every path that runs the detector, the presets
that turn it on, the demo models that must keep it off, and the note about the demo models on real scans.

Each path is checked by what the model itself receives: a wrapper records the points handed to ``model.detect``
(training: the sample the loader builds), which must be exactly the frame's points inside the camera image
(:func:`detector.data.fov.fov_mask`, checked against OpenPCDet's own mask in ``tests/test_fov.py``).
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
import yaml
from conftest import tiny_config

from detector.checkpoint import CheckpointError, load_checkpoint, load_model, read_checkpoint_config, save_checkpoint
from detector.config import PRESETS, DataConfig, DetectorConfig, preset
from detector.data.fov import fov_mask, image_size_of, labelled_all_around
from detector.data.io import DataError
from detector.data.kitti import KittiDataset
from detector.data.sim.writer import write_frame
from detector.interop.openpcdet import config_from_openpcdet, read_openpcdet_yaml
from detector.model import PopRcnn
from detector.train.data import TrainDataset
from workbench import fp as fp_cli
from workbench.evaluate import detector_predictor
from workbench.inspect import main as inspect_main
from workbench.serve import main as serve_main
from workbench.session import (
    DEMO_MODELS,
    Session,
    demo_model_note,
    detect_points,
    load_demo_model,
    model_input,
    resolve_frames,
    resolve_model,
)
from workbench.viser_app import serve

REPO = Path(__file__).resolve().parents[1]
VRC = REPO.parent / "shared" / "interop" / "openpcdet" / "voxel_rcnn_car"


class Recording:
    """A model that records the points each ``detect`` call receives (the detector's input, nothing else)."""

    def __init__(self, model: PopRcnn) -> None:
        self.model, self.cfg, self.seen = model, model.cfg, []

    def detect(self, points: Any, *, trace: bool = False) -> Any:
        self.seen.append(np.asarray(points).copy())
        return self.model.detect(points, trace=trace)


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory, sim_frame) -> Path:
    """The simulated KITTI frame 0 in KITTI layout (points, labels, calibration)."""
    out = tmp_path_factory.mktemp("kitti")
    write_frame(out, sim_frame)
    return out


@pytest.fixture(scope="module")
def frame(root: Path) -> tuple[np.ndarray, np.ndarray]:
    """The frame's points and the camera-FOV mask of them."""
    f = KittiDataset(root, "all").frame("000000")
    mask = fov_mask(f.points, f.calib, image_size_of(f.files.points))
    assert 1000 < mask.sum() < 0.5 * len(mask), "the frame must have points on both sides of the image border"
    return f.points, mask


@pytest.fixture(scope="module")
def model() -> PopRcnn:
    """The conftest tiny POP-RCNN-V with the crop on (as the lite preset it follows), untrained, all scores kept."""
    torch.manual_seed(0)
    return PopRcnn(replace(tiny_config(score_thresh=0.0), data=DataConfig(fov_points_only=True))).eval()


def _off(m: PopRcnn) -> PopRcnn:
    return PopRcnn(replace(m.cfg, data=DataConfig(fov_points_only=False))).eval()


# ----------------------------------------------------------------------------------------------------------------------
# presets, checkpoints, the OpenPCDet importer
# ----------------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_crops_to_the_camera_fov(name: str) -> None:
    """All presets are KITTI-layout detectors (front range), as OpenPCDet's KITTI configs: FOV_POINTS_ONLY True."""
    cfg = preset(name)
    assert cfg.data.fov_points_only
    assert cfg.voxel.point_cloud_range[0] == 0.0, "a preset that sees behind the sensor must not crop to the camera"


def test_a_saved_config_without_a_data_section_loads_without_the_crop(tmp_path: Path, model: PopRcnn) -> None:
    """Checkpoints written before the crop existed (the demo models) have no ``data`` in their config."""
    assert DetectorConfig().data.fov_points_only is False  # the dataclass default: what a missing section means
    data = preset("pop_rcnn_v_lite").to_dict()
    del data["data"]
    assert DetectorConfig.from_dict(data).data.fov_points_only is False
    path = save_checkpoint(_off(model), tmp_path / "old.safetensors")
    saved = json.loads(path.with_suffix(".json").read_text())
    assert saved["data"] == {"fov_points_only": False}
    for loaded in (load_checkpoint(path), load_model(str(path)), resolve_model(str(path), None, "cpu")[0]):
        assert loaded.cfg.data.fov_points_only is False  # the checkpoint's config, not the preset's default
    on = save_checkpoint(model, tmp_path / "new.safetensors")
    assert read_checkpoint_config(on).data.fov_points_only and load_checkpoint(on).cfg.data.fov_points_only


def test_the_demo_models_crop_like_their_presets() -> None:
    """The shipped demo models (v2) were trained on camera-FOV-cropped frames: every way of loading them crops."""
    for name, weights in DEMO_MODELS.items():
        assert json.loads(weights.with_suffix(".json").read_text())["data"]["fov_points_only"] is True, name
        assert load_checkpoint(weights).cfg.data.fov_points_only is True, name
        assert load_demo_model(name).cfg.data.fov_points_only is True, name
        assert preset(name).data.fov_points_only, name
    default, warning = resolve_model(None, None, "cpu")
    assert warning is None and default.cfg.data.fov_points_only is True
    # --checkpoint with --preset: the preset's architecture, the checkpoint's frame pipeline; --set still decides last
    demo = str(DEMO_MODELS["pop_rcnn_v_lite"])
    assert resolve_model(demo, "pop_rcnn_v_lite", "cpu")[0].cfg.data.fov_points_only is True
    off = resolve_model(demo, "pop_rcnn_v_lite", "cpu", overrides=["data.fov_points_only=false"])[0]
    assert off.cfg.data.fov_points_only is False


def test_openpcdet_importer_maps_fov_points_only() -> None:
    """OpenPCDet's kitti_dataset.yaml says FOV_POINTS_ONLY: True; the importer carries it, and False as False."""
    if not (VRC / "voxel_rcnn_car.yaml").is_file():
        pytest.skip(f"OpenPCDet reference configs not found at {VRC}")
    dataset, _ = read_openpcdet_yaml(VRC / "kitti_dataset.yaml")
    assert dataset["FOV_POINTS_ONLY"] is True
    model = yaml.safe_load((VRC / "voxel_rcnn_car.yaml").read_text())
    for flag in (True, False):
        data = {k: v for k, v in model["DATA_CONFIG"].items() if k != "_BASE_CONFIG_"}
        cfg = {**model, "DATA_CONFIG": {**dataset, **data, "FOV_POINTS_ONLY": flag}}
        assert config_from_openpcdet(cfg).config.data.fov_points_only is flag


# ----------------------------------------------------------------------------------------------------------------------
# every path that runs the detector
# ----------------------------------------------------------------------------------------------------------------------


def test_session_detect_path_crops_and_keeps_the_rest(root: Path, frame, model: PopRcnn) -> None:
    points, mask = frame
    rec = Recording(model)
    d = Session(tuple(resolve_frames(root, split="all")), rec).detect(0)
    assert len(rec.seen) == 1
    np.testing.assert_array_equal(rec.seen[0], points[mask])
    assert d.trace.points.frame_points(0).shape[0] == int(mask.sum()) < d.num_points == len(points)
    np.testing.assert_array_equal(d.outside, points[~mask])
    off = Recording(_off(model))
    d = Session(tuple(resolve_frames(root, split="all")), off).detect(0)
    assert len(off.seen[0]) == len(points) and d.outside is None and d.note is None


def test_benchmark_input_is_what_the_model_sees(tmp_path: Path, root: Path, frame, model: PopRcnn) -> None:
    """``model_input`` (the benchmarks' points) crops as the detect path does; no calibration: the whole file."""
    points, mask = frame
    path = root / "training" / "velodyne" / "000000.bin"
    np.testing.assert_array_equal(model_input(model, path), points[mask])
    np.testing.assert_array_equal(model_input(_off(model), resolve_frames(path)[0]), points)
    bare = tmp_path / "000000.bin"
    bare.write_bytes(path.read_bytes())
    np.testing.assert_array_equal(model_input(model, bare), points)


def test_no_calibration_runs_the_whole_frame_with_a_note(frame, model: PopRcnn) -> None:
    points, _ = frame
    d = detect_points(model, points, None, "x/velodyne/000000.bin")
    assert len(d.points) == len(points) and d.outside is None
    assert d.note is not None and "no calibration" in d.note and "FOV_POINTS_ONLY" in d.note


def test_evaluate_detect_path_crops(root: Path, frame, model: PopRcnn) -> None:
    points, mask = frame
    rec, seen = Recording(model), []
    predict = detector_predictor(rec, trace=True, on_detect=seen.append)
    lines = predict(KittiDataset(root, "all").frame("000000"))
    assert isinstance(lines, list) and len(seen) == 1
    np.testing.assert_array_equal(rec.seen[0], points[mask])
    assert seen[0].trace.points.frame_points(0).shape[0] == int(mask.sum()) < len(points)


def test_fp_detect_path_crops(root: Path, frame, model: PopRcnn) -> None:
    points, mask = frame
    rec = Recording(model)
    out = list(fp_cli._detected_frames(rec, KittiDataset(root, "all"), ["000000"], fp_cli._FovTally(None)))
    assert len(out) == 1 and len(rec.seen) == 1
    np.testing.assert_array_equal(rec.seen[0], points[mask])


def test_training_samples_are_cropped_like_inference(root: Path, frame, model: PopRcnn) -> None:
    points, mask = frame
    sample = TrainDataset(root, "all", model.cfg)[0]  # no augmentation: the frame as the loader builds it
    np.testing.assert_array_equal(sample.points.numpy(), points[mask].astype(np.float32))
    whole = TrainDataset(root, "all", _off(model).cfg)[0]
    assert whole.points.shape[0] == len(points)


def test_training_refuses_the_crop_on_data_labelled_all_around(tmp_path: Path, root: Path, model: PopRcnn) -> None:
    (tmp_path / "training").symlink_to(root / "training", target_is_directory=True)
    (tmp_path / "sim_config.json").write_text(json.dumps({"config": {"label_fov": "all", "image_size": [1242, 375]}}))
    assert labelled_all_around(tmp_path) and not labelled_all_around(root)
    with pytest.raises(DataError, match=r"label_fov 'all'.*data\.fov_points_only=false"):
        TrainDataset(tmp_path, "all", model.cfg)
    assert len(TrainDataset(tmp_path, "all", _off(model).cfg)) == 1


def test_image_size_comes_from_the_simulators_config(tmp_path: Path) -> None:
    velo = tmp_path / "training" / "velodyne"
    velo.mkdir(parents=True)
    (tmp_path / "sim_config.json").write_text(json.dumps({"config": {"image_size": [640, 200]}}))
    assert image_size_of(velo / "000000.bin") == (640, 200)
    (tmp_path / "sim_config.json").write_text("{not json")
    assert image_size_of(velo / "000000.bin") == (1242, 375)


def test_serve_path_draws_what_the_model_saw(tmp_path: Path, root: Path, frame, model: PopRcnn) -> None:
    points, mask = frame
    ckpt = save_checkpoint(model, tmp_path / "tiny.safetensors")
    app = serve(str(root / "training" / "velodyne" / "000000.bin"), checkpoint=str(ckpt), max_points=None)
    try:
        assert app.view.num_points == int(mask.sum()) and app.view.num_outside_fov == int((~mask).sum())
        (inside,) = app.layer_handles("points")
        (outside,) = app.layer_handles("points_outside_fov")
        np.testing.assert_allclose(np.asarray(inside.points), points[mask, :3])
        np.testing.assert_allclose(np.asarray(outside.points), points[~mask, :3])
        assert outside.point_size < inside.point_size
    finally:
        app.stop()


# ----------------------------------------------------------------------------------------------------------------------
# the note about the demo models
# ----------------------------------------------------------------------------------------------------------------------


def test_demo_model_note_only_for_the_demo_weights(tmp_path: Path, model: PopRcnn) -> None:
    default = demo_model_note(None)
    assert default is not None and "demo model pop_rcnn_v_lite" in default
    assert "simulated LiDAR only" in default and "assets/models/README.md" in default
    voxel = DEMO_MODELS["voxel_rcnn_lite"]
    for named in (str(voxel), str(voxel.with_suffix(".json")), str(voxel.with_suffix(""))):
        note = demo_model_note(named)
        assert note is not None and "demo model voxel_rcnn_lite" in note, named
    assert demo_model_note(str(DEMO_MODELS["pop_rcnn_v_lite"]), "pop_rcnn_v_lite") == default  # same weights
    ours = save_checkpoint(model, tmp_path / "ours.safetensors")
    assert demo_model_note(str(ours)) is None
    assert demo_model_note(None, "pop_rcnn_v_lite") is None  # untrained preset: its own warning, not this note
    assert demo_model_note("model.pth") is None
    assert "demo model voxel_rcnn_lite" in demo_model_note("voxel_rcnn_lite")  # a demo model by its name


def test_a_demo_model_is_opened_by_its_name(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    if not DEMO_MODELS["voxel_rcnn_lite"].is_file():
        pytest.skip("no shipped demo model")
    by_name, warning = resolve_model("voxel_rcnn_lite", None, "cpu")
    by_path = load_checkpoint(DEMO_MODELS["voxel_rcnn_lite"])
    assert warning is None and by_name.cfg == by_path.cfg
    assert all(
        torch.equal(a, b) for a, b in zip(by_name.state_dict().values(), by_path.state_dict().values(), strict=True)
    )
    monkeypatch.chdir(tmp_path)  # a file of that name here wins over the demo model
    (tmp_path / "voxel_rcnn_lite").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError):
        resolve_model("voxel_rcnn_lite", None, "cpu")


def test_inspect_prints_the_demo_note(tmp_path: Path, root: Path, model: PopRcnn, capsys) -> None:
    frame_path = root / "training" / "velodyne" / "000000.bin"
    assert inspect_main([str(frame_path), "--rerun-save", str(tmp_path / "demo.rrd")]) == 0
    err = capsys.readouterr().err.splitlines()
    notes = [ln for ln in err if "trained on simulated LiDAR only" in ln]
    assert notes == [f"note: {demo_model_note(None)}"], err
    ckpt = save_checkpoint(model, tmp_path / "tiny.safetensors")
    assert inspect_main([str(frame_path), "--checkpoint", str(ckpt), "--rerun-save", str(tmp_path / "t.rrd")]) == 0
    assert "simulated LiDAR" not in capsys.readouterr().err


def _serve_stderr(argv: list[str], capsys, deadline_s: float = 300.0) -> str:
    """``workbench.serve`` in a thread until it prints its URL, then stopped; everything it wrote to stderr."""
    stop, rc, out, err = threading.Event(), [], "", ""
    t = threading.Thread(target=lambda: rc.append(serve_main(argv, stop=stop)))
    t.start()
    try:
        deadline = time.monotonic() + deadline_s
        while "serving the workbench at" not in out and time.monotonic() < deadline and t.is_alive():
            got = capsys.readouterr()
            out, err = out + got.out, err + got.err
            time.sleep(0.1)
        assert "serving the workbench at" in out, (rc, err)
    finally:
        stop.set()
        t.join(timeout=deadline_s)
    assert rc == [0]
    return err + capsys.readouterr().err


def test_serve_prints_the_demo_note(tmp_path: Path, root: Path, model: PopRcnn, capsys) -> None:
    frame_path = str(root / "training" / "velodyne" / "000000.bin")
    err = _serve_stderr([frame_path, "--max-points", "2000"], capsys)
    assert f"note: {demo_model_note(None)}" in err.splitlines(), err
    ckpt = save_checkpoint(model, tmp_path / "tiny.safetensors")
    err = _serve_stderr([frame_path, "--checkpoint", str(ckpt), "--max-points", "2000"], capsys)
    assert "simulated LiDAR" not in err, err
