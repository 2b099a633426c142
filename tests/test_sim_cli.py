"""``python -m detector.data.sim``: KITTI layout, determinism, resume, parallel output and one-line errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from detector.boxes import count_points_in_boxes
from detector.data.io import read_calib, read_label
from detector.data.kitti import KittiDataset
from detector.data.sim import main
from detector.data.sim.dataset import dataset_preset
from detector.data.sim.writer import split_ids, write_dataset

REPO = Path(__file__).resolve().parents[1]


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "ds"
    assert main(["--out", str(out), "--frames", "4", "--seed", "5", "--split-val", "0.25", "--quiet"]) == 0
    return out


def test_layout(dataset: Path) -> None:
    t = dataset / "training"
    for sub, ext in (("velodyne", "bin"), ("label_2", "txt"), ("calib", "txt"), ("sim_info", "json")):
        assert sorted(p.name for p in (t / sub).iterdir()) == [f"{i:06d}.{ext}" for i in range(4)]
    train = (dataset / "ImageSets" / "train.txt").read_text().split()
    val = (dataset / "ImageSets" / "val.txt").read_text().split()
    assert len(val) == 1 and sorted(train + val) == [f"{i:06d}" for i in range(4)]
    assert (train, val) == split_ids(4, 5, 0.25)
    assert json.loads((dataset / "sim_config.json").read_text())["seed"] == 5
    assert not list(dataset.rglob("*.tmp"))  # no half-written files
    calib = read_calib(t / "calib" / "000000.txt")
    ref = dataset_preset("kitti")
    assert np.allclose(calib.P2[0, 0], 721.5) and ref.image_size == (1242, 375)
    assert (t / "calib" / "000000.txt").read_bytes() == (t / "calib" / "000003.txt").read_bytes()


def test_files_read_back_with_exact_counts(dataset: Path) -> None:
    """Through the project's KITTI reader: every labelled box holds exactly the side file's number of points."""
    ds = KittiDataset(dataset, split="all")
    assert len(ds) == 4
    for i in range(4):
        fr = ds[i]
        info = json.loads((dataset / "training" / "sim_info" / f"{fr.frame_id}.json").read_text())
        gt = fr.gt()
        assert gt is not None and len(gt.names) == len(info["objects"]) > 0
        n = count_points_in_boxes(torch.from_numpy(fr.points), torch.from_numpy(gt.boxes)).tolist()
        assert n == [o["num_points_in_box"] for o in info["objects"]]
        assert list(gt.names) == [o["type"] for o in info["objects"]]
        assert info["num_points"] == fr.points.shape[0]
        labels = read_label(dataset / "training" / "label_2" / f"{fr.frame_id}.txt")
        assert sum(o.is_dontcare for o in labels) == info["num_dontcare"]


def test_same_seed_same_bytes_and_resume(dataset: Path, tmp_path: Path) -> None:
    other = tmp_path / "again"
    assert main(["--out", str(other), "--frames", "4", "--seed", "5", "--split-val", "0.25", "--quiet"]) == 0
    assert _files(other) == _files(dataset)
    # Interrupted run: one frame lost its side file (written last), another its point file.
    (other / "training" / "sim_info" / "000002.json").unlink()
    (other / "training" / "velodyne" / "000001.bin").unlink()
    stats = write_dataset(other, 4, 5, dataset_preset("kitti"), 0.25, progress=False)
    assert stats == {"generated": 2, "skipped": 2}
    assert _files(other) == _files(dataset)


@pytest.mark.slow
def test_parallel_workers_give_the_same_bytes(dataset: Path, tmp_path: Path) -> None:
    par = tmp_path / "par"
    assert (
        main(["--out", str(par), "--frames", "4", "--seed", "5", "--split-val", "0.25", "--workers", "2", "--quiet"])
        == 0
    )
    assert _files(par) == _files(dataset)


def test_other_seed_other_data(dataset: Path, tmp_path: Path) -> None:
    other = tmp_path / "s6"
    assert main(["--out", str(other), "--frames", "1", "--seed", "6", "--quiet"]) == 0
    a = (dataset / "training" / "velodyne" / "000000.bin").read_bytes()
    assert (other / "training" / "velodyne" / "000000.bin").read_bytes() != a


def _error(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    with pytest.raises(SystemExit) as e:
        rc = main(argv)
        raise SystemExit(rc)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    return err


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--frames", "-1"], "--frames must be >= 0"),
        (["--frames", "2", "--seed", "-3"], "--seed must be >= 0"),
        (["--frames", "2", "--preset", "nuscenes"], "invalid choice"),
        (["--frames", "2", "--split-val", "1.5"], "--split-val"),
        (["--frames", "2", "--workers", "0"], "--workers"),
        (["--frames", "two"], "invalid int value"),
    ],
)
def test_bad_arguments(capsys: pytest.CaptureFixture[str], tmp_path: Path, args: list[str], needle: str) -> None:
    err = _error(capsys, ["--out", str(tmp_path / "x"), *args])
    assert needle in err
    assert not (tmp_path / "x" / "training").exists()


def test_unwritable_output(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    err = _error(capsys, ["--out", str(blocker / "sub"), "--frames", "1"])
    assert "cannot write to output directory" in err
    err = _error(capsys, ["--out", str(blocker), "--frames", "1"])
    assert "not a directory" in err
    if os.geteuid() != 0:  # root may write anywhere, so this case only means something for other users
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o500)
        assert "cannot write" in _error(capsys, ["--out", str(ro / "d"), "--frames", "1"])


def test_resume_with_other_settings_is_refused(capsys: pytest.CaptureFixture[str], dataset: Path) -> None:
    before = _files(dataset)
    err = _error(capsys, ["--out", str(dataset), "--frames", "4", "--seed", "9"])
    assert "another seed" in err
    err = _error(capsys, ["--out", str(dataset), "--frames", "4", "--seed", "5", "--preset", "waymo"])
    assert "another preset" in err
    assert _files(dataset) == before


def test_module_entry_point(tmp_path: Path) -> None:
    out = tmp_path / "m"
    r = subprocess.run(
        [sys.executable, "-m", "detector.data.sim", "--out", str(out), "--frames", "1", "--preset", "waymo", "--quiet"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert r.returncode == 0, r.stderr
    assert "1 frames generated" in r.stdout
    info = json.loads((out / "training" / "sim_info" / "000000.json").read_text())
    assert info["preset"] == "waymo" and info["sensor"] == "waymo_top"
    r = subprocess.run(
        [sys.executable, "-m", "detector.data.sim", "--out", str(out), "--frames", "-2"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert r.returncode == 2 and r.stderr.count("\n") == 1
