"""Training: targets and losses against hand-computed values, augmentation invariants, every preset's gradients,
over-fitting, exact resume, and torchrun data parallelism on CPU."""

from __future__ import annotations

import json
import math
import os
import shutil
import socket
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

import workbench.training as training
from detector.boxes import count_points_in_boxes, iou_3d
from detector.checkpoint import load_checkpoint, save_checkpoint
from detector.cli import UsageError
from detector.config import PRESETS, AnchorConfig, NmsConfig, RoiHeadConfig, RpnConfig, preset
from detector.data.io import DataError
from detector.data.kitti import KittiDataset
from detector.data.predictions import detections_to_kitti
from detector.losses import sigmoid_focal_loss, smooth_l1
from detector.model import PopRcnn
from detector.roi_targets import canonical_targets, corner_loss, rcnn_losses, sample_rois
from detector.rpn_targets import assign_anchor_targets, nearest_bev_iou, rpn_losses
from detector.stages import GroundTruth, PointBatch
from detector.train.augment import AugmentConfig, GtDatabase, augment, build_gt_database, gt_sample
from detector.train.data import TrainDataset
from detector.train.loop import Dist, TrainConfig, _batches, build_parser, iters_per_epoch, train
from detector.train.loop import main as train_main
from workbench.train import main as workbench_train
from workbench.training import kitti_validation

sys.path.insert(0, str(Path(__file__).parent))
from conftest import synthetic_scene, tiny_config

REPO = Path(__file__).resolve().parents[1]
CAR = AnchorConfig("Car", (4.0, 2.0, 1.5), -1.75, rotations=(0.0, math.pi / 2), matched_iou=0.6, unmatched_iou=0.45)


# ------------------------------------------------------------------------------------------------ targets


def test_nearest_bev_iou_swaps_near_90_degrees() -> None:
    a = torch.tensor([[0.0, 0.0, 0.0, 4.0, 2.0, 1.0, 0.0]])
    b = torch.tensor([[0.0, 0.0, 0.0, 4.0, 2.0, 1.0, math.pi / 2], [1.0, 0.0, 0.0, 4.0, 2.0, 1.0, 0.1]])
    iou = nearest_bev_iou(a, b)
    # b0 becomes a 2 x 4 rectangle: overlap 2 x 2 = 4 of union 8 + 8 - 4
    assert iou[0, 0].item() == pytest.approx(4 / 12)
    assert iou[0, 1].item() == pytest.approx(6 / 10)  # 3 x 2 overlap, heading 0.1 stays unswapped


def _anchors(xs: list[float]) -> torch.Tensor:
    a = torch.zeros(1, len(xs), 2, 7)
    a[0, :, :, 0] = torch.tensor(xs)[:, None]
    a[..., 2] = -1.0
    a[..., 3:6] = torch.tensor([4.0, 2.0, 1.5])
    a[..., 6] = torch.tensor([0.0, math.pi / 2])
    return a


def test_anchor_assignment_hand_computed() -> None:
    cfg = RpnConfig(anchors=(CAR,))
    anchors = _anchors([0.0, 1.0, 10.0])  # (1, 3 cells, 2 rotations)
    gt = torch.tensor([[0.2, 0.0, -1.0, 4.0, 2.0, 1.5, 0.05]])
    t = assign_anchor_targets(anchors, gt, torch.tensor([1]), cfg)
    # IoU with the rotation-0 anchors at x = 0 and 1: 3.8*2/(16-7.6)=0.905 and 3.2*2/(16-6.4)=0.667 -> positive;
    # the rotated anchors (2 x 4 nearest rects): 2*2/(16-4) = 0.333 < 0.45 -> background; x = 10: background
    assert t.labels.tolist() == [1, 0, 1, 0, 0, 0]
    shifted = assign_anchor_targets(anchors, gt + torch.tensor([1.3, 0, 0, 0, 0, 0, 0]), torch.tensor([1]), cfg)
    # now x = 1.5: IoU 0.5 / 0.5 with the x = 0 / x = 1 anchors... x=0: 2.5*2/(16-5)=0.4545 -> ignore (between)
    assert shifted.labels[0].item() == -1 and shifted.labels[2].item() == 1
    assert t.reg_weights.tolist() == [1, 0, 1, 0, 0, 0]
    d = math.hypot(4, 2)
    assert t.box_targets[0].tolist() == pytest.approx([0.2 / d, 0, 0, 0, 0, 0, 0.05], abs=1e-6)
    assert t.box_targets[2, 0].item() == pytest.approx(-0.8 / d, abs=1e-6)
    assert t.dir_targets[0].item() == 1  # 0.05 - pi/4 wraps into the upper half of [0, 2 pi)


def test_anchor_assignment_forces_best_anchor_and_handles_no_gt() -> None:
    cfg = RpnConfig(anchors=(CAR,))
    anchors = _anchors([0.0, 3.5])
    far = torch.tensor([[2.5, 0.0, -1.0, 1.0, 1.0, 1.5, 0.0]])  # tiny GT: every IoU below 0.45
    t = assign_anchor_targets(anchors, far, torch.tensor([1]), cfg)
    ious = nearest_bev_iou(anchors.reshape(-1, 7), far)[:, 0]
    best = int(ious.argmax())
    assert ious.max() < 0.45 and t.labels[best] == 1 and (t.labels > 0).sum() == 1
    t0 = assign_anchor_targets(anchors, torch.zeros(0, 7), torch.zeros(0, dtype=torch.long), cfg)
    assert t0.labels.tolist() == [0, 0, 0, 0] and t0.reg_weights.sum() == 0


