"""Voxelisation + MeanVFE against a dict-of-voxels oracle of spconv's ``Point2VoxelCPU3d`` rule."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from detector.voxelize import VoxelConfig, Voxelizer, mean_vfe, voxelize

SMALL = VoxelConfig(
    point_cloud_range=(0.0, -2.0, -1.0, 4.0, 2.0, 1.0),
    voxel_size=(0.5, 0.5, 0.5),
    max_points_per_voxel=3,
    max_voxels_train=20,
    max_voxels_test=45,
)


def oracle(points: np.ndarray, batch: np.ndarray, batch_size: int, cfg: VoxelConfig, training: bool):
    """Loop over the points of each sample in input order, as spconv's CPU voxeliser does."""
    lo = np.asarray(cfg.point_cloud_range[:3], dtype=points.dtype)
    vs = np.asarray(cfg.voxel_size, dtype=points.dtype)
    grid = cfg.grid_size
    cap = cfg.max_voxels(training)
    coords, members = [], []
    for b in range(batch_size):
        voxels: dict[tuple[int, int, int], list[int]] = {}
        for i in range(points.shape[0]):
            if batch[i] != b or not np.isfinite(points[i]).all():
                continue
            c = np.floor((points[i, :3] - lo) / vs).astype(np.int64)
            if (c < 0).any() or (c >= np.asarray(grid)).any():
                continue
            key = (int(c[2]), int(c[1]), int(c[0]))
            if key not in voxels:
                if len(voxels) >= cap:
                    continue
                voxels[key] = []
            if len(voxels[key]) < cfg.max_points_per_voxel:
                voxels[key].append(i)
        for key, rows in voxels.items():
            coords.append((b, *key))
            members.append(rows)
    return coords, members


def random_cloud(seed: int, n: int = 1500, batch_size: int = 2, columns: int = 4):
    rng = np.random.default_rng(seed)
    # Clustered points so that many voxels overflow the 3-point cap, plus points outside the range.
    centers = rng.uniform([-0.5, -2.5, -1.5], [4.5, 2.5, 1.5], size=(40, 3))
    pts = centers[rng.integers(0, 40, n)] + rng.normal(0, 0.3, (n, 3))
    extra = rng.uniform(0, 1, (n, columns - 3))
    points = np.concatenate([pts, extra], 1).astype(np.float32)
    points[rng.integers(0, n, 20), rng.integers(0, columns, 20)] = np.nan
    points[rng.integers(0, n, 5), 0] = np.inf
    points[:3, :3] = [[4.0, 0.0, 0.0], [0.0, 0.0, 0.0], [3.999, 1.999, 0.999]]  # on the bounds
    batch = rng.integers(0, batch_size, n)
    return points, batch


@pytest.mark.parametrize("training", [True, False])
@pytest.mark.parametrize("seed", [0, 1])
def test_voxelize_equals_oracle(seed, training):
    points, batch = random_cloud(seed)
    v = voxelize(torch.from_numpy(points), SMALL, batch_index=torch.from_numpy(batch), batch_size=2, training=training)
    coords, members = oracle(points, batch, 2, SMALL, training)
    assert v.coords.dtype == torch.long and v.coords.tolist() == [list(c) for c in coords]
    assert v.num_points.tolist() == [len(m) for m in members]
    buffer = np.zeros((len(members), 3, 4), dtype=np.float32)
    for j, rows in enumerate(members):
        buffer[j, : len(rows)] = points[rows]
    assert np.array_equal(v.point_buffer.numpy(), buffer)
    means = np.stack([points[rows].sum(0) / len(rows) for rows in members])
    assert np.allclose(v.features.numpy(), means, rtol=1e-6, atol=1e-6)
    pvi = -np.ones(points.shape[0], dtype=np.int64)
    for j, rows in enumerate(members):
        pvi[rows] = j
    assert np.array_equal(v.point_voxel_index.numpy(), pvi)
    # The case exercises both caps, NaN/inf rows, out-of-range rows and both samples.
    cap = SMALL.max_voxels(training)
    assert all(sum(1 for c in coords if c[0] == b) == cap for b in (0, 1))
    assert max(len(m) for m in members) == 3
    assert v.batch_size == 2 and v.spatial_shape == (4, 8, 8)
    assert not torch.isnan(v.features).any()


def test_bounds_and_point_order():
    pts = torch.tensor(
        [
            [4.0, 0.0, 0.0, 1.0],  # x = x_max: outside the half-open grid, dropped (spconv)
            [0.0, -2.0, -1.0, 2.0],  # the minimum corner: voxel (0, 0, 0)
            [0.1, -1.9, -0.9, 3.0],
            [0.2, -1.8, -0.8, 4.0],
            [0.3, -1.7, -0.7, 5.0],  # 4th point of the voxel: dropped
            [3.9, 1.9, 0.9, 6.0],
        ]
    )
    v = voxelize(pts, SMALL)
    assert v.coords.tolist() == [[0, 0, 0, 0], [0, 3, 7, 7]]
    assert v.num_points.tolist() == [3, 1]
    assert torch.equal(v.point_buffer[0], pts[1:4])
    assert torch.allclose(v.features[0], pts[1:4].mean(0))
    assert v.point_voxel_index.tolist() == [-1, 0, 0, 0, -1, 1]
    assert torch.allclose(v.centers(), torch.tensor([[0.25, -1.75, -0.75], [3.75, 1.75, 0.75]]))


