"""Frozen configuration dataclasses for every stage, the named presets, and a strict loader.

Each field's docstring is its documentation (and the CLI help). A config is never mutated: derived values are
properties. ``DetectorConfig.from_dict`` rejects unknown keys and wrong types with a message naming the dotted path of
the field, so a typo never silently switches a stage off (the OpenPCDet ``.get(key, None)`` anti-pattern, STYLE.md §13).
:func:`apply_overrides` sets fields by dotted path (``head.score_thresh=0.05``, the command lines' ``--set``) through
the same strict loader, so defaults live only here, in the dataclasses.

Presets (:func:`preset`, :data:`PRESETS`):

* ``pop_rcnn_v`` — the paper (§IV-A "POP-RCNN-V"): VoxelBackBone8x, the Voxel-RCNN BEV network, POP-Pool with four
  levels (x_conv2 6³, x_conv3 4³, x_conv4 2³, BEV 2³), POP-Fuse ``(L, D, C_i, C_o) = (4, 14, 256, 60)`` with log2n
  shortcuts and 3NN resampling, and DADCS, for Car, Pedestrian and Cyclist.
* ``pop_rcnn_v_release`` — the public release's choices (`../shared/reference/DETECTOR.md` §2.7): VoxelResBackBone8x,
  BEV 128/256, three levels on one shared 6³ grid, no resampling, density ``log10(N + 0.5)·‖xyz / extent‖``.
* ``voxel_rcnn`` — the Voxel-RCNN baseline: Voxel RoI pooling of x_conv2/3/4 on one 6³ grid, no fusion, no density.
* ablations of the paper (§IV-E): ``pop_rcnn_v_no_fuse``, ``pop_rcnn_v_no_dadcs``, ``pop_rcnn_v_pdv`` (PDV density
  confidence instead of DADCS), ``pop_rcnn_v_pyramid`` (Pyramid-RCNN RoI-grid pyramid: every level pools every source),
  and the POP-Fuse depth/width sweep ``pop_rcnn_v_d9_c400``, ``_d11_c320``, ``_d14_c256``, ``_d16_c216``, ``_d20_c160``.
* ``pop_rcnn_v_lite`` and ``voxel_rcnn_lite`` — narrow versions sized for training on a 2-core CPU (the demo models).
* ``voxel_rcnn_car`` / ``pop_rcnn_v_car`` — single-class (Car) versions matching the reference parameter counts.

Every preset is a KITTI-layout detector (range x 0…70.4 m in front of the sensor, camera-FOV labels), so every preset
crops each frame to the camera field of view (``data.fov_points_only``, OpenPCDet's ``FOV_POINTS_ONLY: True`` of its
KITTI configs). For data labelled all around the sensor (``python -m detector.data.sim --preset waymo``, 360° scans)
turn it off: ``--set data.fov_points_only=false``. The field's dataclass default stays off, so a checkpoint whose
saved config has no ``data`` section (the demo models, trained before the crop existed) keeps loading without it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import types
import typing
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Literal

from detector.voxelize import VoxelConfig

__all__ = [
    "PRESETS",
    "AnchorConfig",
    "Backbone3dConfig",
    "BevConfig",
    "ConfigError",
    "DataConfig",
    "DensityConfig",
    "DetectorConfig",
    "NmsConfig",
    "PoolLevelConfig",
    "PopFuseConfig",
    "RoiHeadConfig",
    "RoiPoolConfig",
    "RpnConfig",
    "VoxelConfig",
    "apply_overrides",
    "from_dict",
    "preset",
    "to_dict",
]

Source = Literal["x_conv1", "x_conv2", "x_conv3", "x_conv4", "bev"]
SOURCE_STRIDE = {"x_conv1": 1, "x_conv2": 2, "x_conv3": 4, "x_conv4": 8, "bev": 8}


class ConfigError(ValueError):
    """A config dictionary that does not match the dataclasses (unknown key, wrong type, bad value)."""


@dataclass(frozen=True)
class DataConfig:
    """What the frame pipeline does to a frame's points before the detector sees them."""

    fov_points_only: bool = False
    """Keep only points whose projection through the calibration's ``P2`` falls inside the camera image, in front
    of the camera (OpenPCDet's ``FOV_POINTS_ONLY``, its exact rule: :func:`detector.data.fov.fov_mask`). Needs the
    frame's calibration; a frame without one is run on all its points, with a warning. On in every preset (KITTI
    layout); off here, the default of a saved config without this field (models trained before it existed)."""


