"""Sparse convolution vs dense ``F.conv3d`` on the densified input (forward, site set, every gradient)."""

from __future__ import annotations

import contextlib
import itertools

import pytest
import torch
import torch.nn.functional as F
from torch import nn

import detector.ops.sparse_conv as sparse_conv_module
from detector.ops.sparse_conv import (
    SparseConv3d,
    SparseModule,
    SparseSequential,
    SparseTensor,
    SubMConv3d,
    apply_rulebook,
    build_strided_rulebook,
    build_subm_rulebook,
    clear_workspace,
    weight_from_conv3d,
    weight_from_spconv,
    weight_to_conv3d,
)


@pytest.fixture(params=[1, 2], ids=["1thread", "2threads"])
def threads(request):
    old = torch.get_num_threads()
    torch.set_num_threads(request.param)
    yield request.param
    torch.set_num_threads(old)


def random_sites(
    gen: torch.Generator, batch: int, shape: tuple[int, int, int], density: float, dtype=torch.int64
) -> torch.Tensor:
    """Random unique (b, z, y, x) sites in shuffled order, with every sample non-empty."""
    occ = torch.rand((batch, *shape), generator=gen) < density
    for b in range(batch):
        occ[b, 0, 0, 0] = True
    idx = occ.nonzero()
    return idx[torch.randperm(idx.shape[0], generator=gen)].to(dtype)


def rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    """max |a − b| / max |b| (0 when both are empty or zero)."""
    if b.numel() == 0:
        return 0.0
    a, b = a.detach(), b.detach()
    scale = b.abs().max().clamp(min=torch.finfo(b.dtype).tiny)
    return float((a - b).abs().max() / scale)


def sample_at(dense: torch.Tensor, indices: torch.Tensor) -> torch.Tensor:
    """(B, C, D, H, W) sampled at (N, 4) sites → (N, C)."""
    i = indices.long()
    return dense.permute(0, 2, 3, 4, 1)[i[:, 0], i[:, 1], i[:, 2], i[:, 3]]


