"""OpenPCDet checkpoint import (``detector.interop.openpcdet``) against OpenPCDet's own forward of the same weights.

Reference data: ``../shared/interop/openpcdet/`` (its README.md documents every file, tensor and known difference; the
section numbers below refer to it). Every float stage must match to 1e-4 relative (max|a − b| / max|ref|); headings
only modulo 2π, because OpenPCDet does not wrap them and we do. The RoI stages are compared on the reference's own
``rois``: RoI pooling is not continuous in the box (README §8), so chained RoIs ~1e-5 m off would not tell anything.
Each model runs its forward once (module-scoped fixtures).
"""

from __future__ import annotations

import copy
import hashlib
import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
import yaml

DATA = Path(__file__).resolve().parents[2] / "shared" / "interop" / "openpcdet"
VRC = DATA / "voxel_rcnn_car"
POP = DATA / "pop_rcnn_release"

pytestmark = pytest.mark.skipif(
    not (VRC / "stages.safetensors").is_file(), reason=f"OpenPCDet reference data not found at {DATA}"
)

TOL = 1e-4
TWO_PI = 2 * math.pi
MEASURED: dict[str, float] = {}
"""Every relative difference measured in this module (printed as it is taken; ``pytest -s`` shows them)."""


# ----------------------------------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------------------------------


def rel_diff(ours: torch.Tensor, ref: torch.Tensor) -> float:
    """max|a − b| / max|ref| (absolute when the reference is all zero)."""
    a, b = ours.detach().double(), ref.detach().double()
    num = (a - b).abs().max().item() if a.numel() else 0.0
    den = b.abs().max().item() if b.numel() else 0.0
    return num / den if den > 0 else num


def assert_close(name: str, ours: torch.Tensor, ref: torch.Tensor, tol: float = TOL) -> float:
    assert tuple(ours.shape) == tuple(ref.shape), f"{name}: shape {tuple(ours.shape)} != reference {tuple(ref.shape)}"
    r = rel_diff(ours, ref)
    MEASURED[name] = r
    print(f"{name}: max relative diff {r:.3g}")
    assert r <= tol, f"{name}: max relative diff {r:.3g} > {tol:g}"
    return r


def assert_exact(name: str, ours: torch.Tensor, ref: torch.Tensor) -> None:
    assert tuple(ours.shape) == tuple(ref.shape), f"{name}: shape {tuple(ours.shape)} != reference {tuple(ref.shape)}"
    if ours.dtype.is_floating_point or ref.dtype.is_floating_point:
        ok = torch.equal(ours.double(), ref.double())
    else:
        ok = torch.equal(ours.long(), ref.long())
    if not ok:
        bad = (ours.double() != ref.double()).reshape(ours.shape[0], -1).any(dim=1).nonzero()[:5, 0].tolist()
        raise AssertionError(f"{name}: not exactly equal to the reference (first differing rows {bad})")
    MEASURED[name] = 0.0


def assert_boxes(name: str, ours: torch.Tensor, ref: torch.Tensor, tol: float = TOL) -> int:
    """x..dz to ``tol`` relative; heading equal modulo 2π to ``tol`` rad. Returns how many headings differ by a
    non-zero multiple of 2π (ours wrapped to [−π, π), OpenPCDet's not)."""
    assert tuple(ours.shape) == tuple(ref.shape), f"{name}: shape {tuple(ours.shape)} != reference {tuple(ref.shape)}"
    assert_close(f"{name} x..dz", ours[..., :6], ref[..., :6], tol)
    raw = ours[..., 6].double() - ref[..., 6].double()
    turns = torch.round(raw / TWO_PI)
    off = (raw - turns * TWO_PI).abs().max().item() if raw.numel() else 0.0
    MEASURED[f"{name} heading mod 2pi (rad)"] = off
    print(f"{name} heading (mod 2pi): max diff {off:.3g} rad")
    assert off <= tol, f"{name}: heading differs by {off:.3g} rad from a multiple of 2π (> {tol:g})"
    wrapped = torch.remainder(raw + math.pi, TWO_PI) - math.pi
    assert wrapped.abs().max().item() <= tol, f"{name}: heading differs modulo 2π by {wrapped.abs().max():.3g} rad"
    return int((turns != 0).sum())


def sorted_rows(indices: torch.Tensor, features: torch.Tensor, shape) -> tuple[torch.Tensor, torch.Tensor]:
    """Rows sorted by (b, z, y, x) (README §5.2)."""
    idx = indices.long()
    d, h, w = (int(s) for s in shape)
    key = ((idx[:, 0] * d + idx[:, 1]) * h + idx[:, 2]) * w + idx[:, 3]
    order = torch.argsort(key)
    return idx[order], features[order]


def frame_points() -> np.ndarray:
    return np.fromfile(DATA / "frame.bin", dtype=np.float32).reshape(-1, 4)