def test_roi_equal_to_gt_gets_iou_one_and_zero_residuals() -> None:
    gt = torch.tensor([[10.0, 2.0, -1.0, 4.0, 1.7, 1.5, 0.4]])
    rois = torch.cat([gt, torch.tensor([[30.0, -5.0, -1.0, 4.0, 1.7, 1.5, 0.0]])])
    cfg = RoiHeadConfig(rois_per_image=8)
    t = sample_rois(rois, torch.tensor([1, 1]), gt, torch.tensor([1]), cfg, torch.Generator().manual_seed(0))
    fg = t.iou > 0.55
    assert t.rois.shape == (8, 7) and fg.sum() == 1  # one fg (without replacement), 7 bg drawn with replacement
    assert t.iou[fg].item() == pytest.approx(1.0, abs=1e-6)
    assert t.cls_labels[fg].item() == 1.0 and t.reg_mask[fg].item()
    assert torch.allclose(t.reg_targets[fg], torch.zeros(1, 7), atol=1e-6)
    assert (t.cls_labels[~fg] == 0).all() and not t.reg_mask[~fg].any()
    none = sample_rois(rois, torch.tensor([1, 1]), torch.zeros(0, 7), torch.zeros(0, dtype=torch.long), cfg)
    assert (none.iou == 0).all() and (none.cls_labels == 0).all() and not none.reg_mask.any()


def test_soft_labels_and_flipped_heading_target() -> None:
    roi = torch.tensor([[5.0, 5.0, -1.0, 4.0, 2.0, 1.5, 0.3]])
    gt = roi.clone()
    gt[0, 6] += math.pi  # the same box facing backwards: canonical heading residual 0
    assert canonical_targets(gt, roi)[0, 6].abs().item() < 1e-6
    gt2 = roi.clone()
    gt2[0, 0] += 1.0
    t = canonical_targets(gt2, roi)
    d = math.hypot(4, 2)
    assert t[0, 0].item() == pytest.approx(math.cos(0.3) / d, abs=1e-5)  # rotated into the RoI frame
    assert t[0, 1].item() == pytest.approx(-math.sin(0.3) / d, abs=1e-5)
    cfg = RoiHeadConfig(rois_per_image=4)
    shifted = roi.clone()
    shifted[0, 0] += 0.8  # IoU 0.6 -> soft label (0.6 - 0.25) / 0.5
    out = sample_rois(shifted, torch.tensor([1]), roi, torch.tensor([1]), cfg)
    expected = iou_3d(shifted, roi)[0, 0].item()
    assert out.iou[0].item() == pytest.approx(expected, abs=1e-6)
    assert out.cls_labels[0].item() == pytest.approx((expected - 0.25) / 0.5, abs=1e-6)


# ------------------------------------------------------------------------------------------------ losses


def test_smooth_l1_and_focal_values() -> None:
    x = torch.tensor([0.05, -0.5, 2.0])
    assert smooth_l1(x, 1 / 9).tolist() == pytest.approx([0.5 * 0.05**2 * 9, 0.5 - 0.5 / 9, 2.0 - 0.5 / 9])
    logit = torch.tensor([0.0, 2.0])
    target = torch.tensor([1.0, 0.0])
    p = torch.sigmoid(logit)
    expected = [0.25 * 0.5**2 * math.log(2), 0.75 * p[1].item() ** 2 * -math.log(1 - p[1].item())]
    assert sigmoid_focal_loss(logit, target).tolist() == pytest.approx(expected, rel=1e-5)


def test_rpn_losses_normalisation_and_weights() -> None:
    cls = torch.zeros(1, 3, 1)
    labels = torch.tensor([[1, 0, -1]])
    box = torch.zeros(1, 3, 7)
    box[0, 0, 0] = 1.0
    targets = torch.zeros(1, 3, 7)
    dirs = torch.zeros(1, 3, 2)
    out = rpn_losses(cls, box, dirs, labels, targets, torch.zeros(1, 3, dtype=torch.long), num_classes=1)
    focal = 0.25 * 0.25 * math.log(2) + 0.75 * 0.25 * math.log(2)  # positive + negative, ignored anchor weight 0
    assert out["rpn_cls"].item() == pytest.approx(focal, rel=1e-5)
    assert out["rpn_loc"].item() == pytest.approx(2.0 * (1.0 - 0.5 / 9), rel=1e-5)
    assert out["rpn_dir"].item() == pytest.approx(0.2 * math.log(2), rel=1e-5)


def test_corner_loss_and_rcnn_losses() -> None:
    box = torch.tensor([[3.0, 1.0, -1.0, 4.0, 2.0, 1.5, 0.2]])
    flipped = box.clone()
    flipped[0, 6] += math.pi
    assert corner_loss(box, box).item() == 0.0 and corner_loss(box, flipped).item() < 1e-6
    moved = box.clone()
    moved[0, 0] += 0.5  # every corner 0.5 m off: smooth-L1 (beta 1) = 0.5 * 0.25
    assert corner_loss(moved, box).item() == pytest.approx(0.125, abs=1e-5)
    logits = torch.tensor([0.0, 0.0])
    deltas = torch.zeros(2, 7)
    out = rcnn_losses(
        logits,
        deltas,
        box.repeat(2, 1),
        torch.tensor([1.0, 0.0]),
        torch.tensor([True, False]),
        torch.zeros(2, 7),
        box.repeat(2, 1),
    )
    assert out["rcnn_cls"].item() == pytest.approx(math.log(2), rel=1e-5)
    assert out["rcnn_reg"].item() == 0.0 and out["rcnn_corner"].item() == pytest.approx(0.0, abs=1e-6)


# ------------------------------------------------------------------------------------------------ augmentation


