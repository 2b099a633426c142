"""three_nn / three_interpolate (per RoI) against a Python-loop port of the OpenPCDet kernels."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from detector.ops.interpolate import (
    interpolation_matrix,
    interpolation_weights,
    three_interpolate,
    three_nn,
    three_nn_interpolate,
)


def oracle_three_nn(dst: torch.Tensor, src: torch.Tensor):
    """Port of ``three_nn_kernel_stack`` per RoI: sequential scan, strict ``<``, float32 distances."""
    r, gd, _ = dst.shape
    dist = np.zeros((r, gd, 3))
    idx = np.zeros((r, gd, 3), dtype=np.int64)
    s = src.numpy()
    for i in range(r):
        for j, (ux, uy, uz) in enumerate(dst[i].numpy()):
            best = [np.inf, np.inf, np.inf]
            besti = [0, 0, 0]
            for k, (x, y, z) in enumerate(s[i]):
                d = (ux - x) * (ux - x) + (uy - y) * (uy - y) + (uz - z) * (uz - z)
                if d < best[0]:
                    best = [d, best[0], best[1]]
                    besti = [k, besti[0], besti[1]]
                elif d < best[1]:
                    best = [best[0], d, best[1]]
                    besti = [besti[0], k, besti[1]]
                elif d < best[2]:
                    best[2], besti[2] = d, k
            dist[i, j] = np.sqrt(best)
            idx[i, j] = besti
    return torch.from_numpy(dist), torch.from_numpy(idx)


def roi_grid(n: int, boxes: torch.Tensor) -> torch.Tensor:
    """(R, n³, 3) regular grid points (idx + 0.5)/n · size − size/2 + centre, axis-aligned boxes (R, 6)."""
    t = (torch.arange(n, dtype=torch.float32) + 0.5) / n - 0.5
    g = torch.stack(torch.meshgrid(t, t, t, indexing="ij"), -1).reshape(-1, 3)
    return g[None] * boxes[:, None, 3:] + boxes[:, None, :3]


def random_boxes(gen: torch.Generator, r: int) -> torch.Tensor:
    return torch.cat([torch.rand(r, 3, generator=gen) * 20, 1 + torch.rand(r, 3, generator=gen) * 3], 1)


@pytest.mark.parametrize("gd,gs,ties", [(64, 216, False), (216, 64, True), (8, 64, True), (27, 8, True)])
def test_three_nn_equals_oracle_on_roi_grids(gd, gs, ties):
    """Regular grids have many exactly tied distances: ties must go to the lower source index."""
    gen = torch.Generator().manual_seed(gd + gs)
    boxes = random_boxes(gen, 3)
    dst = roi_grid(round(gd ** (1 / 3)), boxes)
    src = roi_grid(round(gs ** (1 / 3)), boxes)
    dist, idx = three_nn(dst, src, chunk_elems=20000)
    odist, oidx = oracle_three_nn(dst, src)
    assert torch.equal(idx, oidx)
    assert torch.allclose(dist.double(), odist, rtol=1e-6, atol=1e-6)
    assert torch.all(dist[..., 1:] >= dist[..., :-1])
    diff = dst[:, :, None] - src[:, None]
    nearest4 = (diff * diff).sum(-1).sort(-1).values[..., :4]
    assert bool((nearest4[..., 1:] == nearest4[..., :-1]).any()) == ties  # ties that decide the 3NN


def test_three_nn_equals_oracle_random_points():
    gen = torch.Generator().manual_seed(0)
    dst = torch.randn(4, 30, 3, generator=gen)
    src = torch.randn(4, 17, 3, generator=gen)
    dist, idx = three_nn(dst, src)
    odist, oidx = oracle_three_nn(dst, src)
    assert torch.equal(idx, oidx)
    assert torch.allclose(dist.double(), odist, rtol=1e-6, atol=1e-7)
    # Neighbours never cross RoIs: moving another RoI's sources changes nothing.
    src2 = src.clone()
    src2[1:] += 100
    assert torch.equal(three_nn(dst[:1], src2[:1])[1], idx[:1])


def test_three_interpolate_values_weights_and_gradients():
    gen = torch.Generator().manual_seed(1)
    dst = torch.randn(3, 10, 3, generator=gen, dtype=torch.float64)
    src = torch.randn(3, 7, 3, generator=gen, dtype=torch.float64)
    feats = torch.randn(3, 7, 4, generator=gen, dtype=torch.float64, requires_grad=True)
    dist, idx = three_nn(dst, src)
    w = interpolation_weights(dist)
    assert torch.allclose(w.sum(-1), torch.ones(3, 10, dtype=torch.float64))
    recip = 1 / (dist + 1e-8)
    assert torch.allclose(w, recip / recip.sum(-1, keepdim=True))
    out = three_interpolate(feats, idx, w)
    expect = torch.zeros(3, 10, 4, dtype=torch.float64)
    for r in range(3):
        for j in range(10):
            for t in range(3):
                expect[r, j] += w[r, j, t] * feats[r, idx[r, j, t]]
    assert torch.allclose(out, expect, rtol=0, atol=1e-12)
    assert torch.allclose(three_nn_interpolate(dst, src, feats), out)
    # Dense interpolation matrix gives the same result.
    a = interpolation_matrix(idx, w, 7)
    assert torch.allclose(a @ feats, out, rtol=0, atol=1e-12)
    w_ = w.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda f, ww: three_interpolate(f, idx, ww), (feats, w_))
    assert torch.autograd.gradcheck(lambda f, ww: interpolation_matrix(idx, ww, 7) @ f, (feats, w_))


def test_shared_index_broadcasts_over_rois():
    gen = torch.Generator().manual_seed(2)
    feats = torch.randn(5, 8, 3, generator=gen)
    dist, idx = three_nn(
        roi_grid(3, torch.tensor([[0.0, 0, 0, 1, 1, 1]])), roi_grid(2, torch.tensor([[0.0, 0, 0, 1, 1, 1]]))
    )
    w = interpolation_weights(dist)
    shared = three_interpolate(feats, idx, w)
    full = three_interpolate(feats, idx.expand(5, -1, -1), w.expand(5, -1, -1))
    assert shared.shape == (5, 27, 3) and torch.equal(shared, full)


def test_empty_and_tiny_inputs():
    d, i = three_nn(torch.zeros(0, 5, 3), torch.zeros(0, 4, 3))
    assert d.shape == (0, 5, 3) and i.shape == (0, 5, 3)
    assert three_interpolate(torch.zeros(0, 4, 2), i, d).shape == (0, 5, 2)
    d, i = three_nn(torch.zeros(2, 0, 3), torch.rand(2, 4, 3))
    assert d.shape == (2, 0, 3)
    assert three_interpolate(torch.rand(2, 4, 2), i, d).shape == (2, 0, 2)
    with pytest.raises(ValueError):
        three_nn(torch.rand(2, 3, 3), torch.zeros(2, 0, 3))
    # Fewer than three sources: missing neighbours get weight 0, so one source is copied exactly.
    src = torch.tensor([[[1.0, 2.0, 3.0]]])
    dst = torch.rand(1, 4, 3)
    d, i = three_nn(dst, src)
    assert torch.equal(i, torch.zeros(1, 4, 3, dtype=torch.long)) and torch.isinf(d[..., 1:]).all()
    f = torch.tensor([[[7.0, -1.0]]])
    assert torch.allclose(three_nn_interpolate(dst, src, f), f.expand(1, 4, 2))
    d, i = three_nn(dst, torch.cat([src, src + 1], 1))
    assert torch.equal(i[..., 2], torch.zeros(1, 4, dtype=torch.long)) and torch.isinf(d[..., 2]).all()


@pytest.mark.gpu
def test_cuda_matches_cpu():
    gen = torch.Generator().manual_seed(3)
    boxes = random_boxes(gen, 16)
    dst, src = roi_grid(6, boxes), roi_grid(4, boxes)
    feats = torch.randn(16, 64, 32, generator=gen)
    d, i = three_nn(dst, src)
    dg, ig = three_nn(dst.cuda(), src.cuda())
    assert torch.equal(i, ig.cpu()) and torch.allclose(d, dg.cpu(), atol=1e-5)
    out = three_interpolate(feats, i, interpolation_weights(d))
    outg = three_interpolate(feats.cuda(), ig, interpolation_weights(dg))
    assert torch.allclose(out, outg.cpu(), atol=1e-5)
