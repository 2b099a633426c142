"""OpenPCDet checkpoints (Voxel-RCNN, the POP-RCNN release) as models of this project.

An OpenPCDet model is a ``.pth`` (a training checkpoint ``{"model_state": ..., "epoch", "it", "optimizer_state",
"version"}`` or a bare state dict) plus the model yaml it was trained with. Conversion has two halves:

* **config** — :mod:`detector.interop.openpcdet_config`: the yaml (with its ``_BASE_CONFIG_``) translated into a
  :class:`~detector.config.DetectorConfig`, strictly: a field that is not implemented is an error naming it.
* **weights** — ``torch.load(weights_only=True)`` only; ``global_step`` dropped; 1×1 ``Conv1d``/``Conv2d`` → ``Linear``;
  the spconv weight layout (1.x ``(kz,ky,kx,Cin,Cout)``, 2.0/2.1 ``(kz,ky,kx,Cout,Cin)``, ≥ 2.2
  ``(Cout,kz,ky,kx,Cin)``) decided once for the whole file from the first sparse conv whose Cin ≠ Cout and applied to
  every sparse conv; the release's GiraffeNeck nodes get their input blocks reordered to our concatenation order and
  its shared FC its columns reordered from (channel, level, grid) to (level, grid, channel). The result is loaded
  strictly (:func:`detector.weights.check_state_dict`), and every tensor of the file must have been used.

Reference data and the numbers this reaches: ``../shared/interop/openpcdet/README.md`` (every stage of OpenPCDet's own
forward; ``tests/test_openpcdet_import.py``). Known differences by design: headings are wrapped to [−π, π) here and not
in OpenPCDet (equal modulo 2π); proposals that NMS leaves short of ``NMS_POST_MAXSIZE`` are dropped here where OpenPCDet
zero-pads them and runs the head on the padding.
"""

from __future__ import annotations

import hashlib
import os
import pickle
import re
from pathlib import Path

import torch

from detector.config import DetectorConfig
from detector.interop.openpcdet_config import (
    OpenPcdetConversion,
    OpenPcdetError,
    config_from_openpcdet,
    read_openpcdet_yaml,
)
from detector.model import PopRcnn
from detector.ops.sparse_conv import weight_from_spconv
from detector.pop_fuse import FuseGraph, NodeRef, build_graph
from detector.weights import check_finite, check_state_dict, save_checkpoint

__all__ = [
    "SPCONV_LAYOUTS",
    "OpenPcdetConversion",
    "OpenPcdetError",
    "config_from_openpcdet",
    "convert_openpcdet",
    "convert_state_dict",
    "load_openpcdet",
    "read_openpcdet_state",
    "read_openpcdet_yaml",
    "release_input_order",
    "spconv_layout",
]

SPCONV_LAYOUTS = {"KRSC": "spconv >= 2.2", "RSCK": "spconv 1.x", "RSKC": "spconv 2.0/2.1"}
"""The sparse-conv weight layouts an OpenPCDet checkpoint can hold, by spconv's name, and who writes them."""


# ----------------------------------------------------------------------------------------------------------------------
# weights
# ----------------------------------------------------------------------------------------------------------------------


