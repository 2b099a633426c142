"""Issue 16, input validation: bad points, calibrations, labels, split files and checkpoints are refused in one line.

Grouped by input kind. Each group checks the library (the DataError subclass and its message) and at least one CLI in
a subprocess: exit status 2, exactly one line on stderr, no traceback, no output file. Inputs are built from
``assets/kitti_sim`` (two simulated frames in KITTI layout) and, to calibrate the point-layout rules on real scans,
from ``../shared/data`` (skipped visibly when absent).
"""

from __future__ import annotations

import json
import logging
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from detector.data import io, labels
from detector.data.kitti import DatasetError, KittiDataset, labels_to_lidar

REPO = Path(__file__).resolve().parents[1]
SIM = REPO / "assets" / "kitti_sim"
SIM_FRAME = SIM / "training" / "velodyne" / "000000.bin"
SIM_LABEL = SIM / "training" / "label_2" / "000000.txt"
SIM_CALIB = SIM / "training" / "calib" / "000000.txt"
CAR = "Car 0.00 0 -1.58 587.01 173.33 614.12 200.12 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59"


def run_cli(*args: str | Path) -> subprocess.CompletedProcess[str]:
    """A CLI in a fresh interpreter, from the repository root (generous timeout: a loaded 2-core machine is slow)."""
    cmd = [sys.executable, "-m", *map(str, args)]
    return subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=600)


def assert_refused(r: subprocess.CompletedProcess[str], *needles: str) -> str:
    """Exit status 2, exactly one line on stderr, no traceback; the line contains every needle."""
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr[-2000:]
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


def truncated(data: bytes, fits: tuple[int, ...]) -> bytes:
    """``data`` minus the fewest trailing bytes (a multiple of 4) whose size is a multiple of exactly ``fits`` among
    the KITTI (16), nuScenes (20) and Waymo (24) record sizes."""
    for cut in range(4, 4096, 4):
        size = len(data) - cut
        if tuple(c for c in (16, 20, 24) if size % c == 0) == fits:
            return data[:size]
    raise AssertionError(f"no truncation fits {fits}")


