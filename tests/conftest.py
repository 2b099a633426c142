"""Shared fixtures: paths to the real sample frames, and the visible skip of GPU-only tests."""

from __future__ import annotations

import contextlib
import threading
import time
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


def pytest_configure(config: pytest.Config) -> None:
    # One intra-op thread per test process: `pytest -n 2` already runs two processes on the two cores, and tiny sparse
    # matmuls get slower, not faster, with a second thread on a busy core. Tests of 2-thread behaviour set it
    # themselves.
    torch.set_num_threads(1)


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


def synthetic_scene(seed: int = 0, num_cars: int = 6) -> tuple[torch.Tensor, torch.Tensor]:
    """A small deterministic LiDAR-like scene: a ground grid at z = -1.73 m and cars sampled on their surfaces.

    Returns ``(points (N, 4) float32, boxes (num_cars, 7))`` in the LiDAR frame, inside the KITTI detection range.
    """
    g = torch.Generator().manual_seed(seed)
    gx, gy = torch.meshgrid(torch.linspace(1, 69, 140), torch.linspace(-38, 38, 150), indexing="ij")
    ground = torch.stack([gx.reshape(-1), gy.reshape(-1), torch.full((gx.numel(),), -1.73)], dim=1)
    ground[:, :2] += torch.rand(ground.shape[0], 2, generator=g) * 0.3
    boxes = torch.zeros(num_cars, 7)
    boxes[:, 0] = torch.linspace(8, 60, num_cars)
    boxes[:, 1] = (torch.rand(num_cars, generator=g) - 0.5) * 30
    boxes[:, 3:6] = torch.tensor([3.9, 1.6, 1.56])
    boxes[:, 2] = -1.73 + 0.78
    boxes[:, 6] = (torch.rand(num_cars, generator=g) - 0.5) * 3
    per = 400
    u = torch.rand(num_cars, per, 3, generator=g) - 0.5
    face = torch.randint(0, 3, (num_cars, per), generator=g)
    sign = torch.where(torch.rand(num_cars, per, generator=g) < 0.5, -0.5, 0.5)
    u.scatter_(2, face[..., None], sign[..., None])  # on a face of the unit cube
    local = u * boxes[:, None, 3:6]
    c, s = torch.cos(boxes[:, 6])[:, None], torch.sin(boxes[:, 6])[:, None]
    x = c * local[..., 0] - s * local[..., 1] + boxes[:, None, 0]
    y = s * local[..., 0] + c * local[..., 1] + boxes[:, None, 1]
    z = local[..., 2] + boxes[:, None, 2]
    cars = torch.stack([x, y, z], dim=-1).reshape(-1, 3)
    xyz = torch.cat([ground, cars])
    inten = torch.rand(xyz.shape[0], 1, generator=g)
    return torch.cat([xyz, inten], dim=1).float(), boxes


@pytest.fixture(scope="session")
def scene() -> tuple[torch.Tensor, torch.Tensor]:
    """The default synthetic scene."""
    return synthetic_scene()


def tiny_config(**head_changes: object):
    """A small, fast detector with every stage of POP-RCNN-V (range 32 x 32 m, coarse voxels, narrow layers)."""
    from dataclasses import replace

    from detector.config import (
        BevConfig,
        NmsConfig,
        PoolLevelConfig,
        RoiPoolConfig,
        VoxelConfig,
        preset,
    )

    cfg = preset("pop_rcnn_v_lite")
    levels = (
        PoolLevelConfig("x_conv2", 4, 0.8, nsample=8, query_range=2, mlp=(8, 8)),
        PoolLevelConfig("x_conv3", 3, 1.2, nsample=8, query_range=2, mlp=(8, 8)),
        PoolLevelConfig("x_conv4", 2, 2.4, nsample=8, query_range=2, mlp=(8, 8)),
        PoolLevelConfig("bev", 2, mlp=(8,)),
    )
    return replace(
        cfg,
        name="tiny",
        voxel=VoxelConfig((0.0, -16.0, -3.0, 32.0, 16.0, 1.0), (0.1, 0.1, 0.1), 5, 40000, 40000),
        backbone=replace(cfg.backbone, channels=(4, 8, 16, 16), out_channels=16, bn_momentum=0.1),
        bev=BevConfig(layer_nums=(1, 1), num_filters=(16, 32), num_upsample_filters=(16, 16), bn_momentum=0.1),
        rpn=replace(cfg.rpn, nms_train=NmsConfig(512, 32, 0.8), nms_test=NmsConfig(512, 16, 0.7)),
        pool=RoiPoolConfig(levels=levels),
        fuse=replace(cfg.fuse, depth=3, internal_channels=16, out_channels=8),
        head=replace(
            cfg.head, shared_fc=(32, 32), cls_fc=(32,), reg_fc=(32,), rois_per_image=16, dropout=0.0, **head_changes
        ),
    )


@pytest.fixture(scope="session")
def sim_frame():
    """Frame 0 of the simulator's KITTI preset (seed 0): a full ray-cast street scene with labels."""
    from detector.data.sim import dataset_preset, simulate_frame

    return simulate_frame(dataset_preset("kitti"), seed=0, index=0)


@contextlib.contextmanager
def serve_in_thread(argv: list[str], capsys: pytest.CaptureFixture[str], deadline_s: float = 300.0):
    """``workbench.serve`` in a thread until it prints its URL; yields ``(url, rc)`` and stops it like Ctrl-C after.

    ``rc`` is a list that holds the exit status once the server stopped. Deadlines are generous: a loaded machine
    is slow to import, build the model and start viser.
    """
    from workbench.serve import main

    stop = threading.Event()
    rc: list[int] = []
    t = threading.Thread(target=lambda: rc.append(main(argv, stop=stop)))
    t.start()
    try:
        url = None
        deadline = time.monotonic() + deadline_s
        while url is None and time.monotonic() < deadline and t.is_alive():
            for line in capsys.readouterr().out.splitlines():
                if line.startswith("serving the workbench at "):
                    url = line.split()[4]
            time.sleep(0.1)
        assert url is not None, f"workbench.serve printed no URL within {deadline_s:.0f} s (exit {rc})"
        yield url, rc
    finally:
        stop.set()
        t.join(timeout=deadline_s)
    assert not t.is_alive(), "workbench.serve did not stop"


def ipv6_loopback() -> bool:
    """Whether this machine can bind ::1 (IPv6 tests skip visibly without it)."""
    import socket

    try:
        with socket.socket(socket.AF_INET6) as s:
            s.bind(("::1", 0))
        return True
    except OSError:
        return False