def test_augmentation_moves_points_and_boxes_together() -> None:
    pts, boxes = synthetic_scene(3)
    pts, boxes = pts.numpy(), boxes.numpy()

    def count(p: np.ndarray, b: np.ndarray) -> np.ndarray:  # the sampled points lie on the faces: count with a margin
        grown = b.copy()
        grown[:, 3:6] += 0.1
        return count_points_in_boxes(torch.from_numpy(p), torch.from_numpy(grown)).numpy()

    before = count(pts, boxes)
    cfg = AugmentConfig(gt_sampling=False)
    for seed in range(4):
        p2, b2, names = augment(pts, boxes, ["Car"] * len(boxes), cfg, np.random.default_rng(seed))
        assert np.array_equal(count(p2, b2), before) and names == ["Car"] * len(boxes)
        assert not np.allclose(b2, boxes)
    a = augment(pts, boxes, ["Car"] * 6, cfg, np.random.default_rng(9))
    b = augment(pts, boxes, ["Car"] * 6, cfg, np.random.default_rng(9))
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def _write_frames(root: Path, n: int) -> None:
    """``n`` frames of the simulator's scenario API: three cars each, inside the tiny config's 32 x 32 m range."""
    from detector.data.sim import ObjectSpec, simulate_scenario
    from detector.data.sim.writer import write_frame

    ids = []
    for i in range(n):
        cars = [
            ObjectSpec("Car", distance_m=9.0 + i, azimuth_deg=-35.0 + 5 * i, heading_deg=10.0 * i),
            ObjectSpec("Car", distance_m=16.0, azimuth_deg=15.0 - 3 * i, heading_deg=90.0 - 20 * i),
            ObjectSpec("Car", distance_m=24.0 - i, azimuth_deg=-5.0 + 4 * i, heading_deg=-30.0),
        ]
        frame = simulate_scenario(cars, seed=i, frame_id=f"{i:06d}")
        write_frame(root, frame)
        ids.append(frame.frame_id)
    (root / "ImageSets").mkdir(parents=True, exist_ok=True)
    (root / "ImageSets" / "train.txt").write_text("\n".join(ids) + "\n")
    (root / "ImageSets" / "val.txt").write_text("\n".join(ids) + "\n")


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("tinydata")
    _write_frames(root, 4)
    return root


def test_gt_database_and_sampling_never_overlap(tiny_data: Path, tmp_path: Path) -> None:
    from detector.data.kitti import KittiDataset

    db = build_gt_database(KittiDataset(tiny_data, "train"), ("Car",), tmp_path / "db", progress=False)
    assert len(db.entries["Car"]) == 12
    db = GtDatabase.load(tmp_path / "db")
    frame = KittiDataset(tiny_data, "train").frame("000000")
    gt = frame.gt()
    cfg = AugmentConfig(sample_groups=(("Car", 8),))
    pts, boxes, names = gt_sample(frame.points, gt.boxes, list(gt.names), db, cfg, np.random.default_rng(0), "000000")
    assert len(boxes) > len(gt.boxes) and names.count("Car") == len(boxes)
    from detector.boxes import iou_bev

    ov = iou_bev(torch.from_numpy(boxes), torch.from_numpy(boxes)).numpy()
    np.fill_diagonal(ov, 0)
    assert ov.max() == 0  # pasted objects collide with nothing
    counts = count_points_in_boxes(torch.from_numpy(pts), torch.from_numpy(boxes)).numpy()
    assert (counts[len(gt.boxes) :] >= 5).all()


# ------------------------------------------------------------------------------------------------ gradients


def _steps(cfg, n: int = 2) -> dict:
    torch.manual_seed(0)
    model = PopRcnn(cfg).train()
    pts, boxes = synthetic_scene()
    batch = PointBatch.collate([pts])
    gt = GroundTruth((boxes,), (torch.ones(len(boxes), dtype=torch.long),))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    for _ in range(n):
        out = model(batch, targets=gt, generator=torch.Generator().manual_seed(0))
        opt.zero_grad()
        out.losses["total"].backward()
        missing = [name for name, p in model.named_parameters() if p.grad is None or not torch.any(p.grad != 0)]
        opt.step()
    return {"losses": out.losses, "missing": missing}


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_trains_two_steps(name: str) -> None:
    cfg = preset(name)
    cfg = replace(
        cfg,
        rpn=replace(cfg.rpn, nms_train=NmsConfig(512, 16, 0.8)),
        head=replace(cfg.head, rois_per_image=8, add_gt_as_proposals=True),
    )
    res = _steps(cfg)
    assert all(torch.isfinite(v) for v in res["losses"].values())
    assert res["missing"] == [], res["missing"][:5]


@pytest.mark.parametrize("bev_map", ["rpn_features", "height_compression"])
def test_bev_grad_off_keeps_the_refinement_losses_out_of_the_bev_map(bev_map: str) -> None:
    base = preset("pop_rcnn_v_lite")
    base = replace(
        base,
        rpn=replace(base.rpn, nms_train=NmsConfig(512, 16, 0.8)),
        head=replace(base.head, rois_per_image=8, add_gt_as_proposals=True),
    )
    pts, boxes = synthetic_scene()
    batch = PointBatch.collate([pts])
    gt = GroundTruth((boxes,), (torch.ones(len(boxes), dtype=torch.long),))
    got = {}
    for grad in (True, False):
        cfg = replace(base, pool=replace(base.pool, bev_map=bev_map, bev_grad=grad))
        torch.manual_seed(0)
        model = PopRcnn(cfg).train()
        out = model(batch, targets=gt, generator=torch.Generator().manual_seed(0))
        rcnn = sum(v for k, v in out.losses.items() if k.startswith("rcnn"))
        rcnn.backward()  # the refinement losses alone
        source = model.bev if bev_map == "rpn_features" else model.backbone.conv_out  # only the BEV level reads it
        reached = [p.grad is not None and bool(torch.any(p.grad != 0)) for p in source.parameters()]
        got[grad] = (out.losses, any(reached))
    assert got[True][1] and not got[False][1]  # the map's producer is trained by the RoI head only when on
    # the forward (and every loss) is the same either way
    assert all(torch.equal(got[True][0][k], got[False][0][k]) for k in got[True][0])


# ------------------------------------------------------------------------------------------------ the loop


def _tc(iters: int, **kw: object) -> TrainConfig:
    aug = AugmentConfig(gt_sampling=False, flip=False, rotation=0.0, scaling=(1.0, 1.0))
    return TrainConfig(**{"iters": iters, "batch_size": 2, "lr": 0.01, "checkpoint_every": 1, "augment": aug, **kw})