def load_stages(path: Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    if not path.is_file():
        pytest.skip(f"reference tensors not found at {path}")
    return load_file(str(path))


def base_yaml() -> dict[str, Any]:
    """voxel_rcnn_car.yaml as a plain dict (not merged with its base)."""
    return yaml.safe_load((VRC / "voxel_rcnn_car.yaml").read_text())


def write_yaml(folder: Path, name: str, cfg: dict[str, Any], dataset_yaml: Path = VRC / "kitti_dataset.yaml") -> Path:
    """Write a model yaml with a copy of its ``_BASE_CONFIG_`` beside it."""
    folder.mkdir(parents=True, exist_ok=True)
    shutil.copy(dataset_yaml, folder / "kitti_dataset.yaml")
    path = folder / name
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    return path


def narrow_yaml_dict() -> dict[str, Any]:
    """The narrow VoxelRCNN of README §3.5."""
    cfg = base_yaml()
    m = cfg["MODEL"]
    m["BACKBONE_2D"]["NUM_FILTERS"] = [8, 16]
    m["BACKBONE_2D"]["NUM_UPSAMPLE_FILTERS"] = [16, 16]
    for k in ("SHARED_FC", "CLS_FC", "REG_FC"):
        m["ROI_HEAD"][k] = [32, 32]
    for src in ("x_conv2", "x_conv3", "x_conv4"):
        m["ROI_HEAD"]["ROI_GRID_POOL"]["POOL_LAYERS"][src]["MLPS"] = [[8, 8]]
    return cfg


FPN_NECK = {
    "FPN_NAME": "giraffeneck",
    "MIN_LEVEL": 0,
    "MAX_LEVEL": 2,
    "NUM_LEVELS": 3,
    "DEPTH": 14,
    "WEIGHT_METHOD": "concat",
    "WITH_BACKSLASH": True,
    "WITH_SLASH": True,
    "WITH_SKIP_CONNECT": True,
    "SKIP_CONNECT_TYPE": "log2n",
    "DOWNSAMPLE_TYPE": "max",
    "UPSAMPLE_TYPE": "nearest",
    "APPLY_RESMAPLE_BN": True,
    "CONV_AFTER_DOWNSAMPLE": False,
    "REDUNDANT_BIAS": False,
    "FPN_CHANNELS": [32, 32, 32],
    "OUT_CHANNELS": [8, 8, 8],
}


def pop_yaml_dict() -> dict[str, Any]:
    """The narrowed POP-RCNN-V release yaml of README §10.1, built on voxel_rcnn_car.yaml."""
    cfg = base_yaml()
    m = cfg["MODEL"]
    m["BACKBONE_3D"]["NAME"] = "VoxelResBackBone8x"
    m["BACKBONE_2D"]["NUM_FILTERS"] = [16, 32]
    m["BACKBONE_2D"]["NUM_UPSAMPLE_FILTERS"] = [32, 32]
    head = m["ROI_HEAD"]
    head["NAME"] = "PGHead_V"
    for k in ("SHARED_FC", "CLS_FC", "REG_FC"):
        head[k] = [32, 32]
    for layer in head["ROI_GRID_POOL"]["POOL_LAYERS"].values():
        layer["MLPS"] = [[16, 16]]
    head["NMS_CONFIG"]["TEST"]["NMS_PRE_MAXSIZE"] = 1024
    head["NMS_CONFIG"]["TEST"]["SCORE_THRESH"] = 0.1
    head["FPN_NECK"] = dict(FPN_NECK)
    head["DENSITY_CONFIDENCE"] = {"ENABLED": True, "ADD_SHARED_FEATURES": True}
    m["POST_PROCESSING"]["SCORE_THRESH"] = 0.1
    return cfg


def merged(cfg: dict[str, Any]) -> dict[str, Any]:
    """A model yaml dict merged with kitti_dataset.yaml, as read_openpcdet_yaml would (for config-only tests)."""
    from detector.interop.openpcdet import read_openpcdet_yaml

    base, _ = read_openpcdet_yaml(VRC / "kitti_dataset.yaml")
    out = copy.deepcopy(cfg)
    data = out["DATA_CONFIG"]
    data.pop("_BASE_CONFIG_", None)
    out["DATA_CONFIG"] = {**copy.deepcopy(base), **data}
    return out


def roi_stages(model, trace, rois: torch.Tensor) -> dict[str, Any]:
    """Our RoI stages run on given (R, 7) RoIs of frame 0."""
    from detector.roi_head import decode_roi_boxes

    r = rois.shape[0]
    with torch.no_grad():
        grid = model.pool(rois, torch.zeros(r, dtype=torch.long), trace.sparse, trace.bev)
        fused = model._fuse(grid, keep_nodes=False)
        shared = model.head.shared(fused.flat)
        reg = model.head.reg_pred(model.head.reg(shared))
        out = {"grid": grid, "fused": fused, "shared": shared, "reg": reg, "boxes": decode_roi_boxes(reg, rois)}
        if model.cfg.density.num_features == 0:
            out["cls"] = model.head.cls_pred(model.head.cls(shared))
    return out


def dense_decoded(model, proposals) -> torch.Tensor:
    """Our decoded anchor boxes (1, N, 7) from the dense-head maps (what Rpn.forward feeds the proposal layer)."""
    from detector.rpn import decode_boxes

    n = model.rpn.anchors.shape[0]
    return decode_boxes(
        proposals.box_preds.reshape(1, -1, 7), proposals.dir_preds.reshape(1, n, -1), model.rpn.anchors, model.cfg.rpn
    )


def crop(bev: torch.Tensor) -> torch.Tensor:
    """The window of README §5.1."""
    return bev[:, :, 84:116, 0:32]


# ----------------------------------------------------------------------------------------------------------------------
# fixtures: one forward per model
# ----------------------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def points() -> np.ndarray:
    return frame_points()


@pytest.fixture(scope="module")
def full(points):
    """The full-size Voxel-RCNN: model, conversion, traced output on frame.bin, RoI stages on the stored rois."""
    from detector.interop.openpcdet import load_openpcdet

    ref = load_stages(VRC / "stages.safetensors")
    model, conv = load_openpcdet(VRC / "checkpoint_epoch_80.pth", VRC / "voxel_rcnn_car.yaml")
    out = model.detect(points, trace=True)
    roi = roi_stages(model, out.trace, ref["rois"][0])
    return {"model": model, "conv": conv, "out": out, "ref": ref, "roi": roi}


@pytest.fixture(scope="module")
def narrow_yaml(tmp_path_factory) -> Path:
    return write_yaml(tmp_path_factory.mktemp("narrow"), "voxel_rcnn_car_narrow.yaml", narrow_yaml_dict())


@pytest.fixture(scope="module")
def narrow(points, narrow_yaml):
    """The narrow Voxel-RCNN from both narrow files; the forward runs on the spconv-1.x one."""
    from detector.interop.openpcdet import load_openpcdet

    ref = load_stages(VRC / "stages_narrow.safetensors")
    m1, c1 = load_openpcdet(VRC / "checkpoint_spconv1.pth", narrow_yaml)
    m2, c2 = load_openpcdet(VRC / "model_state_only.pth", narrow_yaml)
    out = m1.detect(points, trace=True)
    roi = roi_stages(m1, out.trace, ref["rois"][0])
    return {"m1": m1, "c1": c1, "m2": m2, "c2": c2, "out": out, "ref": ref, "roi": roi}


@pytest.fixture(scope="module")
def pop(points, tmp_path_factory):
    """The narrowed POP-RCNN-V release."""
    from detector.interop.openpcdet import load_openpcdet

    ref = load_stages(POP / "stages.safetensors")
    idx = load_stages(VRC / "stages.safetensors")
    yml = write_yaml(tmp_path_factory.mktemp("pop"), "pop_rcnn_v.yaml", pop_yaml_dict(), POP / "kitti_dataset.yaml")
    model, conv = load_openpcdet(POP / "checkpoint_epoch_80.pth", yml)
    out = model.detect(points, trace=True)
    roi = roi_stages(model, out.trace, ref["rois"][0])
    return {"model": model, "conv": conv, "out": out, "ref": ref, "idx": idx, "roi": roi, "yaml": yml}


def check_sparse_levels(trace, ref: dict[str, torch.Tensor], idx: dict[str, torch.Tensor], prefix: str) -> None:
    """x_conv1 in voxel order; x_conv2..4 and conv_out sorted by (b, z, y, x) (README §5.2)."""
    lv = trace.sparse.levels
    assert_exact("x_conv1 indices", lv["x_conv1"].indices, idx["voxel_coords"])
    assert_close(f"{prefix}x_conv1 features", lv["x_conv1"].features, ref["multi_scale_3d_features.x_conv1.features"])
    names = {
        "x_conv2": "multi_scale_3d_features.x_conv2",
        "x_conv3": "multi_scale_3d_features.x_conv3",
        "x_conv4": "multi_scale_3d_features.x_conv4",
        "conv_out": "encoded_spconv_tensor",
    }
    for ours, theirs in names.items():
        st = lv[ours]
        shape = tuple(int(s) for s in idx[f"{theirs}.spatial_shape"])
        assert tuple(st.spatial_shape) == shape, f"{ours}: spatial shape {st.spatial_shape} != reference {shape}"
        oi, of = sorted_rows(st.indices, st.features, shape)
        ri, rf = sorted_rows(idx[f"{theirs}.indices"], ref[f"{theirs}.features"], shape)
        assert oi.shape == ri.shape, f"{ours}: {oi.shape[0]} active sites, reference {ri.shape[0]}"
        assert torch.equal(oi, ri), f"{ours}: the set of active sites differs from the reference"
        assert_close(f"{prefix}{ours} features (sorted)", of, rf)


# ----------------------------------------------------------------------------------------------------------------------
# 1. the full-size Voxel-RCNN
# ----------------------------------------------------------------------------------------------------------------------


def test_voxel_rcnn_full_checkpoint_conversion(full):
    model, conv = full["model"], full["conv"]
    n = sum(p.numel() for p in model.parameters())
    assert n == 7_586_620, f"parameter count {n:,} != OpenPCDet's 7,586,620"
    assert conv.spconv_layout == "KRSC", f"detected spconv layout {conv.spconv_layout!r}, the file is spconv >= 2.2"
    assert not model.training, "load_openpcdet must return an eval-mode model"
    assert conv.base_configs and Path(conv.base_configs[0]).name == "kitti_dataset.yaml", conv.base_configs


def test_voxel_rcnn_voxels_and_sparse_backbone(full):
    out, ref = full["out"], full["ref"]
    v = out.trace.voxels
    assert_exact("voxel_coords", v.coords, ref["voxel_coords"])
    assert_exact("voxel_num_points", v.num_points, ref["voxel_num_points"])
    assert_exact("voxels", v.point_buffer, ref["voxels"])
    assert_exact("voxel_features", v.features, ref["voxel_features"])
    check_sparse_levels(out.trace, ref, ref, "")


def test_voxel_rcnn_bev_and_dense_head(full):
    model, out, ref = full["model"], full["out"], full["ref"]
    tr = out.trace
    assert tuple(tr.bev.spatial.shape) == (1, 256, 200, 176), f"BEV map shape {tuple(tr.bev.spatial.shape)}"
    assert_close("spatial_features.crop", crop(tr.bev.spatial), ref["spatial_features.crop"])
    assert_close("spatial_features_2d.crop", crop(tr.bev.features), ref["spatial_features_2d.crop"])
    p = tr.proposals
    assert_close("dense_head.cls_preds", p.cls_preds, ref["dense_head.cls_preds"])
    assert_close("dense_head.box_preds", p.box_preds, ref["dense_head.box_preds"])
    assert_close("dense_head.dir_cls_preds", p.dir_preds, ref["dense_head.dir_cls_preds"])
    # OpenPCDet does not wrap the dense head's headings either ([0.785, 7.07)): compared as they are
    assert_close("dense_head.batch_box_preds", dense_decoded(model, p), ref["dense_head.batch_box_preds"])
    assert_close("dense_head.batch_cls_preds", p.cls_preds.reshape(1, -1, 1), ref["dense_head.batch_cls_preds"])


def test_voxel_rcnn_anchors_are_openpcdets_arange(full):
    model = full["model"]
    anchors = model.rpn.anchors.reshape(200, 176, 2, 7)
    x_min, y_min, _, x_max, y_max, _ = model.cfg.voxel.point_cloud_range
    ax = torch.arange(x_min, x_max + 1e-5, step=(x_max - x_min) / (176 - 1), dtype=torch.float32)
    ay = torch.arange(y_min, y_max + 1e-5, step=(y_max - y_min) / (200 - 1), dtype=torch.float32)
    assert ax.numel() == 176 and ay.numel() == 200
    assert torch.equal(anchors[0, :, 0, 0], ax), "anchor x centres differ from OpenPCDet's float arange"
    assert torch.equal(anchors[:, 0, 0, 1], ay), "anchor y centres differ from OpenPCDet's float arange"
    assert torch.equal(anchors[..., 0], ax[None, :, None].expand(200, 176, 2)), "x centres vary along y/rotation"
    assert torch.allclose(anchors[..., 2], torch.tensor(-1.0)), "anchor z must be -1.78 + 1.56 / 2"
    # the documented difference (README §8): linspace is not what OpenPCDet computes
    dx = (torch.linspace(x_min, x_max, 176) - ax).abs().max().item()
    dy = (torch.linspace(y_min, y_max, 200) - ay).abs().max().item()
    MEASURED["anchors linspace - arange x (m)"], MEASURED["anchors linspace - arange y (m)"] = dx, dy
    print(f"anchors: linspace differs from arange by {dx:.3g} m in x, {dy:.3g} m in y")
    assert 0 < dx <= 2e-5, f"linspace vs arange in x: {dx:.3g} m (README: 7.6e-6 m)"
    assert dy <= 2e-5, f"linspace vs arange in y: {dy:.3g} m (README: 1.9e-6 m)"


def test_voxel_rcnn_proposals(full):
    out, ref = full["out"], full["ref"]
    p = out.trace.proposals
    assert int(p.mask.sum()) == 100, f"{int(p.mask.sum())} proposals, OpenPCDet keeps 100"
    assert_close("rois", p.rois, ref["rois"])
    assert_close("roi_scores (raw logits)", p.roi_scores, ref["roi_scores"])
    assert_exact("roi_labels", p.roi_labels, ref["roi_labels"])


def test_voxel_rcnn_roi_head_on_stored_rois(full):
    ref, roi = full["ref"], full["roi"]
    levels = roi["grid"].levels
    assert [lv.features.shape[1:] for lv in levels] == [torch.Size([216, 32])] * 3, [lv.features.shape for lv in levels]
    pooled = torch.cat([lv.features for lv in levels], dim=2)
    assert_close("roi_head.pooled_features", pooled, ref["roi_head.pooled_features"])
    assert_close("roi_head.shared_features", roi["shared"], ref["roi_head.shared_features"])
    assert_close("roi_head.rcnn_cls", roi["cls"], ref["roi_head.rcnn_cls"])
    assert_close("roi_head.rcnn_reg", roi["reg"], ref["roi_head.rcnn_reg"])
    wrapped = assert_boxes("roi_head.batch_box_preds", roi["boxes"][None], ref["roi_head.batch_box_preds"])
    h = roi["boxes"][:, 6]
    assert bool(((h >= -math.pi) & (h < math.pi)).all()), "our refined headings must lie in [-pi, pi)"
    assert wrapped > 0, "some reference headings lie above pi (README §6.5): the 2π-multiple check is not exercised"


def test_voxel_rcnn_final_detections(full):
    out, ref = full["out"], full["ref"]
    det = out.detections
    assert len(det) == 19, f"{len(det)} detections, OpenPCDet has 19"
    assert_close("pred_scores", det.scores, ref["pred_scores"])
    assert_boxes("pred_boxes", det.boxes, ref["pred_boxes"])
    assert_exact("pred_labels", det.labels, ref["pred_labels"])


def test_short_proposal_lists_are_not_zero_padded(full, points):
    """README §8 "zero-padded RoIs": when NMS keeps fewer than NMS_POST_MAXSIZE proposals, OpenPCDet pads them with
    all-zero boxes and runs the head on those; we drop them, so the head sees only real proposals. On the fixture frame
    both agree (100 of 100 slots filled); with NMS_PRE_MAXSIZE 60 fewer than 100 survive and the difference shows."""
    from dataclasses import replace

    from detector.config import NmsConfig
    from detector.model import PopRcnn

    base = full["model"]
    cfg = replace(base.cfg, rpn=replace(base.cfg.rpn, nms_test=NmsConfig(60, 100, 0.7)))
    model = PopRcnn(cfg).eval()
    model.load_state_dict(base.state_dict())
    tr = model.detect(points, trace=True).trace
    kept = int(tr.proposals.mask.sum())
    assert 0 < kept <= 60, f"{kept} proposals from 60 candidates"
    assert tr.density.logits.shape[0] == kept, "the RoI head ran on padding"
    assert (tr.proposals.rois[0, kept:] == 0).all(), "the unused slots of the padded (B, P, 7) array are zeros"
    assert (tr.grid.rois[:, 3:6] > 0).all(), "a size-0 padding box reached RoI pooling"


# ----------------------------------------------------------------------------------------------------------------------
# 2. the narrow variants (spconv 1.x training checkpoint, bare state dict)
# ----------------------------------------------------------------------------------------------------------------------


def assert_same_state(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor], what: str) -> None:
    assert a.keys() == b.keys(), f"{what}: different tensor names"
    diff = [k for k in a if a[k].dtype != b[k].dtype or not torch.equal(a[k], b[k])]
    assert not diff, f"{what}: {len(diff)} tensors differ, first {diff[:3]}"


