"""KITTI AP: the vectorised engine against a straightforward loop implementation, and hand-built known answers.

The reference below is written directly from `../shared/reference/EVALUATION.md` §1 (per frame, per ground truth,
per detection, per threshold: the loops of the official ``compute_statistics_jit``), with a dense IoU matrix from
:mod:`detector.boxes`; the engine in :mod:`workbench.analysis.kitti_ap` must give the same precision arrays.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import example, given, settings
from hypothesis import strategies as st

from detector.boxes import iou_3d, iou_bev
from detector.data.io import KittiObject
from workbench.analysis.kitti_ap import (
    DIFFICULTIES,
    KITTI_CLASSES,
    MIN_OVERLAPS,
    clean_data,
    evaluate_kitti,
    get_thresholds,
)
from workbench.analysis.matching import EvalInputs, ObjectTable, kitti_camera_boxes

# ------------------------------------------------------------------------------------------------ reference

MIN_H, MAX_OCC, MAX_TRUNC = (40, 25, 25), (0, 1, 2), (0.15, 0.3, 0.5)


def ref_thresholds(scores: list[float], num_gt: int) -> list[float]:
    scores = sorted(scores, reverse=True)
    current, out = 0.0, []
    for i, s in enumerate(scores):
        lo = (i + 1) / num_gt
        hi = (i + 2) / num_gt if i < len(scores) - 1 else lo
        if (hi - current) < (current - lo) and i < len(scores) - 1:
            continue
        out.append(s)
        current += 1 / 40.0
    return out


def ref_clean(gts: list[KittiObject], dts: list[KittiObject], cls: str, d: int) -> tuple[list, list, int, list]:
    cls = cls.lower()
    ig, idt, dc, n_valid = [], [], [], 0
    for g in gts:
        name = g.type.lower()
        if name == cls:
            vc = 1
        elif (cls == "car" and name == "van") or (cls == "pedestrian" and name == "person_sitting"):
            vc = 0
        else:
            vc = -1
        height = g.bbox[3] - g.bbox[1]
        bad = g.occluded > MAX_OCC[d] or g.truncated > MAX_TRUNC[d] or height <= MIN_H[d]
        if vc == 1 and not bad:
            ig.append(0)
            n_valid += 1
        elif vc == 0 or (bad and vc == 1):
            ig.append(1)
        else:
            ig.append(-1)
        if g.type == "DontCare":
            dc.append(g.bbox)
    for t in dts:
        if abs(t.bbox[3] - t.bbox[1]) < MIN_H[d]:
            idt.append(1)
        elif t.type.lower() == cls:
            idt.append(0)
        else:
            idt.append(-1)
    return ig, idt, n_valid, dc


def box2d_overlap(a: tuple, b: tuple, own_area: bool = False) -> float:
    iw = min(a[2], b[2]) - max(a[0], b[0])
    ih = min(a[3], b[3]) - max(a[1], b[1])
    if iw <= 0 or ih <= 0:
        return 0.0
    area_a = (a[2] - a[0]) * (a[3] - a[1])
    if own_area:
        return iw * ih / area_a
    return iw * ih / (area_a + (b[2] - b[0]) * (b[3] - b[1]) - iw * ih)


def ref_overlaps(dts: list[KittiObject], gts: list[KittiObject], metric: str) -> np.ndarray:
    out = np.zeros((len(dts), len(gts)))
    if not dts or not gts:
        return out
    if metric == "bbox":
        for i, t in enumerate(dts):
            for j, g in enumerate(gts):
                out[i, j] = box2d_overlap(t.bbox, g.bbox)
        return out

    def cam(objs: list[KittiObject]) -> torch.Tensor:
        b = kitti_camera_boxes([o.location for o in objs], [o.dimensions for o in objs], [o.rotation_y for o in objs])
        return torch.from_numpy(b)

    fn = iou_bev if metric == "bev" else iou_3d
    gt_ok = [g.dimensions[0] > 0 for g in gts]
    ov = fn(cam(dts), cam(gts)).numpy()
    return ov * np.array(gt_ok)[None, :]


def ref_statistics(ov, gts, dts, ig, idt, dc, metric, min_ov, thresh, compute_fp):
    n_dt = len(dts)
    assigned = [False] * n_dt
    below = [compute_fp and dts[j].score < thresh for j in range(n_dt)]
    tp = fp = fn = 0
    sim = 0.0
    tp_scores = []
    for i in range(len(gts)):
        if ig[i] == -1:
            continue
        best, best_score, best_ov, took_ignored = -1, None, 0.0, False
        for j in range(n_dt):
            if idt[j] == -1 or assigned[j] or below[j] or not ov[j, i] > min_ov:
                continue
            if not compute_fp:
                if best_score is None or dts[j].score > best_score:
                    best, best_score = j, dts[j].score
            elif idt[j] == 0 and (ov[j, i] > best_ov or took_ignored):
                best, best_ov, took_ignored = j, ov[j, i], False
            elif idt[j] == 1 and best == -1:
                best, took_ignored = j, True
        if best == -1:
            if ig[i] == 0:
                fn += 1
        elif ig[i] == 1 or idt[best] == 1:
            assigned[best] = True
        else:
            tp += 1
            tp_scores.append(dts[best].score)
            sim += (1 + math.cos(gts[i].alpha - dts[best].alpha)) / 2
            assigned[best] = True
    if compute_fp:
        for j in range(n_dt):
            if not (assigned[j] or idt[j] != 0 or below[j]):
                fp += 1
        if metric == "bbox":
            for box in dc:
                for j in range(n_dt):
                    if assigned[j] or idt[j] != 0 or below[j]:
                        continue
                    if box2d_overlap(dts[j].bbox, box, own_area=True) > min_ov:
                        assigned[j] = True
                        fp -= 1
    return tp, fp, fn, sim, tp_scores


def ref_eval(frames, cls: str, d: int, metric: str, min_ov: float, overlaps=None) -> tuple[np.ndarray, np.ndarray]:
    """(precision (41,), aos (41,)) of one cell, the straightforward way."""
    cleaned = [ref_clean(g, t, cls, d) for g, t in frames]
    if overlaps is None:
        overlaps = [ref_overlaps(t, g, metric) for g, t in frames]
    n_valid = sum(c[2] for c in cleaned)
    scores = []
    for (g, t), ov, (ig, idt, _, dc) in zip(frames, overlaps, cleaned, strict=True):
        scores += ref_statistics(ov, g, t, ig, idt, dc, metric, min_ov, 0.0, False)[4]
    thresholds = ref_thresholds(scores, n_valid)
    prec, aos = np.zeros(41), np.zeros(41)
    for k, thr in enumerate(thresholds):
        tp = fp = fn = 0
        sim = 0.0
        for (g, t), ov, (ig, idt, _, dc) in zip(frames, overlaps, cleaned, strict=True):
            a, b, c, s, _ = ref_statistics(ov, g, t, ig, idt, dc, metric, min_ov, thr, True)
            tp, fp, fn, sim = tp + a, fp + b, fn + c, sim + s
        prec[k] = tp / (tp + fp)
        aos[k] = sim / (tp + fp)
    for k in range(len(thresholds)):
        prec[k] = prec[k:].max()
        aos[k] = aos[k:].max()
    return prec, aos


# ------------------------------------------------------------------------------------------------ helpers

CLASSES = ("Car", "Van", "Pedestrian", "Person_sitting", "Cyclist", "Truck")
SIZES = {
    "Car": (1.5, 1.6, 3.9),
    "Van": (2.1, 1.9, 5.0),
    "Truck": (3.0, 2.5, 10.0),
    "Pedestrian": (1.75, 0.6, 0.8),
    "Person_sitting": (1.2, 0.6, 0.9),
    "Cyclist": (1.7, 0.6, 1.8),
}


def obj(
    cls: str,
    x: float,
    z: float,
    ry: float = 0.0,
    *,
    score: float | None = None,
    top: float = 150.0,
    height_px: float = 50.0,
    left: float | None = None,
    occluded: int = 0,
    truncated: float = 0.0,
    dims: tuple[float, float, float] | None = None,
    alpha: float | None = None,
) -> KittiObject:
    """A label line; the 2D box is placed by hand (left defaults to a function of x so that boxes differ)."""
    h, w, length = dims or SIZES.get(cls, SIZES["Car"])
    left = 600.0 + 20.0 * x if left is None else left
    return KittiObject(
        type=cls,
        truncated=truncated,
        occluded=occluded,
        alpha=ry if alpha is None else alpha,
        bbox=(left, top, left + 40.0, top + height_px),
        dimensions=(h, w, length),
        location=(x, 1.7, z),
        rotation_y=ry,
        score=score,
    )


def dontcare(bbox: tuple[float, float, float, float]) -> KittiObject:
    return KittiObject("DontCare", -1, -1, -10, bbox, (-1, -1, -1), (-1000, -1000, -1000), -10)


def inputs_of(frames: list[tuple[list[KittiObject], list[KittiObject]]]) -> EvalInputs:
    return EvalInputs(
        tuple(f"{i:06d}" for i in range(len(frames))),
        ObjectTable.from_objects([g for g, _ in frames]),
        ObjectTable.from_objects([t for _, t in frames]),
    )


def random_frames(seed: int, n_frames: int = 6) -> list[tuple[list[KittiObject], list[KittiObject]]]:
    """Crowded frames: all classes, every difficulty, duplicates, tied and rounded scores, short boxes, DontCare."""
    rng = np.random.default_rng(seed)
    frames = []
    for _ in range(n_frames):
        gts, dts = [], []
        for _ in range(int(rng.integers(0, 9))):
            cls = str(rng.choice(CLASSES, p=[0.35, 0.1, 0.2, 0.05, 0.2, 0.1]))
            x, z, ry = rng.uniform(-6, 6), rng.uniform(5, 25), rng.uniform(-math.pi, math.pi)
            top, left = float(rng.uniform(100, 200)), float(rng.uniform(0, 1000))
            if gts and rng.random() < 0.6:  # crowd: next to an earlier object, in 3D and in the image
                near = gts[int(rng.integers(0, len(gts)))]
                x, z = near.location[0] + rng.normal(0, 0.6), near.location[2] + rng.normal(0, 0.6)
                top, left = near.bbox[1] + rng.normal(0, 4), near.bbox[0] + rng.normal(0, 8)
            g = obj(
                cls,
                x,
                z,
                ry,
                top=top,
                height_px=float(rng.choice([20, 25, 30, 40, 41, 60])),
                left=left,
                occluded=int(rng.integers(0, 4)),
                truncated=float(rng.choice([0.0, 0.1, 0.2, 0.4, 0.6])),
            )
            gts.append(g)
            for _ in range(int(rng.integers(0, 3))):  # detections near this object (possibly wrong class)
                jitter = rng.normal(0, [0.3, 0.3, 0.15])
                if g.is_dontcare:
                    break
                dcls = cls if rng.random() < 0.8 else str(rng.choice(CLASSES))
                dh = g.bbox[3] - g.bbox[1] + rng.normal(0, 6)
                dts.append(
                    obj(
                        dcls,
                        x + jitter[0],
                        z + jitter[1],
                        ry + jitter[2],
                        score=float(np.round(rng.uniform(0, 1), 1)),
                        top=g.bbox[1] + rng.normal(0, 3),
                        height_px=float(dh),
                        left=g.bbox[0] + rng.normal(0, 4),
                        dims=SIZES[cls],
                        alpha=float(rng.uniform(-3, 3)),
                    )
                )
        for _ in range(int(rng.integers(0, 4))):  # background false positives
            cls = str(rng.choice(CLASSES[:5]))
            dts.append(
                obj(
                    cls,
                    rng.uniform(-6, 6),
                    rng.uniform(5, 25),
                    score=float(rng.uniform(0, 1)),
                    left=float(rng.uniform(0, 1000)),
                    height_px=float(rng.uniform(15, 80)),
                )
            )
        if rng.random() < 0.5:
            le, tp = rng.uniform(0, 1000), rng.uniform(100, 200)
            gts.append(dontcare((le, tp, le + 80, tp + 60)))
        order = rng.permutation(len(dts))
        frames.append((gts, [dts[i] for i in order]))
    return frames


# ------------------------------------------------------------------------------------------------ engine vs reference


@pytest.mark.parametrize("seed", range(5))
def test_engine_matches_reference_loops(seed: int) -> None:
    frames = random_frames(seed)
    overlaps = {m: [ref_overlaps(t, g, m) for g, t in frames] for m in ("bbox", "bev", "3d")}
    res = evaluate_kitti(
        inputs_of(frames), metrics=("bbox", "bev", "3d"), compute_aos=True, categories=("Car", "Pedestrian", "Cyclist")
    )
    checked = 0
    for curve in res.curves:
        d = DIFFICULTIES.index(curve.difficulty)
        prec, aos = ref_eval(frames, curve.category, d, curve.metric, curve.min_overlap, overlaps[curve.metric])
        np.testing.assert_allclose(curve.precision, prec, atol=1e-12, err_msg=str(curve))
        if curve.metric == "bbox":
            assert curve.aos is not None
            np.testing.assert_allclose(curve.aos, aos, atol=1e-12)
        checked += curve.num_gt > 0
    assert checked > 10  # the random frames do exercise non-empty cells


@settings(max_examples=40, deadline=None)
@given(
    scores=st.lists(st.floats(0, 1, allow_nan=False).map(lambda s: round(s, 2)), min_size=0, max_size=60),
    extra=st.integers(0, 50),
)
def test_get_thresholds_matches_loop(scores: list[float], extra: int) -> None:
    n = len(scores) + extra
    if n == 0:
        return
    assert get_thresholds(np.array(scores), n).tolist() == ref_thresholds(scores, n)


# ------------------------------------------------------------------------------------------------ known answers


def perfect_frames(n_gt: int, cls: str = "Car", per_frame: int = 5) -> list:
    frames = []
    for start in range(0, n_gt, per_frame):
        gts = [obj(cls, -8.0 + 4 * (k % 5), 10.0 + 8 * k, 0.3) for k in range(min(per_frame, n_gt - start))]
        dts = [KittiObject(**{**g.__dict__, "score": 0.9}) for g in gts]
        frames.append((gts, dts))
    return frames


@pytest.mark.parametrize(
    ("n", "r40", "r11"),
    [
        (1, 0.0, 1 / 11),
        (2, 2.5, 1 / 11),
        (5, 10.0, 2 / 11),
        (10, 22.5, 3 / 11),
        (20, 47.5, 5 / 11),
        (40, 97.5, 10 / 11),
        (41, 100.0, 1.0),
        (57, 100.0, 1.0),
    ],
)
def test_perfect_predictions_small_subset_bias(n: int, r40: float, r11: float) -> None:
    """Ground truth as predictions: R40 = (n - 1)/40 below 41 gt, 100 from 41 (EVALUATION.md §1.5 table)."""
    res = evaluate_kitti(inputs_of(perfect_frames(n)), categories=("Car",))
    for metric in ("bev", "3d"):
        for diff in DIFFICULTIES:
            c = res.get(metric, "Car", diff)
            assert c.num_gt == n
            assert c.ap_r40 == pytest.approx(r40, abs=1e-9)
            assert c.ap_r11 == pytest.approx(100 * r11, abs=1e-9)


def test_identical_boxes_have_iou_one_in_every_metric() -> None:
    """The official float32 kernel can give IoU(b, b) << 1 (§1.7); ours must give AP 100 for gt used as predictions."""
    frames = perfect_frames(45, "Pedestrian", per_frame=9)
    res = evaluate_kitti(inputs_of(frames), categories=("Pedestrian",), metrics=("bbox", "bev", "3d"))
    assert all(c.ap_r40 == pytest.approx(100.0) for c in res.curves)


def test_all_wrong_class_gives_zero() -> None:
    frames = [(gts, [KittiObject(**{**t.__dict__, "type": "Cyclist"}) for t in dts]) for gts, dts in perfect_frames(50)]
    res = evaluate_kitti(inputs_of(frames))
    for c in res.curves:
        assert c.ap_r40 == 0.0 and c.ap_r11 == 0.0
    assert res.get("3d", "Car", "Moderate").num_gt == 50
    assert res.get("3d", "Cyclist", "Moderate").num_gt == 0


def test_duplicates_halve_precision_and_ties_keep_first() -> None:
    """Each gt detected twice with the same score: one TP and one FP per gt at every threshold -> precision 1/2."""
    frames = [(g, d + [KittiObject(**{**t.__dict__, "score": t.score}) for t in d]) for g, d in perfect_frames(50)]
    c = evaluate_kitti(inputs_of(frames), categories=("Car",)).get("3d", "Car", "Easy")
    assert len(c.thresholds) == 41 and set(c.tp.tolist()) == {50} and set(c.fp.tolist()) == {50}
    assert c.ap_r40 == pytest.approx(50.0)


@pytest.mark.parametrize("good_first", [True, False])
def test_overlap_ties_go_to_the_first_detection(good_first: bool) -> None:
    """Two identical detections per gt (same box and score), alpha right in one and flipped in the other.

    The PR pass takes the first listed (strict ``>`` on overlap), which AOS reveals: 2D AOS R40 = 50 or 0, while
    AP R40 = 50 either way."""
    frames = []
    for gts, dts in perfect_frames(45):
        pairs = []
        for t in dts:
            good = KittiObject(**{**t.__dict__, "alpha": t.alpha})
            bad = KittiObject(**{**t.__dict__, "alpha": t.alpha + math.pi})
            pairs += [good, bad] if good_first else [bad, good]
        frames.append((gts, pairs))
    c = evaluate_kitti(inputs_of(frames), categories=("Car",), metrics=("bbox",), compute_aos=True).get(
        "bbox", "Car", "Easy"
    )
    assert c.ap_r40 == pytest.approx(50.0)
    assert c.aos_r40 == pytest.approx(50.0 if good_first else 0.0, abs=1e-9)


def test_score_ties_collapse_thresholds() -> None:
    """All TP scores equal: the thresholds repeat the same score; AP depends only on the PR at that score."""
    frames = perfect_frames(50)
    frames[0] = (frames[0][0], frames[0][1] + [obj("Car", 30.0, 40.0, score=0.9)])  # one FP with the same score
    c = evaluate_kitti(inputs_of(frames), categories=("Car",)).get("bev", "Car", "Easy")
    assert len(set(c.thresholds.tolist())) == 1 and len(c.thresholds) == 41
    assert c.ap_r40 == pytest.approx(100 * 50 / 51)


def test_low_scored_predictions_below_every_threshold_leave_ap_unchanged() -> None:
    frames = perfect_frames(50)
    base = evaluate_kitti(inputs_of(frames)).get("3d", "Car", "Moderate").ap_r40
    # FPs scoring below every TP score change nothing: all thresholds are >= 0.9.
    frames2 = [(g, [*d, obj("Car", 20.0, 60.0, score=0.1)]) for g, d in frames]
    assert evaluate_kitti(inputs_of(frames2)).get("3d", "Car", "Moderate").ap_r40 == pytest.approx(base)


def test_empty_frames_and_no_predictions() -> None:
    frames = [([], [])] * 3 + perfect_frames(41) + [([], [])]
    res = evaluate_kitti(inputs_of(frames), categories=("Car",))
    assert res.get("3d", "Car", "Hard").ap_r40 == pytest.approx(100.0)
    empty = evaluate_kitti(inputs_of([(g, []) for g, _ in perfect_frames(41)]), categories=("Car",))
    assert all(c.ap_r40 == 0.0 and len(c.thresholds) == 0 for c in empty.curves)
    nothing = evaluate_kitti(inputs_of([([], [])]), categories=("Car",))
    assert all(c.ap_r40 == 0.0 and c.num_gt == 0 for c in nothing.curves)


# ------------------------------------------------------------------------------------------- difficulty and classes


def test_difficulty_filtering_is_cumulative() -> None:
    """Easy: height > 40, occ 0, trunc <= 0.15; Moderate: > 25, occ <= 1, <= 0.3; Hard: > 25, occ <= 2, <= 0.5."""
    g = [
        obj("Car", 0, 10, height_px=41, occluded=0, truncated=0.15),  # E M H
        obj("Car", 4, 10, height_px=40, occluded=0, truncated=0.0),  # M H (40 is not > 40)
        obj("Car", 8, 10, height_px=30, occluded=1, truncated=0.3),  # M H
        obj("Car", -4, 10, height_px=30, occluded=2, truncated=0.5),  # H
        obj("Car", -8, 10, height_px=25, occluded=0, truncated=0.0),  # none (25 is not > 25)
        obj("Car", 0, 30, height_px=60, occluded=3, truncated=0.0),  # none (occlusion 3 "unknown")
        obj("Car", 4, 30, height_px=60, occluded=0, truncated=0.51),  # none
    ]
    inp = inputs_of([(g, [])])
    expect = {0: [0, 1, 1, 1, 1, 1, 1], 1: [0, 0, 0, 1, 1, 1, 1], 2: [0, 0, 0, 0, 1, 1, 1]}
    for d, ig in expect.items():
        ignored_gt, _, n_valid, _ = clean_data(inp, "Car", d)
        assert ignored_gt.tolist() == ig and n_valid == ig.count(0)


def test_class_handling_van_person_sitting_and_other_classes() -> None:
    g = [
        obj("Car", 0, 10),
        obj("Van", 4, 10),
        obj("Truck", 8, 10),
        obj("Person_sitting", -4, 10),
        obj("Pedestrian", -8, 10),
        obj("Cyclist", 0, 20),
    ]
    t = [obj("car", 0, 10, score=0.5), obj("Pedestrian", 0, 20, score=0.5, height_px=20)]
    inp = inputs_of([(g, t)])
    ig, idt, n, _ = clean_data(inp, "Car", 1)
    assert ig.tolist() == [0, 1, -1, -1, -1, -1] and n == 1
    # 'car' is not a KITTI class (names are case-sensitive): ignored and reported; the short Pedestrian is ignored (1)
    assert idt.tolist() == [-1, 1]
    ig, idt, _, _ = clean_data(inp, "Pedestrian", 1)
    assert ig.tolist() == [-1, -1, -1, 1, 0, -1] and idt.tolist() == [-1, 1]


def test_van_detected_as_car_is_neither_tp_nor_fp() -> None:
    frames = perfect_frames(45)
    van = obj("Van", 25.0, 50.0)
    frames[0] = (frames[0][0] + [van], frames[0][1] + [KittiObject(**{**van.__dict__, "type": "Car", "score": 0.95})])
    c = evaluate_kitti(inputs_of(frames), categories=("Car",)).get("3d", "Car", "Moderate")
    assert c.num_gt == 45 and c.ap_r40 == pytest.approx(100.0) and c.fp.max() == 0


def test_short_detection_wins_threshold_pass_example() -> None:
    """EVALUATION.md §1.3: a 32 px Car detection (ignored at Easy) with 2D IoU 0.57 to an Easy Cyclist gt, both
    scores 1.0 and listed first, takes that gt in the threshold pass: 13 valid gt, bbox R40 30.0 -> 27.5."""
    gts = [obj("Cyclist", float(k), 10.0 + k, top=100.0, height_px=50.0, left=50.0 * k) for k in range(13)]
    perfect = [KittiObject(**{**g.__dict__, "score": 1.0}) for g in gts]
    base = evaluate_kitti(inputs_of([(gts, perfect)]), categories=("Cyclist",), metrics=("bbox",))
    assert base.get("bbox", "Cyclist", "Easy").ap_r40 == pytest.approx(30.0)
    # Same left/right, top 118 -> height 32: 2D IoU = 32/50 = 0.64 > 0.5 with gt 0 (any value in (0.5, 1) will do).
    short = KittiObject(**{**perfect[0].__dict__, "type": "Car", "bbox": (0.0, 118.0, 40.0, 150.0)})
    res = evaluate_kitti(inputs_of([(gts, [short, *perfect])]), categories=("Cyclist",), metrics=("bbox",))
    assert res.get("bbox", "Cyclist", "Easy").ap_r40 == pytest.approx(27.5)
    # Listed after the valid detection, the short one loses the tie and nothing changes.
    res = evaluate_kitti(inputs_of([(gts, [*perfect, short])]), categories=("Cyclist",), metrics=("bbox",))
    assert res.get("bbox", "Cyclist", "Easy").ap_r40 == pytest.approx(30.0)


def test_dontcare_removes_fp_only_in_2d_metric() -> None:
    frames = perfect_frames(45)
    region = (0.0, 0.0, 100.0, 100.0)
    fp_inside = obj("Car", 30.0, 60.0, score=0.95, left=10.0, top=10.0, height_px=50.0)  # 2D box inside the region
    frames[0] = (frames[0][0] + [dontcare(region)], frames[0][1] + [fp_inside])
    res = evaluate_kitti(inputs_of(frames), categories=("Car",), metrics=("bbox", "bev", "3d"))
    # the FP scores above every TP: at the first thresholds precision is 45/46 unless it is forgiven
    assert res.get("bbox", "Car", "Easy").fp.max() == 0
    assert res.get("3d", "Car", "Easy").fp.max() == 1 and res.get("bev", "Car", "Easy").fp.max() == 1


def test_loose_overlap_set() -> None:
    """Shifted by 1 m along its length (3.9 m): BEV and 3D IoU 2.9/4.9 = 0.59 -> FN at 0.7, TP at the loose 0.5."""
    frames = []
    for k in range(45):
        g = obj("Car", 0.0, 10.0 + 10 * k)
        t = KittiObject(**{**g.__dict__, "location": (g.location[0] + 1.0, *g.location[1:]), "score": 0.5})
        frames.append(([g], [t]))
    res = evaluate_kitti(inputs_of(frames), categories=("Car",))
    for metric in ("bev", "3d"):
        assert res.get(metric, "Car", "Easy", "strict").ap_r40 == 0.0
        assert res.get(metric, "Car", "Easy", "loose").ap_r40 == pytest.approx(100.0)
    assert MIN_OVERLAPS["loose"]["bev"]["Car"] == 0.5 and MIN_OVERLAPS["loose"]["3d"]["Cyclist"] == 0.25


@pytest.mark.parametrize(("bottom", "matched"), [(30.0, False), (31.0, True)])
def test_min_overlap_is_strict(bottom: float, matched: bool) -> None:
    """2D IoU exactly 0.5 (1200/2400 px^2) is not a match at the Pedestrian threshold 0.5; 31/60 is."""
    g = obj("Pedestrian", 0.0, 10.0, left=0.0, top=0.0, height_px=60.0)
    t = KittiObject(**{**g.__dict__, "bbox": (0.0, 0.0, 40.0, bottom), "score": 0.5})
    c = evaluate_kitti(inputs_of([([g], [t])]), categories=("Pedestrian",), metrics=("bbox",)).get(
        "bbox", "Pedestrian", "Hard"
    )
    assert c.tp.sum() == (1 if matched else 0)


def test_camera_frame_bev_iou_matches_shapely_polygons() -> None:
    """The x-z plane convention of kitti_camera_boxes: length along (cos ry, -sin ry) in (x, z)."""
    shapely = pytest.importorskip("shapely.geometry")
    rng = np.random.default_rng(3)
    for _ in range(20):
        objs = [obj("Car", rng.uniform(-1, 1), 10 + rng.uniform(-1, 1), rng.uniform(-3, 3)) for _ in range(2)]

        def poly(o: KittiObject):
            _, w, length = o.dimensions
            x, _, z = o.location
            ry = o.rotation_y
            u, v = np.array([math.cos(ry), -math.sin(ry)]), np.array([math.sin(ry), math.cos(ry)])
            c = np.array([x, z])
            return shapely.Polygon(
                [c + su * length / 2 * u + sv * w / 2 * v for su, sv in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
            )

        pa, pb = poly(objs[0]), poly(objs[1])
        want = pa.intersection(pb).area / pa.union(pb).area
        got = ref_overlaps([objs[0]], [objs[1]], "bev")[0, 0]
        assert got == pytest.approx(want, abs=1e-9)


def test_frame_order_does_not_change_ap() -> None:
    frames = random_frames(11, n_frames=10)
    a = evaluate_kitti(inputs_of(frames), metrics=("bev", "3d"))
    b = evaluate_kitti(inputs_of(frames[::-1]), metrics=("bev", "3d"))
    for ca, cb in zip(a.curves, b.curves, strict=True):
        assert ca.ap_r40 == pytest.approx(cb.ap_r40, abs=1e-12) and ca.ap_r11 == pytest.approx(cb.ap_r11, abs=1e-12)


def separated_frames(seed: int, n_frames: int = 5) -> list:
    """Cars on a 10 m grid (no two ground truths overlap), noisy detections, background FPs, random scores."""
    rng = np.random.default_rng(seed)
    frames = []
    for _ in range(n_frames):
        gts, dts = [], []
        for k in range(int(rng.integers(1, 10))):
            x, z = -20.0 + 10 * (k % 5), 10.0 + 10 * (k // 5)
            g = obj(
                "Car", x, z, rng.uniform(-3, 3), height_px=float(rng.choice([30, 50])), occluded=int(rng.integers(0, 2))
            )
            gts.append(g)
            if rng.random() < 0.7:
                j = rng.normal(0, 0.4, 3)
                dts.append(
                    KittiObject(
                        **{
                            **g.__dict__,
                            "location": (x + j[0], 1.7, z + j[1]),
                            "rotation_y": g.rotation_y + 0.2 * j[2],
                            "score": float(rng.random()),
                        }
                    )
                )
        for _ in range(int(rng.integers(0, 4))):
            dts.append(obj("Car", rng.uniform(-25, 25), rng.uniform(5, 40), score=float(rng.random())))
        frames.append((gts, dts))
    return frames


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), score=st.floats(0, 1))
def test_adding_a_true_positive_never_lowers_ap(seed: int, score: float) -> None:
    """A valid ground truth that no detection touches gets a perfect detection (any score): AP cannot drop."""
    frames = separated_frames(seed)
    cam = [
        kitti_camera_boxes([o.location for o in g + d], [o.dimensions for o in g + d], [o.rotation_y for o in g + d])
        for g, d in frames
    ]
    for fi, (gts, dts) in enumerate(frames):
        for gi, g in enumerate(gts):
            if g.bbox[3] - g.bbox[1] <= 40 or g.occluded:
                continue
            boxes = torch.from_numpy(cam[fi])
            touched = len(dts) and iou_bev(boxes[gi : gi + 1], boxes[len(gts) :]).max() > 0
            if touched:
                continue
            for metric in ("bev", "3d"):
                before = evaluate_kitti(inputs_of(frames), categories=("Car",), metrics=(metric,))
                new = [*frames[:fi], (gts, [*dts, KittiObject(**{**g.__dict__, "score": score})]), *frames[fi + 1 :]]
                after = evaluate_kitti(inputs_of(new), categories=("Car",), metrics=(metric,))
                for diff in DIFFICULTIES:
                    for s in ("strict", "loose"):
                        b, a = before.get(metric, "Car", diff, s), after.get(metric, "Car", diff, s)
                        assert a.ap_r40 >= b.ap_r40 - 1e-9 and a.ap_r11 >= b.ap_r11 - 1e-9
            return


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000), n_extra=st.integers(1, 6))
@example(seed=64, n_extra=1)  # an R11 precision of 0/0 (NaN), which once made this test fail at random
def test_predictions_below_every_threshold_change_nothing(seed: int, n_extra: int) -> None:
    """Detections scoring below every threshold of every cell, overlapping nothing (3D and image): same AP."""
    frames = random_frames(seed, n_frames=4)
    before = evaluate_kitti(inputs_of(frames), metrics=("bbox", "bev", "3d"))
    lows = [c.thresholds.min() for c in before.curves if len(c.thresholds)]
    low = (min(lows) if lows else 1.0) - 0.05
    rng = np.random.default_rng(seed)
    extra = [
        obj(str(rng.choice(CLASSES)), 60.0 + 10 * k, 80.0, score=low, left=2000.0 + 60 * k, top=500.0)
        for k in range(n_extra)
    ]
    frames[0] = (frames[0][0], [*frames[0][1], *extra])
    after = evaluate_kitti(inputs_of(frames), metrics=("bbox", "bev", "3d"))
    for a, b in zip(after.curves, before.curves, strict=True):
        # NaN == NaN here: a precision of 0/0 (every detection above a threshold on an ignored gt, e.g. seed 64) is NaN
        # in the official code as in ours, and stays NaN
        assert np.array_equal([a.ap_r40, a.ap_r11], [b.ap_r40, b.ap_r11], equal_nan=True)
        assert a.thresholds.tolist() == b.thresholds.tolist()


# ------------------------------------------------------------------------------------------------ the official code


def _official_eval_module(monkeypatch: pytest.MonkeyPatch):
    """The official Python KITTI evaluation (``kitti_utils/eval.py`` of mmdet3d, the OpenPCDet algorithm), loaded from
    ``$KITTI_OFFICIAL_EVAL`` (a path to that ``eval.py``) or an installed ``mmdet3d``, with numba stubbed out and the
    CUDA-only ``rotate_iou_gpu_eval`` replaced by our exact BEV IoU (so its identical-box defect does not apply)."""
    import importlib.util
    import os
    import sys
    import types
    from pathlib import Path

    path = os.environ.get("KITTI_OFFICIAL_EVAL")
    if not path:
        spec = importlib.util.find_spec("mmdet3d")
        if spec is None or not spec.submodule_search_locations:
            pytest.skip("official eval.py not available: set KITTI_OFFICIAL_EVAL or `pip install mmdet3d --no-deps`")
        path = str(Path(spec.submodule_search_locations[0]) / "evaluation/functional/kitti_utils/eval.py")
    if not Path(path).is_file():
        pytest.skip(f"official eval.py not found at {path}")

    def jit(*a, **k):
        return a[0] if a and callable(a[0]) else (lambda f: f)

    def rotate_iou_gpu_eval(boxes, qboxes, criterion=-1):
        b, q = np.asarray(boxes, np.float64), np.asarray(qboxes, np.float64)
        if len(b) == 0 or len(q) == 0:
            return np.zeros((len(b), len(q)))

        def ours(x):  # official corners: the local x axis maps to (cos a, -sin a), i.e. heading -a
            z = np.zeros(len(x))
            return torch.from_numpy(np.stack([x[:, 0], x[:, 1], z, x[:, 2], x[:, 3], z + 1, -x[:, 4]], 1))

        iou = iou_bev(ours(b), ours(q)).numpy()
        if criterion == -1:
            return iou
        area_b, area_q = (b[:, 2] * b[:, 3])[:, None], (q[:, 2] * q[:, 3])[None, :]
        inter = iou * (area_b + area_q) / (1 + iou)
        return {2: inter, 0: inter / area_b, 1: inter / area_q}[criterion]

    numba = types.ModuleType("numba")
    numba.jit = numba.njit = jit
    numba.prange = range
    pkg = types.ModuleType("_kitti_official")
    pkg.__path__ = []
    rot = types.ModuleType("_kitti_official.rotate_iou")
    rot.rotate_iou_gpu_eval = rotate_iou_gpu_eval
    # kept installed for the whole test: the official code imports ``.rotate_iou`` lazily inside its functions
    for name, module in (("numba", numba), ("_kitti_official", pkg), ("_kitti_official.rotate_iou", rot)):
        monkeypatch.setitem(sys.modules, name, module)
    spec = importlib.util.spec_from_file_location("_kitti_official.eval", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _annos(objs: list[KittiObject], det: bool) -> dict[str, np.ndarray]:
    n = len(objs)
    return {
        "name": np.array([o.type for o in objs]),
        "truncated": np.array([o.truncated for o in objs], float),
        "occluded": np.array([o.occluded for o in objs], int),
        "alpha": np.array([o.alpha for o in objs], float),
        "bbox": np.array([o.bbox for o in objs], float).reshape(n, 4),
        "dimensions": np.array([[o.dimensions[2], o.dimensions[0], o.dimensions[1]] for o in objs]).reshape(n, 3),
        "location": np.array([o.location for o in objs], float).reshape(n, 3),
        "rotation_y": np.array([o.rotation_y for o in objs], float),
        "score": np.array([o.score if det else 0.0 for o in objs], float),
    }


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_the_official_eval_code(seed: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """The official do_eval (verbatim, numba stubbed, exact IoU) and our engine agree on every R11/R40 cell."""
    official = _official_eval_module(monkeypatch)
    frames = random_frames(seed, n_frames=12) + separated_frames(seed, n_frames=8)
    strict = np.array([[0.7, 0.5, 0.5]] * 3)
    loose = np.array([[0.7, 0.5, 0.5], [0.5, 0.25, 0.25], [0.5, 0.25, 0.25]])
    out = official.do_eval(
        [_annos(g, False) for g, _ in frames],
        [_annos(t, True) for _, t in frames],
        [0, 1, 2],
        np.stack([strict, loose]),
        ["bbox", "bev", "3d", "aos"],
    )
    r11 = {"bbox": out[0], "bev": out[1], "3d": out[2], "aos": out[3]}
    r40 = {"bbox": out[4], "bev": out[5], "3d": out[6], "aos": out[7]}
    mine = evaluate_kitti(inputs_of(frames), metrics=("bbox", "bev", "3d"), compute_aos=True)
    nonzero = 0
    for c in mine.curves:
        idx = (
            KITTI_CLASSES.index(c.category),
            DIFFICULTIES.index(c.difficulty),
            ("strict", "loose").index(c.overlap_set),
        )
        assert c.ap_r40 == pytest.approx(r40[c.metric][idx], abs=1e-9)
        assert c.ap_r11 == pytest.approx(r11[c.metric][idx], abs=1e-9)
        if c.metric == "bbox":
            assert c.aos_r40 == pytest.approx(r40["aos"][idx], abs=1e-9)
        nonzero += c.ap_r40 > 0
    assert nonzero > 20
