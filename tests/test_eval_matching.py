"""Matching machinery: within-frame pairs, components, the vectorised greedy matcher, inputs, one-frame status."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from detector.boxes import iou_3d, iou_bev
from detector.data.io import Calibration, KittiObject
from workbench.analysis.matching import (
    DEFAULT_MATCH_IOU,
    MATCH_IOU,
    EvalInputs,
    FrameRecord,
    ObjectTable,
    build_inputs,
    frame_pairs,
    match_frame,
    match_threshold,
    overlap_matrix,
    pair_overlaps,
)
from workbench.analysis.metric_matchers import connected_components, sequential_match


def test_frame_pairs_enumerates_exactly_the_same_frame_pairs() -> None:
    fa = np.array([0, 0, 2, 3, 3, 3])
    fb = np.array([0, 1, 1, 3, 3])
    ia, ib = frame_pairs(fa, fb)
    want = [(i, j) for i in range(len(fa)) for j in range(len(fb)) if fa[i] == fb[j]]
    assert list(zip(ia.tolist(), ib.tolist(), strict=True)) == want
    assert frame_pairs(np.zeros(0, np.int64), fb)[0].size == 0


def test_connected_components_chain() -> None:
    # gts 0-1 share pred 10, 1-2 share pred 11; gt 3 alone; gt 5 with pred 12
    pg = np.array([0, 0, 1, 1, 2, 3, 5])
    pp = np.array([10, 20, 10, 11, 11, 30, 12])
    gts, comp, gop = connected_components(pg, pp)
    assert gts.tolist() == [0, 1, 2, 3, 5]
    assert comp.tolist() == [0, 0, 0, 3, 4]
    assert gts[gop].tolist() == pg.tolist()


def brute_sequential(pg, pp, avail):
    """The loop: per column, ground truths in index order take their first free, available candidate."""
    gts = sorted(set(pg.tolist()))
    out = np.full((len(gts), avail.shape[1]), -1)
    for t in range(avail.shape[1]):
        taken = set()
        for gi, g in enumerate(gts):
            for k in np.flatnonzero(pg == g):
                if avail[k, t] and pp[k] not in taken:
                    out[gi, t] = k
                    taken.add(pp[k])
                    break
    return out


@settings(max_examples=80, deadline=None)
@given(
    edges=st.lists(st.tuples(st.integers(0, 7), st.integers(0, 7)), min_size=0, max_size=30, unique=True),
    cols=st.integers(1, 4),
    seed=st.integers(0, 1000),
)
def test_sequential_match_equals_the_loop(edges: list[tuple[int, int]], cols: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    edges = sorted(edges, key=lambda e: (e[0], rng.random()))  # sorted by gt, random preference inside
    pg = np.array([e[0] for e in edges], np.int64)
    pp = np.array([e[1] for e in edges], np.int64)
    avail = rng.random((len(edges), cols)) < 0.7
    gts, chosen = sequential_match(pg, pp, avail)
    assert gts.tolist() == sorted(set(pg.tolist()))
    assert chosen.tolist() == brute_sequential(pg, pp, avail).tolist()


def test_pair_overlaps_floor_only_drops_pairs_below_it() -> None:
    rng = np.random.default_rng(0)
    a = np.column_stack(
        [
            rng.uniform(0, 6, (400, 2)),
            rng.uniform(-0.3, 0.3, 400),
            rng.uniform(0.5, 4, (400, 3)),
            rng.uniform(-3, 3, 400),
        ]
    )
    b = a[rng.permutation(400)]
    idx = np.arange(400)
    for kind in ("bev", "3d"):
        full = pair_overlaps(a, b, idx, idx, kind)
        for floor in (0.1, 0.25, 0.5):
            cut = pair_overlaps(a, b, idx, idx, kind, floor=floor)
            keep = full >= floor
            assert np.array_equal(cut[keep], full[keep]) and (cut[~keep] <= full[~keep]).all()
        assert (full > 0).sum() > 20  # the test does exercise overlapping pairs
    bad = a[:2].copy()
    bad[0, 3] = 0.0
    bad[1, 0] = np.nan
    assert pair_overlaps(bad, a[:2], np.arange(2), np.arange(2), "3d").tolist() == [0.0, 0.0]


def test_match_frame_score_order_and_threshold() -> None:
    gt = np.array([[10, 0, 0, 4, 2, 1.5, 0], [20, 0, 0, 4, 2, 1.5, 0]], float)
    pred = np.array([[10.2, 0, 0, 4, 2, 1.5, 0], [10, 0, 0, 4, 2, 1.5, 0], [30, 0, 0, 4, 2, 1.5, 0]], float)
    m = match_frame(gt, pred, np.array([0.9, 0.5, 0.7]), 0.7)
    assert m.pred_gt.tolist() == [0, -1, -1] and m.gt_pred.tolist() == [0, -1]
    assert (m.num_tp, m.num_fp, m.num_fn) == (1, 2, 1)
    assert m.iou[0] == pytest.approx(3.8 / 4.2)
    empty = match_frame(np.zeros((0, 7)), pred, np.ones(3), 0.5)
    assert empty.num_fp == 3 and empty.gt_pred.size == 0


@pytest.mark.parametrize("kind", ["bev", "3d"])
def test_overlap_matrix_is_the_exact_iou_and_feeds_match_frame(kind: str) -> None:
    rng = np.random.default_rng(1)
    centres = np.column_stack([rng.uniform(0, 8, (5, 2)), rng.uniform(-0.3, 0.3, 5)])
    gt = np.column_stack([centres, np.tile([4, 2, 1.5], (5, 1)), rng.uniform(-3, 3, 5)])
    pred = gt[[0, 0, 2, 4]] + np.r_[0.3, 0.2, 0.1, 0, 0, 0, 0.1]
    ov = overlap_matrix(pred, gt, kind)
    fn = iou_bev if kind == "bev" else iou_3d
    np.testing.assert_allclose(ov, fn(torch.from_numpy(pred), torch.from_numpy(gt)).numpy(), atol=1e-9)
    assert overlap_matrix(np.zeros((0, 7)), gt, kind).shape == (0, 5)
    scores = np.array([0.2, 0.9, 0.5, 0.7])
    a = match_frame(gt, pred, scores, 0.5, kind=kind)
    b = match_frame(gt, pred, scores, 0.5, kind=kind, overlaps=ov)
    assert a.pred_gt.tolist() == b.pred_gt.tolist() and a.gt_pred.tolist() == b.gt_pred.tolist()
    assert a.pred_gt[1] == 0 and a.pred_gt[0] != 0  # the better-scored copy takes the shared ground truth
    with pytest.raises(ValueError, match="overlaps must be"):
        match_frame(gt, pred, scores, 0.5, overlaps=ov.T)
    with pytest.raises(ValueError, match="scores"):
        match_frame(gt, pred, scores[:2], 0.5)


def test_match_threshold_reads_the_one_table() -> None:
    assert MATCH_IOU == {"Car": 0.7, "Pedestrian": 0.5, "Cyclist": 0.5}
    assert [match_threshold(c) for c in ("Car", "Pedestrian", "Van")] == [0.7, 0.5, DEFAULT_MATCH_IOU]


def test_object_table_validation() -> None:
    with pytest.raises(ValueError, match="sorted by frame"):
        ObjectTable.from_lidar(np.array([1, 0]), ["Car", "Car"], np.zeros((2, 7)))
    t = ObjectTable.from_lidar(np.array([0]), ["Car"], np.zeros((1, 7)))
    with pytest.raises(ValueError, match="needs a score"):
        EvalInputs(("a",), t, t)
    with pytest.raises(ValueError, match="outside"):
        EvalInputs((), t, ObjectTable.empty())
    assert len(t.select(np.array([False]))) == 0


def test_build_inputs_counts_points_and_converts_boxes() -> None:
    calib = Calibration.kitti_like()
    car = KittiObject("Car", 0.0, 0, 0.0, (0, 0, 50, 50), (1.5, 1.6, 3.9), (0.0, 1.0, 20.0), 0.3)
    dc = KittiObject("DontCare", -1, -1, -10, (0, 0, 5, 5), (-1, -1, -1), (-1000, -1000, -1000), -10)
    # points at the car's centre (LiDAR x ~ 20 m forward) and far away
    from detector.data.kitti import labels_to_lidar

    centre = labels_to_lidar([car], calib).boxes[0, :3]
    pts = np.vstack([centre + np.random.default_rng(0).uniform(-0.3, 0.3, (7, 3)), [[50, 50, 0]]]).astype(np.float32)
    rec = FrameRecord("000000", [car, dc], [KittiObject(**{**car.__dict__, "score": 0.5})], calib, pts)
    inp = build_inputs(iter([rec]))
    assert inp.gt.num_points.tolist() == [7, -1]
    assert np.isnan(inp.gt.boxes_lidar[1]).all() and inp.pred.boxes_lidar.shape == (1, 7)
    assert inp.gt.boxes_lidar[0, 0] == pytest.approx(20.0 + 0.27, abs=0.1)  # the camera sits 0.27 m ahead
    assert math.isnan(inp.gt.score[0]) and inp.pred.score[0] == 0.5
    no_calib = build_inputs([FrameRecord("000000", [car], [], None, None)])
    assert no_calib.gt.boxes_lidar is None and no_calib.gt.num_points is None
    with pytest.raises(ValueError, match="unique"):
        build_inputs([rec, rec])