def test_narrow_files_convert_bit_identically(narrow):
    assert narrow["c1"].spconv_layout == "RSCK", f"checkpoint_spconv1.pth detected as {narrow['c1'].spconv_layout}"
    assert narrow["c2"].spconv_layout == "KRSC", f"model_state_only.pth detected as {narrow['c2'].spconv_layout}"
    n = sum(p.numel() for p in narrow["m1"].parameters())
    assert n == 921_364, f"narrow parameter count {n:,} != 921,364"
    assert_same_state(narrow["m1"].state_dict(), narrow["m2"].state_dict(), "spconv1 vs bare state dict")


def test_narrow_end_to_end(narrow):
    out, ref, roi = narrow["out"], narrow["ref"], narrow["roi"]
    tr = out.trace
    assert_close("narrow spatial_features_2d.crop", crop(tr.bev.features), ref["spatial_features_2d.crop"])
    assert_close("narrow dense_head.cls_preds", tr.proposals.cls_preds, ref["dense_head.cls_preds"])
    assert_close("narrow rois", tr.proposals.rois, ref["rois"])
    assert_close("narrow roi_scores", tr.proposals.roi_scores, ref["roi_scores"])
    assert_exact("narrow roi_labels", tr.proposals.roi_labels, ref["roi_labels"])
    assert_close("narrow roi_head.rcnn_cls (stored rois)", roi["cls"], ref["roi_head.rcnn_cls"])
    assert_close("narrow roi_head.rcnn_reg (stored rois)", roi["reg"], ref["roi_head.rcnn_reg"])
    assert_boxes("narrow roi_head.batch_box_preds (stored rois)", roi["boxes"][None], ref["roi_head.batch_box_preds"])
    det = out.detections
    assert len(det) == 6, f"{len(det)} narrow detections, OpenPCDet has 6"
    assert_close("narrow pred_scores", det.scores, ref["pred_scores"])
    assert_boxes("narrow pred_boxes", det.boxes, ref["pred_boxes"])
    assert_exact("narrow pred_labels", det.labels, ref["pred_labels"])