@dataclass(frozen=True)
class Backbone3dConfig:
    """Sparse 3D backbone (DETECTOR.md §1.2)."""

    kind: Literal["plain", "res"] = "plain"
    """``plain`` = VoxelBackBone8x (paper, Voxel-RCNN); ``res`` = VoxelResBackBone8x (the release)."""
    channels: tuple[int, int, int, int] = (16, 32, 64, 64)
    """Output channels of conv1..conv4 (x_conv1..x_conv4). The release uses (16, 32, 64, 128)."""
    out_channels: int = 128
    """Channels of conv_out (before height compression: BEV channels = 2 × this)."""
    bn_eps: float = 1e-3
    """BatchNorm epsilon."""
    bn_momentum: float = 0.01
    """BatchNorm momentum (PyTorch convention)."""


@dataclass(frozen=True)
class BevConfig:
    """Height compression + BaseBEVBackbone (DETECTOR.md §1.3)."""

    layer_nums: tuple[int, ...] = (5, 5)
    """Extra 3×3 convs per block."""
    layer_strides: tuple[int, ...] = (1, 2)
    """Stride of each block's first conv."""
    num_filters: tuple[int, ...] = (64, 128)
    """Channels of each block."""
    upsample_strides: tuple[int, ...] = (1, 2)
    """Deconv stride of each block's upsampling branch."""
    num_upsample_filters: tuple[int, ...] = (128, 128)
    """Channels of each upsampling branch; their sum is the BEV feature width."""
    bn_momentum: float = 0.01
    """BatchNorm momentum (PyTorch convention; OpenPCDet's 0.01)."""

    @property
    def out_channels(self) -> int:
        """Width of the BEV feature map fed to the RPN."""
        return sum(self.num_upsample_filters)


@dataclass(frozen=True)
class AnchorConfig:
    """Anchors of one class (DETECTOR.md §1.4)."""

    class_name: str
    """Class of these anchors."""
    size: tuple[float, float, float]
    """Anchor (l, w, h) in metres."""
    bottom_z: float
    """Anchor bottom height in the LiDAR frame (centre z = bottom + h / 2)."""
    rotations: tuple[float, ...] = (0.0, 1.57)
    """Anchor headings per location."""
    matched_iou: float = 0.6
    """Nearest-BEV IoU at or above which an anchor is positive."""
    unmatched_iou: float = 0.45
    """Nearest-BEV IoU below which an anchor is background."""


@dataclass(frozen=True)
class NmsConfig:
    """Pre-top-k, rotated NMS, post-top-k."""

    pre_max: int
    """Boxes kept by score before NMS."""
    post_max: int
    """Boxes kept after NMS."""
    iou_thresh: float
    """BEV IoU above which a box is suppressed."""


CAR = AnchorConfig("Car", (3.9, 1.6, 1.56), -1.78, matched_iou=0.6, unmatched_iou=0.45)
PEDESTRIAN = AnchorConfig("Pedestrian", (0.8, 0.6, 1.73), -0.6, matched_iou=0.5, unmatched_iou=0.35)
CYCLIST = AnchorConfig("Cyclist", (1.76, 0.6, 1.73), -0.6, matched_iou=0.5, unmatched_iou=0.35)


@dataclass(frozen=True)
class RpnConfig:
    """Anchor head, direction classifier and proposal layer (DETECTOR.md §1.4-1.8)."""

    anchors: tuple[AnchorConfig, ...] = (CAR, PEDESTRIAN, CYCLIST)
    """One anchor set per class, in class order."""
    dir_offset: float = math.pi / 4
    """Direction-classifier offset (DIR_OFFSET)."""
    dir_limit_offset: float = 0.0
    """Direction-classifier limit offset (DIR_LIMIT_OFFSET)."""
    num_dir_bins: int = 2
    """Direction bins."""
    nms_train: NmsConfig = NmsConfig(9000, 512, 0.8)
    """Proposal NMS in training."""
    nms_test: NmsConfig = NmsConfig(2048, 100, 0.7)
    """Proposal NMS at test time (the release uses pre_max 1024)."""


@dataclass(frozen=True)
class PoolLevelConfig:
    """One level of the RoI grid pyramid (POP-Pool, paper §III-B1, eq. 4)."""

    source: Source
    """Feature source pooled by this level (one source per level in POP-Pool)."""
    grid: int
    """Grid points per axis (n_x = n_y = n_z)."""
    radius: float = 0.4
    """Voxel-query radius (m) for sparse sources."""
    nsample: int = 16
    """Neighbours per grid point for sparse sources."""
    query_range: int = 4
    """Voxel-query window half-width (cells) for sparse sources."""
    mlp: tuple[int, ...] = (32, 32)
    """Channels of the NeighborVoxelSA MLP (the last is the pooled width); for BEV, a Linear to the last width."""


