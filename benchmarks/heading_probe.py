"""Does the BEV map carry the heading direction? The RPN's direction bin at positive anchors, per class.

The refinement stage cannot fix a box that faces backwards: its heading target is flip-invariant (OpenPCDet's, and
ours, DETECTOR.md §1.9), so a detection keeps the direction of its proposal, which the RPN's 2-bin direction
classifier set (DETECTOR.md §1.6). This measures that classifier where it is trained — at the positive anchors of the
anchor targets (DETECTOR.md §1.4) — on the frames of a labelled split, per class: the share whose direction bin is
wrong. With ``--probe-data`` it also refits the direction head alone (a linear probe: the same 1×1 conv, Adam on the
cross-entropy, starting from the model's weights) on the frozen BEV map of a training split, and measures the refit
on the same held-out frames: no better there means the map itself lacks the direction, not the head.

Measured on the demo models (200 frames of the model card's validation set; probe on 100 augmented frames of their
fine-tuning set): pedestrian direction bins wrong 40.8 % (POP-RCNN-V lite) vs 23.0 % (Voxel-RCNN lite); the refit
does no better (43.4 % / 29.0 %). Cars 8.4 % / 9.1 %, cyclists 8.5 % / 6.1 %.

Run: ``python benchmarks/heading_probe.py --data VAL_ROOT [--split val] [--frames 200] [--models NAME_OR_CKPT ...]
[--probe-data TRAIN_ROOT --probe-frames 100] [--out probe.json]``.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from detector.bev import height_compression
from detector.cli import UsageError, run_guarded
from detector.model import PopRcnn
from detector.rpn_targets import assign_anchor_targets
from detector.train.augment import AugmentConfig
from detector.train.data import TrainDataset, collate
from detector.voxelize import voxelize
from workbench.session import DEMO_MODELS, open_model


@dataclass(frozen=True)
class Positives:
    """The positive anchors of a set of frames: the BEV feature under each, its anchor slot and targets."""

    features: torch.Tensor
    """(P, C) BEV map features at the anchor's cell."""
    anchor: torch.Tensor
    """(P,) int64 anchor slot within its cell (class-major, then rotation)."""
    direction: torch.Tensor
    """(P,) int64 target direction bin."""
    label: torch.Tensor
    """(P,) int64 1-based class of the assigned ground truth."""


@torch.no_grad()
def positives(model: PopRcnn, dataset: TrainDataset, frames: int, desc: str = "frames") -> Positives:
    """The positive anchors of the first ``frames`` frames of ``dataset`` (augmented as the dataset says)."""
    cfg = model.cfg
    a = model.rpn.head.num_anchors
    out: list[list[torch.Tensor]] = [[], [], [], []]
    n = min(frames, len(dataset))
    for i in tqdm(range(n), desc=desc, unit="frame", disable=None):
        batch, gt = collate([dataset[i]])
        vox = voxelize(
            batch.points[:, :4].float(), cfg.voxel, batch_index=batch.batch_index, batch_size=1, training=False
        )
        sparse = model.backbone(vox)
        bev = model.bev(height_compression(sparse.levels["conv_out"]), model.bev_stride).features[0]
        h, w = bev.shape[1:]
        t = assign_anchor_targets(model.rpn.anchors.view(h, w, a, 7), gt.boxes[0], gt.labels[0], cfg.rpn)
        labels = t.labels.reshape(h, w, a)
        y, x, k = (labels > 0).nonzero(as_tuple=True)
        out[0].append(bev[:, y, x].T)
        out[1].append(k)
        out[2].append(t.dir_targets.reshape(h, w, a)[y, x, k].long())
        out[3].append(labels[y, x, k].long())
    c = model.rpn.head.conv_dir.in_channels
    if not out[0]:
        return Positives(torch.zeros(0, c), *(torch.zeros(0, dtype=torch.long) for _ in range(3)))
    return Positives(*(torch.cat(v) for v in out))


def head_weights(model: PopRcnn) -> tuple[torch.Tensor, torch.Tensor]:
    """The direction head as ``(A, bins, C)`` weights and ``(A, bins)`` biases (the 1×1 conv regrouped by anchor)."""
    conv = model.rpn.head.conv_dir
    a = model.rpn.head.num_anchors
    bias = conv.bias if conv.bias is not None else torch.zeros(conv.out_channels)
    return conv.weight.detach().reshape(a, -1, conv.in_channels).clone(), bias.detach().reshape(a, -1).clone()


def logits(weight: torch.Tensor, bias: torch.Tensor, pos: Positives) -> torch.Tensor:
    """(P, bins) direction logits of the head ``(weight, bias)`` at the positive anchors."""
    return torch.einsum("pc,pkc->pk", pos.features, weight[pos.anchor]) + bias[pos.anchor]


