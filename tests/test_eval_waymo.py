"""Waymo-style AP/APH: the engine against brute-force matching, the AP integration, levels, ranges, headings."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from detector.boxes import iou_3d
from workbench.analysis.matching import MATCH_IOU, EvalInputs, ObjectTable
from workbench.analysis.metric_matchers import max_weight_matching
from workbench.analysis.waymo_ap import (
    SCORE_CUTOFFS,
    evaluate_waymo,
    heading_accuracy,
    mean_average_precision,
    range_bucket,
)

SIZE = {"Car": (3.9, 1.6, 1.5), "Pedestrian": (0.8, 0.6, 1.7), "Cyclist": (1.8, 0.6, 1.7)}


def box(cls: str, x: float, y: float, heading: float = 0.0, z: float = 0.0) -> list[float]:
    return [x, y, z, *SIZE[cls], heading]


def make_inputs(frames: list[dict]) -> EvalInputs:
    """frames: dicts with gt = [(cls, box, npts)], pred = [(cls, box, score)]."""
    gf, gn, gb, gp, pf, pn, pb, ps = [], [], [], [], [], [], [], []
    for i, f in enumerate(frames):
        for cls, b, n in f.get("gt", []):
            gf.append(i), gn.append(cls), gb.append(b), gp.append(n)
        for cls, b, s in f.get("pred", []):
            pf.append(i), pn.append(cls), pb.append(b), ps.append(s)
    gt = ObjectTable.from_lidar(np.array(gf, np.int64), gn, np.array(gb).reshape(-1, 7), num_points=np.array(gp))
    pred = ObjectTable.from_lidar(np.array(pf, np.int64), pn, np.array(pb).reshape(-1, 7), scores=np.array(ps))
    return EvalInputs(tuple(str(i) for i in range(len(frames))), gt, pred)


# ------------------------------------------------------------------------------------------------ AP integration


def test_map_of_perfect_and_single_point_curves() -> None:
    ones = np.ones(101, np.float32)
    assert mean_average_precision(ones, ones) == pytest.approx(1.0)
    # One operating point (p=0.5, r=0.5) everywhere: area p * r (no extension to r = 1, no sentinel).
    assert mean_average_precision(ones * 0.5, ones * 0.5) == pytest.approx(0.25, abs=1e-6)
    # Recall 0 everywhere (precision forced to 1): AP 0.
    assert mean_average_precision(ones, np.zeros(101, np.float32)) == 0.0
    assert mean_average_precision(np.zeros(0), np.zeros(0)) == 0.0


def test_map_envelope_and_gap_filling() -> None:
    """Points (r, p) = (0.2, 1.0), (0.6, 0.5): envelope 1 on [0, 0.2], 0.5 on (0.2, 0.6], 0.05-steps in between."""
    p = np.array([1.0, 0.5], np.float32)
    r = np.array([0.2, 0.6], np.float32)
    got = mean_average_precision(p, r)
    # Direct evaluation of the construction: descending list (0.5,.6) (0.5,.55) ... (0.5,.25) (1,.2) (1,.15) ... (1,.05)
    # then (1, 0) with p overridden by the previous entry (1).
    pts = [(0.5, 0.6 - 0.05 * k) for k in range(8)] + [(1.0, 0.2)] + [(1.0, 0.2 - 0.05 * k) for k in range(1, 4)]
    pts.append((1.0, 0.0))
    want = sum(0.5 * (pts[i - 1][1] - pts[i][1]) * (pts[i - 1][0] + pts[i][0]) for i in range(1, len(pts)))
    assert got == pytest.approx(want, abs=1e-6)
    assert want == pytest.approx(0.35 * 0.5 + 0.05 * 0.75 + 0.2 * 1.0)  # = 0.4125


def test_heading_accuracy_wraps() -> None:
    assert heading_accuracy(np.array([0.0]), np.array([0.0]))[0] == 1.0
    assert heading_accuracy(np.array([math.pi]), np.array([0.0]))[0] == pytest.approx(0.0, abs=1e-12)
    assert heading_accuracy(np.array([3.0]), np.array([-3.0]))[0] == pytest.approx(1 - (2 * math.pi - 6) / math.pi)
    assert heading_accuracy(np.array([0.5 + 4 * math.pi]), np.array([0.0]))[0] == pytest.approx(1 - 0.5 / math.pi)


def test_range_buckets_boundaries() -> None:
    c = np.array([[29.999, 0, 0], [30.0, 0, 0], [49.999, 0, 0], [50.0, 0, 0], [0, 0, 0], [29.99, 0, 1.0]])
    _, b3 = range_bucket(c, "3d")
    _, b2 = range_bucket(c, "bev")
    assert b3.tolist() == [0, 1, 1, 2, 0, 1] and b2.tolist() == [0, 1, 1, 2, 0, 0]


# ------------------------------------------------------------------------------------------------ known answers


def perfect(n: int, cls: str = "Car", heading_offset: float = 0.0, npts: int = 100) -> list[dict]:
    frames = []
    for start in range(0, n, 5):
        k = min(5, n - start)
        gts = [(cls, box(cls, 8.0 + 12 * j, 3.0 * j, 0.4), npts) for j in range(k)]
        preds = [(cls, box(cls, 8.0 + 12 * j, 3.0 * j, 0.4 + heading_offset), 0.8) for j in range(k)]
        frames.append({"gt": gts, "pred": preds})
    return frames


def test_perfect_predictions_score_one_at_any_count() -> None:
    for n in (1, 7, 60):
        res = evaluate_waymo(make_inputs(perfect(n)))
        for level in ("LEVEL_1", "LEVEL_2"):
            c = res.get("Car", level)
            assert c.ap == pytest.approx(1.0) and c.aph == pytest.approx(1.0) and c.num_gt == n


def test_heading_flipped_by_pi_keeps_ap_and_zeroes_aph() -> None:
    frames = perfect(20)
    flipped = perfect(20, heading_offset=math.pi)
    mixed = [
        {"gt": f["gt"] + g["gt"], "pred": f["pred"] + g["pred"]}
        for f, g in zip(
            perfect(10),
            [
                {
                    "gt": [(c, [b[0], b[1] + 40, *b[2:]], n) for c, b, n in f["gt"]],
                    "pred": [(c, [b[0], b[1] + 40, *b[2:6], b[6] + math.pi], s) for c, b, s in f["pred"]],
                }
                for f in perfect(10)
            ],
            strict=True,
        )
    ]
    a, b, m = (evaluate_waymo(make_inputs(x)).get("Car", "LEVEL_2") for x in (frames, flipped, mixed))
    assert a.ap == pytest.approx(1.0) and b.ap == pytest.approx(1.0) and m.ap == pytest.approx(1.0)
    assert b.aph == pytest.approx(0.0, abs=1e-6)
    # half the TPs flipped: heading-weighted precision 0.5 at every cutoff below the scores
    assert m.aph == pytest.approx(0.5, abs=1e-6)
    assert m.sum_heading[0] == pytest.approx(10.0, abs=1e-6)


def test_all_wrong_class_and_empty() -> None:
    frames = [{"gt": f["gt"], "pred": [("Cyclist", b, s) for _, b, s in f["pred"]]} for f in perfect(10)]
    res = evaluate_waymo(make_inputs(frames))
    assert res.get("Car", "LEVEL_1").ap == 0.0 and res.get("Cyclist", "LEVEL_1").ap == 0.0
    assert res.get("Cyclist", "LEVEL_1").num_gt == 0 and res.get("Cyclist", "LEVEL_1").fp[0] == 10
    res = evaluate_waymo(make_inputs([{}, {}]))
    assert all(c.ap == 0.0 and c.num_gt == 0 for c in res.curves)


def test_duplicates_and_score_cutoffs() -> None:
    """A duplicate at a lower score is an FP only at the cutoffs it passes: precision 1/2 below 0.3, 1 above."""
    frames = [{"gt": f["gt"], "pred": f["pred"] + [(c, b, 0.3) for c, b, _ in f["pred"]]} for f in perfect(10)]
    c = evaluate_waymo(make_inputs(frames)).get("Car", "LEVEL_2")
    i03 = int(np.flatnonzero(SCORE_CUTOFFS >= np.float32(0.3))[0])
    assert c.tp[: i03 + 1].tolist() == [10] * (i03 + 1) and c.fp[: i03 + 1].tolist() == [10] * (i03 + 1)
    assert c.fp[i03 + 1] == 0 and c.tp[80] == 10 and c.fp[80] == 0  # score 0.8 >= cutoff 0.80 (float32, inclusive)
    assert c.tp[81] == 0 and c.fp[81] == 0  # 0.81 drops all
    assert c.ap == pytest.approx(1.0)  # the envelope keeps precision 1 at recall 1


def test_levels_from_point_counts() -> None:
    """0 points: dropped; <= 5: LEVEL_2; L1 counts TPs on L2 ground truth but not their FNs."""
    gts = [("Car", box("Car", 10 + 10 * k, 0), n) for k, n in enumerate([0, 3, 5, 6, 100])]
    preds = [("Car", box("Car", 20, 0), 0.9), ("Car", box("Car", 40, 0), 0.9)]  # hit the 3-point and 6-point gts
    res = evaluate_waymo(make_inputs([{"gt": gts, "pred": preds}]))
    l1, l2 = res.get("Car", "LEVEL_1"), res.get("Car", "LEVEL_2")
    assert l1.num_gt == 2 and l2.num_gt == 4
    assert l1.tp[0] == 2 and l1.fn[0] == 1 and l2.fn[0] == 2 and l1.fp[0] == 0
    assert l1.recall[0] == pytest.approx(2 / 3) and l2.recall[0] == pytest.approx(0.5)
    assert res.gt_num_points.tolist() == [3, 5, 6, 100]
    assert res.gt_matched.tolist() == [True, False, True, False]


def test_range_shards_split_at_30_and_50_with_predictions_by_own_position() -> None:
    on30 = ("Pedestrian", box("Pedestrian", 30.0, 0.0), 50)
    on50 = ("Pedestrian", box("Pedestrian", 0.0, 50.0), 50)
    near = ("Pedestrian", box("Pedestrian", 0.0, -29.97), 50)
    frames = [
        {
            "gt": [on30, on50, near],
            "pred": [(c, b, 0.9) for c, b, _ in (on30, on50)] + [("Pedestrian", box("Pedestrian", 0.0, -30.03), 0.9)],
        }
    ]
    res = evaluate_waymo(make_inputs(frames))
    # exactly 30 m belongs to [30, 50), exactly 50 m to [50, inf)
    assert res.get("Pedestrian", "LEVEL_1", "30-50").tp[0] == 1 and res.get("Pedestrian", "LEVEL_1", "50+").tp[0] == 1
    # the gt at 29.97 m and its prediction at 30.03 m (IoU 0.82) match in "all" but not across the range shards
    assert res.get("Pedestrian", "LEVEL_1", "all").tp[0] == 3
    r0 = res.get("Pedestrian", "LEVEL_1", "0-30")
    r1 = res.get("Pedestrian", "LEVEL_1", "30-50")
    assert r0.num_gt == 1 and r0.tp[0] == 0 and r0.fn[0] == 1 and r0.ap == 0.0
    assert r1.num_gt == 1 and r1.fp[0] == 1 and r1.tp[0] == 1


def test_low_scored_predictions_below_every_cutoff_change_nothing() -> None:
    """Scores below 0.01 only pass the 0.00 cutoff; at recall 1 with precision 1 elsewhere, AP stays 1."""
    base = evaluate_waymo(make_inputs(perfect(30))).get("Car", "LEVEL_2")
    frames = [{"gt": f["gt"], "pred": f["pred"] + [("Car", box("Car", 60, -20), 0.005)]} for f in perfect(30)]
    c = evaluate_waymo(make_inputs(frames)).get("Car", "LEVEL_2")
    assert c.fp[0] == 6 and c.fp[1] == 0
    assert c.ap == pytest.approx(base.ap) and c.aph == pytest.approx(base.aph)


# ------------------------------------------------------------------------------------------------ brute force


def brute_matching(w: np.ndarray) -> float:
    """Largest total weight of a matching (rows x cols), by recursion."""
    if w.shape[0] == 0 or w.shape[1] == 0:
        return 0.0
    best = brute_matching(w[1:])
    for j in range(w.shape[1]):
        if w[0, j] > 0:
            best = max(best, w[0, j] + brute_matching(np.delete(w[1:], j, axis=1)))
    return best


@settings(max_examples=60, deadline=None)
@given(st.lists(st.lists(st.integers(0, 9), min_size=1, max_size=5), min_size=1, max_size=5))
def test_hungarian_is_optimal(rows: list[list[int]]) -> None:
    width = max(len(r) for r in rows)
    w = np.array([r + [0] * (width - len(r)) for r in rows], np.float64)
    m = max_weight_matching(w)
    assert len({i for i, _ in m}) == len(m) == len({j for _, j in m})
    assert all(w[i, j] > 0 for i, j in m)
    assert sum(w[i, j] for i, j in m) == pytest.approx(brute_matching(w))


def ref_counts(
    frames: list[dict], cls: str, shard: int | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """tp, fp, fn_L1, fn_L2 per cutoff: per frame, per cutoff, the best matching by brute force."""
    thr = np.float32(MATCH_IOU[cls])
    n = len(SCORE_CUTOFFS)
    tp, fp, fn1, fn2 = (np.zeros(n, np.int64) for _ in range(4))

    def bucket(b: list[float]) -> int:
        d = math.sqrt(b[0] ** 2 + b[1] ** 2 + b[2] ** 2)
        return 0 if d < 30 else 1 if d < 50 else 2

    for f in frames:
        g = [
            (b, npts)
            for c, b, npts in f.get("gt", [])
            if c == cls and npts > 0 and (shard is None or bucket(b) == shard)
        ]
        p = [(b, s) for c, b, s in f.get("pred", []) if c == cls and (shard is None or bucket(b) == shard)]
        if g and p:
            iou = iou_3d(
                torch.tensor([b for b, _ in p], dtype=torch.float64),
                torch.tensor([b for b, _ in g], dtype=torch.float64),
            ).numpy()
        else:
            iou = np.zeros((len(p), len(g)))
        w = np.where(iou.astype(np.float32) >= thr, np.round(iou * 1e6), 0.0)
        for k, cut in enumerate(SCORE_CUTOFFS):
            keep = [i for i, (_, s) in enumerate(p) if np.float32(s) >= cut]
            wk = w[keep]
            # matched count of the optimal matching, and which gts: enumerate matchings of the optimum
            m = max_weight_matching(wk)
            assert sum(wk[i, j] for i, j in m) == pytest.approx(brute_matching(wk))
            matched_g = {j for _, j in m}
            tp[k] += len(m)
            fp[k] += len(keep) - len(m)
            fn2[k] += len(g) - len(m)
            fn1[k] += sum(1 for j, (_, npts) in enumerate(g) if npts > 5 and j not in matched_g)
    return tp, fp, fn1, fn2


def crowded_frames(seed: int) -> list[dict]:
    rng = np.random.default_rng(seed)
    frames = []
    for _ in range(4):
        gts, preds = [], []
        for _ in range(int(rng.integers(0, 7))):
            cls = str(rng.choice(["Car", "Pedestrian", "Cyclist"]))
            h = float(rng.uniform(-3, 3))
            x, y = rng.uniform(-60, 60), rng.uniform(-60, 60)
            if gts and rng.random() < 0.6:  # overlapping an earlier object so that predictions overlap two of them
                ref = gts[int(rng.integers(0, len(gts)))][1]
                h = ref[6] + float(rng.normal(0, 0.05))
                step = float(rng.normal(0, 0.12)) * ref[3]
                x, y = ref[0] + step * math.cos(h), ref[1] + step * math.sin(h)
            gts.append((cls, box(cls, x, y, h, z=float(rng.normal(0, 0.1))), int(rng.choice([0, 2, 5, 6, 50]))))
            for _ in range(int(rng.integers(0, 3))):
                j = rng.normal(0, [0.12, 0.12, 0.03, 0.05])
                pc = cls if rng.random() < 0.85 else str(rng.choice(["Car", "Pedestrian", "Cyclist"]))
                preds.append((pc, box(cls, x + j[0], y + j[1], h + j[3], z=float(j[2])), float(rng.random())))
        frames.append({"gt": gts, "pred": preds})
    return frames


@pytest.mark.parametrize("seed", range(6))
def test_engine_counts_match_brute_force(seed: int) -> None:
    frames = crowded_frames(seed)
    res = evaluate_waymo(make_inputs(frames))
    for cls in ("Car", "Pedestrian", "Cyclist"):
        for shard, name in ((None, "all"), (0, "0-30"), (1, "30-50"), (2, "50+")):
            tp, fp, fn1, fn2 = ref_counts(frames, cls, shard)
            l1, l2 = res.get(cls, "LEVEL_1", name), res.get(cls, "LEVEL_2", name)
            assert l1.tp.tolist() == tp.tolist() and l1.fp.tolist() == fp.tolist()
            assert l1.fn.tolist() == fn1.tolist() and l2.fn.tolist() == fn2.tolist()


def test_multi_gt_components_are_exercised() -> None:
    """Two pedestrians 0.3 m apart and one prediction between them plus one on the second: the assignment must give
    the middle prediction to the first and keep both TPs (a greedy best-IoU matcher would lose one)."""
    g1, g2 = box("Pedestrian", 10.0, 0.0), box("Pedestrian", 10.3, 0.0)
    mid = box("Pedestrian", 10.1, 0.0)  # IoU with g1 (0.7/0.9 = 0.78) and g2 (0.6/1.0 = 0.6)
    on2 = box("Pedestrian", 10.38, 0.0)  # IoU with g2 0.82, with g1 0.52
    frames = [
        {
            "gt": [("Pedestrian", g1, 50), ("Pedestrian", g2, 50)],
            "pred": [("Pedestrian", mid, 0.9), ("Pedestrian", on2, 0.5)],
        }
    ]
    c = evaluate_waymo(make_inputs(frames)).get("Pedestrian", "LEVEL_1")
    i05 = int(np.flatnonzero(SCORE_CUTOFFS > np.float32(0.5))[0])
    assert c.tp[0] == 2 and c.fp[0] == 0 and c.tp[i05] == 1 and c.fp[i05] == 0


def test_frame_order_invariance() -> None:
    frames = crowded_frames(21) + crowded_frames(22)
    a = evaluate_waymo(make_inputs(frames))
    b = evaluate_waymo(make_inputs(frames[::-1]))
    for ca, cb in zip(a.curves, b.curves, strict=True):
        assert ca.ap == pytest.approx(cb.ap, abs=1e-7) and ca.aph == pytest.approx(cb.aph, abs=1e-7)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), score=st.floats(0, 1, width=32))
def test_adding_a_true_positive_never_lowers_ap(seed: int, score: float) -> None:
    """An unmatched ground truth (on a 10 m grid: nothing else overlaps it) gets a perfect prediction of any score."""
    rng = np.random.default_rng(seed)
    frames = []
    for _ in range(3):
        gts, preds = [], []
        for k in range(int(rng.integers(1, 9))):
            cls = str(rng.choice(["Car", "Pedestrian", "Cyclist"]))
            b = box(cls, 5.0 + 10 * (k % 4), -15.0 + 10 * (k // 4), float(rng.uniform(-3, 3)))
            gts.append((cls, b, int(rng.choice([3, 50]))))
            if rng.random() < 0.6:
                j = rng.normal(0, 0.1, 3)
                preds.append((cls, [b[0] + j[0], b[1] + j[1], *b[2:6], b[6] + j[2]], float(rng.random())))
        preds += [("Car", box("Car", rng.uniform(0, 40), rng.uniform(-20, 20)), float(rng.random()))]
        frames.append({"gt": gts, "pred": preds})
    before = evaluate_waymo(make_inputs(frames))
    for fi, f in enumerate(frames):
        for cls, b, _ in f["gt"]:
            hit = [p for p in f["pred"] if p[0] == cls and np.hypot(p[1][0] - b[0], p[1][1] - b[1]) < 5]
            if hit:
                continue
            new = [dict(x) for x in frames]
            new[fi] = {"gt": f["gt"], "pred": [*f["pred"], (cls, b, score)]}
            after = evaluate_waymo(make_inputs(new))
            for a, c in zip(after.curves, before.curves, strict=True):
                assert a.ap >= c.ap - 1e-6, (a.category, a.level, a.range)
            return


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_predictions_below_every_cutoff_change_nothing(seed: int) -> None:
    """Predictions scoring below the lowest cutoff (0.0), even on top of ground truth, leave every count unchanged."""
    frames = crowded_frames(seed)
    before = evaluate_waymo(make_inputs(frames))
    extra = [{"gt": f["gt"], "pred": f["pred"] + [(c, b, -0.5) for c, b, _ in f["gt"]]} for f in frames]
    after = evaluate_waymo(make_inputs(extra))
    for a, b in zip(after.curves, before.curves, strict=True):
        assert a.tp.tolist() == b.tp.tolist() and a.fp.tolist() == b.fp.tolist() and a.ap == b.ap and a.aph == b.aph