@dataclass(frozen=True)
class RoiPoolConfig:
    """RoI feature pooling."""

    mode: Literal["pop_pool", "shared_grid", "pyramid"] = "pop_pool"
    """``pop_pool``: level l pools only its own source on its own grid (paper); ``shared_grid``: every level on the
    first level's grid (Voxel-RCNN, release); ``pyramid``: every level's grid pools from all sources (Pyramid-RCNN)."""
    levels: tuple[PoolLevelConfig, ...] = (
        PoolLevelConfig("x_conv2", 6, 0.4),
        PoolLevelConfig("x_conv3", 4, 0.8),
        PoolLevelConfig("x_conv4", 2, 1.6),
        PoolLevelConfig("bev", 2),
    )
    """Pyramid levels, finest first."""
    bev_map: Literal["rpn_features", "height_compression"] = "rpn_features"
    """Which BEV map the BEV level samples: the BEV backbone output fed to the RPN (the paper's F_BEV "from the 2D RPN")
    or the height-compressed 3D features (PV-RCNN's choice)."""
    bev_grad: bool = True
    """Let the refinement losses' gradients reach the BEV map through the BEV level (the paper is silent). Off, the
    level samples a detached map: only the RPN's losses shape it. The refinement's heading targets are flip-invariant,
    so its gradients do not keep the direction in the map, and the RPN's direction bin is what a detection keeps.
    Measured (``benchmarks/heading_probe.py``, ``pop_rcnn_v_lite`` at iteration 2000 of the demo schedule, same data
    and seed): pedestrian direction bins wrong at positive anchors 34.0 % off vs 44.8 % on."""

    @property
    def sources(self) -> tuple[str, ...]:
        """Distinct sources in level order."""
        return tuple(dict.fromkeys(lv.source for lv in self.levels))


@dataclass(frozen=True)
class PopFuseConfig:
    """POP-Fuse: generalised FPN over the grid levels (paper §III-B2, DETECTOR.md §2.4-2.5)."""

    enabled: bool = True
    """Off: the pooled levels are flattened and concatenated (the "no POP-Fuse" ablation, and Voxel-RCNN)."""
    depth: int = 14
    """D: columns of feature nodes."""
    internal_channels: int = 256
    """C_i: width of internal nodes."""
    out_channels: int = 60
    """C_o: width of each level's output node."""
    shortcuts: Literal["log2n", "dense"] = "log2n"
    """Same-level shortcuts from columns d-1, d-2, d-4, ... (log2n) or from every earlier column (dense)."""
    resample: Literal["3nn", "same_grid"] = "3nn"
    """Cross-level resampling: point-wise 3NN interpolation between the levels' grid points (paper) or none (the
    release, where all levels share one grid)."""
    knn_space: Literal["metric", "normalised"] = "metric"
    """3NN distances between grid points in metres (point-specific, per RoI) or in box-normalised coordinates (the
    same neighbours for every RoI)."""
    dropout: float = 0.0
    """Dropout inside each node (the release uses 0)."""


@dataclass(frozen=True)
class DensityConfig:
    """Density confidence scoring (paper §III-C, eq. 8-9)."""

    mode: Literal["dadcs", "release", "pdv", "none"] = "dadcs"
    """``dadcs``: f = ln(N_b + offset) · ‖centre‖ (metres), the paper; ``release``: log10(N + 0.5)·‖xyz / extent‖;
    ``pdv``: PDV's [log10(N + 0.5), xyz / extent] (4 values); ``none``: no density feature."""
    count_offset: float = 0.5
    """Added to N_b inside the logarithm so that empty boxes stay finite (the paper's log(N_b) is undefined at 0)."""

    @property
    def num_features(self) -> int:
        """Values prepended to the shared features before the classification MLP."""
        return {"dadcs": 1, "release": 1, "pdv": 4, "none": 0}[self.mode]