def wrong(weight: torch.Tensor, bias: torch.Tensor, pos: Positives, names: tuple[str, ...]) -> dict[str, object]:
    """Per class name: ``{"wrong_pct", "anchors"}``, the share of positive anchors whose direction bin is wrong."""
    bad = logits(weight, bias, pos).argmax(dim=1) != pos.direction
    res: dict[str, object] = {}
    for k, name in enumerate(names, start=1):
        m = pos.label == k
        n = int(m.sum())
        res[name] = {"wrong_pct": 100.0 * float(bad[m].float().mean()) if n else None, "anchors": n}
    return res


def refit(
    weight: torch.Tensor, bias: torch.Tensor, pos: Positives, steps: int = 2000, lr: float = 1e-3
) -> tuple[torch.Tensor, torch.Tensor]:
    """The direction head refitted on ``pos`` (full-batch Adam on the cross-entropy, from ``(weight, bias)``)."""
    w, b = weight.clone().requires_grad_(), bias.clone().requires_grad_()
    opt = torch.optim.Adam([w, b], lr=lr)
    for _ in range(steps):
        loss = F.cross_entropy(logits(w, b, pos), pos.direction)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return w.detach(), b.detach()


def probe(
    model: PopRcnn, val: TrainDataset, frames: int, train: TrainDataset | None = None, train_frames: int = 0
) -> dict[str, object]:
    """The direction error of ``model``'s head on ``val``, and (with ``train``) of the head refitted on it."""
    names = model.cfg.class_names
    w, b = head_weights(model)
    held = positives(model, val, frames, "held-out frames")
    res: dict[str, object] = {"frames": min(frames, len(val)), "model head": wrong(w, b, held, names)}
    if train is not None and train_frames > 0:
        fit = positives(model, train, train_frames, "probe frames")
        if fit.direction.numel() == 0:
            raise UsageError("the probe frames have no positive anchor (no labelled object of the detected classes)")
        rw, rb = refit(w, b, fit)
        res["refit head"] = wrong(rw, rb, held, names)
        res["refit head, on its own frames"] = wrong(rw, rb, fit, names)
    return res


def _dataset(model: PopRcnn, root: Path, split: str, augment: AugmentConfig | None) -> TrainDataset:
    if not (root / "ImageSets" / f"{split}.txt").is_file():
        raise UsageError(f"{root}: no split {split!r} (ImageSets/{split}.txt)")
    ds = TrainDataset(root, split, model.cfg, augment)
    if len(ds) == 0:
        raise UsageError(f"{root}: the {split} split has no frames")
    return ds


def main(argv: list[str] | None = None) -> int:
    """Print (and write) the direction error per model and class; returns the exit status (2 on bad input)."""
    p = argparse.ArgumentParser(prog="heading_probe", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, required=True, help="labelled KITTI-layout folder (held-out frames)")
    p.add_argument("--split", default="val", help="its split")
    p.add_argument("--frames", type=int, default=200, help="held-out frames (the first of the split)")
    p.add_argument("--models", nargs="+", default=list(DEMO_MODELS), help="demo-model names or checkpoints")
    p.add_argument("--probe-data", type=Path, help="training folder to refit the direction head on (train split)")
    p.add_argument("--probe-frames", type=int, default=100, help="its frames (augmented: flip, rotation, scaling)")
    p.add_argument("--out", type=Path, help="also write the numbers as JSON")
    args = p.parse_args(argv)

    def body() -> int:
        if args.frames < 1 or args.probe_frames < 1:
            raise UsageError("--frames and --probe-frames must be ≥ 1")
        res: dict[str, object] = {}
        for entry in args.models:
            model = open_model(str(DEMO_MODELS.get(entry, entry)), warn_prefix="").eval()
            val = _dataset(model, args.data, args.split, None)
            train = None
            if args.probe_data is not None:
                train = _dataset(model, args.probe_data, "train", AugmentConfig(gt_sampling=False))
            res[entry] = r = probe(model, val, args.frames, train, args.probe_frames)
            for head in ("model head", "refit head"):
                if head in r:
                    cells = ", ".join(
                        f"{c} {v['wrong_pct']:.1f} % of {v['anchors']}"  # type: ignore[index]
                        for c, v in r[head].items()  # type: ignore[attr-defined]
                        if v["anchors"]  # type: ignore[index]
                    )
                    print(f"{entry}, {head}: direction bin wrong at positive anchors: {cells}")
        if args.out is not None:
            args.out.write_text(json.dumps(res, indent=1) + "\n")
        return 0

    return run_guarded(p.prog, body)


if __name__ == "__main__":
    raise SystemExit(main())