def read_openpcdet_state(path: str | os.PathLike[str]) -> dict[str, torch.Tensor]:
    """The model tensors of an OpenPCDet ``.pth`` (training checkpoint or bare state dict), ``global_step`` dropped."""
    p = Path(path)
    if not p.is_file():
        raise OpenPcdetError(f"{p}: no such checkpoint")
    try:
        obj = torch.load(p, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        found = re.search(r"GLOBAL ([\w.]+)", str(e))
        if found:
            raise OpenPcdetError(
                f"{p}: the pickle needs code to load ({found.group(1)}), "
                "which is refused (torch.load weights_only=True)"
            ) from None
        raise OpenPcdetError(f"{p}: not a PyTorch checkpoint (unpickling failed)") from None
    except Exception as e:  # an arbitrary file can make the unpickler fail in any way
        raise OpenPcdetError(f"{p}: not a PyTorch checkpoint ({type(e).__name__}: {_first_line(e)})") from None
    state = obj.get("model_state", obj) if isinstance(obj, dict) else obj
    if not isinstance(state, dict) or not state:
        raise OpenPcdetError(f"{p}: not a model checkpoint (no 'model_state' and not a state dict of tensors)")
    out: dict[str, torch.Tensor] = {}
    for k, v in state.items():
        if not isinstance(k, str) or not isinstance(v, torch.Tensor):
            raise OpenPcdetError(f"{p}: entry {k!r} of the state dict is {type(v).__name__}, not a tensor")
        if k != "global_step":
            out[k] = v
    return out


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return (text.splitlines()[0] if text else type(e).__name__)[:160]


def spconv_layout(state: dict[str, torch.Tensor], model: PopRcnn, where: str) -> str:
    """The layout of every sparse-conv weight of ``state``, decided from the first conv whose Cin ≠ Cout."""
    ours = model.state_dict()
    for key, w in ours.items():
        if w.dim() != 5 or w.shape[-2] == w.shape[-1]:
            continue
        theirs = _their_key(key, model.cfg)
        if theirs not in state:
            raise OpenPcdetError(
                f"{where}: tensor {theirs!r} {_spconv_shapes(w)['KRSC']} is missing from the checkpoint"
            )
        got = tuple(state[theirs].shape)
        for layout, shape in _spconv_shapes(w).items():
            if got == shape:
                return layout
        raise OpenPcdetError(
            f"{where}: tensor {theirs!r} has shape {got}, which fits no spconv layout of the yaml's "
            f"{tuple(w.shape[-2:])} conv (a checkpoint of another yaml?)"
        )
    raise OpenPcdetError(f"{where}: no sparse conv with Cin != Cout to tell the spconv weight layout from")


def _spconv_shapes(w: torch.Tensor) -> dict[str, tuple[int, ...]]:
    kz, ky, kx, cin, cout = w.shape
    return {"KRSC": (cout, kz, ky, kx, cin), "RSCK": (kz, ky, kx, cin, cout), "RSKC": (kz, ky, kx, cout, cin)}


def _their_key(key: str, cfg: DetectorConfig) -> str:
    """The OpenPCDet state-dict name of one of our tensors (see :func:`convert_state_dict`)."""
    parts = key.split(".")
    head, rest = parts[0], parts[1:]
    if head == "backbone":
        if cfg.backbone.kind == "plain" and rest[0] == "conv1":
            rest = ["conv1", "0", *rest[1:]]  # OpenPCDet wraps the single block of conv1 in a SparseSequential
        return ".".join(["backbone_3d", *rest])
    if head == "bev":
        return ".".join(["backbone_2d", *rest])
    if head == "rpn":  # rpn.head.conv_*
        name = {"conv_dir": "conv_dir_cls"}.get(rest[1], rest[1])
        return ".".join(["dense_head", name, *rest[2:]])
    if head == "pool":  # pool.poolers.<level>.<source>.<mlp>.<i>.<param>
        level = int(rest[1])
        layer, scale = _pool_layer_of_level(cfg)[level]
        mlp, idx, param = rest[3], rest[4], rest[5]
        name = {"mlp_in": "mlps_in", "mlp_pos": "mlps_pos", "mlp_out": "mlps_out"}[mlp]
        return f"roi_head.roi_grid_pool_layers.{layer}.{name}.{scale}.{idx}.{param}"
    if head == "fuse":  # fuse.nodes.<d>_<l>.<fc1|bn|fc2>.<param> or fuse.outputs.<l>.<...>
        graph = _graph(cfg)
        if rest[0] == "nodes":
            d, lv = (int(v) for v in rest[1].split("_"))
            n = graph.order.index((d, lv))
        else:
            n = len(graph.order) + int(rest[1])
        sub = {"fc1": "0", "bn": "1", "fc2": "4"}[rest[2]]
        return f"roi_head.fpn_layer.fnode.{n}.after_combine.conv.{sub}.{rest[3]}"
    if head == "head":
        name = {"shared": "shared_fc_layer", "cls": "cls_fc_layers", "reg": "reg_fc_layers"}.get(rest[0])
        name = name or {"cls_pred": "cls_pred_layer", "reg_pred": "reg_pred_layer"}[rest[0]]
        return ".".join(["roi_head", name, *rest[1:]])
    raise KeyError(key)


def _pool_layer_of_level(cfg: DetectorConfig) -> list[tuple[int, int]]:
    """(index in FEATURES_SOURCE, scale within that source) of each pool level."""
    out, sources = [], list(dict.fromkeys(lv.source for lv in cfg.pool.levels))
    seen: dict[str, int] = {}
    for lv in cfg.pool.levels:
        out.append((sources.index(lv.source), seen.get(lv.source, 0)))
        seen[lv.source] = seen.get(lv.source, 0) + 1
    return out


def _graph(cfg: DetectorConfig) -> FuseGraph:
    return build_graph(len(cfg.pool.levels), cfg.fuse.depth, cfg.fuse.shortcuts)


def release_input_order(graph: FuseGraph, node: tuple[int, int]) -> tuple[NodeRef, ...]:
    """The release GiraffeNeck's concatenation order of a node's inputs (the same edges as ours, reordered).

    Same-level shortcuts by ascending column (the level's pooled input in column 0), then the node processed just
    before it in its column, then the previous column's level l + 1, then its level l − 1.
    """
    d, lv = node
    refs = graph.inputs[node]
    same = sorted(
        (r for r in refs if r[2] == lv and (r[0] == "in" or r[1] < d)), key=lambda r: -1 if r[0] == "in" else r[1]
    )
    prev = [r for r in refs if r[0] == "node" and r[1] == d and r[2] != lv]
    up = [r for r in refs if r[2] == lv + 1 and (r[0] == "in" or r[1] < d)]
    down = [r for r in refs if r[2] == lv - 1 and (r[0] == "in" or r[1] < d)]
    out = tuple(same + prev + up + down)
    if sorted(out) != sorted(refs):
        raise AssertionError(f"release order of node {node} lost edges: {out} vs {refs}")
    return out


def _node_width(ref: NodeRef, cfg: DetectorConfig, in_widths: list[int]) -> int:
    return in_widths[ref[2]] if ref[0] == "in" else cfg.fuse.internal_channels


def convert_state_dict(
    state: dict[str, torch.Tensor], model: PopRcnn, where: str
) -> tuple[dict[str, torch.Tensor], str]:
    """OpenPCDet tensors → our state dict for ``model`` (strictly: every tensor used, every shape checked)."""
    cfg = model.cfg
    ours = model.state_dict()
    check_finite(state, where)  # names the file's own tensor
    layout = spconv_layout(state, model, where)
    graph = _graph(cfg) if cfg.fuse.enabled else None
    in_widths = [lv.mlp[-1] for lv in cfg.pool.levels]
    used: set[str] = set()
    out: dict[str, torch.Tensor] = {}
    for key, mine in ours.items():
        theirs = _their_key(key, cfg)
        if theirs not in state:
            raise OpenPcdetError(
                f"{where}: tensor {theirs!r} (for {key}, {tuple(mine.shape)}) is missing from the checkpoint"
            )
        t = state[theirs]
        used.add(theirs)
        if mine.dim() == 5:
            t = _spconv(t, layout, mine, theirs, where)
        elif mine.dim() == 2 and t.dim() in (3, 4) and all(s == 1 for s in t.shape[2:]):
            t = t.reshape(t.shape[0], t.shape[1])  # kernel-1 Conv1d / 1×1 Conv2d == Linear
        if tuple(t.shape) != tuple(mine.shape):
            raise OpenPcdetError(
                f"{where}: tensor {theirs!r} has shape {tuple(state[theirs].shape)}, the yaml's model needs "
                f"{tuple(mine.shape)} (a checkpoint of another yaml?)"
            )
        if graph is not None and key.startswith("fuse.nodes.") and key.endswith("fc1.weight"):
            d, lv = (int(v) for v in key.split(".")[2].split("_"))
            t = _reorder_node_inputs(t, graph, (d, lv), cfg, in_widths)
        if graph is not None and key == "head.shared.0.weight":
            t = _reorder_shared_fc(t, model)
        out[key] = t.to(mine.dtype).contiguous()
    unused = [k for k in state if k not in used]
    if unused:
        raise OpenPcdetError(
            f"{where}: checkpoint tensor {unused[0]!r} {tuple(state[unused[0]].shape)} has no place in the yaml's "
            "model (a checkpoint of another yaml?)"
        )
    check_state_dict(ours, out, where)
    return out, layout


def _spconv(t: torch.Tensor, layout: str, mine: torch.Tensor, name: str, where: str) -> torch.Tensor:
    if t.dim() != 5 or tuple(t.shape) != _spconv_shapes(mine)[layout]:
        raise OpenPcdetError(
            f"{where}: tensor {name!r} has shape {tuple(t.shape)}, not the {SPCONV_LAYOUTS[layout]} layout "
            f"{_spconv_shapes(mine)[layout]} of the rest of the file"
        )
    return weight_from_spconv(t, layout)  # type: ignore[arg-type]


def _reorder_node_inputs(
    w: torch.Tensor, graph: FuseGraph, node: tuple[int, int], cfg: DetectorConfig, in_widths: list[int]
) -> torch.Tensor:
    """fc1 columns in the release's input order → ours."""
    release = release_input_order(graph, node)
    starts, pos = {}, 0
    for ref in release:
        starts[ref] = pos
        pos += _node_width(ref, cfg, in_widths)
    blocks = [w[:, starts[r] : starts[r] + _node_width(r, cfg, in_widths)] for r in graph.inputs[node]]
    return torch.cat(blocks, dim=1)


def _reorder_shared_fc(w: torch.Tensor, model: PopRcnn) -> torch.Tensor:
    """Shared-FC input columns (channel, level, grid) of the release → our (level, grid, channel)."""
    levels, c = len(model.pool.grids), model.cfg.fuse.out_channels
    g = model.pool.grids[0] ** 3
    return w.reshape(w.shape[0], c, levels, g).permute(0, 2, 3, 1).reshape(w.shape[0], -1)


# ----------------------------------------------------------------------------------------------------------------------
# public entry points
# ----------------------------------------------------------------------------------------------------------------------


def _default_yaml(checkpoint: Path) -> Path:
    cand = checkpoint.with_suffix(".yaml")
    if cand.is_file():
        return cand
    raise OpenPcdetError(
        f"{checkpoint}: an OpenPCDet checkpoint needs its model yaml (give MODEL.yaml, or put {cand.name} beside it)"
    )


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def load_openpcdet(
    checkpoint: str | os.PathLike[str],
    openpcdet_cfg: str | os.PathLike[str] | None = None,
    *,
    cfg_root: str | os.PathLike[str] | None = None,
    device: str | torch.device = "cpu",
) -> tuple[PopRcnn, OpenPcdetConversion]:
    """Our model, in eval mode, holding an OpenPCDet checkpoint's weights, and what the conversion decided."""
    ckpt = Path(checkpoint)
    yml = Path(openpcdet_cfg) if openpcdet_cfg is not None else _default_yaml(ckpt)
    merged, bases = read_openpcdet_yaml(yml, cfg_root)
    conv = config_from_openpcdet(merged, where=str(yml), name=f"openpcdet:{yml.stem}")
    conv.yaml_path, conv.base_configs = str(yml), bases
    state = read_openpcdet_state(ckpt)
    model = PopRcnn(conv.config)
    converted, conv.spconv_layout = convert_state_dict(state, model, str(ckpt))
    model.load_state_dict(converted, strict=True)
    conv.source_sha256 = _sha256(ckpt)
    return model.to(device).eval(), conv


def convert_openpcdet(
    checkpoint: str | os.PathLike[str],
    openpcdet_cfg: str | os.PathLike[str] | None,
    out: str | os.PathLike[str],
    *,
    cfg_root: str | os.PathLike[str] | None = None,
) -> tuple[Path, OpenPcdetConversion]:
    """Convert and write a checkpoint of ours (``.safetensors`` + ``.json``); returns its path and the conversion."""
    model, conv = load_openpcdet(checkpoint, openpcdet_cfg, cfg_root=cfg_root)
    meta = {
        "source": "openpcdet",
        "source_checkpoint": Path(checkpoint).name,
        "source_sha256": conv.source_sha256,
        "openpcdet_yaml": Path(conv.yaml_path).name,
        "openpcdet_base_configs": ",".join(Path(b).name for b in conv.base_configs),
        "spconv_layout": conv.spconv_layout,
    }
    return save_checkpoint(model, out, extra=meta), conv