@dataclass(frozen=True)
class RoiHeadConfig:
    """Refinement head, proposal sampling and post-processing (DETECTOR.md §1.9-1.13)."""

    shared_fc: tuple[int, ...] = (256, 256)
    """Shared FC widths."""
    cls_fc: tuple[int, ...] = (256, 256)
    """Classification-branch FC widths."""
    reg_fc: tuple[int, ...] = (256, 256)
    """Regression-branch FC widths."""
    dropout: float = 0.3
    """Dropout after every shared FC but the last."""
    rois_per_image: int = 128
    """RoIs sampled per frame in training."""
    fg_ratio: float = 0.5
    """Foreground fraction of the sampled RoIs."""
    reg_fg_thresh: float = 0.55
    """3D IoU above which a RoI is regressed."""
    cls_fg_thresh: float = 0.75
    """3D IoU above which the soft class label is 1."""
    cls_bg_thresh: float = 0.25
    """3D IoU below which the soft class label is 0."""
    cls_bg_thresh_lo: float = 0.1
    """3D IoU below which a background RoI is 'easy'."""
    hard_bg_ratio: float = 0.8
    """Share of hard backgrounds among the sampled backgrounds."""
    add_gt_as_proposals: bool = False
    """Training only: append the GT boxes to the proposals before sampling (mmdetection's ``add_gt_as_proposals``), so
    the refinement stage sees foreground RoIs from the first step. Off in OpenPCDet/Voxel-RCNN; on in the lite presets,
    where it shortens CPU training."""
    score_thresh: float = 0.3
    """Final score threshold (0.1 in the release)."""
    nms: NmsConfig = NmsConfig(4096, 500, 0.1)
    """Final class-agnostic NMS."""


@dataclass(frozen=True)
class DetectorConfig:
    """The whole two-stage detector."""

    name: str = "pop_rcnn_v"
    """Preset name (informational)."""
    class_names: tuple[str, ...] = ("Car", "Pedestrian", "Cyclist")
    """Detected classes; label k (1-based) is ``class_names[k - 1]``."""
    data: DataConfig = DataConfig()
    """Frame pipeline before voxelisation (camera-FOV crop)."""
    voxel: VoxelConfig = field(default_factory=VoxelConfig)
    """Voxelisation (DETECTOR.md §1.1)."""
    backbone: Backbone3dConfig = Backbone3dConfig()
    """Sparse 3D backbone."""
    bev: BevConfig = BevConfig()
    """BEV backbone."""
    rpn: RpnConfig = RpnConfig()
    """Region proposal network."""
    pool: RoiPoolConfig = RoiPoolConfig()
    """RoI pooling."""
    fuse: PopFuseConfig = PopFuseConfig()
    """POP-Fuse."""
    density: DensityConfig = DensityConfig()
    """Density confidence scoring."""
    head: RoiHeadConfig = RoiHeadConfig()
    """Refinement head."""

    def __post_init__(self) -> None:
        names = tuple(a.class_name for a in self.rpn.anchors)
        if names != tuple(self.class_names):
            raise ConfigError(f"rpn.anchors classes {names} must equal class_names {tuple(self.class_names)}")
        if not self.pool.levels:
            raise ConfigError("pool.levels must not be empty")
        if self.fuse.enabled and self.fuse.resample == "same_grid" and self.pool.mode == "pop_pool":
            grids = {lv.grid for lv in self.pool.levels}
            if len(grids) > 1:
                raise ConfigError("fuse.resample 'same_grid' needs one grid for all levels (pool.mode 'shared_grid')")
        if self.fuse.depth < 1:
            raise ConfigError("fuse.depth must be >= 1")

    @property
    def num_classes(self) -> int:
        """K."""
        return len(self.class_names)

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict (JSON-serialisable)."""
        return to_dict(self)

    def to_json(self) -> str:
        """JSON text of :meth:`to_dict`."""
        return json.dumps(self.to_dict(), indent=2)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DetectorConfig:
        """Strict inverse of :meth:`to_dict` (unknown keys and wrong types raise :class:`ConfigError`)."""
        return from_dict(cls, data)

    def describe(self) -> str:
        """Readable one-field-per-line dump."""
        lines: list[str] = []

        def walk(obj: Any, prefix: str) -> None:
            for f in dataclasses.fields(obj):
                v = getattr(obj, f.name)
                if dataclasses.is_dataclass(v):
                    walk(v, f"{prefix}{f.name}.")
                else:
                    lines.append(f"{prefix}{f.name} = {v!r}")

        walk(self, "")
        return "\n".join(lines)


# ----------------------------------------------------------------------------------------------------------------------
# strict (de)serialisation
# ----------------------------------------------------------------------------------------------------------------------


def to_dict(obj: Any) -> Any:
    """Dataclasses -> dicts, tuples -> lists, recursively."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple | list):
        return [to_dict(v) for v in obj]
    return obj