def dense_conv(conv, dense: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    if conv.subm:
        pad = tuple((k // 2) * d for k, d in zip(conv.kernel_size, conv.dilation, strict=True))
        return F.conv3d(dense, weight_to_conv3d(weight), bias, 1, pad, conv.dilation)
    return F.conv3d(dense, weight_to_conv3d(weight), bias, conv.stride, conv.padding, conv.dilation)


@contextlib.contextmanager
def single_thread():
    """The dense oracle runs on one thread whatever the op under test uses (it is not under test)."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def check_against_dense(conv, x: SparseTensor, tol: float) -> None:
    """Forward, active set and dL/dfeatures, dL/dW, dL/db against dense conv3d for L = Σ out · R."""
    feats = x.features.detach().clone().requires_grad_(True)
    xs = SparseTensor(feats, x.indices, x.spatial_shape, x.batch_size)
    y = conv(xs)
    r = torch.randn(y.features.shape, dtype=y.features.dtype)
    params = [conv.weight] + ([conv.bias] if conv.bias is not None else [])
    grads = torch.autograd.grad((y.features * r).sum(), [feats, *params])
    with single_thread():
        dense_in = xs.dense().detach().requires_grad_(True)
        w = conv.weight.detach().clone().requires_grad_(True)
        b = conv.bias.detach().clone().requires_grad_(True) if conv.bias is not None else None
        yd = dense_conv(conv, dense_in, w, b)
        mask = torch.zeros_like(yd.permute(0, 2, 3, 4, 1))
        oi = y.indices.long()
        mask[oi[:, 0], oi[:, 1], oi[:, 2], oi[:, 3]] = r
        dense_grads = torch.autograd.grad(
            (yd.permute(0, 2, 3, 4, 1) * mask).sum(), [dense_in, w] + ([b] if b is not None else [])
        )
        if conv.subm:
            expected_sites = x.indices
            assert y.spatial_shape == x.spatial_shape
        else:
            occ = torch.zeros((x.batch_size, 1, *x.spatial_shape), dtype=torch.float64)
            i = x.indices.long()
            occ[i[:, 0], 0, i[:, 1], i[:, 2], i[:, 3]] = 1
            ones = torch.ones((1, 1, *conv.kernel_size), dtype=torch.float64)
            reach = F.conv3d(occ, ones, None, conv.stride, conv.padding, conv.dilation)[:, 0] > 0
            assert y.spatial_shape == tuple(reach.shape[1:])
            expected_sites = reach.nonzero()  # the same set, listed in (b, z, y, x) order
    assert torch.equal(y.indices.long(), expected_sites.long())
    assert y.features.shape == (y.indices.shape[0], conv.out_channels)
    assert rel_err(y.features, sample_at(yd, y.indices)) <= tol
    assert rel_err(grads[0], sample_at(dense_grads[0], x.indices)) <= tol
    assert rel_err(grads[1], dense_grads[1]) <= tol
    if b is not None:
        assert rel_err(grads[2], dense_grads[2]) <= tol


SUBM_CASES = [
    dict(kernel_size=3, dilation=1, bias=True),
    dict(kernel_size=3, dilation=1, bias=False),
    dict(kernel_size=(3, 1, 1), dilation=1, bias=True),
    dict(kernel_size=(1, 3, 5), dilation=1, bias=False),
    dict(kernel_size=3, dilation=2, bias=True),
    dict(kernel_size=(3, 3, 3), dilation=(1, 2, 3), bias=False),
]
STRIDED_CASES = [
    dict(kernel_size=3, stride=2, padding=1),  # spconv2 / spconv3
    dict(kernel_size=3, stride=2, padding=(0, 1, 1)),  # spconv4
    dict(kernel_size=(3, 1, 1), stride=(2, 1, 1), padding=0),  # conv_out
    dict(kernel_size=2, stride=2, padding=0),
    dict(kernel_size=3, stride=1, padding=1),  # regular sparse conv: the site set dilates
    dict(kernel_size=3, stride=(1, 2, 3), padding=(1, 0, 2), dilation=(2, 1, 1)),
]


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("case", SUBM_CASES, ids=str)
def test_subm_equals_dense_conv3d(case, dtype, threads):
    gen = torch.Generator().manual_seed(sum(map(ord, str(case))) + threads)
    idx = random_sites(gen, 2, (9, 12, 10), 0.15)
    x = SparseTensor(torch.randn(idx.shape[0], 5, generator=gen, dtype=dtype), idx, (9, 12, 10), 2)
    conv = SubMConv3d(5, 7, **case).to(dtype)
    check_against_dense(conv, x, 1e-12 if dtype == torch.float64 else 1e-5)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("case", STRIDED_CASES, ids=str)
def test_strided_equals_dense_conv3d(case, dtype, threads):
    gen = torch.Generator().manual_seed(sum(map(ord, str(case))) + threads)
    idx = random_sites(gen, 3, (11, 13, 12), 0.1)
    x = SparseTensor(torch.randn(idx.shape[0], 4, generator=gen, dtype=dtype), idx, (11, 13, 12), 3)
    conv = SparseConv3d(4, 6, bias=True, **case).to(dtype)
    check_against_dense(conv, x, 1e-12 if dtype == torch.float64 else 1e-5)


def test_larger_grid_more_channels_float32(threads):
    """A KITTI-like aspect ratio (41 × 64 × 56, sparse) with 16 → 32 channels, as in DETECTOR.md §4.2."""
    gen = torch.Generator().manual_seed(7)
    idx = random_sites(gen, 2, (41, 64, 56), 0.01)
    x = SparseTensor(torch.randn(idx.shape[0], 16, generator=gen), idx, (41, 64, 56), 2)
    check_against_dense(SubMConv3d(16, 32, 3, bias=False), x, 1e-5)
    check_against_dense(SparseConv3d(16, 32, 3, 2, 1, bias=False), x, 1e-5)


def test_batch_samples_do_not_interact():
    """Sites of sample 1 placed at the same (z, y, x) as sample 0 must not feed sample 0's outputs."""
    gen = torch.Generator().manual_seed(3)
    idx0 = random_sites(gen, 1, (6, 7, 8), 0.3)
    idx = torch.cat([idx0, idx0 + torch.tensor([1, 0, 0, 0])])
    f0 = torch.randn(idx0.shape[0], 3, generator=gen, dtype=torch.float64)
    feats = torch.cat([f0, 10 * torch.randn(idx0.shape[0], 3, generator=gen, dtype=torch.float64)])
    for conv in (SubMConv3d(3, 4, 3).double(), SparseConv3d(3, 4, 3, 2, 1).double()):
        alone = conv(SparseTensor(f0, idx0, (6, 7, 8), 1))
        both = conv(SparseTensor(feats, idx, (6, 7, 8), 2))
        in0 = both.indices[:, 0] == 0
        assert torch.equal(both.indices[in0], alone.indices)
        assert torch.allclose(both.features[in0], alone.features, rtol=0, atol=1e-12)


@pytest.mark.parametrize("kind", ["subm", "strided"])
def test_empty_input(kind):
    x = SparseTensor(torch.zeros(0, 3, requires_grad=True), torch.zeros(0, 4, dtype=torch.int32), (5, 6, 7), 2)
    conv = SubMConv3d(3, 4, 3) if kind == "subm" else SparseConv3d(3, 4, 3, 2, 1)
    y = conv(x)
    assert y.features.shape == (0, 4)
    assert y.indices.shape == (0, 4)
    assert y.indices.dtype == torch.int32
    assert y.spatial_shape == ((5, 6, 7) if kind == "subm" else (3, 3, 4))
    y.features.sum().backward()
    assert x.features.grad.shape == (0, 3)
    assert torch.count_nonzero(conv.weight.grad) == 0
    assert torch.count_nonzero(conv.bias.grad) == 0


def test_one_sample_empty():
    gen = torch.Generator().manual_seed(11)
    idx = random_sites(gen, 1, (7, 8, 9), 0.2)
    idx[:, 0] = 1  # sample 0 has no site
    x = SparseTensor(torch.randn(idx.shape[0], 3, generator=gen, dtype=torch.float64), idx, (7, 8, 9), 2)
    check_against_dense(SubMConv3d(3, 2, 3).double(), x, 1e-12)
    check_against_dense(SparseConv3d(3, 2, 3, 2, 1).double(), x, 1e-12)


@pytest.fixture
def one_thread():
    old = torch.get_num_threads()
    torch.set_num_threads(1)  # gradcheck makes hundreds of tiny calls: thread start-up would dominate
    yield
    torch.set_num_threads(old)


@pytest.mark.parametrize("kind", ["subm", "strided"])
def test_gradcheck_float64(kind, one_thread):
    gen = torch.Generator().manual_seed(5)
    idx = random_sites(gen, 2, (4, 5, 4), 0.25)
    feats = torch.randn(idx.shape[0], 2, generator=gen, dtype=torch.float64, requires_grad=True)
    conv = (SubMConv3d(2, 3, 3) if kind == "subm" else SparseConv3d(2, 3, 3, 2, 1)).double()
    rb = conv.rulebook_for(SparseTensor(feats, idx, (4, 5, 4), 2))
    assert rb.num_pairs > 0
    w = conv.weight.detach().clone().requires_grad_(True)
    b = conv.bias.detach().clone().requires_grad_(True)  # type: ignore[union-attr]
    assert torch.autograd.gradcheck(lambda f, w_, b_: apply_rulebook(f, w_, b_, rb), (feats, w, b), eps=1e-6, atol=1e-8)


def brute_force_pairs(indices, shape, batch_size, ks, stride, pad, dil, subm):
    """Python loops over sites and kernel taps: set of (k, in_row, out_key) and the output site set."""
    idx = indices.long().tolist()
    site = {tuple(r): i for i, r in enumerate(idx)}
    kz, ky, kx = ks
    out_shape = tuple(
        (s + 2 * p - d * (k - 1) - 1) // st + 1 for s, k, st, p, d in zip(shape, ks, stride, pad, dil, strict=True)
    )
    pairs = set()
    for i, (b, z, y, x) in enumerate(idx):
        for k, (tz, ty, tx) in enumerate(itertools.product(range(kz), range(ky), range(kx))):
            if subm:
                c = ((tz - kz // 2) * dil[0], (ty - ky // 2) * dil[1], (tx - kx // 2) * dil[2])
                j = site.get((b, z + c[0], y + c[1], x + c[2]))
                if j is not None and (tz, ty, tx) != (kz // 2, ky // 2, kx // 2):
                    pairs.add((k, j, (b, z, y, x)))
            else:
                o = []
                for p_, t, st, pd, d, n in zip((z, y, x), (tz, ty, tx), stride, pad, dil, out_shape, strict=True):
                    num = p_ + pd - t * d
                    if num % st or num < 0 or num // st >= n:
                        break
                    o.append(num // st)
                else:
                    pairs.add((k, i, (b, *o)))
    return pairs


@pytest.mark.parametrize(
    "subm,ks,stride,pad,dil",
    [
        (True, (3, 3, 3), (1, 1, 1), None, (1, 1, 1)),
        (True, (3, 5, 3), (1, 1, 1), None, (2, 1, 1)),
        (False, (3, 3, 3), (2, 2, 2), (1, 1, 1), (1, 1, 1)),
        (False, (3, 1, 1), (2, 1, 1), (0, 0, 0), (1, 1, 1)),
        (False, (2, 3, 2), (2, 1, 3), (1, 0, 1), (1, 2, 1)),
    ],
)
def test_rulebook_equals_brute_force(subm, ks, stride, pad, dil):
    gen = torch.Generator().manual_seed(9)
    shape = (6, 9, 7)
    idx = random_sites(gen, 2, shape, 0.2)
    if subm:
        rb = build_subm_rulebook(idx, shape, 2, ks, dil)
    else:
        rb = build_strided_rulebook(idx, shape, 2, ks, stride, pad, dil)
    out_rows = rb.out_indices.long().tolist()
    got = set()
    for k, s, e in rb.segments:
        for i, o in zip(rb.in_idx[s:e].tolist(), rb.out_idx[s:e].tolist(), strict=True):
            got.add((k, i, tuple(out_rows[o])))
    assert rb.num_pairs == len(got)  # no duplicate pair
    expected = brute_force_pairs(idx, shape, 2, ks, stride, pad or (0, 0, 0), dil, subm)
    assert got == expected
    assert all(s < e for _, s, e in rb.segments) and sum(e - s for _, s, e in rb.segments) == rb.num_pairs
    if not subm:
        assert {tuple(o) for o in out_rows} == {p[2] for p in expected}


def test_rulebook_cache_shared_per_key(monkeypatch):
    gen = torch.Generator().manual_seed(2)
    idx = random_sites(gen, 1, (8, 8, 8), 0.2)
    net = SparseSequential(
        SubMConv3d(2, 4, 3, indice_key="subm1"),
        nn.ReLU(),
        SubMConv3d(4, 4, 3, indice_key="subm1"),
        SparseConv3d(4, 4, 3, 2, 1, indice_key="spconv2"),
        SubMConv3d(4, 4, 3, indice_key="subm2"),
    )
    x = SparseTensor(torch.randn(idx.shape[0], 2, generator=gen), idx, (8, 8, 8), 1)
    calls = []

    def counting(*a, **k):
        calls.append(1)
        return build_subm_rulebook(*a, **k)

    monkeypatch.setattr(sparse_conv_module, "build_subm_rulebook", counting)
    y = net(x)
    assert len(calls) == 2  # subm1 once for two layers, subm2 once
    assert set(x.rulebooks) == {"subm1", "spconv2", "subm2"}
    assert y.rulebooks is x.rulebooks
    assert x.rulebooks["subm1"].num_out == x.num_sites
    net(SparseTensor(x.features, idx, (8, 8, 8), 1))  # a new input builds its own rulebooks
    assert len(calls) == 4
    monkeypatch.undo()
    # Same key with another geometry, or for other sites, is an error rather than a silent wrong result.
    with pytest.raises(ValueError, match="geometry"):
        SubMConv3d(2, 4, (3, 1, 1), indice_key="subm1")(x)
    other = SparseTensor(
        torch.randn(3, 2), torch.tensor([[0, 1, 1, 1], [0, 2, 2, 2], [0, 3, 3, 3]]), (8, 8, 8), 1, x.rulebooks
    )
    with pytest.raises(ValueError, match="different input sites"):
        SubMConv3d(2, 4, 3, indice_key="subm1")(other)


def test_chain_equals_masked_dense_chain():
    """subm → strided → subm with shared keys equals the dense chain masked to each layer's site set."""
    gen = torch.Generator().manual_seed(4)
    idx = random_sites(gen, 2, (9, 10, 11), 0.12)
    x = SparseTensor(torch.randn(idx.shape[0], 3, generator=gen, dtype=torch.float64), idx, (9, 10, 11), 2)
    c1 = SubMConv3d(3, 4, 3, indice_key="a").double()
    c2 = SubMConv3d(4, 4, 3, indice_key="a").double()
    c3 = SparseConv3d(4, 5, 3, 2, 1, indice_key="b").double()
    c4 = SubMConv3d(5, 3, 3, indice_key="c").double()
    y = c4(c3(c2(c1(x))))

    def mask_to(dense, sites):
        m = torch.zeros_like(dense[:, :1])
        i = sites.long()
        m[i[:, 0], 0, i[:, 1], i[:, 2], i[:, 3]] = 1
        return dense * m

    d = x.dense()
    d = mask_to(dense_conv(c1, d, c1.weight, c1.bias), idx)
    d = mask_to(dense_conv(c2, d, c2.weight, c2.bias), idx)
    mid = c3(c2(c1(x)))
    d = mask_to(dense_conv(c3, d, c3.weight, c3.bias), mid.indices)
    d = mask_to(dense_conv(c4, d, c4.weight, c4.bias), mid.indices)
    assert rel_err(y.features, sample_at(d, y.indices)) <= 1e-12


def test_int32_and_int64_indices_agree():
    gen = torch.Generator().manual_seed(8)
    idx = random_sites(gen, 2, (7, 7, 7), 0.2)
    feats = torch.randn(idx.shape[0], 3, generator=gen)
    conv = SparseConv3d(3, 4, 3, 2, 1)
    a = conv(SparseTensor(feats, idx, (7, 7, 7), 2))
    b = conv(SparseTensor(feats, idx.int(), (7, 7, 7), 2))
    assert b.indices.dtype == torch.int32
    assert torch.equal(a.indices, b.indices.long())
    assert torch.equal(a.features, b.features)


def test_one_and_two_threads_agree():
    gen = torch.Generator().manual_seed(12)
    idx = random_sites(gen, 2, (20, 30, 30), 0.05)
    feats = torch.randn(idx.shape[0], 16, generator=gen)
    conv = SubMConv3d(16, 32, 3)
    old = torch.get_num_threads()
    outs = []
    try:
        for t in (1, 2):
            torch.set_num_threads(t)
            f = feats.clone().requires_grad_(True)
            y = conv(SparseTensor(f, idx, (20, 30, 30), 2)).features
            (gw,) = torch.autograd.grad(y.square().sum(), [conv.weight])
            outs.append((y.detach(), gw))
    finally:
        torch.set_num_threads(old)
    assert rel_err(outs[0][0], outs[1][0]) <= 1e-6
    assert rel_err(outs[0][1], outs[1][1]) <= 1e-6


def test_weight_layouts():
    """spconv ≥ 2.2 KRSC (Cout, kz, ky, kx, Cin) equals conv3d with ``w.permute(0, 4, 1, 2, 3)`` (DETECTOR.md §4.1)."""
    gen = torch.Generator().manual_seed(1)
    idx = random_sites(gen, 1, (6, 7, 8), 0.3)
    x = SparseTensor(torch.randn(idx.shape[0], 3, generator=gen, dtype=torch.float64), idx, (6, 7, 8), 1)
    krsc = torch.randn(5, 3, 1, 2, 3, generator=gen, dtype=torch.float64)  # Cout=5, k=(3,1,2), Cin=3
    conv = SparseConv3d(3, 5, (3, 1, 2), 1, (1, 0, 1), bias=False).double()
    with torch.no_grad():
        conv.weight.copy_(weight_from_spconv(krsc, "KRSC"))
    ref = F.conv3d(x.dense(), krsc.permute(0, 4, 1, 2, 3), None, 1, (1, 0, 1))
    y = conv(x)
    assert rel_err(y.features, sample_at(ref, y.indices)) <= 1e-12
    rsck = krsc.permute(1, 2, 3, 4, 0)
    rskc = krsc.permute(1, 2, 3, 0, 4)
    assert torch.equal(weight_from_spconv(rsck, "RSCK"), conv.weight.detach())
    assert torch.equal(weight_from_spconv(rskc, "RSKC"), conv.weight.detach())
    assert torch.equal(weight_from_conv3d(weight_to_conv3d(conv.weight)), conv.weight)
    with pytest.raises(ValueError):
        weight_from_spconv(krsc, "XYZ")  # type: ignore[arg-type]


def test_dense_round_trip_and_validation():
    gen = torch.Generator().manual_seed(6)
    idx = random_sites(gen, 2, (4, 5, 6), 0.3)
    x = SparseTensor(torch.randn(idx.shape[0], 3, generator=gen) + 5, idx, (4, 5, 6), 2)
    back = SparseTensor.from_dense(x.dense())
    order = torch.argsort(((idx[:, 0] * 4 + idx[:, 1]) * 5 + idx[:, 2]) * 6 + idx[:, 3])
    assert torch.equal(back.indices, idx[order])
    assert torch.equal(back.features, x.features[order])
    assert x.dense(channels_first=False).shape == (2, 4, 5, 6, 3)
    dup = torch.cat([idx, idx[:1]])
    with pytest.raises(ValueError, match="duplicate"):
        SubMConv3d(3, 3)(SparseTensor(torch.randn(dup.shape[0], 3), dup, (4, 5, 6), 2))
    bad = idx.clone()
    bad[0, 3] = 6
    with pytest.raises(ValueError, match="out of range"):
        SparseConv3d(3, 3, 3, 2, 1)(SparseTensor(torch.randn(bad.shape[0], 3), bad, (4, 5, 6), 2))
    with pytest.raises(ValueError):
        SparseTensor(torch.randn(3, 2), torch.zeros(4, 4, dtype=torch.long), (4, 5, 6), 1)
    with pytest.raises(TypeError):
        SparseTensor(torch.randn(3, 2), torch.zeros(3, 4), (4, 5, 6), 1)
    with pytest.raises(ValueError):
        SubMConv3d(3, 3, 2)
    with pytest.raises(ValueError):
        SubMConv3d(3, 3, 3, stride=2)
    with pytest.raises(ValueError, match="channels"):
        SubMConv3d(4, 3)(x)


def test_workspace_reuse_does_not_alias_outputs():
    """Outputs of two calls stay intact although the scratch buffers are shared."""
    gen = torch.Generator().manual_seed(13)
    idx = random_sites(gen, 1, (10, 10, 10), 0.2)
    x = SparseTensor(torch.randn(idx.shape[0], 4, generator=gen), idx, (10, 10, 10), 1)
    conv = SubMConv3d(4, 4)
    y1 = conv(x).features.clone()
    y2 = conv(x.replace_feature(2 * x.features)).features
    assert torch.allclose(conv(x).features, y1)
    assert torch.allclose(y2 - conv.bias, 2 * (y1 - conv.bias), atol=1e-5)
    clear_workspace()
    assert torch.allclose(conv(x).features, y1)


@pytest.mark.parametrize("kind", ["subm", "strided"])
@pytest.mark.gpu
def test_cuda_matches_cpu(kind):
    gen = torch.Generator().manual_seed(21)
    idx = random_sites(gen, 2, (21, 40, 35), 0.05)
    feats = torch.randn(idx.shape[0], 16, generator=gen)
    conv = SubMConv3d(16, 32, 3) if kind == "subm" else SparseConv3d(16, 32, 3, 2, 1)
    outs = []
    for device in ("cpu", "cuda"):
        c = conv.to(device)
        c.zero_grad()
        f = feats.to(device).requires_grad_(True)
        y = c(SparseTensor(f, idx.to(device), (21, 40, 35), 2))
        y.features.square().sum().backward()
        outs.append([t.detach().cpu() for t in (y.indices, y.features, f.grad, c.weight.grad, c.bias.grad)])
    assert torch.equal(outs[0][0], outs[1][0])
    for a, b in zip(outs[0][1:], outs[1][1:], strict=True):
        assert rel_err(b, a) <= 1e-4


@pytest.mark.parametrize("kind", ["subm", "strided"])
def test_offset_groups_bounded_buffers(kind, monkeypatch):
    """With tiny buffers every offset group is processed separately; results still equal dense conv3d."""
    monkeypatch.setattr(sparse_conv_module, "CHUNK_ELEMENTS", 40)
    gen = torch.Generator().manual_seed(17)
    idx = random_sites(gen, 2, (8, 9, 10), 0.2)
    x = SparseTensor(torch.randn(idx.shape[0], 4, generator=gen, dtype=torch.float64), idx, (8, 9, 10), 2)
    conv = (SubMConv3d(4, 5, 3) if kind == "subm" else SparseConv3d(4, 5, 3, 2, 1)).double()
    rb = conv.rulebook_for(x)
    groups = sparse_conv_module._groups(rb, 5)
    assert len(groups) > 3 and sum(g1 - g0 for g0, g1, _ in groups) == rb.num_pairs
    check_against_dense(conv, x, 1e-12)


def test_sparse_sequential_dispatch():
    """Sparse modules get the tensor, others the features; a user SparseModule is passed the tensor too."""

    class Shift(SparseModule):
        def forward(self, x: SparseTensor) -> SparseTensor:
            return x.replace_feature(x.features + 1)

    gen = torch.Generator().manual_seed(0)
    idx = random_sites(gen, 1, (5, 5, 5), 0.3)
    x = SparseTensor(torch.randn(idx.shape[0], 3, generator=gen), idx, (5, 5, 5), 1)
    conv = SubMConv3d(3, 2, 3, indice_key="k")
    seq = SparseSequential(conv, nn.ReLU(), SparseSequential(Shift()), nn.Identity())
    y = seq(x)
    assert torch.equal(y.features, torch.relu(conv(x).features) + 1)
    assert torch.equal(y.indices, x.indices) and "k" in x.rulebooks


@pytest.mark.parametrize("kind", ["subm", "strided"])
def test_autocast_bfloat16_runs_in_bfloat16_and_matches_dense(kind):
    """Under ``torch.autocast`` to bfloat16 (``workbench.evaluate --amp bf16``) the conv takes float32 features and
    weights, computes in bfloat16 and sums the kernel offsets in float32, returned in float32 (for the BatchNorm
    after it): within bfloat16 precision of the float64 dense conv of the bfloat16-rounded inputs. Its backward
    reaches the float32 parameters."""
    gen = torch.Generator().manual_seed(7)
    idx = random_sites(gen, 2, (9, 12, 10), 0.3)
    x = SparseTensor(torch.randn(idx.shape[0], 16, generator=gen), idx, (9, 12, 10), 2)
    conv = SubMConv3d(16, 24, 3, bias=True) if kind == "subm" else SparseConv3d(16, 24, 3, stride=2, padding=1)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = conv(x)
    assert y.features.dtype == torch.float32
    y.features.float().square().sum().backward()
    assert conv.weight.grad is not None and conv.weight.grad.dtype == torch.float32
    assert torch.isfinite(conv.weight.grad).all() and conv.weight.grad.abs().sum() > 0
    if conv.bias is not None:
        assert conv.bias.grad.dtype == torch.float32 and conv.bias.grad.abs().sum() > 0
    x64 = SparseTensor(x.features.bfloat16().double(), idx, x.spatial_shape, 2)
    w64 = conv.weight.detach().bfloat16().double()
    b64 = None if conv.bias is None else conv.bias.detach().double()  # the bias is added in float32
    with single_thread():
        ref = sample_at(dense_conv(conv, x64.dense(), w64, b64), y.indices)
    assert 0 < rel_err(y.features.double(), ref) <= 1e-2


def test_autocast_conv_then_batchnorm_keeps_a_signal_on_a_large_mean():
    """A conv output whose channels sit on a large mean (as in the backbone) keeps its spread through the BatchNorm
    under bfloat16 autocast: the conv's float32 sum reaches the normalisation unrounded. Rounded to bfloat16 first,
    the same output loses most of the signal (the error this guards against: 5.7 points of Car 3D AP on the demo
    models under ``--amp bf16``)."""
    gen = torch.Generator().manual_seed(3)
    idx = random_sites(gen, 1, (8, 10, 10), 0.3)
    x = SparseTensor(torch.randn(idx.shape[0], 8, generator=gen), idx, (8, 10, 10), 1)
    conv = SubMConv3d(8, 8, 3, bias=True)
    with torch.no_grad():
        conv.bias.fill_(200.0)  # every channel's output sits near 200, its spread near 1
    bn = torch.nn.BatchNorm1d(8).eval()
    with torch.no_grad():
        y = conv(x).features
        bn.running_mean.copy_(y.mean(0))
        bn.running_var.copy_(y.var(0))
        ref = bn(y)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            got = bn(conv(x).features).float()
        rounded = bn(y.bfloat16().float())

    def err(a: torch.Tensor) -> float:
        return float((a - ref).abs().mean() / ref.abs().mean())

    assert err(got) < 0.05 < 0.2 < err(rounded), (err(got), err(rounded))


def test_a_conv_converted_to_bfloat16_keeps_its_dtype():
    """Outside autocast, a conv converted with ``.bfloat16()`` takes and returns bfloat16 (only autocast hands its
    float32 sum on), and its gradients are bfloat16 like its parameters."""
    gen = torch.Generator().manual_seed(1)
    idx = random_sites(gen, 1, (6, 8, 8), 0.3)
    conv = SubMConv3d(4, 8, 3, bias=True).bfloat16()
    x = SparseTensor(torch.randn(idx.shape[0], 4, generator=gen).bfloat16().requires_grad_(), idx, (6, 8, 8), 1)
    y = conv(x)
    assert y.features.dtype == torch.bfloat16
    y.features.float().square().sum().backward()
    assert conv.weight.grad.dtype == conv.bias.grad.dtype == x.features.grad.dtype == torch.bfloat16
    assert conv.weight.grad.abs().sum() > 0