# ----------------------------------------------------------------------------------------------------------------------
# 3. a layout held out of the fixture: spconv 2.0/2.1 (RSKC), with different weights
# ----------------------------------------------------------------------------------------------------------------------


def test_spconv2_0_layout_held_out(narrow, narrow_yaml, points, tmp_path):
    from detector.interop.openpcdet import load_openpcdet

    state = torch.load(VRC / "model_state_only.pth", map_location="cpu", weights_only=True)
    g = torch.Generator().manual_seed(1234)
    perturbed = {}
    for k, v in state.items():
        if v.dtype.is_floating_point:  # a "different seed" model: every float tensor scaled by U(0.8, 1.2)
            v = v * (0.8 + 0.4 * torch.rand(v.shape, generator=g))
        perturbed[k] = v
    n5 = sum(v.dim() == 5 for v in perturbed.values())
    assert n5 == 12, f"{n5} sparse-conv weights in the narrow state (README: 12)"
    rskc = {k: v.permute(1, 2, 3, 0, 4).contiguous() if v.dim() == 5 else v for k, v in perturbed.items()}
    ckpt = {"model_state": rskc, "epoch": 1, "it": 2, "version": "pcdet+0.6.0+x"}
    torch.save(ckpt, tmp_path / "rskc.pth")
    torch.save(perturbed, tmp_path / "krsc.pth")

    m_rskc, c_rskc = load_openpcdet(tmp_path / "rskc.pth", narrow_yaml)
    m_krsc, c_krsc = load_openpcdet(tmp_path / "krsc.pth", narrow_yaml)
    assert c_rskc.spconv_layout == "RSKC", f"the spconv 2.0/2.1 file was detected as {c_rskc.spconv_layout}"
    assert c_krsc.spconv_layout == "KRSC", f"the spconv >= 2.2 file was detected as {c_krsc.spconv_layout}"
    s_rskc, s_krsc = m_rskc.state_dict(), m_krsc.state_dict()
    assert_same_state(s_rskc, s_krsc, "RSKC vs KRSC conversion")
    # the perturbation reached the model (every float tensor changed, the sparse weights included)
    orig = narrow["m2"].state_dict()
    same = [k for k, v in s_krsc.items() if v.dtype.is_floating_point and torch.equal(v, orig[k])]
    assert not same, f"perturbed tensors equal the original narrow weights: {same[:3]}"
    a, b = m_rskc.detect(points).detections, m_krsc.detect(points).detections
    assert len(a) == len(b), f"{len(a)} vs {len(b)} detections"
    for f in ("boxes", "scores", "labels"):
        assert torch.equal(getattr(a, f), getattr(b, f)), f"detections differ in {f} between RSKC and KRSC"


