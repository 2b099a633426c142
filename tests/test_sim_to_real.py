"""benchmarks/sim_to_real.py: the same fine-tuning on each simulator preset, then the real-scan report."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from workbench.session import DEMO_MODELS

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "benchmarks" / "sim_to_real.py"


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], cwd=REPO, capture_output=True, text=True)


def test_bad_arguments_exit_2(tmp_path: Path) -> None:
    for args, msg in (
        (["--presets", "nuscenes"], "unknown preset 'nuscenes'"),
        (["--frames", "1"], "--frames must be >= 2"),
        (["--checkpoint", str(tmp_path / "missing.safetensors")], "missing"),
    ):
        r = _run(*args, "--work", str(tmp_path / "w"))
        assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1 and msg in r.stderr, r.stderr
    assert not (tmp_path / "w").exists()


@pytest.mark.slow
@pytest.mark.skipif(not DEMO_MODELS["voxel_rcnn_lite"].is_file(), reason="no shipped demo model")
def test_fine_tunes_on_each_preset_and_scores_them_side_by_side(tmp_path: Path) -> None:
    out = tmp_path / "report.md"
    args = ["--checkpoint", "voxel_rcnn_lite", "--presets", "kitti_measured", "--frames", "2", "--iters", "1"]
    args += ["--work", str(tmp_path / "w")]
    r = _run(*args, "--data", str(REPO / "assets" / "kitti_sim"), "--out", str(out))
    assert r.returncode == 0, r.stderr[-600:]
    rows = json.loads(out.with_suffix(".json").read_text())
    assert list(rows) == ["base", "ft_kitti_measured"]
    run = tmp_path / "w" / "run_kitti_measured"
    assert json.loads((run / "init_from.json").read_text())["source_config"] == "voxel_rcnn_lite"
    assert (
        json.loads((tmp_path / "w" / "sim_kitti_measured" / "sim_config.json").read_text())["preset"]
        == "kitti_measured"
    )
    assert "| confident unmatched / frame |" in out.read_text()
    again = _run(*args, "--data", str(REPO / "assets" / "kitti_sim"))  # everything is there: only the scoring runs
    assert again.returncode == 0 and "ft_kitti_measured" in again.stdout
