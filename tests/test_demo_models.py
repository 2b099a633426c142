"""The shipped demo models (``assets/models/``): within budget, strictly loadable as their presets, described by their
model card (exact files, by SHA-256), and detecting the well-observed objects of the shipped demo frames."""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

import pytest
import torch

from detector.boxes import count_points_in_boxes, iou_3d
from detector.checkpoint import load_checkpoint
from detector.config import preset
from detector.data.kitti import KittiDataset
from workbench.analysis.matching import MATCH_IOU
from workbench.session import DEMO_MODELS

REPO = Path(__file__).resolve().parents[1]
MODELS = REPO / "assets" / "models"


@pytest.mark.parametrize("name", sorted(DEMO_MODELS))
def test_shipped_model_files(name: str) -> None:
    weights = DEMO_MODELS[name]
    for path in (weights, weights.with_suffix(".json")):
        assert path.is_file(), path
        assert path.stat().st_size <= 25e6, (path, path.stat().st_size)
    model = load_checkpoint(weights)  # strict: every tensor present with its shape, config validated
    # the shipped model is the preset it claims (stale if the preset changes), camera-FOV crop included (v2)
    assert model.cfg == preset(name)


def test_model_card_names_the_shipped_files() -> None:
    card = (MODELS / "README.md").read_text()
    for name, weights in DEMO_MODELS.items():
        digest = hashlib.sha256(weights.read_bytes()).hexdigest()
        row = next((ln for ln in card.splitlines() if ln.startswith(f"| `{name}.safetensors` |")), None)
        assert row is not None, f"the model card has no row for {name}"
        assert f"`{digest}`" in row, f"the model card describes another {name}.safetensors than the shipped one"
    for png in re.findall(r"!\[[^\]]*\]\(([^)]+\.png)\)", card):
        assert (MODELS / png).read_bytes()[:4] == b"\x89PNG", png
    for section in ("## Data", "## Training", "## Accuracy on the validation set", "CPU inference time per frame"):
        assert section in card


@pytest.mark.parametrize("name", sorted(DEMO_MODELS))
def test_demo_models_find_the_well_observed_objects(name: str) -> None:
    """Recall of the demo frames' objects with >= 50 points, class-aware at the KITTI IoU thresholds (an untrained
    model, or a checkpoint with broken BatchNorm statistics, finds none)."""
    model = load_checkpoint(DEMO_MODELS[name])
    ds = KittiDataset(REPO / "assets" / "kitti_sim", "all")
    found = total = 0
    for frame in ds:
        gt = frame.gt()
        assert gt is not None
        boxes = torch.from_numpy(gt.boxes).float()
        seen = count_points_in_boxes(torch.from_numpy(frame.points[:, :3]).float(), boxes) >= 50
        det = model.detect(frame.points).detections
        names = det.names(model.cfg.class_names)
        for cls, thr in MATCH_IOU.items():
            g = [i for i, n in enumerate(gt.names) if n == cls and seen[i]]
            d = [i for i, n in enumerate(names) if n == cls]
            total += len(g)
            if g and d:
                found += int((iou_3d(boxes[g], det.boxes[d].float()).max(dim=1).values >= thr).sum())
    assert total >= 10  # the demo frames hold enough well-observed objects for the check to mean something
    assert found >= 0.6 * total, (found, total)