# ----------------------------------------------------------------------------------------------------------------------
# 4. convert → save → load
# ----------------------------------------------------------------------------------------------------------------------


def test_convert_save_load_roundtrip(full, points, tmp_path):
    from safetensors import safe_open

    from detector.checkpoint import load_checkpoint
    from detector.interop.openpcdet import convert_openpcdet

    ckpt = VRC / "checkpoint_epoch_80.pth"
    path, conv = convert_openpcdet(ckpt, VRC / "voxel_rcnn_car.yaml", tmp_path / "model.safetensors")
    assert path == tmp_path / "model.safetensors" and path.is_file(), f"converted checkpoint written to {path}"
    loaded = load_checkpoint(path)
    assert loaded.cfg == full["model"].cfg, "the loaded config differs from the converted one"
    assert_same_state(loaded.state_dict(), full["model"].state_dict(), "loaded vs converted")
    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata()
    sha = hashlib.sha256(ckpt.read_bytes()).hexdigest()
    assert meta.get("source_sha256") == sha, f"source_sha256 {meta.get('source_sha256')!r} != {sha}"
    assert conv.source_sha256 == sha
    assert meta.get("openpcdet_yaml") == "voxel_rcnn_car.yaml", meta.get("openpcdet_yaml")
    assert meta.get("spconv_layout") == "KRSC", meta.get("spconv_layout")
    a, b = loaded.detect(points).detections, full["out"].detections
    for f in ("boxes", "scores", "labels"):
        assert torch.equal(getattr(a, f), getattr(b, f)), f"detections of the loaded checkpoint differ in {f}"


# ----------------------------------------------------------------------------------------------------------------------
# 5. where _BASE_CONFIG_ is found
# ----------------------------------------------------------------------------------------------------------------------