def _convert(tp: Any, value: Any, path: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{path}: expected a mapping for {tp.__name__}, got {type(value).__name__}")
        return from_dict(tp, value, path)
    if origin is Literal:
        if value not in args:
            raise ConfigError(f"{path}: {value!r} is not one of {', '.join(repr(a) for a in args)}")
        return value
    if origin in (typing.Union, types.UnionType):
        errors = []
        for a in args:
            try:
                return _convert(a, value, path)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0])
    if tp is type(None):
        if value is not None:
            raise ConfigError(f"{path}: expected null, got {value!r}")
        return None
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{path}: expected a list, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{path}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{path}: expected {len(args)} values, got {len(value)}")
        return tuple(_convert(a, v, f"{path}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True)))
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{path}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{path}: unsupported field type {tp!r}")


def from_dict(cls: type, data: dict[str, Any], path: str = "") -> Any:
    """Build dataclass ``cls`` from ``data``; every key must be a field, every value of the field's type."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        where = path or cls.__name__
        raise ConfigError(f"{where}: unknown key {unknown[0]!r} (known: {', '.join(sorted(names))})")
    kwargs = {k: _convert(hints[k], v, f"{path}.{k}" if path else k) for k, v in data.items()}
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{path or cls.__name__}: {e}") from None


_STEP = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)$")


def _override_value(text: str) -> Any:
    """A ``--set`` value: JSON (``0.05``, ``true``, ``[4, 1.7, 1.6]``, ``"car"``, ``null``), else the bare string."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def apply_overrides(cfg: DetectorConfig, overrides: Sequence[str]) -> DetectorConfig:
    """``cfg`` with fields set by ``PATH=VALUE`` items (``head.score_thresh=0.05``, ``pool.levels[0].radius=0.5``).

    The path names dataclass fields and tuple indices; the value is JSON (bare words are strings). The result goes
    through the strict loader, so a wrong name, index or type raises :class:`ConfigError` naming the path.
    """
    data = cfg.to_dict()
    for item in overrides:
        path, sep, text = item.partition("=")
        path = path.strip()
        if not sep or not path:
            raise ConfigError(f"--set {item!r}: expected FIELD=VALUE, e.g. head.score_thresh=0.05")
        node: Any = data
        keys: list[str | int] = []
        for step in path.split("."):
            m = _STEP.match(step)
            if m is None:
                raise ConfigError(f"--set {path}: {step!r} is not a field name")
            keys += [m.group(1), *(int(i) for i in re.findall(r"\d+", m.group(2)))]
        for depth, key in enumerate(keys):
            if isinstance(key, str):
                if not isinstance(node, dict):
                    parent = "".join(f"[{k}]" if isinstance(k, int) else f".{k}" for k in keys[:depth]).lstrip(".")
                    raise ConfigError(f"--set {path}: {parent} is a value, not a group of fields")
                if key not in node:
                    known = ", ".join(sorted(node))
                    raise ConfigError(f"--set {path}: unknown field {key!r} (known here: {known})")
            elif not isinstance(node, list) or not 0 <= key < len(node):
                raise ConfigError(f"--set {path}: index {key} is out of range")
            if depth == len(keys) - 1:
                node[key] = _override_value(text.strip())
            else:
                node = node[key]
    try:
        return DetectorConfig.from_dict(data)
    except ConfigError as e:
        raise ConfigError(f"--set: {e}") from None


# ----------------------------------------------------------------------------------------------------------------------
# presets
# ----------------------------------------------------------------------------------------------------------------------

VOXEL_RCNN_LEVELS = (
    PoolLevelConfig("x_conv2", 6, 0.4),
    PoolLevelConfig("x_conv3", 6, 0.8),
    PoolLevelConfig("x_conv4", 6, 1.6),
)


KITTI_DATA = DataConfig(fov_points_only=True)
"""The frame pipeline of every preset: KITTI layout, so the camera-FOV crop (module docstring)."""


def _pop_rcnn_v() -> DetectorConfig:
    return DetectorConfig(name="pop_rcnn_v", data=KITTI_DATA)


def _pop_rcnn_v_release() -> DetectorConfig:
    return DetectorConfig(
        name="pop_rcnn_v_release",
        data=KITTI_DATA,
        backbone=Backbone3dConfig(kind="res", channels=(16, 32, 64, 128), out_channels=128),
        bev=BevConfig(num_filters=(128, 256), num_upsample_filters=(256, 256)),
        rpn=RpnConfig(nms_test=NmsConfig(1024, 100, 0.7)),
        pool=RoiPoolConfig(mode="shared_grid", levels=VOXEL_RCNN_LEVELS),
        fuse=PopFuseConfig(resample="same_grid"),
        density=DensityConfig(mode="release"),
        head=RoiHeadConfig(score_thresh=0.1),
    )


def _voxel_rcnn() -> DetectorConfig:
    return DetectorConfig(
        name="voxel_rcnn",
        data=KITTI_DATA,
        pool=RoiPoolConfig(mode="shared_grid", levels=VOXEL_RCNN_LEVELS),
        fuse=PopFuseConfig(enabled=False),
        density=DensityConfig(mode="none"),
    )


def _car_only(cfg: DetectorConfig, name: str) -> DetectorConfig:
    return replace(cfg, name=name, class_names=("Car",), rpn=replace(cfg.rpn, anchors=(CAR,)))


def _lite(cfg: DetectorConfig, name: str) -> DetectorConfig:
    """Narrow channels, fewer RoIs: trainable on a 2-core CPU while keeping every stage of the design."""
    levels = tuple(replace(lv, mlp=(16, 16)) for lv in cfg.pool.levels)
    return replace(
        cfg,
        name=name,
        backbone=replace(cfg.backbone, channels=(8, 16, 32, 32), out_channels=32),
        bev=BevConfig(layer_nums=(2, 2), num_filters=(32, 64), num_upsample_filters=(48, 48)),
        rpn=replace(cfg.rpn, nms_train=NmsConfig(4096, 256, 0.8), nms_test=NmsConfig(1024, 64, 0.7)),
        pool=replace(cfg.pool, levels=levels),
        fuse=replace(cfg.fuse, depth=6, internal_channels=48, out_channels=16),
        head=replace(
            cfg.head, shared_fc=(128, 128), cls_fc=(128,), reg_fc=(128,), rois_per_image=64, add_gt_as_proposals=True
        ),
    )


def _with(name: str, **changes: Any) -> Callable[[], DetectorConfig]:
    def make() -> DetectorConfig:
        base = _pop_rcnn_v()
        return replace(base, name=name, **{k: v(base) if callable(v) else v for k, v in changes.items()})

    return make


def _fuse_size(depth: int, width: int) -> Callable[[], DetectorConfig]:
    return _with(f"pop_rcnn_v_d{depth}_c{width}", fuse=lambda b: replace(b.fuse, depth=depth, internal_channels=width))


PRESETS: dict[str, Callable[[], DetectorConfig]] = {
    "pop_rcnn_v": _pop_rcnn_v,
    "pop_rcnn_v_release": _pop_rcnn_v_release,
    "voxel_rcnn": _voxel_rcnn,
    "pop_rcnn_v_lite": lambda: _lite(_pop_rcnn_v(), "pop_rcnn_v_lite"),
    "voxel_rcnn_lite": lambda: _lite(_voxel_rcnn(), "voxel_rcnn_lite"),
    "voxel_rcnn_car": lambda: _car_only(_voxel_rcnn(), "voxel_rcnn_car"),
    "pop_rcnn_v_car": lambda: _car_only(_pop_rcnn_v(), "pop_rcnn_v_car"),
    "pop_rcnn_v_release_car": lambda: _car_only(_pop_rcnn_v_release(), "pop_rcnn_v_release_car"),
    "pop_rcnn_v_no_fuse": _with("pop_rcnn_v_no_fuse", fuse=lambda b: replace(b.fuse, enabled=False)),
    "pop_rcnn_v_no_dadcs": _with("pop_rcnn_v_no_dadcs", density=DensityConfig(mode="none")),
    "pop_rcnn_v_pdv": _with("pop_rcnn_v_pdv", density=DensityConfig(mode="pdv")),
    "pop_rcnn_v_pyramid": _with("pop_rcnn_v_pyramid", pool=lambda b: replace(b.pool, mode="pyramid")),
    **{f"pop_rcnn_v_d{d}_c{c}": _fuse_size(d, c) for d, c in ((9, 400), (11, 320), (14, 256), (16, 216), (20, 160))},
}


def preset(name: str) -> DetectorConfig:
    """The named preset (see the module docstring); unknown names raise :class:`ConfigError` listing the known ones."""
    try:
        make = PRESETS[name]
    except KeyError:
        raise ConfigError(f"unknown preset {name!r} (known: {', '.join(PRESETS)})") from None
    return make()
