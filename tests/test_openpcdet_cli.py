"""OpenPCDet checkpoints through the command lines: ``detector.convert``, ``--checkpoint X.pth --openpcdet-cfg``
of ``inspect`` / ``evaluate`` / ``fp`` / ``serve`` / ``detector.summary``, ``detector.load_model``, and bad input
(one line, exit 2, nothing written). The numbers of the import itself are checked in ``test_openpcdet_import.py``.

Reference checkpoints: ``../shared/interop/openpcdet/`` (written by OpenPCDet's own code); skipped visibly without it.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import serve_in_thread

REPO = Path(__file__).resolve().parents[1]
FIXTURE = REPO.parent / "shared" / "interop" / "openpcdet"
VR = FIXTURE / "voxel_rcnn_car"
CKPT = VR / "checkpoint_epoch_80.pth"
YAML = VR / "voxel_rcnn_car.yaml"
SIM = REPO / "assets" / "kitti_sim"
SIM_FRAME = SIM / "training" / "velodyne" / "000000.bin"

pytestmark = pytest.mark.skipif(not CKPT.is_file(), reason=f"OpenPCDet reference data not found at {FIXTURE}")


class NotAWeight:
    """A class a pickle can name: loading it needs code, which weights_only loading refuses."""


def _run(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, *args], capture_output=True, text=True, cwd=cwd or REPO, timeout=600, check=False
    )


def _inspect(*args: str | Path, checkpoint: Path | None = CKPT) -> subprocess.CompletedProcess:
    """``workbench.inspect`` of the simulated frame with an OpenPCDet checkpoint and its yaml."""
    model = ["--checkpoint", str(checkpoint)] if checkpoint is not None else []
    return _run("-m", "workbench.inspect", str(SIM_FRAME), *model, "--openpcdet-cfg", str(YAML), *map(str, args))


def _one_line_error(res: subprocess.CompletedProcess, *needles: str) -> None:
    assert res.returncode == 2, (res.returncode, res.stdout, res.stderr)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert "Traceback" not in res.stderr
    for n in needles:
        assert n in lines[0], lines[0]


@pytest.fixture(scope="module")
def converted(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("conv") / "voxel_rcnn_car.safetensors"
    res = _run("-m", "detector.convert", "openpcdet", str(CKPT), "--cfg", str(YAML), "--out", str(out))
    assert res.returncode == 0, res.stderr
    assert "7,586,620 parameters" in res.stdout and "spconv >= 2.2" in res.stdout
    return out


def test_convert_writes_a_checkpoint_every_tool_opens(converted: Path) -> None:
    from safetensors import safe_open

    from detector.checkpoint import load_checkpoint
    from detector.interop.openpcdet import load_openpcdet

    assert converted.is_file() and converted.with_suffix(".json").is_file()
    assert converted.stat().st_mode & 0o044 == 0o044  # readable like every other output, not 0600
    with safe_open(str(converted), framework="pt") as f:
        meta = f.metadata()
    assert meta["openpcdet_yaml"] == "voxel_rcnn_car.yaml" and meta["spconv_layout"] == "KRSC"
    mine = load_checkpoint(converted)
    direct, _ = load_openpcdet(CKPT, YAML)
    assert mine.cfg == direct.cfg and mine.cfg.data.fov_points_only  # FOV_POINTS_ONLY of kitti_dataset.yaml
    a, b = mine.state_dict(), direct.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    # a second conversion onto the same name refuses to overwrite (without --force) and leaves the file alone
    before = converted.stat().st_mtime_ns
    res = _run("-m", "detector.convert", "openpcdet", str(CKPT), "--cfg", str(YAML), "--out", str(converted))
    _one_line_error(res, "exists already")
    assert converted.stat().st_mtime_ns == before


def test_summary_prints_the_imported_architecture(converted: Path) -> None:
    res = _run("-m", "detector.summary", "--checkpoint", str(CKPT), "--openpcdet-cfg", str(YAML))
    assert res.returncode == 0, res.stderr
    assert "7,586,620" in res.stdout and "imported from OpenPCDet" in res.stdout
    res = _run("-m", "detector.summary", "--checkpoint", str(converted))
    assert res.returncode == 0 and "7,586,620" in res.stdout


def _bad_inputs(tmp: Path) -> dict[str, tuple[list[str], str]]:
    text = tmp / "notes.pth"
    text.write_text("this is not a checkpoint\n" * 10)
    code = tmp / "code.pth"
    torch.save({"model_state": NotAWeight()}, code)
    unknown = tmp / "unknown" / "voxel_rcnn_car.yaml"
    unknown.parent.mkdir()
    shutil.copy(VR / "kitti_dataset.yaml", unknown.parent)
    unknown.write_text(YAML.read_text().replace("    DP_RATIO: 0.3", "    DP_RATIO: 0.3\n        ROI_DROPOUT: 0.1"))
    value = tmp / "value" / "voxel_rcnn_car.yaml"
    value.parent.mkdir()
    shutil.copy(VR / "kitti_dataset.yaml", value.parent)
    value.write_text(YAML.read_text().replace("NAME: VoxelBackBone8x", "NAME: PillarBackBone"))
    nan = tmp / "nan.pth"
    state = torch.load(CKPT, map_location="cpu", weights_only=True)
    state["model_state"]["roi_head.shared_fc_layer.4.weight"][0, 0] = float("nan")
    torch.save(state, nan)
    return {
        "NaN weights": ([str(nan), "--cfg", str(YAML)], "roi_head.shared_fc_layer.4.weight"),
        "text file": ([str(text), "--cfg", str(YAML)], "not a PyTorch checkpoint"),
        "pickle with code": ([str(code), "--cfg", str(YAML)], "needs code"),
        "unknown yaml field": ([str(CKPT), "--cfg", str(unknown)], "MODEL.ROI_HEAD.ROI_DROPOUT"),
        "unsupported value": ([str(CKPT), "--cfg", str(value)], "PillarBackBone"),
        "checkpoint of another yaml": ([str(VR / "checkpoint_spconv1.pth"), "--cfg", str(YAML)], "another yaml"),
        "no yaml": ([str(CKPT)], "model yaml"),
    }


@pytest.mark.parametrize(
    "case",
    [
        "NaN weights",
        "text file",
        "pickle with code",
        "unknown yaml field",
        "unsupported value",
        "checkpoint of another yaml",
        "no yaml",
    ],
)
def test_convert_bad_input_one_line_exit_2_nothing_written(tmp_path: Path, case: str) -> None:
    args, needle = _bad_inputs(tmp_path)[case]
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    res = _run("-m", "detector.convert", "openpcdet", *args, "--out", str(out_dir / "m.safetensors"))
    _one_line_error(res, needle)
    assert list(out_dir.iterdir()) == []


def test_inspect_bad_openpcdet_input(tmp_path: Path) -> None:
    args, _ = _bad_inputs(tmp_path)["pickle with code"]
    out = tmp_path / "x.rrd"
    _one_line_error(_inspect("--rerun-save", out, checkpoint=Path(args[0])), "needs code")
    _one_line_error(_inspect("--preset", "voxel_rcnn_car", "--rerun-save", out), "--preset")
    _one_line_error(_inspect("--rerun-save", out, checkpoint=None), "--checkpoint")
    assert list(tmp_path.glob("*.rrd*")) == []


def test_inspect_evaluate_fp_open_the_pth(tmp_path: Path) -> None:
    rrd = tmp_path / "out.rrd"
    res = _inspect("--rerun-save", rrd)
    assert res.returncode == 0, res.stderr
    assert rrd.is_file() and rrd.stat().st_size > 10_000
    # FOV_POINTS_ONLY: 17,525 of the frame's 113,425 points are in the camera image (the fixture's own mask)
    assert "113,425 points (17,525 in the camera field of view)" in res.stdout

    split_args = ["--data", str(SIM), "--split", "all", "--ids", "000000", "--no-figures", "--quiet"]
    model_args = ["--checkpoint", str(CKPT), "--openpcdet-cfg", str(YAML)]
    ev = tmp_path / "eval"
    res = _run("-m", "workbench.evaluate", *split_args, *model_args, "--out", str(ev))
    assert res.returncode == 0, res.stderr
    pred = (ev / "predictions" / "000000.txt").read_text().splitlines()
    assert pred and all(line.split()[0] == "Car" for line in pred)

    fp = tmp_path / "fp"
    res = _run("-m", "workbench.fp", *split_args, *model_args, "--out", str(fp))
    assert res.returncode == 0, res.stderr
    assert (fp / "false_positives.csv").is_file() and (fp / "report.md").is_file()


def test_serve_opens_the_pth(capsys) -> None:
    argv = [str(SIM_FRAME), "--checkpoint", str(CKPT), "--openpcdet-cfg", str(YAML), "--max-points", "3000"]
    with serve_in_thread(argv, capsys) as (url, rc):
        assert url.startswith("http://127.0.0.1:")
        with urllib.request.urlopen(url, timeout=60) as r:
            assert r.status == 200
    assert rc == [0]


def test_load_model_takes_a_pth_and_finds_the_yaml_beside_it(tmp_path: Path) -> None:
    import detector
    from detector.interop.openpcdet import OpenPcdetError

    model = detector.load_model(CKPT, openpcdet_cfg=YAML)
    assert sum(p.numel() for p in model.parameters()) == 7_586_620 and not model.training
    # a yaml of the same stem beside the checkpoint (its _BASE_CONFIG_ beside it too) needs no argument
    shutil.copy(CKPT, tmp_path / "voxel_rcnn_car.pth")
    shutil.copy(YAML, tmp_path / "voxel_rcnn_car.yaml")
    shutil.copy(VR / "kitti_dataset.yaml", tmp_path)
    beside = detector.load_model(tmp_path / "voxel_rcnn_car.pth")
    pts = np.fromfile(FIXTURE / "frame.bin", dtype=np.float32).reshape(-1, 4)[::4]
    a, b = model.detect(pts).detections, beside.detect(pts).detections
    assert torch.equal(a.boxes, b.boxes) and torch.equal(a.scores, b.scores)
    (tmp_path / "voxel_rcnn_car.yaml").unlink()
    with pytest.raises(OpenPcdetError, match="model yaml"):
        detector.load_model(tmp_path / "voxel_rcnn_car.pth")


def test_fov_switch_on_one_of_our_presets(tmp_path: Path) -> None:
    """``data.fov_points_only`` is a config field of every model: on for one of ours, inspect crops the frame too."""
    from dataclasses import replace

    from detector.checkpoint import save_checkpoint
    from detector.config import DataConfig, preset
    from detector.model import PopRcnn

    cfg = replace(preset("voxel_rcnn_lite"), data=DataConfig(fov_points_only=True))
    ckpt = save_checkpoint(PopRcnn(cfg), tmp_path / "fov.safetensors")
    res = _run(
        "-m", "workbench.inspect", str(SIM_FRAME), "--checkpoint", str(ckpt), "--rerun-save", str(tmp_path / "o.rrd")
    )
    assert res.returncode == 0, res.stderr
    assert "(17,525 in the camera field of view)" in res.stdout
    # without a calibration the crop cannot be made: the frame runs whole, and a note says so
    lone = tmp_path / "lone.bin"
    shutil.copy(SIM_FRAME, lone)
    res = _run("-m", "workbench.inspect", str(lone), "--checkpoint", str(ckpt), "--rerun-save", str(tmp_path / "l.rrd"))
    assert res.returncode == 0, res.stderr
    assert "no calibration" in res.stderr and "camera field of view)" not in res.stdout
