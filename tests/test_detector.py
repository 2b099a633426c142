"""The detector: faithfulness (parameter counts, graph), every preset's trace, empty inputs, checkpoints, configs."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from detector import load_model
from detector.boxes import ResidualCoder, count_points_in_boxes
from detector.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from detector.config import PRESETS, ConfigError, DensityConfig, DetectorConfig, NmsConfig, preset
from detector.dadcs import density_features
from detector.model import PopRcnn
from detector.pop_fuse import PopFuse, build_graph
from detector.pop_pool import BevBilinearPool, roi_grid_points
from detector.roi_head import decode_roi_boxes
from detector.rpn import make_anchors
from detector.stages import PointBatch
from detector.summary import main as summary_main


def few_rois(cfg: DetectorConfig, n: int = 6) -> DetectorConfig:
    """Same architecture, fewer proposals at test time: keeps the full-size presets fast on a 2-core CPU."""
    return replace(cfg, rpn=replace(cfg.rpn, nms_test=NmsConfig(512, n, 0.7)), head=replace(cfg.head, score_thresh=0.0))


def params(m: torch.nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())


# ------------------------------------------------------------------------------------------------ faithfulness


@pytest.mark.parametrize(
    ("name", "module", "expected_m"),
    [
        ("voxel_rcnn_car", None, 7.59),
        ("pop_rcnn_v_car", None, 29.32),
        ("pop_rcnn_v_release_car", None, 33.78),
        ("pop_rcnn_v", "fuse", 22.48),
        ("pop_rcnn_v_release", "fuse", 16.20),
        ("voxel_rcnn", "backbone", 0.712),
        ("pop_rcnn_v_release", "backbone", 2.695),
        ("pop_rcnn_v_release", "bev", 4.577),
    ],
)
def test_parameter_counts_match_reference(name: str, module: str | None, expected_m: float) -> None:
    model = PopRcnn(preset(name))
    n = params(model if module is None else getattr(model, module))
    assert n / 1e6 == pytest.approx(expected_m, rel=0.01)


@pytest.mark.parametrize(("depth", "width", "l4", "l3"), [(9, 400, 31.48, 22.61), (16, 216, 18.75, 13.52)])
def test_pop_fuse_width_depth_ablation_sizes(depth: int, width: int, l4: float, l3: float) -> None:
    cfg = preset(f"pop_rcnn_v_d{depth}_c{width}").fuse
    assert params(PopFuse(cfg, [32] * 4)) / 1e6 == pytest.approx(l4, rel=0.005)
    assert params(PopFuse(cfg, [32] * 3)) / 1e6 == pytest.approx(l3, rel=0.005)


def test_fuse_graph_matches_release_counts() -> None:
    g = build_graph(3, 14)
    assert len(g.order) == 42
    c = g.edge_counts()
    assert (c["shortcut_d-1"], c["shortcut_d-2"], c["shortcut_d-4"], c["shortcut_d-8"]) == (39, 36, 30, 18)
    assert (c["cross_scale"], c["in_column"], c["from_inputs"]) == (52, 28, 7)
    assert len(build_graph(4, 14).order) == 56
    # column 0 runs top-down, column 1 bottom-up
    assert g.order[:6] == ((0, 2), (0, 1), (0, 0), (1, 0), (1, 1), (1, 2))
    dense = build_graph(3, 5, "dense")
    assert len([r for r in dense.inputs[(4, 1)] if r[2] == 1 and r[1] < 4]) == 4


def test_summary_cli(capsys: pytest.CaptureFixture[str]) -> None:
    assert summary_main(["--preset", "voxel_rcnn_car"]) == 0
    out = capsys.readouterr().out
    total = next(ln for ln in out.splitlines() if ln.strip().startswith("total"))
    assert "7,586,620" in total
    assert summary_main(["--preset", "nope"]) == 2
    assert "unknown preset 'nope'" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------------ stage pieces


def test_anchors_layout() -> None:
    cfg = preset("pop_rcnn_v")
    a = make_anchors(cfg.rpn, cfg.voxel)
    assert a.shape == (200, 176, 6, 7)
    assert a.reshape(-1, 7).shape[0] == 211_200
    assert a[0, 0, 0, 0] == pytest.approx(0.0) and a[0, -1, 0, 0] == pytest.approx(70.4)
    assert a[-1, 0, 0, 1] == pytest.approx(40.0)
    assert a[0, 0, 2, 3:6].tolist() == pytest.approx([0.8, 0.6, 1.73])  # class 1 (Pedestrian), rotation 0
    assert a[0, 0, 1, 6] == pytest.approx(1.57) and a[0, 0, 0, 2] == pytest.approx(-1.78 + 0.78)


def test_roi_grid_points_inside_and_ordered() -> None:
    rois = torch.tensor([[10.0, 5.0, -1.0, 4.0, 2.0, 1.5, 0.7]])
    local, pts = roi_grid_points(rois, 4)
    assert local.shape == pts.shape == (1, 64, 3)
    assert count_points_in_boxes(pts[0], rois).item() == 64
    assert local[0, 0].tolist() == pytest.approx([-1.5, -0.75, -0.5625])
    assert local[0, 1].tolist() == pytest.approx([-1.5, -0.75, -0.1875])  # z fastest


def test_bev_bilinear_matches_brute_force() -> None:
    from detector.config import PoolLevelConfig

    pool = BevBilinearPool(PoolLevelConfig("bev", 2, mlp=(8,)), 3, (0.05, 0.05, 0.1), 8)
    bev = torch.randn(2, 3, 20, 30)
    pts = torch.tensor([[3.3, -38.1, 0.0], [0.0, -40.0, 0.0], [11.95, -39.0, 0.0]])
    bidx = torch.tensor([0, 1, 1])
    got = pool.sample(bev, pts, bidx, (0.0, -40.0, -3.0))
    for k in range(3):
        u, v = pts[k, 0] / 0.4, (pts[k, 1] + 40) / 0.4
        i0, j0 = math.floor(v), math.floor(u)
        acc = torch.zeros(3)
        for di in (0, 1):
            for dj in (0, 1):
                wgt = (1 - abs(v - (i0 + di))) * (1 - abs(u - (j0 + dj)))
                acc += wgt * bev[bidx[k], :, min(i0 + di, 19), min(j0 + dj, 29)]
        assert torch.allclose(got[k], acc, atol=1e-5)


def test_decode_roi_boxes_inverts_canonical_encoding() -> None:
    rois = torch.tensor([[20.0, -3.0, -1.0, 3.9, 1.6, 1.5, 0.9], [5.0, 7.0, -0.5, 0.8, 0.6, 1.7, -2.0]])
    gt = torch.tensor([[20.4, -2.7, -0.9, 4.1, 1.7, 1.4, 1.1], [5.1, 6.8, -0.4, 0.9, 0.5, 1.8, -1.8]])
    local = gt.clone()
    d = gt[:, :2] - rois[:, :2]
    c, s = torch.cos(-rois[:, 6]), torch.sin(-rois[:, 6])
    local[:, 0], local[:, 1] = c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1]
    local[:, 2] = gt[:, 2] - rois[:, 2]
    local[:, 6] = gt[:, 6] - rois[:, 6]
    canon = rois.clone()
    canon[:, [0, 1, 2, 6]] = 0
    back = decode_roi_boxes(ResidualCoder.encode(local, canon), rois)
    assert torch.allclose(back, gt, atol=1e-5)


def test_density_features_formulas() -> None:
    boxes = torch.tensor([[30.0, 40.0, 0.0, 4.0, 2.0, 1.5, 0.0], [3.0, 4.0, 12.0, 1.0, 1.0, 1.0, 0.0]])
    n = torch.tensor([99, 0])
    rng = (0.0, -40.0, -3.0, 70.4, 40.0, 1.0)
    f = density_features(DensityConfig("dadcs"), boxes, n, rng)
    assert f[:, 0].tolist() == pytest.approx([math.log(99.5) * 50.0, math.log(0.5) * 13.0])
    rel = density_features(DensityConfig("release"), boxes, n, rng)
    assert rel[0, 0].item() == pytest.approx(math.log10(99.5) * math.hypot(30 / 70.4, 40 / 80, 0.0))
    pdv = density_features(DensityConfig("pdv"), boxes, n, rng)
    assert pdv.shape == (2, 4) and pdv[1].tolist() == pytest.approx([math.log10(0.5), 3 / 70.4, 4 / 80, 12 / 4])
    assert density_features(DensityConfig("none"), boxes, n, rng).shape == (2, 0)


# ------------------------------------------------------------------------------------------------ every preset


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_returns_a_complete_trace(name: str, sim_frame) -> None:
    points = torch.from_numpy(sim_frame.points)
    cfg = few_rois(preset(name))
    torch.manual_seed(0)
    model = PopRcnn(cfg).eval()
    out = model.detect(points, trace=True)
    tr = out.trace
    assert tr is not None
    assert set(tr.timings) == {
        "voxelize",
        "backbone3d",
        "bev",
        "rpn",
        "pop_pool",
        "pop_fuse",
        "roi_head",
        "post_process",
    }
    assert tr.voxels.coords.shape[1] == 4 and tr.voxels.num_voxels > 0
    assert [tr.sparse.strides[k] for k in ("x_conv1", "x_conv2", "x_conv3", "x_conv4")] == [1, 2, 4, 8]
    assert tr.sparse.levels["x_conv4"].features.shape[1] == cfg.backbone.channels[3]
    assert tr.bev.features.shape == (1, cfg.bev.out_channels, 200, 176)
    assert tr.proposals.score_map.shape == (1, 200, 176)
    r = int(tr.proposals.mask.sum())
    assert r == 6 and tr.proposals.rois.shape == (1, 6, 7)
    grids = [lv.grid for lv in cfg.pool.levels]
    if cfg.pool.mode == "shared_grid":
        grids = [grids[0]] * len(grids)
    assert [lv.points.shape for lv in tr.grid.levels] == [(r, n**3, 3) for n in grids]
    assert all(lv.features.shape[:2] == (r, n**3) for lv, n in zip(tr.grid.levels, grids, strict=True))
    assert tr.fused.flat.shape == (r, model.flat_features)
    if cfg.fuse.enabled:
        assert all(f.shape[2] == cfg.fuse.out_channels for f in tr.fused.levels)
    d = tr.density
    assert d.boxes.shape == (r, 7) and d.scores.shape == (r,) and d.density.shape == (r, cfg.density.num_features)
    assert torch.equal(d.num_points, count_points_in_boxes(points[:, :3], d.boxes))
    assert torch.allclose(d.distance, d.boxes[:, :3].norm(dim=1))
    det = out.detections
    assert det.boxes.shape[1] == 7 and len(det) <= r and ((det.labels >= 1) & (det.labels <= cfg.num_classes)).all()
    assert torch.isfinite(d.scores).all() and torch.isfinite(tr.fused.flat).all()


@pytest.mark.parametrize("name", ["pop_rcnn_v_lite", "voxel_rcnn_lite"])
def test_empty_and_out_of_range_frames_give_no_detections(name: str) -> None:
    model = PopRcnn(few_rois(preset(name))).eval()
    for pts in (torch.zeros(0, 4), torch.tensor([[-10.0, 0.0, 0.0, 0.5], [100.0, 50.0, 9.0, 0.1]])):
        out = model.detect(pts, trace=True)
        assert len(out.detections) == 0
        assert out.trace is not None and out.trace.voxels.num_voxels == 0
    with pytest.raises(ValueError, match="points must be"):
        model.detect(torch.zeros(5, 3))


def test_batch_of_two_frames_matches_single_frames(scene) -> None:
    points, _ = scene
    torch.manual_seed(1)
    model = PopRcnn(few_rois(preset("voxel_rcnn_lite"), 4)).eval()
    other = points.clone()
    other[:, 1] *= -1
    with torch.no_grad():
        both = model(PointBatch.collate([points, other]))
        one = model(PointBatch.collate([other])).detections
    got = both.detections.frame(1)
    assert torch.allclose(got.boxes, one.boxes, atol=1e-4) and torch.allclose(got.scores, one.scores, atol=1e-5)


# ------------------------------------------------------------------------------------------------ checkpoints, configs


def test_checkpoint_round_trip_and_mismatch(tmp_path: Path, scene) -> None:
    points, _ = scene
    torch.manual_seed(2)
    cfg = few_rois(preset("pop_rcnn_v_lite"))
    model = PopRcnn(cfg).eval()
    path = save_checkpoint(model, tmp_path / "m.safetensors")
    assert path.is_file() and (tmp_path / "m.json").is_file()
    loaded = load_model(path)
    a, b = model.detect(points), loaded.detect(points)
    assert torch.equal(a.detections.boxes, b.detections.boxes) and torch.equal(a.detections.scores, b.detections.scores)
    with pytest.raises(CheckpointError, match=r"tensor 'backbone\.conv_input\.0\.weight' has shape"):
        load_checkpoint(path, config=preset("pop_rcnn_v"))
    with pytest.raises(CheckpointError, match="missing from the checkpoint"):
        load_checkpoint(path, config=replace(cfg, density=DensityConfig("none"), fuse=replace(cfg.fuse, depth=7)))
    (tmp_path / "m.json").unlink()  # the config in the weights' metadata still works
    assert load_checkpoint(path).cfg == model.cfg
    trunc = tmp_path / "t.safetensors"
    trunc.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(CheckpointError):
        load_checkpoint(trunc)
    bad = json.loads(model.cfg.to_json())
    bad["fuse"]["depht"] = 3
    (tmp_path / "t.json").write_text(json.dumps(bad))
    with pytest.raises(CheckpointError, match="unknown key 'depht'"):
        load_checkpoint(trunc)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "absent.safetensors")


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_config_round_trip(name: str) -> None:
    cfg = preset(name)
    assert DetectorConfig.from_dict(json.loads(cfg.to_json())) == cfg
    assert f"fuse.depth = {cfg.fuse.depth}" in cfg.describe()


def test_strict_config_loader_errors() -> None:
    d = preset("pop_rcnn_v").to_dict()
    for path, value, pattern in [
        (("fuse", "depth"), "14", r"fuse\.depth: expected an integer"),
        (("density", "mode"), "dacs", r"density\.mode: 'dacs' is not one of"),
        (("pool", "levels"), [{"source": "x_conv9", "grid": 2}], r"pool\.levels\[0\]\.source"),
        (("rpn", "nms_test", "pre_max"), 1.5, r"rpn\.nms_test\.pre_max: expected an integer"),
    ]:
        bad = json.loads(json.dumps(d))
        node = bad
        for k in path[:-1]:
            node = node[k]
        node[path[-1]] = value
        with pytest.raises(ConfigError, match=pattern):
            DetectorConfig.from_dict(bad)
    with pytest.raises(ConfigError, match="unknown key 'colour'"):
        DetectorConfig.from_dict({**d, "colour": 1})
    with pytest.raises(ConfigError, match="must equal class_names"):
        DetectorConfig.from_dict({**d, "class_names": ["Car"]})


@pytest.mark.gpu
def test_cuda_forward_matches_cpu(scene) -> None:
    points, _ = scene
    torch.manual_seed(3)
    model = PopRcnn(few_rois(preset("pop_rcnn_v_lite"))).eval()
    cpu = model.detect(points, trace=True)
    gpu = model.cuda().detect(points.cuda(), trace=True)
    assert torch.allclose(cpu.trace.density.scores, gpu.trace.density.scores.cpu(), atol=1e-4)
    assert torch.allclose(cpu.detections.boxes, gpu.detections.boxes.cpu(), atol=1e-3)