def test_base_config_found_through_cfg_root_and_parents(tmp_path):
    from detector.interop.openpcdet import OpenPcdetError, config_from_openpcdet, read_openpcdet_yaml

    tools = tmp_path / "tools"
    (tools / "cfgs" / "kitti_models").mkdir(parents=True)
    (tools / "cfgs" / "dataset_configs").mkdir(parents=True)
    model_yaml = tools / "cfgs" / "kitti_models" / "voxel_rcnn_car.yaml"
    shutil.copy(VRC / "voxel_rcnn_car.yaml", model_yaml)
    shutil.copy(VRC / "kitti_dataset.yaml", tools / "cfgs" / "dataset_configs" / "kitti_dataset.yaml")
    beside, beside_used = read_openpcdet_yaml(VRC / "voxel_rcnn_car.yaml")
    assert [Path(u) for u in beside_used] == [VRC / "kitti_dataset.yaml"], beside_used
    expected_base = tools / "cfgs" / "dataset_configs" / "kitti_dataset.yaml"

    with_root, used = read_openpcdet_yaml(model_yaml, cfg_root=tools)
    assert [Path(u).resolve() for u in used] == [expected_base.resolve()], used
    assert with_root == beside, "the merged config through --cfg-root differs from the beside-the-yaml one"
    no_root, used = read_openpcdet_yaml(model_yaml)
    assert [Path(u).resolve() for u in used] == [expected_base.resolve()], used
    assert no_root == beside, "the merged config found through the yaml's parents differs"
    assert with_root["DATA_CONFIG"]["POINT_CLOUD_RANGE"] == [0, -40, -3, 70.4, 40, 1]
    assert "_BASE_CONFIG_" not in with_root["DATA_CONFIG"]
    config_from_openpcdet(with_root)  # and it translates

    lonely = tmp_path / "lonely" / "voxel_rcnn_car.yaml"
    lonely.parent.mkdir()
    shutil.copy(VRC / "voxel_rcnn_car.yaml", lonely)
    with pytest.raises(OpenPcdetError, match="--cfg-root") as e:
        read_openpcdet_yaml(lonely)
    assert "kitti_dataset.yaml" in str(e.value), f"the message should name the base file: {e.value}"
    with pytest.raises(OpenPcdetError, match="not found"):
        read_openpcdet_yaml(lonely, cfg_root=tmp_path / "lonely")


# ----------------------------------------------------------------------------------------------------------------------
# 6. the POP-RCNN release
# ----------------------------------------------------------------------------------------------------------------------


def test_pop_release_conversion(pop):
    model, conv = pop["model"], pop["conv"]
    n = sum(p.numel() for p in model.parameters())
    assert n == 3_236_564, f"POP-RCNN release parameter count {n:,} != 3,236,564"
    assert conv.spconv_layout == "KRSC", conv.spconv_layout
    assert model.cfg.fuse.enabled and model.cfg.fuse.depth == 14 and model.cfg.fuse.shortcuts == "log2n"
    assert model.cfg.density.mode == "release", model.cfg.density.mode
    assert not any("ADD_SHARED_FEATURES" in n for n in conv.notes), f"ADD_SHARED_FEATURES is given: {conv.notes}"


def test_pop_release_backbone_bev_and_rpn(pop):
    out, ref, idx = pop["out"], pop["ref"], pop["idx"]
    tr = out.trace
    assert_exact("pop voxel_coords (voxel_rcnn_car's)", tr.voxels.coords, idx["voxel_coords"])
    assert_exact("pop voxel_features", tr.voxels.features, ref["voxel_features"])
    check_sparse_levels(tr, ref, idx, "pop ")
    assert_close("pop spatial_features.crop", crop(tr.bev.spatial), ref["spatial_features.crop"])
    assert_close("pop spatial_features_2d.crop", crop(tr.bev.features), ref["spatial_features_2d.crop"])
    assert_close("pop dense_head.cls_preds", tr.proposals.cls_preds, ref["dense_head.cls_preds"])
    assert int(tr.proposals.mask.sum()) == 100
    assert_close("pop rois", tr.proposals.rois, ref["rois"])
    assert_close("pop roi_scores", tr.proposals.roi_scores, ref["roi_scores"])
    assert_exact("pop roi_labels", tr.proposals.roi_labels, ref["roi_labels"])


def test_pop_release_roi_head_on_stored_rois(pop):
    ref, roi = pop["ref"], pop["roi"]
    levels = roi["grid"].levels
    assert len(levels) == 3
    for i, lv in enumerate(levels):
        assert_close(f"pop roi_head.pooled_features_list.{i}", lv.features, ref[f"roi_head.pooled_features_list.{i}"])
    fpn = ref["roi_head.fpn_features"]
    fused = roi["fused"].levels
    assert len(fused) == 3
    for i, f in enumerate(fused):
        assert_close(f"pop roi_head.fpn_features level {i}", f, fpn[:, :, i * 216 : (i + 1) * 216].permute(0, 2, 1))
    assert_close("pop roi_head.shared_features", roi["shared"], ref["roi_head.shared_features"])
    assert_close("pop roi_head.rcnn_reg", roi["reg"], ref["roi_head.rcnn_reg"])
    assert_boxes("pop roi_head.batch_box_preds", roi["boxes"][None], ref["roi_head.batch_box_preds"])


def read_fpn_graph() -> list[tuple[int, int, bool, list[str], str]]:
    rows = []
    for line in (POP / "fpn_graph.txt").read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        n, _gid, level, is_out, ins, widths = line.split("\t")
        rows.append((int(n), int(level), is_out == "1", ins.split(","), widths))
    return rows


def test_release_input_order_matches_fpn_graph():
    from detector.interop.openpcdet import release_input_order
    from detector.pop_fuse import build_graph

    graph = build_graph(3, 14, "log2n")
    rows = read_fpn_graph()
    assert [r[0] for r in rows] == list(range(45)), "fpn_graph.txt should list fnodes 0..44"
    assert len(graph.order) == 42, f"{len(graph.order)} internal nodes, the release has 42"

    def ref_of(name: str):
        if name.startswith("in"):
            return ("in", 0, int(name[2:]))
        assert name.startswith("fnode."), name
        return ("node", *graph.order[int(name.split(".")[1])])

    for n, level, is_out, ins, widths in rows:
        if n >= 42:  # the output node of level n − 42, fed by the last column's node of that level
            assert is_out and level == n - 42, f"fnode {n}: level {level}, is_out {is_out}"
            assert [ref_of(i) for i in ins] == [("node", 13, level)], f"fnode {n} inputs {ins}"
            continue
        node = graph.order[n]
        assert not is_out, f"fnode {n} is not an output node"
        assert level == node[1], f"fnode {n}: level {level} in the file, {node} here"
        expected = tuple(ref_of(i) for i in ins)
        got = release_input_order(graph, node)
        assert got == expected, f"fnode {n} {node}: release order {got}, fpn_graph.txt {expected}"
        width = sum(16 if r[0] == "in" else 32 for r in expected)
        assert widths == f"{width}->32", f"fnode {n}: Conv1d {widths}, inputs add up to {width}"


