"""Shared fixtures: paths to the real sample frames, and the visible skip of GPU-only tests."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if torch.cuda.is_available():
        return
    skip = pytest.mark.skip(reason="needs a CUDA device (pytest.mark.gpu); none on this machine")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The folder of real sample frames (``../shared/data``); tests using it skip visibly when it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real sample data not found at {SHARED_DATA}")
    return SHARED_DATA


@pytest.fixture(scope="session")
def kitti_real(shared_data: Path) -> Path:
    """The real KITTI frame 000001's velodyne file."""
    p = shared_data / "kitti" / "training" / "velodyne" / "000001.bin"
    if not p.is_file():
        pytest.skip(f"real KITTI frame not found at {p}")
    return p