@pytest.mark.slow
def test_tiny_model_overfits_four_frames(tiny_data: Path, tmp_path: Path) -> None:
    cfg = tiny_config()
    model = train(cfg, tiny_data, tmp_path / "run", _tc(200, checkpoint_every=100), progress=False)
    log = np.genfromtxt(tmp_path / "run" / "train_log.csv", delimiter=",", names=True)
    first, last = log["total"][:5].mean(), log["total"][-10:].mean()
    assert last <= 0.1 * first, (first, last)
    from detector.data.kitti import KittiDataset

    hits = total = 0
    for frame in KittiDataset(tiny_data, "train"):
        gt = torch.from_numpy(frame.gt().boxes)
        det = model.detect(frame.points).detections
        total += len(gt)
        if len(det):
            hits += (
                int((iou_3d(gt, det.boxes[det.scores > 0.3]).max(dim=1).values >= 0.5).sum())
                if (det.scores > 0.3).any()
                else 0
            )
    assert hits >= 0.9 * total, (hits, total)


def test_resume_reproduces_the_uninterrupted_run(tiny_data: Path, tmp_path: Path) -> None:
    # With dropout in the head (the presets have 0.3), whose masks come from the global RNG, and a resume point in the
    # middle of an epoch: a DataLoader made there drew from the global RNG, and the resumed run's masks differed.
    cfg = tiny_config()
    cfg = replace(cfg, head=replace(cfg.head, dropout=0.3))
    tc = replace(_tc(6, batch_size=1), augment=AugmentConfig(gt_sampling=False))  # random flip / rotation / scaling
    assert iters_per_epoch(len(KittiDataset(tiny_data, "train")), tc, 1) == 4
    straight = train(cfg, tiny_data, tmp_path / "a", tc, progress=False)
    # killed after iteration 3 with the last resume point at 2 (inside epoch 0): iteration 3 is trained again and
    # logged once
    train(cfg, tiny_data, tmp_path / "b", replace(tc, checkpoint_every=2), progress=False, stop_after=3)
    assert len(np.genfromtxt(tmp_path / "b" / "train_log.csv", delimiter=",", names=True)) == 3
    resumed = train(cfg, tiny_data, tmp_path / "b", tc, resume=True, progress=False)
    for (k, p), q in zip(straight.state_dict().items(), resumed.state_dict().values(), strict=True):
        assert torch.equal(p, q), k
    a = np.genfromtxt(tmp_path / "a" / "train_log.csv", delimiter=",", names=True)
    b = np.genfromtxt(tmp_path / "b" / "train_log.csv", delimiter=",", names=True)
    assert np.array_equal(a["total"], b["total"]) and b["iteration"].tolist() == [1, 2, 3, 4, 5, 6]
    final = load_checkpoint(tmp_path / "a" / "model.safetensors")
    assert all(
        torch.equal(p, q) for p, q in zip(final.state_dict().values(), straight.state_dict().values(), strict=True)
    )


def test_making_the_batches_leaves_the_global_rng_alone(tiny_data: Path) -> None:
    """The loader of an epoch (made at its start, or at a resume point inside it) draws nothing from the global RNG."""
    cfg = tiny_config()
    dataset = TrainDataset(tiny_data, "train", cfg, AugmentConfig(gt_sampling=False), 0)
    torch.manual_seed(0)
    expected = torch.rand(3)
    torch.manual_seed(0)
    _batches(dataset, _tc(4), Dist(), epoch=1, skip=1)
    assert torch.equal(torch.rand(3), expected)


def test_resume_refuses_a_different_schedule_and_keeps_snapshots(tiny_data: Path, tmp_path: Path) -> None:
    cfg = tiny_config()
    tc = _tc(4, keep_every=2)
    train(cfg, tiny_data, tmp_path / "r", tc, progress=False, stop_after=3)
    assert sorted(p.name for p in (tmp_path / "r").glob("iter_*.safetensors")) == ["iter_000002.safetensors"]
    with pytest.raises(UsageError, match=r"lr=0\.02, but the run was started with lr=0\.01"):
        train(cfg, tiny_data, tmp_path / "r", replace(tc, lr=0.02), resume=True, progress=False)
    with pytest.raises(UsageError, match="iters=8"):
        train(cfg, tiny_data, tmp_path / "r", replace(tc, iters=8), resume=True, progress=False)
    # how often to save is free to change
    train(cfg, tiny_data, tmp_path / "r", replace(tc, checkpoint_every=2, keep_every=1), resume=True, progress=False)
    snaps = sorted(p.name for p in (tmp_path / "r").glob("iter_*.safetensors"))
    assert snaps == ["iter_000002.safetensors", "iter_000004.safetensors"]
    last = load_checkpoint(tmp_path / "r" / "iter_000004.safetensors")
    final = load_checkpoint(tmp_path / "r" / "model.safetensors")
    assert all(torch.equal(p, q) for p, q in zip(last.state_dict().values(), final.state_dict().values(), strict=True))


