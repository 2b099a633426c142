"""detector.boxes against oracles: shapely polygons, brute-force NMS and containment, exact round trips."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely.geometry as sg
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from detector import boxes as B
from detector.data.io import Calibration, read_calib

# ------------------------------------------------------------------------------------------------ helpers / oracles


def _poly(box: np.ndarray) -> sg.Polygon:
    c, s = math.cos(box[6]), math.sin(box[6])
    pts = []
    for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1)):
        lx, ly = sx * box[3] / 2, sy * box[4] / 2
        pts.append((box[0] + c * lx - s * ly, box[1] + s * lx + c * ly))
    return sg.Polygon(pts)


def shapely_iou(a: np.ndarray, b: np.ndarray, three_d: bool) -> float:
    pa, pb = _poly(a), _poly(b)
    inter = pa.intersection(pb).area
    if three_d:
        zo = max(0.0, min(a[2] + a[5] / 2, b[2] + b[5] / 2) - max(a[2] - a[5] / 2, b[2] - b[5] / 2))
        inter *= zo
        union = a[3] * a[4] * a[5] + b[3] * b[4] * b[5] - inter
    else:
        union = pa.area + pb.area - inter
    return inter / union if union > 1e-8 else 0.0


def random_pairs(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Random box pairs mixing generic, near-parallel, nested, identical, touching and far-apart cases."""
    rng = np.random.default_rng(seed)
    a = np.column_stack(
        [
            rng.uniform(-60, 60, n),
            rng.uniform(-40, 40, n),
            rng.uniform(-2, 1, n),
            rng.uniform(0.3, 6, n),
            rng.uniform(0.3, 3, n),
            rng.uniform(0.5, 3, n),
            rng.uniform(-math.pi, math.pi, n),
        ]
    )
    b = a.copy()
    kind = rng.integers(0, 6, n)
    # generic overlap: shift by up to a box size, random size and heading
    g = kind == 0
    b[g, 0:2] += rng.uniform(-3, 3, (g.sum(), 2))
    b[g, 3:6] = rng.uniform(0.3, 6, (g.sum(), 3))
    b[g, 6] = rng.uniform(-math.pi, math.pi, g.sum())
    # near-parallel: tiny heading differences, small shift (incl. exactly parallel and perpendicular)
    p = kind == 1
    b[p, 6] += rng.choice([0.0, 1e-7, -1e-6, 1e-4, math.pi / 2, math.pi], p.sum())
    b[p, 0:2] += rng.uniform(-1, 1, (p.sum(), 2))
    # nested: b strictly inside a
    q = kind == 2
    b[q, 3:6] *= rng.uniform(0.2, 0.9, (q.sum(), 1))
    # identical: kind == 3 keeps b == a
    # touching: b shifted by exactly the length along a's heading
    t = kind == 4
    b[t, 0] += np.cos(a[t, 6]) * a[t, 3]
    b[t, 1] += np.sin(a[t, 6]) * a[t, 3]
    # far apart
    f = kind == 5
    b[f, 0] += 30
    return a, b


# ------------------------------------------------------------------------------------------------ corners, periods


def test_corner_order_is_documented_order() -> None:
    box = torch.tensor([[1.0, 2.0, 3.0, 4.0, 2.0, 1.0, 0.0]])
    c = B.corners(box)[0]
    assert c.shape == (8, 3)
    assert torch.allclose(c[0], torch.tensor([3.0, 3.0, 2.5]))  # front-left bottom
    assert torch.allclose(c[1], torch.tensor([-1.0, 3.0, 2.5]))
    assert torch.allclose(c[6], torch.tensor([-1.0, 1.0, 3.5]))  # rear-right top
    rotated = B.corners(torch.tensor([[0.0, 0.0, 0.0, 4.0, 2.0, 1.0, math.pi / 2]]))[0]
    assert torch.allclose(rotated[0], torch.tensor([-1.0, 2.0, -0.5]), atol=1e-6)  # front now points to +y