def test_empty_nan_and_outside_inputs():
    for pts in (torch.zeros(0, 4), torch.full((5, 4), float("nan")), torch.tensor([[100.0, 0, 0, 1], [-1, 0, 0, 1]])):
        v = voxelize(pts, SMALL)
        assert v.num_voxels == 0
        assert v.coords.shape == (0, 4) and v.features.shape == (0, 4) and v.point_buffer.shape == (0, 3, 4)
        assert v.num_points.shape == (0,) and v.point_voxel_index.tolist() == [-1] * pts.shape[0]
    v = voxelize(torch.zeros(0, 4), SMALL, batch_index=torch.zeros(0, dtype=torch.long), batch_size=3)
    assert v.batch_size == 3 and v.num_voxels == 0


def test_default_config_is_the_kitti_grid():
    cfg = VoxelConfig()
    assert cfg.grid_size == (1408, 1600, 40)
    assert cfg.spatial_shape == (40, 1600, 1408)
    assert cfg.max_points_per_voxel == 5 and cfg.max_voxels(True) == 16000 and cfg.max_voxels(False) == 40000
    with pytest.raises(ValueError):
        VoxelConfig(voxel_size=(0.05, 0.0, 0.1))
    with pytest.raises(ValueError):
        VoxelConfig(point_cloud_range=(0, 0, 0, -1, 1, 1))
    with pytest.raises(ValueError):
        VoxelConfig(max_points_per_voxel=0)
    with pytest.raises(Exception):  # frozen  # noqa: B017
        cfg.voxel_size = (1.0, 1.0, 1.0)  # type: ignore[misc]


def test_kitti_sized_frame_caps_and_numpy_input():
    """A synthetic frame at the real grid: the train cap keeps the first 16,000 voxels created."""
    rng = np.random.default_rng(3)
    pts = np.concatenate(
        [rng.uniform([0, -40, -3], [70.4, 40, 1], (60000, 3)), rng.uniform(0, 1, (60000, 1))], 1
    ).astype(np.float32)
    cfg = VoxelConfig()
    train = voxelize(pts, cfg, training=True)
    test = voxelize(pts, cfg, training=False)
    assert train.num_voxels == 16000 and test.num_voxels == 40000
    assert torch.equal(test.coords[:16000], train.coords)  # same creation order, longer prefix
    assert int(train.coords[:, 1].max()) < 40 and int(train.coords[:, 3].max()) < 1408
    assert train.features.dtype == torch.float32


def test_real_kitti_frame_equals_oracle(kitti_real):
    """The real KITTI scan (120,268 points, shuffled): default grid and caps, against the loop oracle."""
    pts = np.fromfile(kitti_real, np.float32).reshape(-1, 4)
    pts = pts[np.random.default_rng(0).permutation(len(pts))]
    cfg = VoxelConfig()
    v = voxelize(pts, cfg, training=True)
    coords, members = oracle(pts, np.zeros(len(pts), dtype=np.int64), 1, cfg, True)
    assert v.num_voxels == 16000  # the training cap is reached (the frame has 44,279 non-empty voxels)
    assert v.coords.tolist() == [list(c) for c in coords]
    assert v.num_points.tolist() == [len(m) for m in members]
    assert max(len(m) for m in members) == 5


def test_float64_and_extra_columns():
    points, batch = random_cloud(5, n=400, batch_size=1, columns=6)
    v = voxelize(torch.from_numpy(points).double(), SMALL, training=False)
    coords, members = oracle(points.astype(np.float64), batch * 0, 1, SMALL, False)
    assert v.features.dtype == torch.float64 and v.features.shape[1] == 6
    assert v.coords.tolist() == [list(c) for c in coords]
    assert v.num_points.tolist() == [len(m) for m in members]


def test_mean_vfe_and_module():
    buf = torch.tensor([[[1.0, 2.0], [3.0, 4.0], [0.0, 0.0]], [[0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]])
    assert torch.equal(mean_vfe(buf, torch.tensor([2, 0])), torch.tensor([[2.0, 3.0], [0.0, 0.0]]))
    points, batch = random_cloud(2)
    module = Voxelizer(SMALL)
    module.train()
    a = module(torch.from_numpy(points), torch.from_numpy(batch), 2)
    module.eval()
    b = module(torch.from_numpy(points), torch.from_numpy(batch), 2)
    assert a.num_voxels == 40 and b.num_voxels > 40
    with pytest.raises(ValueError):
        voxelize(torch.zeros(3, 2), SMALL)
    with pytest.raises(ValueError):
        voxelize(torch.zeros(3, 4), SMALL, batch_index=torch.tensor([0, 1, 2]), batch_size=2)


@pytest.mark.gpu
def test_cuda_matches_cpu():
    points, batch = random_cloud(7)
    cpu = voxelize(torch.from_numpy(points), SMALL, batch_index=torch.from_numpy(batch), batch_size=2)
    gpu = voxelize(torch.from_numpy(points).cuda(), SMALL, batch_index=torch.from_numpy(batch).cuda(), batch_size=2)
    assert torch.equal(cpu.coords, gpu.coords.cpu())
    assert torch.equal(cpu.point_buffer, gpu.point_buffer.cpu())
    assert torch.equal(cpu.point_voxel_index, gpu.point_voxel_index.cpu())