def test_resume_refuses_another_model_config(tiny_data: Path, tmp_path: Path) -> None:
    """``config.json`` pins the model a run trains: another ``--set`` (even one that changes no weight shape, which
    loading the checkpoint would not notice) is refused; a field the config gained since the run began takes its
    default, as loading the run's checkpoints does."""
    cfg, tc, run = tiny_config(), _tc(4), tmp_path / "r"
    train(cfg, tiny_data, run, tc, progress=False, stop_after=2)
    other = replace(cfg, pool=replace(cfg.pool, bev_map="height_compression"))
    with pytest.raises(
        UsageError,
        match=r'pool\.bev_map="height_compression", but the run was started with pool\.bev_map="rpn_features"',
    ):
        train(other, tiny_data, run, tc, resume=True, progress=False)
    wider = replace(
        cfg, rpn=replace(cfg.rpn, nms_train=replace(cfg.rpn.nms_train, post_max=cfg.rpn.nms_train.post_max + 1))
    )
    with pytest.raises(UsageError, match=r"--resume with rpn\.nms_train\.post_max="):
        train(wider, tiny_data, run, tc, resume=True, progress=False)
    assert len(np.genfromtxt(run / "train_log.csv", delimiter=",", names=True)) == 2  # the run is untouched
    stored = json.loads((run / "config.json").read_text())
    del stored["pool"]["bev_map"]  # a run folder from before the field existed (it has its default)
    (run / "config.json").write_text(json.dumps(stored))
    train(cfg, tiny_data, run, tc, resume=True, progress=False)
    assert len(np.genfromtxt(run / "train_log.csv", delimiter=",", names=True)) == 4
    train(cfg, tiny_data, tmp_path / "bad", tc, progress=False, stop_after=2)
    (tmp_path / "bad" / "config.json").write_text("[1]")
    with pytest.raises(DataError, match=r"config\.json: not a model config of detector\.train"):
        train(cfg, tiny_data, tmp_path / "bad", tc, resume=True, progress=False)