def test_corners_round_trip_to_box() -> None:
    a, _ = random_pairs(200, 1)
    boxes = torch.from_numpy(a)
    c = B.corners(boxes)
    centre = c.mean(dim=1)
    length = (c[:, 0] - c[:, 1]).norm(dim=1)
    width = (c[:, 0] - c[:, 3]).norm(dim=1)
    height = (c[:, 4] - c[:, 0]).norm(dim=1)
    front = c[:, [0, 3]].mean(dim=1) - centre
    heading = torch.atan2(front[:, 1], front[:, 0])
    rebuilt = torch.cat([centre, length[:, None], width[:, None], height[:, None], heading[:, None]], dim=1)
    err = (rebuilt - boxes).abs()
    err[:, 6] = B.limit_period(rebuilt[:, 6] - boxes[:, 6]).abs()
    assert err.max() < 1e-9


def test_limit_period() -> None:
    ang = torch.tensor([-7.0, -math.pi, 0.0, math.pi, 7.0])
    w = B.limit_period(ang)
    assert torch.all(w >= -math.pi) and torch.all(w < math.pi)
    assert torch.allclose(torch.cos(w), torch.cos(ang)) and torch.allclose(torch.sin(w), torch.sin(ang), atol=1e-6)
    assert torch.all(B.limit_period(ang, offset=0.0) >= 0)


# ------------------------------------------------------------------------------------------------ IoU vs shapely


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
@pytest.mark.parametrize("three_d", [False, True], ids=["bev", "3d"])
def test_iou_matches_shapely_on_10000_pairs(three_d: bool, dtype: torch.dtype) -> None:
    a, b = random_pairs(10_000, seed=7 if three_d else 8)
    a, b = a.astype(np.float32).astype(np.float64), b.astype(np.float32).astype(np.float64)  # exact in both dtypes
    fn = B.iou_3d if three_d else B.iou_bev
    ours = fn(torch.from_numpy(a).to(dtype), torch.from_numpy(b).to(dtype), aligned=True).double().numpy()
    ref = np.array([shapely_iou(x, y, three_d) for x, y in zip(a, b, strict=True)])
    assert np.isfinite(ours).all()
    assert np.abs(ours - ref).max() <= 1e-4, np.abs(ours - ref).max()
    # the cases are really exercised: identical pairs give 1, touching and far pairs give 0
    assert (ref > 0.999).sum() > 1000 and (ref < 1e-9).sum() > 1000


def test_iou_matrix_equals_pairwise_and_float32_is_close() -> None:
    a, b = random_pairs(300, 3)
    ta, tb = torch.from_numpy(a), torch.from_numpy(b[:120])
    m = B.iou_bev(ta, tb)
    assert m.shape == (300, 120)
    ii, jj = torch.meshgrid(torch.arange(300), torch.arange(120), indexing="ij")
    flat = B.iou_bev(ta[ii.reshape(-1)], tb[jj.reshape(-1)], aligned=True).reshape(300, 120)
    assert torch.allclose(m, flat, atol=1e-12)
    assert (m > 0).sum() > 100
    m32 = B.iou_3d(ta.float(), tb.float())
    assert m32.dtype == torch.float32
    assert torch.allclose(m32.double(), B.iou_3d(ta, tb), atol=1e-5)


def test_iou_degenerate_inputs_never_nan() -> None:
    box = torch.tensor([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.3]])
    zero = torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
    flat = torch.tensor([[0.0, 0.0, 0.0, 4.0, 0.0, 1.5, 0.3]])
    for x in (zero, flat):
        for fn in (B.iou_bev, B.iou_3d):
            assert torch.isfinite(fn(x, box)).all() and torch.isfinite(fn(x, x)).all()
            assert fn(x, box).item() == 0.0
    assert B.iou_bev(box, box).item() == pytest.approx(1.0, abs=1e-9)
    axis = torch.tensor([[0.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0], [1.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0]], dtype=torch.float64)
    assert B.iou_bev(axis[:1], axis[1:]).item() == pytest.approx(1 / 3, abs=1e-9)  # parallel edges
    assert B.iou_bev(torch.zeros(0, 7), box).shape == (0, 1)
    assert B.iou_3d(box, torch.zeros(0, 7)).shape == (1, 0)
    with pytest.raises(ValueError, match="shape"):
        B.iou_bev(torch.zeros(3, 5), box)


