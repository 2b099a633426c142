"""workbench.evaluate running the detector itself: one process, and sharded over two torchrun ranks."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
import torch

import workbench.evaluate
import workbench.session
from detector.checkpoint import save_checkpoint
from detector.model import PopRcnn
from workbench.evaluate import main as evaluate_main

sys.path.insert(0, str(Path(__file__).parent))
from conftest import tiny_config
from test_train import _write_frames

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def setup(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("evaldata")
    _write_frames(root, 4)
    torch.manual_seed(0)
    ckpt = save_checkpoint(PopRcnn(tiny_config()).eval(), root / "tiny.safetensors")
    return root, ckpt


def test_evaluate_runs_the_detector_and_writes_predictions(setup: tuple[Path, Path], tmp_path: Path) -> None:
    root, ckpt = setup
    out = tmp_path / "out"
    assert (
        evaluate_main(
            [
                "--data",
                str(root),
                "--split",
                "val",
                "--checkpoint",
                str(ckpt),
                "--out",
                str(out),
                "--quiet",
                "--no-figures",
            ]
        )
        == 0
    )
    preds = sorted(p.name for p in (out / "predictions").iterdir())
    assert preds == ["000000.txt", "000001.txt", "000002.txt", "000003.txt"]
    table = pd.read_csv(out / "metrics.csv")
    assert list(table.columns) == ["metric", "category", "difficulty", "range", "iou", "value", "num_gt"]
    assert table[(table.metric == "kitti_3d_r40") & (table.category == "Car")].num_gt.max() == 12
    # this run's row of every paper-layout table names the checkpoint it scored (Table I, II-IV, KITTI val: 5 tables)
    report = (out / "report.md").read_text()
    row = f"| this run: checkpoint `{ckpt}` | ours |"
    assert report.count(row) == 5 and "| this run | ours |" not in report
    assert f"written by the detector run here (checkpoint `{ckpt}`)" in report


def test_evaluate_without_any_source_says_what_to_give(
    setup: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    root, _ = setup
    monkeypatch.setattr(workbench.session, "DEMO_CHECKPOINT", tmp_path / "no_demo_model.safetensors")
    assert evaluate_main(["--data", str(root), "--out", str(tmp_path / "o")]) == 2
    assert "give --predictions, --checkpoint or --preset" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_evaluate_defaults_to_the_demo_model(
    setup: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    root, ckpt = setup
    monkeypatch.setattr(workbench.session, "DEMO_CHECKPOINT", ckpt)
    explicit, default = tmp_path / "explicit", tmp_path / "default"
    args = ["--data", str(root), "--quiet", "--no-figures", "--frames-limit", "2"]
    assert evaluate_main([*args, "--checkpoint", str(ckpt), "--out", str(explicit)]) == 0
    assert evaluate_main([*args, "--out", str(default)]) == 0
    assert "UNTRAINED" not in capsys.readouterr().err
    a, b = (pd.read_csv(d / "metrics.csv") for d in (explicit, default))
    pd.testing.assert_frame_equal(a, b)
    assert f"| this run: demo model `{ckpt}` | ours |" in (default / "report.md").read_text()


def test_sharded_evaluation_with_torchrun(setup: tuple[Path, Path], tmp_path: Path) -> None:
    root, ckpt = setup
    single, sharded = tmp_path / "single", tmp_path / "sharded"
    assert (
        evaluate_main(["--data", str(root), "--checkpoint", str(ckpt), "--out", str(single), "--quiet", "--no-figures"])
        == 0
    )
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--nproc_per_node=2",
            "--master_addr=127.0.0.1",
            f"--master_port={port}",
            "-m",
            "workbench.evaluate",
            "--data",
            str(root),
            "--checkpoint",
            str(ckpt),
            "--out",
            str(sharded),
            "--quiet",
            "--no-figures",
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
        env=env,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    for name in ("000000.txt", "000003.txt"):
        assert (sharded / "predictions" / name).read_text() == (single / "predictions" / name).read_text()
    assert (sharded / "metrics.csv").read_text() == (single / "metrics.csv").read_text()


def test_evaluate_amp_bf16_runs_the_detector_in_bfloat16(
    setup: tuple[Path, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``--amp bf16``: every frame's forward runs under bfloat16 autocast (seen inside the model), the result files
    are written as usual, and the report says the precision."""
    root, ckpt = setup
    seen: list[tuple[bool, torch.dtype]] = []
    real = workbench.evaluate.detect_points

    def spy(*args, **kwargs):
        seen.append((torch.is_autocast_enabled("cpu"), torch.get_autocast_dtype("cpu")))
        return real(*args, **kwargs)

    monkeypatch.setattr(workbench.evaluate, "detect_points", spy)
    out = tmp_path / "amp"
    args = ["--data", str(root), "--checkpoint", str(ckpt), "--quiet", "--no-figures"]
    assert evaluate_main([*args, "--amp", "bf16", "--out", str(out)]) == 0
    assert seen == [(True, torch.bfloat16)] * 4
    assert len(list((out / "predictions").glob("*.txt"))) == 4
    assert "under bfloat16 autocast (--amp bf16)" in (out / "report.md").read_text()
    seen.clear()
    assert evaluate_main([*args, "--frames-limit", "1", "--out", str(tmp_path / "fp32")]) == 0
    assert seen == [(False, torch.bfloat16)]


def test_evaluate_amp_needs_the_detector(setup: tuple[Path, Path], tmp_path: Path, capsys) -> None:
    root, _ = setup
    preds = tmp_path / "preds"
    preds.mkdir()
    assert (
        evaluate_main(["--data", str(root), "--predictions", str(preds), "--amp", "bf16", "--out", str(tmp_path / "o")])
        == 2
    )
    err = capsys.readouterr().err.strip().splitlines()
    prog = "python -m workbench.evaluate"
    assert err == [f"{prog}: error: --amp sets how the detector runs: it needs the detector (not --predictions)"]
    assert not (tmp_path / "o").exists()