def test_resume_refuses_other_data_and_resumes_on_a_copy(
    tiny_data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``data.json`` pins the data a run started on; a copy of it elsewhere (another machine) is the same data."""
    cfg, tc, run = tiny_config(), _tc(4), tmp_path / "r"
    train(cfg, tiny_data, run, tc, progress=False, stop_after=2)
    record = json.loads((run / "data.json").read_text())
    assert record["train_frames"] == 4 and record["data"] == str(tiny_data) and record["gt_database"] is None
    copies = {k: tmp_path / k for k in ("copy", "label", "split", "points")}
    for path in copies.values():
        shutil.copytree(tiny_data, path)
    label = copies["label"] / "training" / "label_2" / "000001.txt"
    label.write_text(label.read_text().replace("Car", "Van", 1))  # one object's class
    (copies["split"] / "ImageSets" / "train.txt").write_text("000000\n000001\n000002\n")  # a frame fewer
    with open(copies["points"] / "training" / "velodyne" / "000003.bin", "ab") as f:
        f.write(np.zeros(4, np.float32).tobytes())  # one point more
    for k in ("label", "split", "points"):
        with pytest.raises(UsageError, match="--resume on other data than the run started on"):
            train(cfg, copies[k], run, tc, resume=True, progress=False)
    # the same through the command line: one line, exit 2 (the check comes before the preset's weights are loaded)
    argv = ["--data", str(copies["split"]), "--out", str(run), "--resume", "--iters", "4", "--lr", "0.01"]
    assert train_main([*argv, "--checkpoint-every", "1", "--no-augment"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "4 train frames in" in err[0] and "now 3 in" in err[0], err
    assert len(np.genfromtxt(run / "train_log.csv", delimiter=",", names=True)) == 2  # the run is untouched
    train(cfg, copies["copy"], run, tc, resume=True, progress=False)
    assert (run / "model.safetensors").is_file()
    # a run folder from before data.json resumes unchecked, and gets one
    train(cfg, tiny_data, tmp_path / "old", tc, progress=False, stop_after=2)
    (tmp_path / "old" / "data.json").unlink()
    train(cfg, copies["label"], tmp_path / "old", tc, resume=True, progress=False)
    assert json.loads((tmp_path / "old" / "data.json").read_text())["data"] == str(copies["label"])
    (tmp_path / "old" / "data.json").write_text("{")
    with pytest.raises(DataError, match=r"not a data\.json of detector\.train"):
        train(cfg, tiny_data, tmp_path / "old", tc, resume=True, progress=False)


def test_train_cli_bad_arguments(tiny_data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for argv, msg in (
        (["--data", str(tiny_data), "--out", str(tmp_path / "r"), "--preset", "nope"], "unknown preset"),
        (["--data", str(tmp_path / "missing"), "--out", str(tmp_path / "r"), "--no-gt-sampling"], "not a KITTI"),
        (["--data", str(tiny_data), "--out", str(tmp_path / "r"), "--batch-size", "0"], "must be positive"),
        (["--data", str(tiny_data), "--out", str(tmp_path / "r")], "no GT database"),
        (
            ["--data", str(tiny_data), "--out", str(tmp_path / "r2"), "--resume", "--no-gt-sampling"],
            "nothing to resume",
        ),
        (
            ["--data", str(tiny_data), "--out", str(tmp_path / "r"), "--no-gt-sampling", "--val-every", "2"],
            "--val-every 2: python -m detector.train has no validation; use python -m workbench.train",
        ),
    ):
        assert train_main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and msg in err[0], (argv, err)
    assert not (tmp_path / "r").exists()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_torchrun_two_processes_match_gradient_accumulation(tiny_data: Path, tmp_path: Path) -> None:
    cfg = tiny_config()
    (tmp_path / "cfg.json").write_text(cfg.to_json())
    tc = replace(_tc(2), batch_size=1, lr=0.003)
    (tmp_path / "tc.json").write_text(json.dumps({"iters": 2, "batch_size": 1, "lr": 0.003}))
    worker = Path(__file__).parent / "ddp_worker.py"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node=2",
        "--master_addr=127.0.0.1",
        f"--master_port={_free_port()}",
        str(worker),
        str(tiny_data),
        str(tmp_path / "run"),
        str(tmp_path),
    ]
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    from safetensors.torch import load_file

    p0, p1 = load_file(str(tmp_path / "rank0.safetensors")), load_file(str(tmp_path / "rank1.safetensors"))
    # reference: one process accumulating the gradients of both ranks' micro-batches, averaged as DDP does
    from detector.train.loop import _optimizer

    torch.manual_seed(tc.seed)
    ref = PopRcnn(cfg).train()
    opt, sched = _optimizer(ref, tc, 2)
    ds = TrainDataset(tiny_data, "train", cfg, tc.augment, tc.seed)
    gens = [torch.Generator().manual_seed(tc.seed * 7919 + r) for r in range(2)]
    streams = [_batches(ds, tc, Dist(r, 2), 0, 0) for r in range(2)]
    for _ in range(2):
        opt.zero_grad()
        for r in range(2):
            batch, gt = next(streams[r])
            loss = ref(batch, targets=gt, generator=gens[r]).losses["total"] / 2
            loss.backward()
        torch.nn.utils.clip_grad_norm_(ref.parameters(), tc.grad_clip)
        opt.step()
        sched.step()
    for name, p in ref.named_parameters():
        assert torch.equal(p0[name], p1[name]), name
        assert torch.allclose(p0[name], p.detach(), atol=1e-5, rtol=1e-4), name


def test_periodic_validation_writes_kitti_ap(tiny_data: Path, tmp_path: Path) -> None:
    validate = kitti_validation(tiny_data, frames=2)
    train(tiny_config(), tiny_data, tmp_path / "v", _tc(2, val_every=1), progress=False, validate=validate)
    rows = (tmp_path / "v" / "val_log.csv").read_text().splitlines()
    assert rows[0] == "iteration,Car_3d_r40_moderate,Pedestrian_3d_r40_moderate,Cyclist_3d_r40_moderate"
    assert rows[1].startswith("2,") and 0.0 <= float(rows[1].split(",")[1]) <= 100.0


def test_validation_leaves_out_predictions_beside_the_image(
    tiny_data: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The curves count what ``workbench.evaluate`` counts: a confident car beside the camera image is no FP."""
    beside = np.array([[10.0, 30.0, -0.8, 3.9, 1.6, 1.5, 0.0]])

    def predictor(model: PopRcnn, extra: bool):
        def predict(fr):
            gt = [replace(o, score=0.9) for o in fr.objects]
            return gt + (detections_to_kitti(beside, np.array([0.95]), ["Car"], fr.calib) if extra else [])

        return predict

    ds = KittiDataset(tiny_data, split="val")
    assert ds.ids and any(o.type == "Car" for fid in ds.ids for o in ds.frame(fid).objects)
    model = PopRcnn(tiny_config())
    scores = {}
    for extra in (False, True):
        monkeypatch.setattr(training, "detector_predictor", lambda m, extra=extra: predictor(m, extra))
        scores[extra] = kitti_validation(tiny_data, frames=4)(model, 1)["Car_3d_r40_moderate"]
    assert scores[False] == scores[True] > 0  # the car beside the image changes nothing
    monkeypatch.setattr(training, "labels_cover_all_around", lambda data: True)  # 360° labels: nothing removed
    assert kitti_validation(tiny_data, frames=4)(model, 1)["Car_3d_r40_moderate"] < scores[True]


def test_validation_hook_runs_every_val_every_epochs_in_eval_mode(tiny_data: Path, tmp_path: Path) -> None:
    calls: list[tuple[int, bool, bool]] = []

    def hook(model: PopRcnn, iteration: int) -> dict[str, float]:
        calls.append((iteration, model.training, torch.is_grad_enabled()))
        return {"score": iteration / 10} if iteration > 2 else {}  # nothing to score at the first validation

    # 4 frames in batches of 2: two iterations per epoch; every epoch validates
    model = train(tiny_config(), tiny_data, tmp_path / "h", _tc(6, val_every=1), progress=False, validate=hook)
    assert calls == [(2, False, False), (4, False, False), (6, False, False)]
    assert model.training  # back in training mode after each validation
    assert (tmp_path / "h" / "val_log.csv").read_text().splitlines() == ["iteration,score", "4,0.4", "6,0.6"]


def test_val_every_without_a_hook_fails_before_any_work(tiny_data: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="validate hook"):
        train(tiny_config(), tiny_data, tmp_path / "n", _tc(2, val_every=1), progress=False)
    assert not (tmp_path / "n").exists()


def test_train_cli_defaults_are_the_train_config_defaults() -> None:
    args = build_parser().parse_args(["--data", "d", "--out", "o"])
    d = TrainConfig()
    assert (args.batch_size, args.lr, args.weight_decay, args.seed, args.workers) == (
        d.batch_size,
        d.lr,
        d.weight_decay,
        d.seed,
        d.num_workers,
    )
    assert (args.checkpoint_every, args.keep_every, args.val_every) == (d.checkpoint_every, d.keep_every, d.val_every)
    assert f"(default {d.epochs})" in " ".join(build_parser().format_help().split())


def test_workbench_train_validates_with_the_same_flags(
    tiny_data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    base = ["--data", str(tiny_data), "--iters", "2", "--no-augment", "--val-every", "1"]
    assert workbench_train([*base, "--out", str(tmp_path / "wb")]) == 0
    rows = (tmp_path / "wb" / "val_log.csv").read_text().splitlines()
    assert rows[0].startswith("iteration,Car_3d_r40_moderate") and rows[1].startswith("2,")
    capsys.readouterr()
    no_val = tmp_path / "noval"
    shutil.copytree(tiny_data, no_val)
    (no_val / "ImageSets" / "val.txt").unlink()
    assert workbench_train([*base, "--data", str(no_val), "--out", str(tmp_path / "nv")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("python -m workbench.train: ") and "no split 'val'" in err[0], err
    assert not (tmp_path / "nv").exists()


def test_dataloader_workers_give_the_same_run(tiny_data: Path, tmp_path: Path) -> None:
    tc = replace(_tc(2), augment=AugmentConfig(gt_sampling=False))
    a = train(tiny_config(), tiny_data, tmp_path / "w0", tc, progress=False)
    b = train(tiny_config(), tiny_data, tmp_path / "w2", replace(tc, num_workers=2), progress=False)
    assert all(torch.equal(p, q) for p, q in zip(a.state_dict().values(), b.state_dict().values(), strict=True))


# ------------------------------------------------------------------------------------------------ precise BN


def test_precise_bn_is_the_average_of_batch_statistics(tiny_data: Path) -> None:
    from detector.train.precise_bn import frame_batches, update_bn_stats

    torch.manual_seed(0)
    model = PopRcnn(tiny_config())
    bn = model.backbone.conv_input[1]
    assert isinstance(bn, torch.nn.BatchNorm1d)
    bn.running_mean.fill_(100.0)  # stale statistics
    momentum = bn.momentum
    seen: list[torch.Tensor] = []
    hook = bn.register_forward_hook(lambda m, inp, out: seen.append(inp[0].detach().clone()))
    weights = {k: v.clone() for k, v in model.state_dict().items() if "running" not in k and "num_batches" not in k}
    model.train()
    n = update_bn_stats(model, frame_batches(tiny_data, "train", 4, 2))
    hook.remove()
    assert n == 2 and len(seen) == 2
    want_mean = torch.stack([x.mean(dim=0) for x in seen]).mean(dim=0)
    want_var = torch.stack([x.var(dim=0, unbiased=True) for x in seen]).mean(dim=0)
    assert torch.allclose(bn.running_mean, want_mean, atol=1e-5)
    assert torch.allclose(bn.running_var, want_var, rtol=1e-4, atol=1e-6)
    assert model.training and bn.momentum == momentum  # mode and momentum restored
    after = model.state_dict()
    assert all(torch.equal(after[k], v) for k, v in weights.items())  # weights untouched
    # no batch: nothing changes
    before = bn.running_mean.clone()
    assert update_bn_stats(model, iter(())) == 0 and torch.equal(bn.running_mean, before)


def test_precise_bn_frames_are_cropped_like_training(tiny_data: Path) -> None:
    """Precise BN sees each frame as training does: with the model's camera-FOV crop, or whole without one."""
    from detector.config import DataConfig
    from detector.data.fov import model_points
    from detector.train.precise_bn import frame_batches

    ds = KittiDataset(tiny_data, split="train")
    fr = ds.frame(ds.ids[0])
    cropped, _ = model_points(fr.points, fr.calib, fr.files.points, DataConfig(fov_points_only=True))
    assert 0 < len(cropped) < len(fr.points)
    on = next(frame_batches(tiny_data, "train", 1, 1, data_cfg=DataConfig(fov_points_only=True)))
    off = next(frame_batches(tiny_data, "train", 1, 1, data_cfg=DataConfig(fov_points_only=False)))
    np.testing.assert_array_equal(on.points.numpy(), cropped)
    assert off.points.shape[0] == len(fr.points)


def test_precise_bn_cli(tiny_data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from detector.train.precise_bn import main as precise_main

    torch.manual_seed(0)
    ckpt = save_checkpoint(PopRcnn(tiny_config()).eval(), tmp_path / "in.safetensors")
    out = tmp_path / "out.safetensors"
    assert precise_main(["--checkpoint", str(ckpt), "--data", str(tiny_data), "--frames", "2", "--out", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out
    a, b = load_checkpoint(ckpt), load_checkpoint(out)
    assert not torch.equal(a.backbone.conv_input[1].running_mean, b.backbone.conv_input[1].running_mean)
    assert torch.equal(a.backbone.conv_input[0].weight, b.backbone.conv_input[0].weight)
    for argv, msg in (
        (["--frames", "0", "--out", str(tmp_path / "x.safetensors")], "at least 1"),
        (["--split", "nope", "--out", str(tmp_path / "x.safetensors")], "no split 'nope'"),
        (["--out", str(tmp_path / "x.pt")], "must end in .safetensors"),
    ):
        assert precise_main(["--checkpoint", str(ckpt), "--data", str(tiny_data), *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert msg in err and len(err.splitlines()) == 1
    assert not (tmp_path / "x.safetensors").exists()


def test_swa_averages_the_weights_and_recomputes_bn(tiny_data: Path, tmp_path: Path) -> None:
    from detector.train.precise_bn import frame_batches, update_bn_stats
    from detector.train.swa import average_checkpoints

    paths = []
    for seed in range(3):
        torch.manual_seed(seed)
        paths.append(save_checkpoint(PopRcnn(tiny_config()).eval(), tmp_path / f"s{seed}.safetensors"))
    avg = average_checkpoints(paths)
    states = [load_checkpoint(p).state_dict() for p in paths]
    params = dict(avg.named_parameters())
    assert params
    for k, v in params.items():  # the oracle: the plain mean over the snapshots
        assert torch.allclose(v, sum(s[k] for s in states) / 3, atol=1e-6), k
    assert not avg.training
    # one snapshot: itself
    one = average_checkpoints(paths[:1])
    assert all(torch.equal(v, states[0][k]) for k, v in one.named_parameters())
    # BN statistics recomputed for the averaged weights
    update_bn_stats(avg, frame_batches(tiny_data, "train", 2, 2))
    bn = avg.backbone.conv_input[1]
    assert not torch.equal(bn.running_mean, states[0]["backbone.conv_input.1.running_mean"])
    with pytest.raises(UsageError, match="at least one"):
        average_checkpoints([])
    other = save_checkpoint(PopRcnn(replace(tiny_config(), name="other")).eval(), tmp_path / "o.safetensors")
    with pytest.raises(UsageError, match="only snapshots of one run"):
        average_checkpoints([paths[0], other])


def test_swa_cli(tiny_data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from safetensors import safe_open

    from detector.train.swa import main as swa_main

    paths = []
    for seed in range(2):
        torch.manual_seed(seed)
        paths.append(str(save_checkpoint(PopRcnn(tiny_config()).eval(), tmp_path / f"s{seed}.safetensors")))
    out = tmp_path / "swa.safetensors"
    assert swa_main(["--checkpoints", *paths, "--data", str(tiny_data), "--frames", "2", "--out", str(out)]) == 0
    assert "mean of 2 snapshots" in capsys.readouterr().out
    a, b, m = load_checkpoint(paths[0]), load_checkpoint(paths[1]), load_checkpoint(out)
    w = "backbone.conv_input.0.weight"
    assert torch.allclose(m.state_dict()[w], (a.state_dict()[w] + b.state_dict()[w]) / 2, atol=1e-6)
    with safe_open(str(out), "pt") as f:
        assert f.metadata()["swa"] == "s0, s1"
    for argv, msg in (
        (["--checkpoints", paths[0], str(tmp_path / "missing.safetensors")], "no such checkpoint"),
        (["--checkpoints", *paths, "--frames", "0"], "at least 1"),
        (["--checkpoints", *paths, "--split", "nope"], "no split 'nope'"),
    ):
        assert swa_main([*argv, "--data", str(tiny_data), "--out", str(tmp_path / "x.safetensors")]) == 2
        err = capsys.readouterr().err.strip()
        assert msg in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "x.safetensors").exists()


def test_init_from_starts_the_run_from_the_checkpoint_weights(tiny_data: Path, tmp_path: Path) -> None:
    cfg = tiny_config()
    train(cfg, tiny_data, tmp_path / "a", _tc(2), progress=False)
    src = tmp_path / "a" / "model.safetensors"
    a = load_checkpoint(src)
    # one step at a vanishing learning rate: the parameters stay the checkpoint's, a fresh run's do not
    tc = _tc(1, lr=1e-12, weight_decay=0.0)
    b = train(cfg, tiny_data, tmp_path / "b", tc, progress=False, init_from=src)
    fresh = train(cfg, tiny_data, tmp_path / "c", tc, progress=False)
    pa, pb, pf = (dict(m.named_parameters()) for m in (a, b, fresh))
    for k in pa:
        torch.testing.assert_close(pb[k], pa[k], atol=1e-6, rtol=0)
    assert any(not torch.allclose(pf[k], pa[k], atol=1e-3) for k in pa)
    record = json.loads((tmp_path / "b" / "init_from.json").read_text())
    import hashlib

    assert record["init_from"] == str(src) and record["sha256"] == hashlib.sha256(src.read_bytes()).hexdigest()
    assert not (tmp_path / "c" / "init_from.json").exists()


def test_init_from_bad_inputs_exit_2(tiny_data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ckpt = tmp_path / "tiny.safetensors"
    save_checkpoint(PopRcnn(tiny_config()), ckpt)
    base = ["--data", str(tiny_data), "--out", str(tmp_path / "r"), "--no-gt-sampling", "--iters", "1"]
    for argv, msg in (
        ([*base, "--init-from", str(tmp_path / "missing.safetensors")], "no such checkpoint file"),
        ([*base, "--preset", "voxel_rcnn_lite", "--init-from", str(ckpt)], "does not fit --preset voxel_rcnn_lite"),
        ([*base, "--init-from", str(ckpt), "--resume"], "--resume continues a run from its own"),
    ):
        assert train_main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and msg in err[0], (argv, err)
    assert not (tmp_path / "r").exists()


def test_workbench_train_fine_tunes_a_demo_model_by_name(
    tiny_data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from workbench.session import DEMO_MODELS

    base = ["--data", str(tiny_data), "--no-gt-sampling", "--iters", "1", "--batch-size", "1"]
    assert workbench_train([*base, "--out", str(tmp_path / "ft"), "--init-from", "voxel_rcnn_lite"]) == 2
    err = capsys.readouterr().err.strip().splitlines()  # the default preset is POP-RCNN-V lite: other tensors
    assert len(err) == 1 and "does not fit --preset pop_rcnn_v_lite" in err[0], err
    argv = [*base, "--out", str(tmp_path / "ft"), "--preset", "voxel_rcnn_lite", "--init-from", "voxel_rcnn_lite"]
    assert workbench_train(argv) == 0
    capsys.readouterr()  # its progress line
    record = json.loads((tmp_path / "ft" / "init_from.json").read_text())
    assert record["init_from"] == str(DEMO_MODELS["voxel_rcnn_lite"]) and record["source_config"] == "voxel_rcnn_lite"
    for main, msg in (
        (workbench_train, "no such checkpoint file, nor a model name (pop_rcnn_v_lite, voxel_rcnn_lite)"),
        (train_main, "--init-from voxel_lite: no such checkpoint file"),  # the detector knows no demo models
    ):
        assert main([*base, "--out", str(tmp_path / "x"), "--init-from", "voxel_lite"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and msg in err[0], err
    assert not (tmp_path / "x").exists()


OPENPCDET_VOXEL_RCNN = Path(__file__).resolve().parents[2] / "shared" / "interop" / "openpcdet" / "voxel_rcnn_car"


@pytest.mark.skipif(not OPENPCDET_VOXEL_RCNN.is_dir(), reason="OpenPCDet reference checkpoints not in ../shared")
def test_fine_tuning_an_openpcdet_checkpoint(tiny_data: Path, tmp_path: Path) -> None:
    from detector.checkpoint import load_model

    pth, yml = OPENPCDET_VOXEL_RCNN / "checkpoint_epoch_80.pth", OPENPCDET_VOXEL_RCNN / "voxel_rcnn_car.yaml"
    out = tmp_path / "ft"
    argv = ["--data", str(tiny_data), "--out", str(out), "--preset", "voxel_rcnn_car", "--no-augment", "--iters", "1"]
    argv += ["--batch-size", "1", "--lr", "1e-12", "--weight-decay", "0", "--init-from", str(pth)]
    assert train_main([*argv[:-2], "--openpcdet-cfg", str(yml)]) == 2  # --openpcdet-cfg without an OpenPCDet source
    assert train_main([*argv, "--openpcdet-cfg", str(yml)]) == 0
    src = dict(load_model(pth, openpcdet_cfg=yml).named_parameters())
    got = dict(load_checkpoint(out / "model.safetensors").named_parameters())
    for k, v in src.items():
        torch.testing.assert_close(got[k], v, atol=1e-6, rtol=0)
    assert json.loads((out / "init_from.json").read_text())["source_config"] == "openpcdet:voxel_rcnn_car"