def test_pop_release_density_confidence_fields(pop, tmp_path):
    from detector.interop.openpcdet import OpenPcdetError, load_openpcdet

    cfg = pop_yaml_dict()
    del cfg["MODEL"]["ROI_HEAD"]["DENSITY_CONFIDENCE"]["ADD_SHARED_FEATURES"]  # the yaml as released
    yml = write_yaml(tmp_path / "released", "pop_rcnn_v.yaml", cfg, POP / "kitti_dataset.yaml")
    model, conv = load_openpcdet(POP / "checkpoint_epoch_80.pth", yml)
    assert any("ADD_SHARED_FEATURES" in n for n in conv.notes), f"no note on ADD_SHARED_FEATURES: {conv.notes}"
    assert_same_state(model.state_dict(), pop["model"].state_dict(), "missing vs True ADD_SHARED_FEATURES")

    cfg["MODEL"]["ROI_HEAD"]["DENSITY_CONFIDENCE"]["ADD_SHARED_FEATURES"] = False
    yml = write_yaml(tmp_path / "false", "pop_rcnn_v.yaml", cfg, POP / "kitti_dataset.yaml")
    with pytest.raises(OpenPcdetError, match="ADD_SHARED_FEATURES"):
        load_openpcdet(POP / "checkpoint_epoch_80.pth", yml)


# ----------------------------------------------------------------------------------------------------------------------
# 7. yaml strictness
# ----------------------------------------------------------------------------------------------------------------------


def test_yaml_unknown_field_is_named():
    from detector.interop.openpcdet import OpenPcdetError, config_from_openpcdet

    cfg = merged(base_yaml())
    cfg["MODEL"]["ROI_HEAD"]["FOO"] = 1
    with pytest.raises(OpenPcdetError, match=r"MODEL\.ROI_HEAD\.FOO"):
        config_from_openpcdet(cfg)
    cfg = merged(base_yaml())
    cfg["MODEL"]["ROI_HEAD"]["ROI_GRID_POOL"]["POOL_LAYERS"]["x_conv3"]["BAR"] = True
    with pytest.raises(OpenPcdetError, match=r"MODEL\.ROI_HEAD\.ROI_GRID_POOL\.POOL_LAYERS\.x_conv3\.BAR"):
        config_from_openpcdet(cfg)


def test_yaml_unsupported_value_is_named():
    from detector.interop.openpcdet import OpenPcdetError, config_from_openpcdet

    cfg = merged(base_yaml())
    cfg["MODEL"]["BACKBONE_3D"]["NAME"] = "PillarBackBone"
    with pytest.raises(OpenPcdetError) as e:
        config_from_openpcdet(cfg)
    msg = str(e.value)
    assert "MODEL.BACKBONE_3D.NAME" in msg and "PillarBackBone" in msg, f"field or value not named: {msg}"
    cfg = merged(base_yaml())
    cfg["MODEL"]["POST_PROCESSING"]["NMS_CONFIG"]["MULTI_CLASSES_NMS"] = True
    with pytest.raises(OpenPcdetError, match=r"MODEL\.POST_PROCESSING\.NMS_CONFIG\.MULTI_CLASSES_NMS"):
        config_from_openpcdet(cfg)


def test_yaml_training_only_sections_are_listed():
    from detector.interop.openpcdet import config_from_openpcdet

    conv = config_from_openpcdet(merged(base_yaml()))
    for name in ("OPTIMIZATION", "DATA_CONFIG.DATA_AUGMENTOR", "MODEL.DENSE_HEAD.LOSS_CONFIG"):
        assert name in conv.training_only, f"{name} not listed as training-only: {conv.training_only}"
    for name in ("MODEL.ROI_HEAD.LOSS_CONFIG", "MODEL.POST_PROCESSING.RECALL_THRESH_LIST"):
        assert name in conv.training_only, f"{name} not listed as training-only: {conv.training_only}"
    assert conv.config.data.fov_points_only, "FOV_POINTS_ONLY: True should be carried into the config"


# ----------------------------------------------------------------------------------------------------------------------
# 8. bad checkpoints
# ----------------------------------------------------------------------------------------------------------------------


class _NotAWeight:
    """A custom class: its pickle needs code to load, which weights_only refuses."""

    def __init__(self) -> None:
        self.value = 3


def test_bad_checkpoints_are_refused(tmp_path):
    from detector.interop.openpcdet import OpenPcdetError, load_openpcdet, read_openpcdet_state

    evil = tmp_path / "evil.pth"
    for obj in (_NotAWeight(), {"model_state": {"w": torch.zeros(1)}, "extra": _NotAWeight()}):
        torch.save(obj, evil)
        with pytest.raises(OpenPcdetError) as e:
            read_openpcdet_state(evil)
        msg = str(e.value)
        assert "pickle" in msg and "_NotAWeight" in msg and "weights_only" in msg, (
            f"a pickle that needs code should be refused as such, naming the class: {msg}"
        )

    text = tmp_path / "x.pth"
    text.write_text("this is a text file, not a checkpoint\n")
    with pytest.raises(OpenPcdetError, match="not a PyTorch checkpoint"):
        read_openpcdet_state(text)

    with pytest.raises(OpenPcdetError, match="another yaml") as e:
        load_openpcdet(VRC / "checkpoint_spconv1.pth", VRC / "voxel_rcnn_car.yaml")
    assert "tensor '" in str(e.value), f"the message should name a tensor: {e.value}"

    for i, obj in enumerate([{"epoch": 80, "it": 148480}, {}, {"model_state": {}}, [1, 2]]):
        p = tmp_path / f"no_tensors_{i}.pth"
        torch.save(obj, p)
        with pytest.raises(OpenPcdetError):
            read_openpcdet_state(p)
    with pytest.raises(OpenPcdetError, match="no such checkpoint"):
        read_openpcdet_state(tmp_path / "missing.pth")


