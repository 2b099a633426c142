"""OpenPCDet model yaml files → :class:`~detector.config.DetectorConfig` (half of :mod:`detector.interop.openpcdet`).

:func:`read_openpcdet_yaml` reads a yaml with OpenPCDet's ``_BASE_CONFIG_`` merge (``merge_new_config``: the base
file is loaded first, the other keys override it). The base path is relative to OpenPCDet's ``tools/``, so it is
looked up under ``cfg_root``, then under the yaml's folder and each of its parents, then beside the yaml.

:func:`config_from_openpcdet` translates the merged fields. Every field is translated, or checked to have the only
value this implementation computes, or known to act in training only (augmentation, losses, optimiser: listed in
:attr:`OpenPcdetConversion.training_only`); any other field or value is an :class:`OpenPcdetError` naming its dotted
path — nothing is silently ignored.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import yaml

from detector.config import (
    AnchorConfig,
    Backbone3dConfig,
    BevConfig,
    ConfigError,
    DataConfig,
    DensityConfig,
    DetectorConfig,
    NmsConfig,
    PoolLevelConfig,
    PopFuseConfig,
    RoiHeadConfig,
    RoiPoolConfig,
    RpnConfig,
)
from detector.model import conv_out_depth
from detector.voxelize import VoxelConfig
from detector.weights import CheckpointError

__all__ = ["OpenPcdetConversion", "OpenPcdetError", "config_from_openpcdet", "read_openpcdet_yaml"]


class OpenPcdetError(CheckpointError):
    """An OpenPCDet checkpoint or yaml that cannot be converted (one line, naming the file and the field/tensor)."""


# channels of OpenPCDet's sparse backbones are fixed in its code, not set by the yaml
_BACKBONES = {
    "VoxelBackBone8x": Backbone3dConfig(kind="plain", channels=(16, 32, 64, 64), out_channels=128),
    "VoxelResBackBone8x": Backbone3dConfig(kind="res", channels=(16, 32, 64, 128), out_channels=128),
}
_HEADS = ("VoxelRCNNHead", "PGHead_V")


@dataclass
class OpenPcdetConversion:
    """What a conversion read and decided (written into the converted checkpoint's metadata)."""

    config: DetectorConfig
    """The translated config."""
    yaml_path: str = ""
    """The model yaml."""
    base_configs: list[str] = field(default_factory=list)
    """The ``_BASE_CONFIG_`` files merged into it, as found."""
    training_only: list[str] = field(default_factory=list)
    """Fields read and recognised as acting in training only (not part of an inference model)."""
    notes: list[str] = field(default_factory=list)
    """Decisions worth telling the user (e.g. a field the release's yaml lacks)."""
    spconv_layout: str = ""
    """Layout of the file's sparse-conv weights (``KRSC``, ``RSCK`` or ``RSKC``)."""
    source_sha256: str = ""
    """SHA-256 of the checkpoint file."""


# ----------------------------------------------------------------------------------------------------------------------
# yaml
# ----------------------------------------------------------------------------------------------------------------------


def _load_yaml(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text()
    except OSError as e:
        raise OpenPcdetError(f"{path}: cannot read the yaml ({e.strerror or e})") from None
    except UnicodeDecodeError:
        raise OpenPcdetError(f"{path}: not a text (yaml) file") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark is not None else ""
        raise OpenPcdetError(f"{path}:{where} not valid yaml ({getattr(e, 'problem', None) or e})") from None
    if not isinstance(data, dict):
        raise OpenPcdetError(
            f"{path}: not an OpenPCDet config (expected a mapping at the top, got {type(data).__name__})"
        )
    return data


def _find_base(ref: str, yaml_path: Path, cfg_root: Path | None) -> Path:
    rel = Path(ref)
    candidates: list[Path] = []
    if rel.is_absolute():
        candidates.append(rel)
    else:
        if cfg_root is not None:
            candidates.append(cfg_root / rel)
        candidates += [parent / rel for parent in yaml_path.resolve().parents]
        candidates.append(yaml_path.parent / rel.name)
    for c in candidates:
        if c.is_file():
            return c
    hint = "" if cfg_root is not None else " (pass --cfg-root pointing at OpenPCDet's tools/ folder)"
    raise OpenPcdetError(f"{yaml_path}: _BASE_CONFIG_ {ref!r} not found{hint}")


def _merge(base: dict[str, Any], new: dict[str, Any], yaml_path: Path, cfg_root: Path | None, used: list[str]) -> None:
    """OpenPCDet's ``merge_new_config``: a ``_BASE_CONFIG_`` is loaded first, then the other keys override it."""
    if "_BASE_CONFIG_" in new:
        found = _find_base(str(new["_BASE_CONFIG_"]), yaml_path, cfg_root)
        used.append(str(found))
        base.update(_load_yaml(found))
    for key, val in new.items():
        if key == "_BASE_CONFIG_":
            continue
        if isinstance(val, dict):
            base.setdefault(key, {})
            if not isinstance(base[key], dict):
                base[key] = {}
            _merge(base[key], val, yaml_path, cfg_root, used)
        else:
            base[key] = val


def read_openpcdet_yaml(
    path: str | os.PathLike[str], cfg_root: str | os.PathLike[str] | None = None
) -> tuple[dict[str, Any], list[str]]:
    """The model yaml with its ``_BASE_CONFIG_`` files merged, and the base files used."""
    p = Path(path)
    if not p.is_file():
        raise OpenPcdetError(f"{p}: no such yaml file")
    root = Path(cfg_root) if cfg_root is not None else None
    if root is not None and not root.is_dir():
        raise OpenPcdetError(f"{root}: --cfg-root is not a folder")
    merged: dict[str, Any] = {}
    used: list[str] = []
    _merge(merged, _load_yaml(p), p, root, used)
    return merged, used


class _Section:
    """A yaml mapping read strictly: every key must be taken, checked or marked training-only before ``done()``."""

    def __init__(self, data: Any, path: str, where: str, conv: OpenPcdetConversion) -> None:
        if not isinstance(data, dict):
            raise OpenPcdetError(f"{where}: {path} must be a mapping, got {type(data).__name__}")
        self.data, self.path, self.where, self.conv = data, path, where, conv
        self.seen: set[str] = set()

    def name(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def fail(self, key: str, why: str) -> OpenPcdetError:
        return OpenPcdetError(f"{self.where}: {self.name(key)} {why}")

    def has(self, key: str) -> bool:
        return key in self.data

    def take(self, key: str, default: Any = ..., kind: type | tuple[type, ...] | None = None) -> Any:
        self.seen.add(key)
        if key not in self.data:
            if default is ...:
                raise self.fail(key, "is missing")
            return default
        val = self.data[key]
        if kind is not None and (not isinstance(val, kind) or (isinstance(val, bool) and bool not in _kinds(kind))):
            raise self.fail(key, f"must be {_kind_name(kind)}, got {val!r}")
        return val

    def number(self, key: str, default: Any = ...) -> float:
        return float(self.take(key, default, (int, float)))

    def integer(self, key: str, default: Any = ...) -> int:
        return int(self.take(key, default, int))

    def nums(self, key: str, n: int | None = None) -> tuple[float, ...]:
        val = self.take(key, kind=(list, tuple))
        if (n is not None and len(val) != n) or not all(
            isinstance(v, int | float) and not isinstance(v, bool) for v in val
        ):
            raise self.fail(key, f"must be a list of {n or 'some'} numbers, got {val!r}")
        return tuple(float(v) for v in val)

    def ints(self, key: str) -> tuple[int, ...]:
        val = self.take(key, kind=(list, tuple))
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in val):
            raise self.fail(key, f"must be a list of integers, got {val!r}")
        return tuple(val)

    def expect(self, key: str, allowed: Iterable[Any], default: Any = ...) -> Any:
        allowed = tuple(allowed)
        val = self.take(key, default)
        if val not in allowed:
            shown = " or ".join(repr(a) for a in allowed)
            raise self.fail(key, f"= {val!r} is not implemented here (supported: {shown})")
        return val

    def sub(self, key: str, default: Any = ...) -> _Section:
        return _Section(self.take(key, default), self.name(key), self.where, self.conv)

    def training(self, *keys: str) -> None:
        for k in keys:
            if k in self.data:
                self.seen.add(k)
                self.conv.training_only.append(self.name(k))

    def done(self) -> None:
        extra = [k for k in self.data if k not in self.seen]
        if extra:
            raise self.fail(extra[0], "is not a field this importer knows (not implemented); refusing to ignore it")


def _kinds(kind: type | tuple[type, ...]) -> tuple[type, ...]:
    return kind if isinstance(kind, tuple) else (kind,)


def _kind_name(kind: type | tuple[type, ...]) -> str:
    names = {
        int: "an integer",
        float: "a number",
        str: "a string",
        bool: "true/false",
        list: "a list",
        dict: "a mapping",
    }
    return " or ".join(names.get(k, k.__name__) for k in _kinds(kind))


def _nms(sec: _Section, *, proposal: bool) -> NmsConfig:
    sec.expect("NMS_TYPE", ["nms_gpu"])
    sec.expect("MULTI_CLASSES_NMS", [False], False)
    sec.expect("USE_FAST_NMS", [False], False)
    if proposal:
        sec.take("SCORE_THRESH", 0.0, (int, float))  # present in OpenPCDet's yaml, never read by proposal_layer
    cfg = NmsConfig(sec.integer("NMS_PRE_MAXSIZE"), sec.integer("NMS_POST_MAXSIZE"), sec.number("NMS_THRESH"))
    sec.done()
    return cfg


def config_from_openpcdet(cfg: dict[str, Any], where: str = "yaml", name: str = "openpcdet") -> OpenPcdetConversion:
    """Translate a merged OpenPCDet config (see the module docstring); raises :class:`OpenPcdetError`."""
    conv = OpenPcdetConversion(config=DetectorConfig())
    top = _Section(cfg, "", where, conv)
    names = top.take("CLASS_NAMES", kind=list)
    if not names or not all(isinstance(n, str) for n in names):
        raise top.fail("CLASS_NAMES", f"must be a list of class names, got {names!r}")
    top.training("OPTIMIZATION")

    # --- DATA_CONFIG
    data = top.sub("DATA_CONFIG")
    data.take("DATASET", "KittiDataset", str)
    data.training("DATA_PATH", "DATA_SPLIT", "INFO_PATH", "GET_ITEM_LIST", "DATA_AUGMENTOR")
    pc_range = data.nums("POINT_CLOUD_RANGE", 6)
    fov = data.take("FOV_POINTS_ONLY", False, bool)
    enc = data.sub("POINT_FEATURE_ENCODING")
    enc.expect("encoding_type", ["absolute_coordinates_encoding"])
    xyzi = ["x", "y", "z", "intensity"]
    enc.expect("used_feature_list", [xyzi])
    src = enc.take("src_feature_list", kind=list)
    if src[:4] != xyzi:
        raise enc.fail("src_feature_list", f"= {src!r}: the first four columns must be {xyzi}")
    enc.done()
    voxel: VoxelConfig | None = None
    procs = data.take("DATA_PROCESSOR", kind=list)
    for i, step in enumerate(procs):
        ps = _Section(step, f"DATA_CONFIG.DATA_PROCESSOR[{i}]", where, conv)
        kind = ps.expect(
            "NAME", ["mask_points_and_boxes_outside_range", "shuffle_points", "transform_points_to_voxels"]
        )
        if kind == "mask_points_and_boxes_outside_range":
            ps.training("REMOVE_OUTSIDE_BOXES")
        elif kind == "shuffle_points":
            shuffle = ps.sub("SHUFFLE_ENABLED", {"test": False})
            shuffle.training("train")
            shuffle.expect("test", [False], False)
            shuffle.done()
        else:
            caps = ps.sub("MAX_NUMBER_OF_VOXELS")
            voxel = VoxelConfig(
                point_cloud_range=pc_range,  # type: ignore[arg-type]
                voxel_size=ps.nums("VOXEL_SIZE", 3),  # type: ignore[arg-type]
                max_points_per_voxel=ps.integer("MAX_POINTS_PER_VOXEL"),
                max_voxels_train=caps.integer("train"),
                max_voxels_test=caps.integer("test"),
            )
            caps.done()
        ps.done()
    if voxel is None:
        raise data.fail("DATA_PROCESSOR", "has no transform_points_to_voxels step")
    data.done()

    # --- MODEL
    model = top.sub("MODEL")
    model.expect("NAME", ["VoxelRCNN"])
    vfe = model.sub("VFE")
    vfe.expect("NAME", ["MeanVFE"])
    vfe.done()
    b3 = model.sub("BACKBONE_3D")
    backbone = _BACKBONES[b3.expect("NAME", list(_BACKBONES))]
    b3.done()
    bev_sec = model.sub("BACKBONE_2D")
    bev_sec.expect("NAME", ["BaseBEVBackbone"])
    bev = BevConfig(
        layer_nums=bev_sec.ints("LAYER_NUMS"),
        layer_strides=bev_sec.ints("LAYER_STRIDES"),
        num_filters=bev_sec.ints("NUM_FILTERS"),
        upsample_strides=bev_sec.ints("UPSAMPLE_STRIDES"),
        num_upsample_filters=bev_sec.ints("NUM_UPSAMPLE_FILTERS"),
    )
    bev_sec.done()
    m2b = model.sub("MAP_TO_BEV")
    m2b.expect("NAME", ["HeightCompression"])
    num_bev = m2b.integer("NUM_BEV_FEATURES")
    m2b.done()

    rpn = _dense_head(model.sub("DENSE_HEAD"), tuple(names))
    head_sec = model.sub("ROI_HEAD")
    head_name = head_sec.expect("NAME", _HEADS)
    pool, fuse, density, head = _roi_head(head_sec, head_name, conv)
    pp = model.sub("POST_PROCESSING")
    pp.training("RECALL_THRESH_LIST", "EVAL_METRIC")
    pp.expect("OUTPUT_RAW_SCORE", [False], False)
    score = pp.number("SCORE_THRESH")
    post_nms = _nms(pp.sub("NMS_CONFIG"), proposal=False)
    pp.done()
    model.done()
    top.done()

    rpn_nms = replace(rpn, nms_train=head.pop("nms_train"), nms_test=head.pop("nms_test"))
    try:
        det = DetectorConfig(
            name=name,
            class_names=tuple(names),
            data=DataConfig(fov_points_only=fov),
            voxel=voxel,
            backbone=backbone,
            bev=bev,
            rpn=rpn_nms,
            pool=pool,
            fuse=fuse,
            density=density,
            head=RoiHeadConfig(score_thresh=score, nms=post_nms, **head),
        )
    except (ConfigError, ValueError) as e:
        raise OpenPcdetError(f"{where}: the translated config is not valid: {e}") from None
    bev_in = det.backbone.out_channels * _z_out(det)
    if num_bev != bev_in:
        raise OpenPcdetError(
            f"{where}: MODEL.MAP_TO_BEV.NUM_BEV_FEATURES = {num_bev}, "
            f"but the backbone's height compression gives {bev_in}"
        )
    conv.config = det
    return conv


def _z_out(cfg: DetectorConfig) -> int:
    return conv_out_depth(cfg.voxel.spatial_shape[0] + 1)


def _dense_head(sec: _Section, names: tuple[str, ...]) -> RpnConfig:
    sec.expect("NAME", ["AnchorHeadSingle"])
    sec.expect("CLASS_AGNOSTIC", [False])
    sec.expect("USE_DIRECTION_CLASSIFIER", [True])
    dir_offset = sec.number("DIR_OFFSET")
    dir_limit = sec.number("DIR_LIMIT_OFFSET")
    bins = sec.integer("NUM_DIR_BINS")
    gens = sec.take("ANCHOR_GENERATOR_CONFIG", kind=list)
    anchors = []
    for i, g in enumerate(gens):
        a = _Section(g, f"{sec.path}.ANCHOR_GENERATOR_CONFIG[{i}]", sec.where, sec.conv)
        cls = a.take("class_name", kind=str)
        sizes = a.take("anchor_sizes", kind=list)
        heights = a.take("anchor_bottom_heights", kind=list)
        if len(sizes) != 1 or len(heights) != 1:
            raise a.fail("anchor_sizes", "with more than one size or bottom height per class is not implemented")
        size = sizes[0]
        if not (isinstance(size, list) and len(size) == 3):
            raise a.fail("anchor_sizes", f"must be [[l, w, h]], got {sizes!r}")
        a.expect("align_center", [False], False)
        a.expect("feature_map_stride", [8])
        anchors.append(
            AnchorConfig(
                cls,
                tuple(float(v) for v in size),  # type: ignore[arg-type]
                float(heights[0]),
                rotations=a.nums("anchor_rotations"),
                matched_iou=a.number("matched_threshold"),
                unmatched_iou=a.number("unmatched_threshold"),
            )
        )
        a.done()
    if tuple(a.class_name for a in anchors) != names:
        raise sec.fail("ANCHOR_GENERATOR_CONFIG", f"classes {[a.class_name for a in anchors]} differ from CLASS_NAMES")
    tac = sec.sub("TARGET_ASSIGNER_CONFIG")
    tac.expect("NAME", ["AxisAlignedTargetAssigner"])
    tac.expect("BOX_CODER", ["ResidualCoder"])
    tac.expect("MATCH_HEIGHT", [False], False)
    tac.training("POS_FRACTION", "SAMPLE_SIZE", "NORM_BY_NUM_EXAMPLES")
    tac.done()
    sec.training("LOSS_CONFIG")
    sec.done()
    return RpnConfig(anchors=tuple(anchors), dir_offset=dir_offset, dir_limit_offset=dir_limit, num_dir_bins=bins)


def _roi_head(
    sec: _Section, head_name: str, conv: OpenPcdetConversion
) -> tuple[RoiPoolConfig, PopFuseConfig, DensityConfig, dict[str, Any]]:
    sec.expect("CLASS_AGNOSTIC", [True])
    shared, cls_fc, reg_fc = sec.ints("SHARED_FC"), sec.ints("CLS_FC"), sec.ints("REG_FC")
    dropout = sec.number("DP_RATIO", 0.0)
    nms_sec = sec.sub("NMS_CONFIG")
    nms_train = _nms(nms_sec.sub("TRAIN"), proposal=True)
    nms_test = _nms(nms_sec.sub("TEST"), proposal=True)
    nms_sec.done()

    gp = sec.sub("ROI_GRID_POOL")
    sources = gp.take("FEATURES_SOURCE", kind=list)
    gp.expect("PRE_MLP", [True], True)
    grid = gp.integer("GRID_SIZE")
    layers = gp.sub("POOL_LAYERS")
    levels: list[PoolLevelConfig] = []
    for src in sources:
        if src not in ("x_conv1", "x_conv2", "x_conv3", "x_conv4"):
            raise gp.fail("FEATURES_SOURCE", f"names {src!r}: only x_conv1..x_conv4 can be pooled")
        lay = layers.sub(src)
        mlps = lay.take("MLPS", kind=list)
        ranges = lay.take("QUERY_RANGES", kind=list)
        radii = lay.take("POOL_RADIUS", kind=list)
        nsample = lay.take("NSAMPLE", kind=list)
        lay.expect("POOL_METHOD", ["max_pool"])
        lay.done()
        if not (len(mlps) == len(ranges) == len(radii) == len(nsample)):
            raise layers.fail(src, "has MLPS, QUERY_RANGES, POOL_RADIUS and NSAMPLE of different lengths")
        for k in range(len(mlps)):
            qr = ranges[k]
            if not (isinstance(qr, list) and len(qr) == 3 and qr[0] == qr[1] == qr[2]):
                raise layers.fail(src, f"QUERY_RANGES[{k}] = {qr!r}: only equal ranges on x, y, z are implemented")
            levels.append(
                PoolLevelConfig(src, grid, float(radii[k]), int(nsample[k]), int(qr[0]), tuple(int(c) for c in mlps[k]))
            )
    layers.done()
    gp.done()
    pool = RoiPoolConfig(mode="shared_grid", levels=tuple(levels))

    fuse = PopFuseConfig(enabled=False)
    density = DensityConfig(mode="none")
    if head_name == "PGHead_V":
        fuse = _fpn_neck(sec.sub("FPN_NECK"), len(levels))
        dc = sec.sub("DENSITY_CONFIDENCE")
        if dc.take("ENABLED", False, bool):
            if not dc.has("ADD_SHARED_FEATURES"):
                conv.notes.append(
                    "ROI_HEAD.DENSITY_CONFIDENCE.ADD_SHARED_FEATURES is missing (the release's yaml lacks it and does "
                    "not build without it): taken as True, the classifier sees [density, shared features]"
                )
            if not dc.take("ADD_SHARED_FEATURES", True, bool):
                raise dc.fail(
                    "ADD_SHARED_FEATURES",
                    "= False (a classifier on the density value alone) is not implemented: only "
                    "[density, shared features] is",
                )
            density = DensityConfig(mode="release")
        dc.done()
        if cls_fc[-1] != shared[-1]:
            raise sec.fail(
                "CLS_FC",
                f"[-1] = {cls_fc[-1]} must equal SHARED_FC[-1] = {shared[-1]}: the release builds reg_fc_layers on "
                "CLS_FC[-1] but feeds it the shared features",
            )
    tc = sec.sub("TARGET_CONFIG")
    tc.expect("BOX_CODER", ["ResidualCoder"])
    tc.expect("SAMPLE_ROI_BY_EACH_CLASS", [True], True)
    tc.expect("CLS_SCORE_TYPE", ["roi_iou"], "roi_iou")
    head = {
        "shared_fc": shared,
        "cls_fc": cls_fc,
        "reg_fc": reg_fc,
        "dropout": dropout,
        "rois_per_image": tc.integer("ROI_PER_IMAGE"),
        "fg_ratio": tc.number("FG_RATIO"),
        "cls_fg_thresh": tc.number("CLS_FG_THRESH"),
        "cls_bg_thresh": tc.number("CLS_BG_THRESH"),
        "cls_bg_thresh_lo": tc.number("CLS_BG_THRESH_LO"),
        "hard_bg_ratio": tc.number("HARD_BG_RATIO"),
        "reg_fg_thresh": tc.number("REG_FG_THRESH"),
        "nms_train": nms_train,
        "nms_test": nms_test,
    }
    tc.done()
    sec.training("LOSS_CONFIG")
    sec.done()
    return pool, fuse, density, head


def _fpn_neck(sec: _Section, num_levels: int) -> PopFuseConfig:
    sec.expect("FPN_NAME", ["giraffeneck"])
    sec.expect("NUM_LEVELS", [num_levels])
    sec.expect("MIN_LEVEL", [0], 0)
    sec.expect("MAX_LEVEL", [num_levels - 1], num_levels - 1)
    sec.expect("WEIGHT_METHOD", ["concat"])
    for k in ("WITH_BACKSLASH", "WITH_SLASH", "WITH_SKIP_CONNECT"):
        sec.expect(k, [True], True)
    shortcuts = sec.expect("SKIP_CONNECT_TYPE", ["log2n", "dense"])
    # PGHead_V always builds the neck with one shared grid: these create no module and change nothing
    for k in ("DOWNSAMPLE_TYPE", "UPSAMPLE_TYPE", "APPLY_RESMAPLE_BN", "CONV_AFTER_DOWNSAMPLE", "REDUNDANT_BIAS"):
        sec.take(k, None)
    fpn = sec.ints("FPN_CHANNELS")
    out = sec.ints("OUT_CHANNELS")
    if len(set(fpn)) != 1 or len(set(out)) != 1:
        raise sec.fail("FPN_CHANNELS", "with different widths per level is not implemented")
    depth = sec.integer("DEPTH")
    sec.done()
    return PopFuseConfig(
        enabled=True,
        depth=depth,
        internal_channels=fpn[0],
        out_channels=out[0],
        shortcuts=shortcuts,
        resample="same_grid",
        dropout=0.0,
    )
