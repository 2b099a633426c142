"""benchmarks/real_scans.py: its one-to-one recall count and the report on the real KITTI scans."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
import real_scans  # noqa: E402 - a benchmark script, imported from its folder


def test_each_detection_finds_one_label_best_score_first() -> None:
    gt = np.array([[10.0, 0, -1, 4, 2, 1.5, 0], [10.5, 0, -1, 4, 2, 1.5, 0], [30.0, 5, -1, 4, 2, 1.5, 0]])
    det = np.array([[10.2, 0, -1, 4, 2, 1.5, 0], [30.0, 5, -1, 4, 2, 1.5, 0.05]])
    assert real_scans.found(gt, det, np.array([0.9, 0.8]), 0.5, "bev") == 2  # not 3: one label per detection
    found = real_scans.found_mask(gt, det, np.array([0.9, 0.8]), 0.5, "bev")
    assert found.tolist() == [True, False, True]  # the first detection takes the label it overlaps most
    assert real_scans.found(gt, det[:0], np.zeros(0), 0.5, "bev") == 0
    far = det.copy()
    far[:, 0] += 3.0
    assert real_scans.found(gt, far, np.array([0.9, 0.8]), 0.7, "3d") == 0


def test_report_on_the_real_scans(shared_data: Path, tmp_path: Path) -> None:
    kitti = shared_data / "kitti"
    if not (kitti / "training" / "label_2").is_dir():
        pytest.skip(f"no labelled KITTI scans in {kitti}")
    out, fig = tmp_path / "real.md", tmp_path / "frames.png"
    cmd = [sys.executable, "benchmarks/real_scans.py", "--data", str(kitti), "--models", "pop_rcnn_v_lite"]
    r = subprocess.run([*cmd, "--out", str(out), "--figure", str(fig)], cwd=REPO, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-400:]
    table = out.read_text()
    assert "| Car recall 3D 0.7 (%) |" in table and "confident unmatched / frame" in table
    rows = json.loads(out.with_suffix(".json").read_text())["pop_rcnn_v_lite"]
    assert rows["Car labels"] >= 1 and 0 <= rows["Car recall BEV 0.5 (%)"] <= 100
    from PIL import Image

    frames = len(list((kitti / "training" / "label_2").glob("*.txt")))
    with Image.open(fig) as im:  # one panel row per frame, the camera image's aspect (1242 x 375) in each
        assert im.format == "PNG" and im.size[0] > 700 and im.size[1] > 250 * frames
        assert len(np.unique(np.asarray(im.convert("RGB")).reshape(-1, 3), axis=0)) > 1000  # the image, not a blank


def test_the_figure_draws_what_the_table_counts(shared_data: Path) -> None:
    kitti = shared_data / "kitti"
    if not (kitti / "training" / "label_2").is_dir():
        pytest.skip(f"no labelled KITTI scans in {kitti}")
    model = real_scans.open_model(str(real_scans.DEMO_MODELS["voxel_rcnn_lite"]), warn_prefix="")
    tally = real_scans.Tally()
    drawn = [
        real_scans.score_frame(tally, model, f)
        for f in real_scans.resolve_frames(kitti, split="all")
        if f.label and f.calib
    ]
    assert sum(int((r.kind == "unmatched").sum()) for r in drawn) == tally.confident_unmatched
    assert sum(int((r.kind == "dontcare").sum()) for r in drawn) == tally.confident_dontcare
    assert sum(len(r.kind) for r in drawn) == tally.confident
    assert sum(int(r.gt_found.sum()) for r in drawn) == sum(tally.found_bev.values())
    assert sum(len(r.gt_boxes) for r in drawn) == sum(tally.gt.values())
    assert all((r.scores >= real_scans.CONFIDENT).all() and r.image is not None for r in drawn)


def test_figure_of_a_frame_without_camera_image_or_detections(tmp_path: Path) -> None:
    from PIL import Image

    from detector.data.calibration import Calibration

    calib = Calibration.kitti_like()
    gt = np.array([[15.0, 0.0, -0.9, 4.0, 1.7, 1.5, 0.0]])
    empty = np.zeros((0, 7))
    r = real_scans.FrameResult(
        "x", None, calib, (1242, 375), np.array([[15.0, 0.0, -0.5, 0.1]]),
        gt, np.array(["Car"]), np.array([False]), empty, np.array([]), np.array([]), np.array([], object),
    )  # fmt: skip
    out = tmp_path / "f.png"
    real_scans.draw_figure({"m": [r]}, out)
    with Image.open(out) as im:
        px = np.asarray(im.convert("RGB"))
    fn = np.array(real_scans.STATUS_COLORS["fn"])
    assert (np.abs(px.astype(int) - fn).sum(axis=2) < 60).sum() > 50  # the missed label drawn in the FN yellow


def test_dontcare_cover_is_the_share_of_the_detection_inside() -> None:
    det = np.array([[0, 0, 10, 10], [0, 0, 10, 10], [20, 20, 20, 30], [100, 100, 110, 110]], float)
    dc = np.array([[0, 0, 6, 10], [5, 0, 100, 100]], float)
    cover = real_scans.dontcare_cover(det, dc)
    np.testing.assert_allclose(cover, [0.6, 0.6, 0.0, 0.0])  # best region; an empty box covers nothing
    assert real_scans.dontcare_cover(det, dc[:0]).tolist() == [0, 0, 0, 0]
    assert real_scans.dontcare_cover(det[:0], dc).shape == (0,)


def test_bad_arguments_exit_2(tmp_path: Path) -> None:
    for args, msg in (
        (["--data", str(tmp_path)], "no point files"),
        (["--models", str(tmp_path / "x.safetensors")], "no such checkpoint"),
        (["--figure", str(tmp_path / "frames.jpg")], "needs a .png path in an existing folder"),
        (["--figure", str(tmp_path / "missing" / "frames.png")], "needs a .png path in an existing folder"),
    ):
        (tmp_path / "training").mkdir(exist_ok=True)
        r = subprocess.run(
            [sys.executable, "benchmarks/real_scans.py", *args], cwd=REPO, capture_output=True, text=True
        )
        assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1 and msg in r.stderr