def text_bytes(size: int) -> bytes:
    """ASCII prose of exactly ``size`` bytes."""
    line = b"Car 0.00 0 -1.58 587.01 173.33 614.12 200.12 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59 # a label line\n"
    return (line * (size // len(line) + 1))[:size]


# ------------------------------------------------------------------------------------------------ points


@pytest.mark.parametrize(("fits", "read_as"), [((20,), "nuscenes"), ((24,), "waymo"), ((), None)])
def test_kitti_scan_cut_to_another_record_size_is_refused(tmp_path: Path, fits: tuple[int, ...], read_as: str) -> None:
    """Before: a KITTI scan cut to 20 (24) bytes per record was read as nuScenes (Waymo) and every tool went on."""
    p = tmp_path / "scan.bin"
    p.write_bytes(truncated(SIM_FRAME.read_bytes(), fits))
    size = p.stat().st_size
    with pytest.raises(io.FrameFormatError) as e:
        io.read_points(p)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(f"{p}: {size} bytes")
    if fits:  # each layout considered is named with the reason it was refused
        assert "kitti (4 floats): the size is not a multiple of 16 bytes" in msg
        assert f"{read_as} (" in msg and "% of rows look like points" in msg


def test_kitti_scan_cut_to_whole_points_still_reads(tmp_path: Path) -> None:
    data = SIM_FRAME.read_bytes()
    cut = truncated(data, (16,))
    p = tmp_path / "scan.bin"
    p.write_bytes(cut)
    pc = io.read_points(p)
    full = np.frombuffer(data, np.float32).reshape(-1, 4)
    assert pc.source == "kitti" and len(pc) == len(cut) // 16 and np.array_equal(pc.points, full[: len(pc)])


@pytest.mark.parametrize("fits", [(20,), (24,), ()])
def test_truncated_scan_inside_velodyne_is_refused_not_reread(tmp_path: Path, fits: tuple[int, ...]) -> None:
    p = tmp_path / "training" / "velodyne" / "000000.bin"
    p.parent.mkdir(parents=True)
    p.write_bytes(truncated(SIM_FRAME.read_bytes(), fits))
    with pytest.raises(
        io.FrameFormatError, match=r"bytes is not a multiple of 16 \(4 float32 per point, as it lies in"
    ):
        io.read_points(p)


@pytest.mark.parametrize("where", ["plain", "velodyne", "layout"])
def test_text_file_is_never_points(tmp_path: Path, where: str) -> None:
    """Before: 16,000 bytes of text became 1,000 KITTI points with x up to 1e31 (or, all digits, points at ~1e-10 m)."""
    folder = tmp_path / "velodyne" if where == "velodyne" else tmp_path
    folder.mkdir(exist_ok=True)
    for name, data in (("prose.bin", text_bytes(16_000)), ("digits.bin", b"12.5 3.25 -1.0 0.5\n" * 800 + b"...\n")):
        p = folder / name
        p.write_bytes(data)
        with pytest.raises(io.FrameFormatError, match=r"bytes of plain text, not binary float32 point rows"):
            io.read_points(p, layout="kitti" if where == "layout" else "auto")


def test_layout_decided_by_name_folder_or_argument_still_passes_the_gate(tmp_path: Path) -> None:
    data = SIM_FRAME.read_bytes()  # 1,814,800 bytes: a multiple of 16 and of 20
    named = tmp_path / "x__LIDAR_TOP__1.pcd.bin"
    named.write_bytes(data)
    with pytest.raises(io.FrameFormatError, match=r"as its name ends in \.pcd\.bin.*ring index 0-127"):
        io.read_points(named)
    velodyne = tmp_path / "velodyne" / "000000.bin"
    velodyne.parent.mkdir()
    velodyne.write_bytes(data)
    assert io.read_points(velodyne).source == "kitti"
    # an unusual but point-like file: refused where its name or folder claims KITTI, read when layout= forces it
    rng = np.random.default_rng(0)
    odd = np.column_stack([rng.uniform(-20, 20, (50, 3)), rng.uniform(-20, 20, 50)]).astype(np.float32)
    io.write_points(velodyne, odd)
    with pytest.raises(io.FrameFormatError, match=r"intensity in \[0, 255\].*layout='kitti' reads it anyway"):
        io.read_points(velodyne)
    assert np.array_equal(io.read_points(velodyne, layout="kitti").points[:, :3], odd[:, :3])
    # an all-zero cloud fits KITTI and nuScenes equally: the tie goes to KITTI
    io.write_points(tmp_path / "zeros.bin", np.zeros((10, 4), np.float32))
    assert io.read_points(tmp_path / "zeros.bin").source == "kitti"


def test_real_scans_pass_the_gate_and_their_damaged_copies_do_not(shared_data: Path, tmp_path: Path) -> None:
    kitti = sorted((shared_data / "kitti" / "training" / "velodyne").glob("00000[0-2].bin"))
    nus = next((shared_data / "nuscenes").glob("*.pcd.bin"))
    way = shared_data / "waymo" / "0000000_6floats.bin"
    if len(kitti) < 3 or not way.is_file():
        pytest.skip(f"real sample frames incomplete in {shared_data}")
    assert [len(io.read_points(p)) for p in kitti] == [115_384, 120_268, 126_891]
    assert all(io.read_points(p).source == "kitti" for p in kitti)
    # the same bytes outside any dataset folder, and the nuScenes scan without its .pcd.bin name, read by plausibility
    plain = tmp_path / "plain"
    plain.mkdir()
    for src, source in ((kitti[2], "kitti"), (nus, "nuscenes"), (way, "waymo")):
        shutil.copy(src, plain / "scan.bin")
        assert io.read_points(plain / "scan.bin").source == source, src
    # truncated copies that fit another record size are refused
    for src, fits in ((kitti[0], (20,)), (kitti[1], (24,)), (nus, (16,)), (nus, (24,)), (way, (20,))):
        (plain / "cut.bin").write_bytes(truncated(src.read_bytes(), fits))
        with pytest.raises(io.FrameFormatError, match="do not look like LiDAR points in any layout"):
            io.read_points(plain / "cut.bin")
    # nuScenes and Waymo scans inside velodyne/ are refused with the layout that fits them, and read when asked for
    velo = tmp_path / "velodyne"
    velo.mkdir()
    for src, name in ((nus, "nuscenes"), (way, "waymo")):
        shutil.copy(src, velo / "000000.bin")
        with pytest.raises(io.FrameFormatError, match=rf"reads cleanly as {name} .*pass layout='{name}'"):
            io.read_points(velo / "000000.bin")
        assert io.read_points(velo / "000000.bin", layout=name).source == name


def test_cli_refuses_truncated_and_text_frames(tmp_path: Path) -> None:
    cut = tmp_path / "cut.bin"
    cut.write_bytes(truncated(SIM_FRAME.read_bytes(), (20,)))
    assert_refused(run_cli("detector.data.info", cut), str(cut), f"{cut.stat().st_size} bytes", "nuscenes (5 floats)")
    text = tmp_path / "text.bin"
    text.write_bytes(text_bytes(16_000))
    out = tmp_path / "out.rrd"
    assert_refused(run_cli("workbench.inspect", text, "--rerun-save", out), str(text), "16000 bytes of plain text")
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["cut.bin", "text.bin"]


# ------------------------------------------------------------------------------------------------ calibration


def calib_text(**changes: str) -> str:
    """The simulated frame's calibration with some matrices replaced (``KEY="values"``)."""
    lines = []
    for line in SIM_CALIB.read_text().splitlines():
        key = line.split(":")[0]
        lines.append(f"{key}: {changes[key]}" if key in changes else line)
    return "\n".join(lines) + "\n"


P2_ZERO_FOCAL = "0 0 609.6 44.9 0 0 172.9 0.2 0 0 1 0.003"
BAD_CALIBS = {
    "R0_rect zero": (calib_text(R0_rect=" ".join(["0"] * 9)), "R0_rect is singular"),
    "R0_rect rank 2": (calib_text(R0_rect="1 0 0 0 1 0 1 1 0"), "R0_rect is singular"),
    "Tr zero rotation": (calib_text(Tr_velo_to_cam="0 0 0 0.1 0 0 0 0.2 0 0 0 0.3"), "Tr_velo_to_cam is singular"),
    "P2 zero focal": (calib_text(P2=P2_ZERO_FOCAL), "P2 is degenerate: focal lengths fx 0, fy 0"),
    "P2 singular": (calib_text(P2="700 0 600 0 0 700 170 0 700 0 600 0"), "P2 is degenerate: its 3x3 camera"),
}


@pytest.mark.parametrize("case", sorted(BAD_CALIBS))
def test_singular_or_degenerate_calibration_is_refused(tmp_path: Path, case: str) -> None:
    text, needle = BAD_CALIBS[case]
    p = tmp_path / "calib.txt"
    p.write_text(text)
    with pytest.raises(io.CalibrationError) as e:
        io.read_calib(p)
    assert str(e.value).startswith(f"{p}: ") and needle in str(e.value), str(e.value)


@pytest.mark.parametrize("data", [bytes(range(256)) * 4, b"\0" * 600], ids=["binary", "zeros"])
def test_binary_calibration_is_refused(tmp_path: Path, data: bytes) -> None:
    p = tmp_path / "calib.txt"
    p.write_bytes(data)
    with pytest.raises(io.CalibrationError, match=r"calib\.txt: not a text file"):
        io.read_calib(p)


def test_good_calibrations_still_read(shared_data: Path) -> None:
    files = [SIM_CALIB, *sorted((shared_data / "kitti" / "training" / "calib").glob("*.txt"))]
    for f in files:
        cal = io.read_calib(f)
        pts = np.random.default_rng(0).uniform(-30, 30, (50, 3))
        assert np.allclose(cal.rect_to_lidar(cal.lidar_to_rect(pts)), pts, atol=1e-9), f


def test_singular_calibration_built_in_code_raises_calibration_error() -> None:
    good = io.Calibration.kitti_like()
    bad = io.Calibration(P2=good.P2, R0_rect=np.zeros((3, 3)), Tr_velo_to_cam=good.Tr_velo_to_cam)
    with pytest.raises(io.CalibrationError, match="R0_rect is singular"):  # was numpy's LinAlgError
        bad.rect_to_lidar(np.zeros((1, 3)))
    with pytest.raises(io.CalibrationError, match="R0_rect is singular"):
        labels_to_lidar(io.read_label(SIM_LABEL), bad)


def test_cli_refuses_singular_and_binary_calibration(tmp_path: Path) -> None:
    singular = tmp_path / "singular.txt"
    singular.write_text(BAD_CALIBS["R0_rect zero"][0])
    r = run_cli("detector.data.info", SIM_FRAME, "--labels", SIM_LABEL, "--calib", singular)
    assert_refused(r, str(singular), "R0_rect is singular")
    binary = tmp_path / "binary.txt"
    binary.write_bytes(bytes(range(256)) * 4)
    r = run_cli("detector.data.info", SIM_FRAME, "--labels", SIM_LABEL, "--calib", binary)
    assert_refused(r, str(binary), "not a text file")


# ------------------------------------------------------------------------------------------------ labels


def with_fields(line: str, **values: str) -> str:
    """A label line with fields replaced by index name: h w l x y z (dimensions and location)."""
    f = line.split()
    for key, idx in (("h", 8), ("w", 9), ("l", 10), ("x", 11), ("y", 12), ("z", 13)):
        if key in values:
            f[idx] = values[key]
    return " ".join(f)


@pytest.mark.parametrize(
    ("values", "needle"),
    [
        ({"h": "-1.65"}, "dimensions (h w l) -1.65 1.67 3.64: each must be > 0 and <= 50 m"),
        ({"w": "0"}, "dimensions (h w l) 1.65 0 3.64"),
        ({"l": "80"}, "dimensions (h w l) 1.65 1.67 80"),
        ({"z": "1500"}, "location (x y z) -0.65 1.71 1500: each must lie within 1000 m"),
        ({"x": "-1000"}, "location (x y z) -1000 1.71 46.70"),
    ],
)
def test_absurd_label_lines_are_refused_with_file_and_line(tmp_path: Path, values: dict, needle: str) -> None:
    """Before: one negative-size ground truth moved KITTI Car Moderate from 27.50 to 22.92 without a word."""
    p = tmp_path / "l.txt"
    p.write_text(CAR + "\n" + with_fields(CAR, **values) + "\n")
    with pytest.raises(io.LabelError) as e:
        io.read_label(p)
    assert str(e.value).startswith(f"{p}:2: Car has {needle}") and "\n" not in str(e.value)
    pred = tmp_path / "pred.txt"
    pred.write_text(with_fields(CAR, **values) + " 0.9\n")
    with pytest.raises(io.LabelError, match=r"pred\.txt:1: Car has"):
        io.read_label(pred, require_score=True)


def test_dontcare_placeholders_and_unknown_classes_are_read(tmp_path: Path) -> None:
    p = tmp_path / "l.txt"
    p.write_text(
        CAR + "\n" + CAR.replace("Car", "car") + "\nDontCare -1 -1 -10 1 2 3 4 -1 -1 -1 -1000 -1000 -1000 -10\n"
    )
    assert [o.type for o in io.read_label(p)] == ["Car", "car", "DontCare"]
    assert io.unknown_classes(o.type for o in io.read_label(p)) == {"car": 1}


def test_unknown_class_is_warned_once_per_run(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.setattr(labels, "_warned_classes", set())
    objs = [io.KittiObject(**{**o.__dict__, "type": "car"}) for o in io.read_label(SIM_LABEL)[:2]]
    cal = io.read_calib(SIM_CALIB)
    with caplog.at_level(logging.WARNING, logger="detector.data.labels"):
        gt = labels_to_lidar(objs, cal, where="frame.txt")
        labels_to_lidar(objs, cal, where="frame.txt")
    assert gt.names == ("car", "car")  # kept as boxes (drawing, collision tests), named as written
    warnings = [r.getMessage() for r in caplog.records]
    assert len(warnings) == 1 and "frame.txt: class 'car' (2 lines) is not a KITTI class" in warnings[0]
    assert "case-sensitive" in warnings[0] and "\n" not in warnings[0]


def kitti_obj(cls: str, x: float, score: float | None = None) -> io.KittiObject:
    """An easy object (50 px tall, unoccluded) 20 m ahead at camera x."""
    left = 600.0 + 30 * x
    return io.KittiObject(
        cls, 0.0, 0, 0.0, (left, 150.0, left + 40, 200.0), (1.5, 1.6, 3.9), (x, 1.7, 20.0), 0.0, score
    )


def test_case_sensitive_class_rule_in_every_metric(monkeypatch: pytest.MonkeyPatch) -> None:
    """``car`` is not ``Car`` anywhere: before, evaluate scored it as Car while inspect and fp dropped it."""
    from workbench.analysis.breakdown import unknown_classes_note
    from workbench.analysis.false_positives import STATUSES, FrameDetections, attribute_frame
    from workbench.analysis.kitti_ap import evaluate_kitti
    from workbench.analysis.matching import EvalInputs, FrameRecord, ObjectTable, build_inputs
    from workbench.analysis.waymo_ap import evaluate_waymo

    monkeypatch.setattr(labels, "_warned_classes", set())
    gt = [kitti_obj("Car", -4), kitti_obj("car", 4)]
    pred = [kitti_obj("Car", -4, 0.9), kitti_obj("Car", 4, 0.8), kitti_obj("car", -4, 0.7)]
    inputs = build_inputs([FrameRecord("000000", gt, pred)])
    assert inputs.unknown_classes == {"gt": {"car": 1}, "pred": {"car": 1}}
    res = evaluate_kitti(inputs, categories=("Car",), metrics=("bbox", "3d"))
    assert res.unknown_classes == inputs.unknown_classes
    note = unknown_classes_note(res.unknown_classes)
    assert note.endswith("ground truth 'car' x1; predictions 'car' x1.") and unknown_classes_note({}) == ""
    assert res.get("3d", "Car", "Easy").num_gt == 1  # the 'car' line is no Car (and the 'car' prediction no TP)
    bbox = res.get("bbox", "Car", "Easy")
    assert bbox.tp.tolist()[:1] == [1] and bbox.fp.tolist()[:1] == [0]  # the Car on the 'car' region: don't care
    # Waymo-style: only the 'Car' ground truth is a Vehicle
    boxes = np.array([[20.0, 4.0, -0.9, 3.9, 1.6, 1.5, 0.0], [20.0, -4.0, -0.9, 3.9, 1.6, 1.5, 0.0]])
    frame = np.zeros(2, np.int64)
    wgt = ObjectTable.from_lidar(frame, ["Car", "car"], boxes, num_points=np.array([50, 50]))
    wpred = ObjectTable.from_lidar(frame, ["Car", "Car"], boxes, scores=np.array([0.9, 0.8]))
    wres = evaluate_waymo(EvalInputs(("000000",), wgt, wpred), categories=("Car",))
    assert wres.get("Car", "LEVEL_1").num_gt == 1 and wres.unknown_classes["gt"] == {"car": 1}
    # TIDE-style: a 'car' ground truth is left out like DontCare, so the Car on it is background, not a Cls error
    fe = attribute_frame(FrameDetections("000000", boxes[1:], ["car"], boxes[1:], ["Car"], np.array([0.9])))
    assert len(fe.gt_names) == 0 and fe.unknown_classes == {"gt": {"car": 1}, "pred": {}}
    assert [STATUSES[k] for k in fe.status] == ["Bkg"]


def test_cli_refuses_absurd_labels_and_warns_about_unknown_classes(tmp_path: Path) -> None:
    bad = tmp_path / "bad.txt"
    bad.write_text(CAR + "\n" + with_fields(CAR, h="-1.65") + "\n")
    assert_refused(run_cli("detector.data.info", SIM_FRAME, "--labels", bad, "--calib", SIM_CALIB), f"{bad}:2: Car has")
    lower = tmp_path / "lower.txt"
    lower.write_text(SIM_LABEL.read_text().replace("Car ", "car "))
    r = run_cli("detector.data.info", SIM_FRAME, "--labels", lower, "--calib", SIM_CALIB)
    assert r.returncode == 0, r.stderr
    lines = r.stderr.strip().splitlines()
    n_car = SIM_LABEL.read_text().count("Car ")
    assert len(lines) == 1 and f"class 'car' ({n_car} lines) is not a KITTI class" in lines[0], r.stderr


# ------------------------------------------------------------------------------------------------ split files


def sim_copy(root: Path, split_text: str) -> Path:
    """assets/kitti_sim's two frames under ``root`` with ImageSets/dup.txt holding ``split_text``."""
    for sub in ("velodyne", "label_2", "calib"):
        shutil.copytree(SIM / "training" / sub, root / "training" / sub)
    (root / "ImageSets").mkdir()
    (root / "ImageSets" / "dup.txt").write_text(split_text)
    return root


def test_split_file_with_a_repeated_id_is_refused(tmp_path: Path) -> None:
    """Before: fp counted Car TP 42 for 23 GT, evaluate printed a traceback, inspect ran the frame twice."""
    root = sim_copy(tmp_path, "000000\n000001\n\n000000\n")
    split = root / "ImageSets" / "dup.txt"
    with pytest.raises(DatasetError) as e:
        KittiDataset(root, split="dup")
    assert str(e.value) == f"{split}:4: frame id '000000' is repeated (first on line 1); a split lists each frame once"
    split.write_bytes(b"000000\n\xff\xfe\x00\n")
    with pytest.raises(DatasetError, match=r"dup\.txt: not a text file"):
        KittiDataset(root, split="dup")
    split.write_text("000001\n 000000 \n")
    assert KittiDataset(root, split="dup").ids == ["000001", "000000"]


def test_unique_ids_helper() -> None:
    from detector.data.kitti import unique_ids

    assert unique_ids(["000001", "000000"], "--ids") == ["000001", "000000"]
    with pytest.raises(DatasetError, match=r"^--ids: frame id '000000' is repeated \(positions 1 and 3\)$"):
        unique_ids(["000000", "000001", "000000"], "--ids")


def test_cli_refuses_repeated_split_ids(tmp_path: Path) -> None:
    root = sim_copy(tmp_path / "data", "000000\n000000\n")
    out = tmp_path / "db"
    r = run_cli("detector.train.gt_database", "--data", root, "--split", "dup", "--out", out)
    assert_refused(r, "dup.txt:2: frame id '000000' is repeated")
    assert not out.exists()


# ------------------------------------------------------------------------------------------------ checkpoints


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from conftest import tiny_config

    from detector.checkpoint import save_checkpoint
    from detector.model import PopRcnn

    torch.manual_seed(0)
    return save_checkpoint(PopRcnn(tiny_config()).eval(), tmp_path_factory.mktemp("ckpt") / "tiny.safetensors")


def copy_checkpoint(src: Path, dst: Path, *, state_change=None, meta_config: str | None = None) -> Path:
    """A copy of ``src`` (weights and .json) with tensors and/or the metadata config replaced."""
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    state = load_file(str(src))
    with safe_open(str(src), framework="pt") as f:
        meta = dict(f.metadata())
    if state_change is not None:
        state_change(state)
    if meta_config is not None:
        meta["config"] = meta_config
    save_file(state, str(dst), metadata=meta)
    dst.with_suffix(".json").write_text(meta["config"])
    return dst


def test_json_that_differs_from_the_metadata_is_refused(tiny_checkpoint: Path, tmp_path: Path) -> None:
    """Before: a .json changing only voxel_size loaded silently (27 detections became 12)."""
    from detector.checkpoint import CheckpointError, load_checkpoint, read_checkpoint_config

    ckpt = copy_checkpoint(tiny_checkpoint, tmp_path / "m.safetensors")
    cfg = json.loads(ckpt.with_suffix(".json").read_text())
    ckpt.with_suffix(".json").write_text(json.dumps(cfg))  # formatting alone is no difference
    assert load_checkpoint(ckpt).cfg == read_checkpoint_config(tiny_checkpoint)
    cfg["voxel"]["voxel_size"] = [0.2, 0.2, 0.1]
    ckpt.with_suffix(".json").write_text(json.dumps(cfg, indent=2))
    for fn in (read_checkpoint_config, load_checkpoint):
        with pytest.raises(CheckpointError) as e:
            fn(ckpt)
        msg = str(e.value)
        assert msg.startswith(f"{ckpt.with_suffix('.json')}: config differs from the one in the metadata of {ckpt}")
        assert "at voxel.voxel_size ([0.2, 0.2, 0.1] in the .json, [0.1, 0.1, 0.1] in the weights)" in msg


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_non_finite_weights_are_refused(tiny_checkpoint: Path, tmp_path: Path, value: float) -> None:
    """Before: NaN weights gave 0 detections and exit 0, or an IndexError traceback."""
    from detector.checkpoint import CheckpointError, load_checkpoint

    name = "head.cls_pred.weight"

    def poison(state: dict) -> None:
        assert name in state, sorted(state)[:20]
        state[name][0, 0] = value

    ckpt = copy_checkpoint(tiny_checkpoint, tmp_path / "bad.safetensors", state_change=poison)
    with pytest.raises(CheckpointError, match=rf"bad\.safetensors: tensor '{name}' \(\d+, \d+\) holds 1 NaN/infinite"):
        load_checkpoint(ckpt)


def test_config_that_builds_no_model_is_one_checkpoint_error(tiny_checkpoint: Path, tmp_path: Path) -> None:
    from detector.checkpoint import CheckpointError, load_checkpoint

    cfg = json.loads(tiny_checkpoint.with_suffix(".json").read_text())
    cfg["voxel"]["point_cloud_range"] = [0.0, -16.0, -3.0, 32.0, 16.0, -2.6]  # 4 z cells: too shallow for the backbone
    ckpt = copy_checkpoint(tiny_checkpoint, tmp_path / "shallow.safetensors", meta_config=json.dumps(cfg))
    with pytest.raises(CheckpointError) as e:
        load_checkpoint(ckpt)
    msg = str(e.value)
    assert msg.startswith(f"{ckpt.with_suffix('.json')}: the config does not build a model: voxel grid has 4 z cells")
    ckpt.with_suffix(".json").unlink()
    with pytest.raises(CheckpointError, match=r"shallow\.safetensors \(config in its metadata\): the config does not"):
        load_checkpoint(ckpt)


def test_cli_refuses_nan_checkpoint(tiny_checkpoint: Path, tmp_path: Path) -> None:
    def poison(state: dict) -> None:
        state["head.cls_pred.weight"].fill_(float("nan"))

    ckpt = copy_checkpoint(tiny_checkpoint, tmp_path / "nan.safetensors", state_change=poison)
    out = tmp_path / "out.rrd"
    r = run_cli("workbench.inspect", SIM_FRAME, "--checkpoint", ckpt, "--rerun-save", out)
    assert_refused(r, str(ckpt), "tensor 'head.cls_pred.weight'", "NaN/infinite")
    assert not out.exists() and not list(tmp_path.glob(".out.rrd*"))