box_strategy = st.tuples(
    st.floats(-50, 50),
    st.floats(-50, 50),
    st.floats(-3, 3),
    st.floats(0.2, 8),
    st.floats(0.2, 4),
    st.floats(0.2, 4),
    st.floats(-4, 4),
)


@settings(max_examples=150, deadline=None)
@given(box_strategy, box_strategy)
def test_iou_properties(a: tuple, b: tuple) -> None:
    ta, tb = torch.tensor([a], dtype=torch.float64), torch.tensor([b], dtype=torch.float64)
    for fn in (B.iou_bev, B.iou_3d):
        assert fn(ta, ta).item() == pytest.approx(1.0, abs=1e-6)
        ab, ba = fn(ta, tb).item(), fn(tb, ta).item()
        assert ab == pytest.approx(ba, abs=1e-9)
        assert 0.0 <= ab <= 1.0


@settings(max_examples=100, deadline=None)
@given(box_strategy, box_strategy, st.floats(-math.pi, math.pi), st.floats(-20, 20), st.floats(-20, 20))
def test_iou_invariant_under_common_rigid_motion(a: tuple, b: tuple, yaw: float, tx: float, ty: float) -> None:
    boxes = torch.tensor([a, b], dtype=torch.float64)
    moved = boxes.clone()
    moved[:, :3] = B.rotate_points_z(boxes[None, :, :3], torch.tensor([yaw], dtype=torch.float64))[0]
    moved[:, 0] += tx
    moved[:, 1] += ty
    moved[:, 6] += yaw
    for fn in (B.iou_bev, B.iou_3d):
        assert fn(moved[:1], moved[1:]).item() == pytest.approx(fn(boxes[:1], boxes[1:]).item(), abs=1e-6)


@settings(max_examples=100, deadline=None)
@given(box_strategy, box_strategy)
def test_iou_zero_for_disjoint_boxes(a: tuple, b: tuple) -> None:
    ta, tb = torch.tensor([a], dtype=torch.float64), torch.tensor([b], dtype=torch.float64)
    ra, rb = ta[0, 3:5].norm() / 2, tb[0, 3:5].norm() / 2
    tb[0, 0] = ta[0, 0] + ra + rb + 0.01  # circumscribed circles apart
    tb[0, 1] = ta[0, 1]
    assert B.iou_bev(ta, tb).item() == 0.0 and B.iou_3d(ta, tb).item() == 0.0


# ------------------------------------------------------------------------------------------------ NMS


def brute_force_nms(boxes: torch.Tensor, scores: torch.Tensor, thresh: float, pre: int | None, post: int | None):
    order = sorted(range(len(scores)), key=lambda i: (-float(scores[i]), i))
    if pre is not None:
        order = order[:pre]
    kept: list[int] = []
    for i in order:
        if all(shapely_iou(boxes[i].numpy(), boxes[k].numpy(), False) <= thresh for k in kept):
            kept.append(i)
        if post is not None and len(kept) >= post:
            break
    return kept