# ----------------------------------------------------------------------------------------------------------------------
# 9. one source pooled at two radii (Voxel R-CNN's 3-class config)
# ----------------------------------------------------------------------------------------------------------------------


def three_class_yaml_dict() -> dict[str, Any]:
    cfg = base_yaml()
    cfg["CLASS_NAMES"] = ["Car", "Pedestrian", "Cyclist"]
    head = cfg["MODEL"]["DENSE_HEAD"]
    car = head["ANCHOR_GENERATOR_CONFIG"][0]
    head["ANCHOR_GENERATOR_CONFIG"] = [
        car,
        {**car, "class_name": "Pedestrian", "anchor_sizes": [[0.8, 0.6, 1.73]], "anchor_bottom_heights": [-0.6]}
        | {"matched_threshold": 0.5, "unmatched_threshold": 0.35},
        {**car, "class_name": "Cyclist", "anchor_sizes": [[1.76, 0.6, 1.73]], "anchor_bottom_heights": [-0.6]}
        | {"matched_threshold": 0.5, "unmatched_threshold": 0.35},
    ]
    gp = cfg["MODEL"]["ROI_HEAD"]["ROI_GRID_POOL"]
    gp["FEATURES_SOURCE"] = ["x_conv3", "x_conv4"]
    gp["POOL_LAYERS"] = {
        "x_conv3": {
            "MLPS": [[32, 32], [32, 32]],
            "QUERY_RANGES": [[3, 3, 3], [6, 6, 6]],
            "POOL_RADIUS": [0.6, 1.2],
            "NSAMPLE": [16, 16],
            "POOL_METHOD": "max_pool",
        },
        "x_conv4": {
            "MLPS": [[32, 32], [32, 32]],
            "QUERY_RANGES": [[2, 2, 2], [4, 4, 4]],
            "POOL_RADIUS": [0.8, 1.6],
            "NSAMPLE": [16, 16],
            "POOL_METHOD": "max_pool",
        },
    }
    return cfg


def test_one_source_pooled_at_two_radii(points):
    from dataclasses import replace

    from detector.interop.openpcdet import config_from_openpcdet
    from detector.model import PopRcnn
    from detector.pop_pool import NeighborVoxelPool
    from detector.stages import BevFeatures
    from detector.voxelize import voxelize

    cfg = config_from_openpcdet(merged(three_class_yaml_dict())).config
    assert cfg.class_names == ("Car", "Pedestrian", "Cyclist")
    assert [a.class_name for a in cfg.rpn.anchors] == list(cfg.class_names)
    assert cfg.rpn.anchors[1].size == (0.8, 0.6, 1.73) and cfg.rpn.anchors[1].bottom_z == -0.6
    expected = [("x_conv3", 0.6, 3), ("x_conv3", 1.2, 6), ("x_conv4", 0.8, 2), ("x_conv4", 1.6, 4)]
    got = [(lv.source, lv.radius, lv.query_range) for lv in cfg.pool.levels]
    assert got == expected, f"translated pool levels {got}"

    torch.manual_seed(0)
    model = PopRcnn(cfg).eval()
    assert model.rpn.head.conv_cls.out_channels == 6 * 3, "6 anchors (3 classes × 2 rotations) × 3 class logits"
    for i, (src, radius, qr) in enumerate(expected):
        pooler = model.pool.poolers[i][src]
        assert (pooler.cfg.radius, pooler.cfg.query_range, pooler.cfg.nsample) == (radius, qr, 16), (
            f"level {i} ({src}) pools with radius {pooler.cfg.radius}, range {pooler.cfg.query_range}: "
            f"expected its own {radius}, {qr}"
        )

    # cheap: backbone only, a few RoIs where the points are dense
    pts = torch.from_numpy(points)
    with torch.no_grad():
        vox = voxelize(pts, cfg.voxel, batch_index=torch.zeros(len(pts), dtype=torch.long), batch_size=1)
        sparse = model.backbone(vox)
        rois = torch.tensor(
            [
                [8.0, 0.5, -1.0, 3.9, 1.6, 1.56, 0.3],
                [12.0, -3.0, -0.8, 4.2, 1.8, 1.6, -1.2],
                [20.0, 4.0, -1.0, 1.0, 0.7, 1.7, 2.0],
            ]
        )
        r = rois.shape[0]
        dummy_bev = BevFeatures(torch.zeros(1, 1, 1, 1), torch.zeros(1, 1, 1, 1), 8)
        grid = model.pool(rois, torch.zeros(r, dtype=torch.long), sparse, dummy_bev)
        assert len(grid.levels) == 4
        feats = [lv.features for lv in grid.levels]
        assert not torch.equal(feats[0], feats[1]), "levels 0 and 1 (both x_conv3) pooled the same features"
        bidx = torch.zeros(r * 216, dtype=torch.long)
        for i, (src, _, _) in enumerate(expected):
            lv_cfg = cfg.pool.levels[i]
            solo = NeighborVoxelPool(lv_cfg, 64, cfg.voxel.voxel_size).eval()
            solo.load_state_dict(model.pool.poolers[i][src].state_dict())
            f, empty = solo(grid.levels[i].points.reshape(-1, 3), bidx, sparse)
            assert torch.equal(f.reshape(r, 216, -1), feats[i]), f"level {i}: differs from a standalone pooler"
            assert torch.equal(empty.reshape(r, 216), grid.levels[i].empty), f"level {i}: empty flags differ"
        # the check is sensitive to the settings: level 0's weights with level 1's radius/range give other features
        wrong = NeighborVoxelPool(replace(cfg.pool.levels[0], radius=1.2, query_range=6), 64, cfg.voxel.voxel_size)
        wrong.load_state_dict(model.pool.poolers[0]["x_conv3"].state_dict())
        f, empty = wrong.eval()(grid.levels[0].points.reshape(-1, 3), bidx, sparse)
        assert not torch.equal(f.reshape(r, 216, -1), feats[0]), "the radius made no difference on these RoIs"
        assert (~grid.levels[0].empty).any(), "no grid point of the test RoIs found a voxel"