def clustered(n_clusters: int, per: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    rng = np.random.default_rng(seed)
    centres = rng.uniform([0, -40], [70, 40], (n_clusters, 2))
    base = np.repeat(centres, per, axis=0)
    n = n_clusters * per
    boxes = np.column_stack(
        [
            base + rng.normal(0, 0.4, (n, 2)),
            rng.normal(-1, 0.1, n),
            rng.normal(3.9, 0.3, n),
            rng.normal(1.6, 0.1, n),
            rng.normal(1.5, 0.1, n),
            rng.normal(0, 0.3, n) + np.repeat(rng.uniform(-3, 3, n_clusters), per),
        ]
    )
    scores = rng.uniform(0, 1, n)
    scores[::7] = scores[3]  # ties
    return torch.from_numpy(boxes), torch.from_numpy(scores)


@pytest.mark.parametrize(
    ("thresh", "pre", "post"), [(0.1, None, None), (0.5, 150, None), (0.8, None, 20), (0.7, 200, 40)]
)
def test_nms_equals_brute_force(thresh: float, pre: int | None, post: int | None) -> None:
    boxes, scores = clustered(12, 25, seed=int(thresh * 10))
    kept = B.nms_bev(boxes, scores, thresh, pre_max=pre, post_max=post)
    assert kept.tolist() == brute_force_nms(boxes, scores, thresh, pre, post)


@pytest.mark.parametrize("block", [1, 7, 4096])
def test_nms_scan_block_does_not_change_the_kept_list(monkeypatch: pytest.MonkeyPatch, block: int) -> None:
    """The greedy scan computes exact IoUs a block of live boxes at a time: any block size gives the brute force's
    list, with and without an early stop at post_max."""
    boxes, scores = clustered(12, 25, seed=4)
    monkeypatch.setattr(B, "_NMS_BLOCK", block)
    for thresh, post in [(0.3, None), (0.7, 20), (0.1, 5)]:
        assert B.nms_bev(boxes, scores, thresh, post_max=post).tolist() == brute_force_nms(
            boxes, scores, thresh, None, post
        )


@pytest.mark.parametrize("part", ["all", "subsets"])
def test_dense_pairs_equal_grid_pairs(part: str) -> None:
    """The dense pair test of a scan block finds exactly the pairs of the grid search (``j > i``, ``i`` live, ``j``
    among the rest), also far from the origin where the float32 test must not lose pairs."""
    boxes, _ = clustered(12, 25, seed=3)
    far = boxes.clone()
    far[:, 0] += 500.0
    for b in (boxes, far, torch.cat([boxes, far])):
        n = b.shape[0]
        live, rest = torch.arange(n), torch.arange(n)
        if part == "subsets":
            live, rest = torch.arange(40, 120), torch.arange(60, n)[torch.arange(60, n) % 3 != 0]
        xy, r = B._circle_table(b)
        i, j = B._live_pairs(xy, r, live, rest)
        gi, gj = B._pair_index(b, b, upper=True)
        sel = torch.isin(gi, live) & torch.isin(gj, rest)
        assert bool((i < j).all()) and bool((i[1:] >= i[:-1]).all())  # grouped by i, in live's order
        assert sorted(zip(i.tolist(), j.tolist(), strict=True)) == sorted(
            zip(gi[sel].tolist(), gj[sel].tolist(), strict=True)
        )
        assert i.numel() > 0


def test_nms_dense_and_grid_paths_agree(monkeypatch: pytest.MonkeyPatch) -> None:
    """4096 proposal-like boxes (the training RPN's pre_max): the same kept list through either pair search."""
    gen = torch.Generator().manual_seed(5)
    n = 4096
    centres = torch.rand(40, 2, generator=gen) * torch.tensor([70.0, 80.0]) - torch.tensor([0.0, 40.0])
    pick = torch.randint(0, 40, (n,), generator=gen)
    boxes = torch.zeros(n, 7)
    boxes[:, 0:2] = centres[pick] + torch.randn(n, 2, generator=gen) * 0.6
    boxes[:, 2] = -1.0 + 0.1 * torch.randn(n, generator=gen)
    boxes[:, 3:6] = torch.tensor([3.9, 1.6, 1.56]) * (1 + 0.1 * torch.randn(n, 3, generator=gen))
    boxes[:, 6] = torch.rand(n, generator=gen) * 6.3 - 3.15
    scores = torch.rand(n, generator=gen)
    dense = B.nms_bev(boxes, scores, 0.8, post_max=512)
    monkeypatch.setattr(B, "_DENSE_PAIRS_MAX", 0)
    grid = B.nms_bev(boxes, scores, 0.8, post_max=512)
    assert dense.tolist() == grid.tolist()
    assert 0 < dense.numel() <= 512


def test_nms_empty_and_bad_scores() -> None:
    assert B.nms_bev(torch.zeros(0, 7), torch.zeros(0), 0.5).numel() == 0
    with pytest.raises(ValueError, match="scores"):
        B.nms_bev(torch.zeros(3, 7), torch.zeros(2), 0.5)


# ------------------------------------------------------------------------------------------------ points in boxes


def test_points_in_boxes_equals_brute_force() -> None:
    rng = np.random.default_rng(0)
    boxes = torch.from_numpy(
        np.column_stack(
            [
                rng.uniform(-10, 10, (30, 3)),
                rng.uniform(0.5, 5, (30, 3)),
                rng.uniform(-4, 4, 30),
            ]
        )
    )
    pts = torch.from_numpy(rng.uniform(-12, 12, (5000, 4)))
    first = B.points_in_boxes(pts, boxes)
    counts = B.count_points_in_boxes(pts, boxes)
    exp_first = np.full(5000, -1)
    exp_count = np.zeros(30, dtype=int)
    for bi, b in enumerate(boxes.numpy()):
        c, s = math.cos(b[6]), math.sin(b[6])
        for pi, p in enumerate(pts.numpy()):
            dx, dy = p[0] - b[0], p[1] - b[1]
            lx, ly = c * dx + s * dy, -s * dx + c * dy
            if abs(p[2] - b[2]) <= b[5] / 2 and abs(lx) < b[3] / 2 + 1e-5 and abs(ly) < b[4] / 2 + 1e-5:
                exp_count[bi] += 1
                if exp_first[pi] == -1:
                    exp_first[pi] = bi
    assert first.tolist() == exp_first.tolist()
    assert counts.tolist() == exp_count.tolist()
    assert (first >= 0).sum() > 100
    assert B.points_in_boxes(torch.zeros(0, 3), boxes).shape == (0,)
    assert B.count_points_in_boxes(pts, torch.zeros(0, 7)).shape == (0,)


@pytest.mark.parametrize("budget", [1 << 23, 7])
def test_count_points_in_boxes_equals_all_pairs_on_a_scan(budget: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """The x-sorted candidate search counts exactly what testing every point against every box counts."""
    from detector.data.sim import dataset_preset, simulate_frame

    monkeypatch.setattr(B, "_PAIR_BUDGET", budget)  # 7: every box in a chunk of its own
    frame = simulate_frame(dataset_preset("kitti"), 3, 0)
    pts = torch.from_numpy(frame.points[:, :3])
    rng = np.random.default_rng(2)
    random = np.column_stack(
        [rng.uniform(0, 60, 60), rng.uniform(-20, 20, 60), rng.uniform(-1.5, 0, 60), rng.uniform(0.3, 6, (60, 3)),
         rng.uniform(-4, 4, 60)]
    )  # fmt: skip
    boxes = torch.from_numpy(np.concatenate([frame.boxes_lidar, random]).astype(np.float32))
    # points exactly on the side faces of two rotated boxes (float32 and float64)
    on_faces = []
    for b in boxes[:2].double():
        loc = torch.from_numpy(rng.uniform(-1, 1, (4000, 3)))
        loc[:2000, 0] = torch.sign(loc[:2000, 0])
        loc[2000:, 1] = torch.sign(loc[2000:, 1])
        loc = loc * b[3:6] / 2
        c, s = math.cos(b[6]), math.sin(b[6])
        world = torch.stack([loc[:, 0] * c - loc[:, 1] * s, loc[:, 0] * s + loc[:, 1] * c, loc[:, 2]], 1)
        on_faces.append(world + b[:3])
    for p, bx in ((pts, boxes), (torch.cat(on_faces).float(), boxes), (torch.cat(on_faces), boxes.double())):
        want = B._inside_mask(p, bx).sum(dim=0)
        got = B.count_points_in_boxes(p, bx)
        assert torch.equal(got, want)
    assert int(B.count_points_in_boxes(pts, boxes[: len(frame.boxes_lidar)]).sum()) > 1000


@settings(max_examples=50, deadline=None)
@given(st.floats(-math.pi, math.pi), st.floats(-30, 30), st.floats(-30, 30))
def test_points_in_boxes_invariant_under_rigid_motion(yaw: float, tx: float, ty: float) -> None:
    rng = np.random.default_rng(1)
    boxes = torch.from_numpy(
        np.column_stack([rng.uniform(-5, 5, (8, 3)), rng.uniform(1, 4, (8, 3)), rng.uniform(-3, 3, 8)])
    )
    pts = torch.from_numpy(rng.uniform(-7, 7, (800, 3)))
    rot = torch.tensor([yaw], dtype=torch.float64)
    moved_pts = B.rotate_points_z(pts[None], rot)[0] + torch.tensor([tx, ty, 0.0], dtype=torch.float64)
    moved_boxes = boxes.clone()
    moved_boxes[:, :3] = B.rotate_points_z(boxes[None, :, :3], rot)[0] + torch.tensor(
        [tx, ty, 0.0], dtype=torch.float64
    )
    moved_boxes[:, 6] += yaw
    a, b = B.count_points_in_boxes(pts, boxes), B.count_points_in_boxes(moved_pts, moved_boxes)
    assert (a - b).abs().max() <= 1  # a point exactly on a face may flip under rounding


# ------------------------------------------------------------------------------------------------ coder, converters


def test_residual_coder_round_trip() -> None:
    a, b = random_pairs(500, 4)
    anchors, gt = torch.from_numpy(a), torch.from_numpy(b)
    deltas = B.ResidualCoder.encode(gt, anchors)
    assert deltas.shape == (500, 7)
    assert torch.allclose(B.ResidualCoder.decode(deltas, anchors), gt, atol=1e-9)
    same = B.ResidualCoder.encode(anchors, anchors)
    assert torch.allclose(same, torch.zeros_like(same), atol=1e-12)
    # DETECTOR.md §1.5: x residual normalised by the BEV diagonal, sizes by logs
    d = math.hypot(a[0, 3], a[0, 4])
    assert deltas[0, 0].item() == pytest.approx((b[0, 0] - a[0, 0]) / d)
    assert deltas[0, 3].item() == pytest.approx(math.log(b[0, 3] / a[0, 3]))


def _calibs(shared_data_dir) -> list[Calibration]:
    cal = [Calibration.kitti_like()]
    p = shared_data_dir / "kitti" / "training" / "calib" / "000001.txt"
    if p.is_file():
        cal.append(read_calib(p))
    return cal


def test_camera_lidar_round_trip_exact(shared_data) -> None:
    a, _ = random_pairs(1000, 5)
    a[:, 0] = np.abs(a[:, 0]) + 2
    boxes = torch.from_numpy(a)
    calibs = _calibs(shared_data)
    assert len(calibs) == 2, "the real KITTI calib must be part of this test"
    for cal in calibs:
        loc, dims, ry = B.boxes_lidar_to_camera(boxes, cal)
        back = B.boxes_camera_to_lidar(loc, dims, ry, cal)
        err = (back - boxes).abs()
        err[:, 6] = B.limit_period(back[:, 6] - boxes[:, 6]).abs()
        assert err.max() < 1e-5
        # the common OpenPCDet shortcut is cm-level off on a real calibration; we agree with it to that level only
        approx_loc = cal.rect_to_lidar(loc.numpy())
        approx_loc[:, 2] += dims[:, 0].numpy() / 2
        assert np.abs(approx_loc - a[:, :3]).max() < 0.1
        assert B.limit_period(-(ry + math.pi / 2) - boxes[:, 6]).abs().max() < 0.05


def test_ray_box_distances_against_marching_along_the_ray() -> None:
    """First hit of a ray against brute force: points every 1 mm along it, tested with :func:`points_in_boxes`."""
    gen = torch.Generator().manual_seed(5)
    boxes = torch.cat(
        [torch.rand(6, 3, generator=gen) * 8 - 4, torch.rand(6, 3, generator=gen) * 2 + 0.5,
         torch.rand(6, 1, generator=gen) * 6.3 - 3.15],
        dim=1,
    )  # fmt: skip
    t = torch.arange(0, 12, 0.001, dtype=torch.float64)
    hits = misses = 0
    for _ in range(80):
        origin = torch.rand(3, generator=gen, dtype=torch.float64) * 12 - 6
        toward = boxes[int(torch.randint(len(boxes), (1,), generator=gen)), :3].double()  # near a box, or through it
        aim = toward + torch.randn(3, generator=gen, dtype=torch.float64)
        direction = torch.nn.functional.normalize(aim - origin, dim=0)
        got = B.ray_box_distances(boxes, origin.tolist(), direction.tolist())
        along = (origin + t[:, None] * direction).float()
        for k in range(len(boxes)):
            inside = (B.points_in_boxes(along, boxes[k : k + 1]) == 0).nonzero()
            if len(inside) == 0:
                assert got[k] == np.inf or got[k] > 11.99, (k, got[k])
                misses += 1
            else:
                assert got[k] == pytest.approx(float(t[inside[0, 0]]), abs=2e-3), k
                hits += 1
    assert hits > 20 and misses > 20  # both cases are exercised
    # from inside: 0; along an axis-parallel ray beside a face: a miss (no division by zero)
    box = np.array([[0.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0]])
    assert B.ray_box_distances(box, (0.5, 0.2, 0.0), (0.0, 0.0, 1.0)).tolist() == [0.0]
    assert B.ray_box_distances(box, (-5.0, 1.5, 0.0), (1.0, 0.0, 0.0)).tolist() == [np.inf]
    assert B.ray_box_distances(box, (-5.0, 0.5, 0.0), (2.0, 0.0, 0.0)).tolist() == [2.0]  # in units of direction
    assert B.ray_box_distances(box, (5.0, 0.0, 0.0), (1.0, 0.0, 0.0)).tolist() == [np.inf]  # behind the origin
    with pytest.raises(ValueError, match="shape"):
        B.ray_box_distances(np.zeros((2, 6)), (0, 0, 0), (1, 0, 0))


def test_rerun_and_viser_converters_rotate_x_to_heading() -> None:
    boxes = torch.tensor([[1.0, 2.0, 3.0, 4.0, 2.0, 1.0, 0.7], [0, 0, 0, 1.0, 1.0, 1.0, -2.5]])
    centers, half, xyzw = B.boxes_to_rerun(boxes)
    pos, dims, wxyz = B.boxes_to_viser(boxes)
    assert np.allclose(centers, boxes[:, :3]) and np.allclose(pos, boxes[:, :3])
    assert np.allclose(half * 2, dims) and np.allclose(dims, boxes[:, 3:6])
    assert np.allclose(xyzw[:, [3, 0, 1, 2]], wxyz)
    for q, h in zip(wxyz, boxes[:, 6].tolist(), strict=True):
        w, x, y, z = q
        rot_x = np.array([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)])  # R @ e_x
        assert np.allclose(rot_x, [math.cos(h), math.sin(h), 0.0], atol=1e-6)


@pytest.mark.gpu
def test_cuda_matches_cpu() -> None:
    a, b = random_pairs(2000, 9)
    ta, tb = torch.from_numpy(a).float(), torch.from_numpy(b).float()
    cpu = B.iou_3d(ta, tb, aligned=True)
    gpu = B.iou_3d(ta.cuda(), tb.cuda(), aligned=True).cpu()
    assert torch.allclose(cpu, gpu, atol=1e-5)
    boxes, scores = clustered(20, 30, 1)
    assert B.nms_bev(boxes.cuda(), scores.cuda(), 0.5).cpu().tolist() == B.nms_bev(boxes, scores, 0.5).tolist()
    pts = torch.from_numpy(np.random.default_rng(0).uniform(-40, 40, (5000, 3)))
    assert B.points_in_boxes(pts.cuda(), boxes.cuda()).cpu().tolist() == B.points_in_boxes(pts, boxes).tolist()
