"""The training loop: ``python -m detector.train --preset NAME --data DIR --out RUN_DIR``.

Voxel-RCNN / POP-RCNN recipe (`../shared/reference/DETECTOR.md` §1.14): ``adam_onecycle`` = Adam with decoupled weight
decay (``torch.optim.AdamW``, betas (0.95, 0.99)) under a one-cycle schedule (``torch.optim.lr_scheduler.OneCycleLR``:
LR/10 → LR by cosine over the first 40 % then down to LR/10/1e4, β1 0.95 → 0.85 → 0.95), gradient-norm clipping at 10.

Multi-process data parallelism is PyTorch's own: launch with ``torchrun --nproc_per_node=N -m detector.train ...``
(``--nnodes`` to span machines); each rank trains on its shard from a ``DistributedSampler`` inside
``DistributedDataParallel`` (gloo on CPU, nccl on GPU; BatchNorm statistics stay per rank, as DDP leaves them); losses
are averaged over ranks for the log, and only rank 0 writes logs and checkpoints.

A run folder holds ``config.json`` (detector), ``train_config.json``, ``train_log.csv`` (every loss term, lr, seconds
per iteration), ``last.safetensors`` + ``state.pt`` (resume point: optimizer, schedule, RNG states, iteration) and, at
the end, ``model.safetensors`` (and ``iter_<N>.safetensors`` every ``--keep-every`` iterations). ``--resume``
continues from ``state.pt`` — refusing options that differ from ``train_config.json``, other than how often to save
or validate, a model (``--preset``, ``--set``) that differs from ``config.json``, and data that differ from
``data.json`` (a SHA-256 of the train split's frame ids, each frame's label and calibration files and point-file
size, and the GT database's index; not of the folder's location, so a copy of the data on another machine resumes) —
and reproduces the uninterrupted run exactly for a fixed seed: a sample's
augmentation is seeded by (seed, epoch, index), the epoch order by (seed, epoch), and the RNGs of dropout and RoI
sampling are restored.

``--init-from CHECKPOINT`` starts the run from trained weights instead of random ones (fine-tuning, OpenPCDet's
``--pretrained_model``): one of ours (``.safetensors``) or an OpenPCDet checkpoint (``.pth``; its model yaml beside it
or given with ``--openpcdet-cfg``, ``--cfg-root`` for its ``_BASE_CONFIG_``); the network of ``--preset`` (with
``--set``) must have the same tensors, or it is a one-line error naming the first that differs. The run trains with
its own config (score thresholds, NMS, ... may differ from the checkpoint's) and records the source and the SHA-256
of its weights in ``init_from.json``.

The data, the GT database, the ``--init-from`` weights and (with ``--resume``) the resume point are read before the
run folder is touched; a run that stops (an error, Ctrl-C, SIGTERM) before its first resume point removes what it
wrote (and the run folder, if it created it), so the folder holds either a resumable run or nothing of this one. A
``state.pt`` that cannot be read is a one-line error naming it.

Validation comes in as a callable (:data:`Validation`: model, iteration → metric name → value), called every
``val_every`` epochs and logged to ``val_log.csv``; this package never imports the workbench, whose KITTI validation
(:func:`workbench.training.kitti_validation`) ``python -m workbench.train`` passes in. That command takes the flags of
this one (:func:`build_parser`, :func:`main`), which refuses ``--val-every`` > 0 as it has no hook of its own.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import os
import shutil
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import torch
from torch import nn
from torch.utils.data import DataLoader, DistributedSampler

from detector.checkpoint import OPENPCDET_SUFFIXES, check_state_dict, load_checkpoint, load_model, save_checkpoint
from detector.cli import (
    ArgumentParser,
    UsageError,
    add_set_argument,
    check_device,
    check_output_folder,
    parse,
    run_guarded,
)
from detector.config import ConfigError, DetectorConfig, apply_overrides, preset
from detector.data.io import DataError, atomic_write
from detector.model import PopRcnn
from detector.progress import progress as progress_bar
from detector.train.augment import AugmentConfig, GtDatabase
from detector.train.data import TrainDataset, collate

__all__ = ["TrainConfig", "Validation", "ValidationFactory", "build_parser", "main", "train"]

LOSS_TERMS = ("rpn_cls", "rpn_loc", "rpn_dir", "rcnn_cls", "rcnn_reg", "rcnn_corner", "total")


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation and data settings of a run."""

    epochs: int = 80
    """Passes over the training split (ignored when ``iters`` is set)."""
    iters: int | None = None
    """Total iterations; overrides ``epochs``."""
    batch_size: int = 2
    """Frames per iteration per process."""
    lr: float = 0.01
    """Peak learning rate (0.01 OpenPCDet, 0.00707 the release, 0.007 the paper)."""
    weight_decay: float = 0.01
    """Decoupled weight decay."""
    moms: tuple[float, float] = (0.95, 0.85)
    """β1 at the start / at the peak of the one cycle."""
    pct_start: float = 0.4
    """Share of the schedule spent warming up."""
    div_factor: float = 10.0
    """Initial LR = lr / div_factor; final LR = initial / 1e4."""
    grad_clip: float = 10.0
    """Gradient-norm clipping."""
    seed: int = 0
    """Seeds augmentation, epoch order, dropout and RoI sampling."""
    num_workers: int = 0
    """DataLoader workers per process."""
    checkpoint_every: int = 100
    """Iterations between resume points (and at the end of every epoch)."""
    keep_every: int = 0
    """Iterations between kept weight snapshots ``iter_<N>.safetensors`` (0 = none; the resume point is overwritten)."""
    val_every: int = 0
    """Epochs between validations on the ``val`` split (0 = never)."""
    val_frames: int = 50
    """Frames of the val split used by the periodic validation."""
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    """Augmentation chain."""


Validation = Callable[[PopRcnn, int], Mapping[str, float]]
"""A validation hook: ``(model, iteration) -> {metric name: value}``, called with the model in eval mode under
``torch.no_grad``; an empty mapping (nothing to score) writes no row."""

ValidationFactory = Callable[[str | os.PathLike[str], TrainConfig], Validation]
"""Builds the :data:`Validation` of a run from its dataset folder and :class:`TrainConfig` (e.g. ``val_frames``)."""


# ----------------------------------------------------------------------------------------------------------------------
# distributed plumbing
# ----------------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Dist:
    rank: int = 0
    world: int = 1
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device: str) -> Dist:
    """Join the process group when launched by torchrun (WORLD_SIZE > 1)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist(0, 1, torch.device(device))
    rank = int(os.environ["RANK"])
    local = int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = device.startswith("cuda")
    torch.distributed.init_process_group("nccl" if use_cuda else "gloo")
    dev = torch.device(f"cuda:{local}") if use_cuda else torch.device("cpu")
    if use_cuda:
        torch.cuda.set_device(dev)
    return Dist(rank, world, dev)


def _all_mean(values: torch.Tensor, dist: Dist) -> torch.Tensor:
    if dist.world > 1:
        values = values.clone()
        torch.distributed.all_reduce(values)
        values /= dist.world
    return values


# ----------------------------------------------------------------------------------------------------------------------
# the loop
# ----------------------------------------------------------------------------------------------------------------------


def _batches(dataset: TrainDataset, tc: TrainConfig, dist: Dist, epoch: int, skip: int) -> Iterator:
    dataset.set_epoch(epoch)
    sampler = DistributedSampler(dataset, num_replicas=dist.world, rank=dist.rank, shuffle=True, seed=tc.seed)
    sampler.set_epoch(epoch)
    idx = list(sampler)
    batches = [idx[i : i + tc.batch_size] for i in range(0, len(idx), tc.batch_size)][skip:]
    # A DataLoader without a generator draws its workers' base seed from the global RNG when its iterator is made, at
    # every epoch start and at a resume point: a resumed run's dropout masks then differed from the uninterrupted run's.
    # Its own generator, a function of (seed, epoch, rank), leaves the global RNG alone.
    gen = torch.Generator().manual_seed((tc.seed * 1_000_003 + epoch) * 1009 + dist.rank)
    loader = DataLoader(dataset, batch_sampler=batches, collate_fn=collate, num_workers=tc.num_workers, generator=gen)
    return iter(loader)


def iters_per_epoch(num_frames: int, tc: TrainConfig, world: int) -> int:
    """Iterations per epoch for every rank (DistributedSampler pads the split to a multiple of the world size)."""
    return max(1, math.ceil(math.ceil(num_frames / world) / tc.batch_size))


def _optimizer(model: nn.Module, tc: TrainConfig, total: int) -> tuple[torch.optim.Optimizer, object]:
    opt = torch.optim.AdamW(
        model.parameters(), lr=tc.lr / tc.div_factor, betas=(tc.moms[0], 0.99), weight_decay=tc.weight_decay
    )
    sched = torch.optim.lr_scheduler.OneCycleLR(
        opt,
        max_lr=tc.lr,
        total_steps=max(total, 2),
        pct_start=tc.pct_start,
        anneal_strategy="cos",
        cycle_momentum=True,
        base_momentum=tc.moms[1],
        max_momentum=tc.moms[0],
        div_factor=tc.div_factor,
        final_div_factor=1e4,
    )
    return opt, sched


def train(
    cfg: DetectorConfig,
    data: str | os.PathLike[str],
    out: str | os.PathLike[str],
    tc: TrainConfig,
    *,
    resume: bool = False,
    device: str = "cpu",
    gt_database: str | os.PathLike[str] | None = None,
    stop_after: int | None = None,
    progress: bool = True,
    validate: Validation | None = None,
    init_from: str | os.PathLike[str] | None = None,
    init_openpcdet_cfg: str | os.PathLike[str] | None = None,
    init_cfg_root: str | os.PathLike[str] | None = None,
) -> PopRcnn:
    """Train ``cfg`` on ``data``'s train split into the run folder ``out`` (see the module docstring).

    ``init_from``: a checkpoint whose weights the run starts from (fine-tuning; not with ``resume``); for an OpenPCDet
    ``.pth``, ``init_openpcdet_cfg`` is its model yaml (default: the ``.yaml`` of the same stem beside it) and
    ``init_cfg_root`` OpenPCDet's ``tools/`` folder for its ``_BASE_CONFIG_`` (:func:`detector.checkpoint.load_model`).

    ``stop_after`` ends the process's work after that many iterations of this call (to test interruption); the run
    folder then resumes from there. ``validate`` is called every ``tc.val_every`` epochs on rank 0 and its metrics
    are appended to ``val_log.csv`` (one row per validation, ``iteration`` first).

    Raises:
        ValueError: ``tc.val_every`` > 0 without a ``validate`` hook.
    """
    if tc.val_every and validate is None:
        raise ValueError(f"val_every={tc.val_every} needs a validate hook (e.g. workbench.training.kitti_validation)")
    dist = init_distributed(device)
    out = Path(out)
    if not Path(data).is_dir():
        raise DataError(f"{data}: not a KITTI dataset folder (the data folder does not exist)")
    if out.exists() and not out.is_dir():
        raise UsageError(f"{out}: the run folder exists and is not a folder")
    db = db_path = None
    if tc.augment.gt_sampling:
        db_path = Path(gt_database) if gt_database else Path(data) / "gt_database"
        db = GtDatabase.load(db_path)
    dataset = TrainDataset(data, "train", cfg, tc.augment, tc.seed, db)
    if len(dataset) == 0:
        raise DataError(f"{data}: the train split has no frames")
    dataset.check_frames(progress=progress and dist.main)
    data_record = _data_record(dataset, db_path)
    per_epoch = iters_per_epoch(len(dataset), tc, dist.world)
    total = tc.iters if tc.iters is not None else tc.epochs * per_epoch

    torch.manual_seed(tc.seed + 1000 * dist.rank)
    model = PopRcnn(cfg).to(dist.device)
    init_record = None
    if init_from is not None:
        if resume:
            raise UsageError("--init-from starts a run from other weights; --resume continues a run from its own")
        init_record = _init_weights(model, Path(init_from), init_openpcdet_cfg, init_cfg_root)
    gen = torch.Generator().manual_seed(tc.seed * 7919 + dist.rank)
    opt, sched = _optimizer(model, tc, total)
    start = 0
    state_path = out / "state.pt"
    if resume:
        if not state_path.is_file():
            raise UsageError(f"{out}: nothing to resume (no state.pt)")
        _check_resume_config(out, tc)
        _check_resume_data(out, data_record)
        state = _load_state(state_path)
        _check_resume_model(out, cfg)
        loaded = load_checkpoint(out / "last.safetensors", config=cfg)
        model.load_state_dict(loaded.state_dict())
        start = _restore_state(state_path, state, opt, sched, gen, dist)
    run = _RunFolder(out, keep=resume or not dist.main)
    log_file = None
    bar = None
    finished = False
    try:
        if not resume and dist.main:
            with atomic_write(out / "config.json", "w") as f:
                f.write(cfg.to_json() + "\n")
            with atomic_write(out / "train_config.json", "w") as f:
                json.dump(asdict(tc), f, indent=2)
            if init_record is not None:
                with atomic_write(out / "init_from.json", "w") as f:
                    json.dump(init_record, f, indent=2)
        if dist.main and not (out / "data.json").is_file():  # (a run folder from before data.json gets one now)
            with atomic_write(out / "data.json", "w") as f:
                json.dump(data_record, f, indent=2)
        net: nn.Module = model
        if dist.world > 1:
            net = nn.parallel.DistributedDataParallel(
                model, device_ids=[dist.device.index] if dist.device.type == "cuda" else None
            )
        model.train()
        log_path = out / "train_log.csv"
        if dist.main:
            new = not log_path.exists() or not resume
            if not new:
                _truncate_log(log_path, start)
            log_file = open(log_path, "w" if new else "a", newline="")
            writer = csv.writer(log_file)
            if new:
                writer.writerow(["iteration", "epoch", "lr", *LOSS_TERMS, "seconds"])
        show = progress and dist.main
        # a log line at every 1 % of the schedule when stderr is a file or a pipe (nohup, the demo recipe)
        bar = progress_bar(desc=f"train {cfg.name}", total=total, initial=start, unit="it", enabled=show, lines=100)
        it = start
        done_here = 0
        while it < total:
            epoch, skip = divmod(it, per_epoch)
            for batch, gt in _batches(dataset, tc, dist, epoch, skip):
                if it >= total:
                    break
                t0 = time.perf_counter()
                out_ = net(batch.to(dist.device), targets=gt.to(dist.device), generator=gen)
                losses = out_.losses
                assert losses is not None
                opt.zero_grad(set_to_none=True)
                losses["total"].backward()
                nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
                opt.step()
                lr = opt.param_groups[0]["lr"]
                sched.step()
                it += 1
                done_here += 1
                vals = _all_mean(torch.stack([losses[k].detach().float() for k in LOSS_TERMS]).cpu(), dist)
                sec = time.perf_counter() - t0
                if dist.main:
                    writer.writerow([it, epoch, f"{lr:.6g}", *(f"{v:.6f}" for v in vals.tolist()), f"{sec:.3f}"])
                    log_file.flush()
                    bar.set_postfix(
                        loss=f"{vals[-1]:.3f}",
                        rpn=f"{vals[0] + vals[1] + vals[2]:.3f}",
                        rcnn=f"{vals[3] + vals[4] + vals[5]:.3f}",
                        lr=f"{lr:.2e}",
                    )
                    bar.update(1)
                end_of_epoch = it % per_epoch == 0
                if it % tc.checkpoint_every == 0 or end_of_epoch or it == total:
                    _save_state(model, opt, sched, gen, it, out, dist)
                    run.saved = True
                if tc.keep_every and it % tc.keep_every == 0 and dist.main:
                    save_checkpoint(model, out / f"iter_{it:06d}.safetensors")
                if validate and end_of_epoch and tc.val_every and (it // per_epoch) % tc.val_every == 0 and dist.main:
                    _log_validation(model, validate, it, out)
                if stop_after is not None and done_here >= stop_after:
                    finished = True
                    return model
        if dist.main:
            save_checkpoint(model, out / "model.safetensors")
        finished = True
        return model
    finally:
        if bar is not None:
            bar.close()
        if log_file is not None:
            log_file.close()
        if not finished:
            run.discard_unless_resumable()
        if dist.world > 1 and torch.distributed.is_initialized():
            torch.distributed.barrier()


class _RunFolder:
    """The run folder of one call: created on demand, and what this call wrote removed again if the call stops
    before its first resume point (a fresh run then leaves nothing; ``keep`` for a resumed run and other ranks)."""

    def __init__(self, out: Path, keep: bool) -> None:
        self.out = out
        self.keep = keep
        self.saved = False
        self.created: list[Path] = []
        if keep:
            return
        p = Path(os.path.abspath(out))
        missing = []
        while not p.exists():
            missing.append(p)
            p = p.parent
        self.before = set(os.listdir(out)) if out.is_dir() else set()
        for d in reversed(missing):
            d.mkdir()
            self.created.append(d)

    def discard_unless_resumable(self) -> None:
        if self.keep or self.saved:
            return
        if self.created:
            shutil.rmtree(self.created[0], ignore_errors=True)
            return
        for name in set(os.listdir(self.out)) - self.before:
            p = self.out / name
            if p.is_dir():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)


def _init_weights(
    model: PopRcnn,
    path: Path,
    openpcdet_cfg: str | os.PathLike[str] | None = None,
    cfg_root: str | os.PathLike[str] | None = None,
) -> dict[str, str]:
    """Load the weights of checkpoint ``path`` into ``model`` (same tensors required); returns the provenance record."""
    if not path.is_file():
        raise UsageError(f"--init-from {path}: no such checkpoint file")
    if (openpcdet_cfg is not None or cfg_root is not None) and not path.name.lower().endswith(OPENPCDET_SUFFIXES):
        raise UsageError("--openpcdet-cfg/--cfg-root are for an OpenPCDet --init-from checkpoint (.pth)")
    src = load_model(path, openpcdet_cfg=openpcdet_cfg, cfg_root=cfg_root)
    have = src.state_dict()
    check_state_dict(model.state_dict(), have, f"--init-from {path} does not fit --preset {model.cfg.name}")
    model.load_state_dict(have, strict=True)
    weights = path if path.suffix != ".json" else path.with_suffix(".safetensors")
    digest = hashlib.sha256(weights.read_bytes()).hexdigest() if weights.is_file() else ""
    return {"init_from": str(path), "sha256": digest, "source_config": src.cfg.name}


def _load_state(path: Path) -> dict:
    """Read ``state.pt``; a truncated, corrupt or foreign file is a :class:`DataError` naming it."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # zip / unpickling / EOF errors of a damaged file
        reason = (str(e).splitlines() or [type(e).__name__])[0]
        raise DataError(
            f"{path}: not a readable training state ({type(e).__name__}: {reason}); "
            "restore it or start a new run folder"
        ) from None
    keys = ("iteration", "optimizer", "scheduler", "torch_rng", "roi_rng")
    if not isinstance(state, dict) or any(k not in state for k in keys):
        raise DataError(f"{path}: not a training state of detector.train (expected the keys {', '.join(keys)})")
    return state


def _restore_state(path: Path, state: dict, opt, sched, gen: torch.Generator, dist: Dist) -> int:
    """Load the optimizer, schedule and RNG states; returns the iteration. A state that does not fit: DataError."""
    try:
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        start = int(state["iteration"])
        if len(state["torch_rng"]) != dist.world:
            raise ValueError(f"saved by {len(state['torch_rng'])} processes, resumed with {dist.world}")
        torch.set_rng_state(state["torch_rng"][dist.rank])
        gen.set_state(state["roi_rng"][dist.rank])
    except (ValueError, KeyError, IndexError, TypeError, RuntimeError) as e:
        reason = (str(e).splitlines() or [type(e).__name__])[0]
        raise DataError(f"{path}: does not fit this run ({reason})") from None
    return start


def _truncate_log(path: Path, last: int) -> None:
    """Drop the log rows written after the resume point (iterations > ``last`` were trained again, not kept)."""
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    kept = rows[:1] + [r for r in rows[1:] if r and r[0].isdigit() and int(r[0]) <= last]
    if len(kept) != len(rows):
        with atomic_write(path, "w") as f:
            csv.writer(f).writerows(kept)


#: TrainConfig fields a resumed run may change: they do not touch the optimisation, the data or the schedule.
_FREE_ON_RESUME = frozenset({"checkpoint_every", "keep_every", "val_every", "val_frames", "num_workers"})


def _check_resume_config(out: Path, tc: TrainConfig) -> None:
    """A resumed run must continue the same schedule: refuse settings that differ from ``train_config.json``."""
    path = out / "train_config.json"
    if not path.is_file():
        raise UsageError(f"{out}: nothing to resume (no train_config.json)")
    try:
        stored = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DataError(f"{path}: not readable JSON ({e}); restore it or start a new run folder") from None
    if not isinstance(stored, dict):
        raise DataError(f"{path}: not a train_config.json of detector.train")
    now = json.loads(json.dumps(asdict(tc)))
    for key in sorted(set(stored) & set(now) - _FREE_ON_RESUME):
        if stored[key] != now[key]:
            raise UsageError(
                f"{out}: --resume with {key}={json.dumps(now[key])}, but the run was started with "
                f"{key}={json.dumps(stored[key])} (pass the same options, or start a new run folder)"
            )


def _first_difference(a: object, b: object, path: str = "") -> tuple[str, object, object] | None:
    """The first dotted key (in ``a``'s order) where two JSON-like values differ: ``(key, a's, b's)``, or None."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in [*a, *(k for k in b if k not in a)]:
            if k not in a or k not in b:
                return f"{path}{k}", a.get(k), b.get(k)
            diff = _first_difference(a[k], b[k], f"{path}{k}.")
            if diff is not None:
                return diff
        return None
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            diff = _first_difference(x, y, f"{path}{i}.")
            if diff is not None:
                return diff
        return None
    return None if a == b else (path.rstrip("."), a, b)


def _check_resume_model(out: Path, cfg: DetectorConfig) -> None:
    """A resumed run must train the model it started (``config.json``): refuse another preset or ``--set``. Fields
    added to the config since the run started take their defaults, as loading its checkpoints does."""
    path = out / "config.json"
    if not path.is_file():
        raise UsageError(f"{out}: nothing to resume (no config.json)")
    try:
        data = json.loads(path.read_text())
        if not isinstance(data, dict):
            raise ConfigError("not a JSON object")
        stored = DetectorConfig.from_dict(data)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, ConfigError) as e:
        raise DataError(
            f"{path}: not a model config of detector.train ({e}); restore it or start a new run folder"
        ) from None
    diff = _first_difference(json.loads(stored.to_json()), json.loads(cfg.to_json()))
    if diff is not None:
        key, was, now = diff
        raise UsageError(
            f"{out}: --resume with {key}={json.dumps(now)}, but the run was started with {key}={json.dumps(was)} "
            "(pass the same --preset and --set, or start a new run folder)"
        )


def _data_record(dataset: TrainDataset, db_path: Path | None) -> dict[str, object]:
    """What a resumed run must find again (``data.json``): the train split's frame ids in order, each frame's label and
    calibration bytes and point-file size, and the GT database's ``index.json`` — one SHA-256 over them — with the
    folder and the frame count for the message. The location is not hashed: a copy of the data elsewhere resumes."""
    h = hashlib.sha256()
    ds = dataset.ds
    for fid in ds.ids:
        f = ds.files(fid)
        h.update(f"{fid}\0{f.points.stat().st_size}\0".encode())
        for path in (f.label, f.calib):
            body = path.read_bytes() if path is not None else b""
            h.update(f"{len(body) if path is not None else -1}\0".encode() + body)
    index = None if db_path is None else db_path / "index.json"
    h.update(b"\0gt_database\0" + (index.read_bytes() if index is not None and index.is_file() else b"-"))
    db = None if db_path is None else str(db_path)
    return {"data": str(ds.root), "train_frames": len(ds.ids), "gt_database": db, "sha256": h.hexdigest()}


def _check_resume_data(out: Path, now: dict[str, object]) -> None:
    """A resumed run must train on the data it started on: refuse other data than ``data.json`` records (a run folder
    without one, from before it was written, is not checked)."""
    path = out / "data.json"
    if not path.is_file():
        return
    try:
        stored = json.loads(path.read_text())
        digest, frames, where = stored["sha256"], stored["train_frames"], stored["data"]
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError) as e:
        raise DataError(
            f"{path}: not a data.json of detector.train ({e}); restore it or start a new run folder"
        ) from None
    if digest != now["sha256"]:
        raise UsageError(
            f"{out}: --resume on other data than the run started on ({frames} train frames in {where}; now "
            f"{now['train_frames']} in {now['data']}: the split, labels, calibration, point files or GT database "
            "differ); pass the run's data, or start a new run folder"
        )


def _save_state(model: PopRcnn, opt, sched, gen: torch.Generator, it: int, out: Path, dist: Dist) -> None:
    rngs = [torch.get_rng_state()]
    gens = [gen.get_state()]
    if dist.world > 1:
        rngs = [torch.empty_like(rngs[0]) for _ in range(dist.world)]
        gens = [torch.empty_like(gens[0]) for _ in range(dist.world)]
        torch.distributed.all_gather_object(rngs, torch.get_rng_state())
        torch.distributed.all_gather_object(gens, gen.get_state())
    if not dist.main:
        return
    save_checkpoint(model, out / "last.safetensors")
    state = {
        "iteration": it,
        "optimizer": opt.state_dict(),
        "scheduler": sched.state_dict(),
        "torch_rng": rngs,
        "roi_rng": gens,
    }
    with atomic_write(out / "state.pt", "wb") as f:
        torch.save(state, f)


def _log_validation(model: PopRcnn, validate: Validation, it: int, out: Path) -> None:
    """Run the hook in eval mode without gradients, append its metrics to ``val_log.csv`` and print them."""
    model.eval()
    try:
        with torch.no_grad():
            metrics = dict(validate(model, it))
    finally:
        model.train()
    if not metrics:
        return
    row = {"iteration": it, **metrics}
    path = out / "val_log.csv"
    new = not path.exists()
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(row))
        if new:
            w.writeheader()
        w.writerow(row)
    print("val " + ", ".join(f"{k} {v}" for k, v in row.items()))


# ----------------------------------------------------------------------------------------------------------------------
# CLI
# ----------------------------------------------------------------------------------------------------------------------


PROG = "python -m detector.train"
_DEFAULTS = TrainConfig()  # every default of the CLI is the dataclass's


def build_parser(prog: str = PROG) -> ArgumentParser:
    """The train command line, shared by ``python -m detector.train`` and ``python -m workbench.train``."""
    d = _DEFAULTS
    p = ArgumentParser(prog=prog, description="Train a POP-RCNN / Voxel-RCNN preset.")
    p.add_argument("--preset", default="pop_rcnn_v_lite", help="detector preset (python -m detector.summary lists)")
    p.add_argument("--data", required=True, help="KITTI-layout dataset root with ImageSets/train.txt")
    p.add_argument("--out", required=True, help="run folder (logs, checkpoints)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--epochs", type=int, help=f"passes over the train split (default {d.epochs})")
    g.add_argument("--iters", type=int, help="total iterations (instead of epochs)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last resume point")
    p.add_argument(
        "--init-from",
        metavar="CHECKPOINT",
        help="start from these weights (ours .safetensors, or an OpenPCDet .pth): fine-tuning",
    )
    p.add_argument("--openpcdet-cfg", metavar="MODEL.yaml", help="model yaml of an OpenPCDet --init-from checkpoint")
    p.add_argument("--cfg-root", metavar="DIR", help="OpenPCDet tools/ folder, for the yaml's _BASE_CONFIG_")
    p.add_argument(
        "--batch-size", type=int, default=d.batch_size, help=f"frames per iteration (default {d.batch_size})"
    )
    p.add_argument("--lr", type=float, default=d.lr, help=f"peak learning rate (default {d.lr})")
    p.add_argument("--weight-decay", type=float, default=d.weight_decay, help=f"default {d.weight_decay}")
    p.add_argument("--seed", type=int, default=d.seed, help=f"default {d.seed}")
    p.add_argument("--workers", type=int, default=d.num_workers, help="DataLoader workers per process")
    p.add_argument(
        "--checkpoint-every",
        type=int,
        default=d.checkpoint_every,
        help=f"iterations between resume points ({d.checkpoint_every})",
    )
    p.add_argument(
        "--keep-every",
        type=int,
        default=d.keep_every,
        help=f"iterations between kept iter_N.safetensors ({d.keep_every} = none)",
    )
    p.add_argument(
        "--val-every",
        type=int,
        default=d.val_every,
        help=f"epochs between validations on the val split ({d.val_every} = off; needs python -m workbench.train)",
    )
    p.add_argument("--no-augment", action="store_true", help="no augmentation at all")
    p.add_argument("--no-gt-sampling", action="store_true", help="augment without GT database sampling")
    p.add_argument("--gt-database", help="GT database folder (default DATA/gt_database)")
    p.add_argument("--device", default="cpu", help="where to train: cpu, cuda or cuda:N")
    add_set_argument(p)
    return p


def main(
    argv: Sequence[str] | None = None,
    *,
    make_validation: ValidationFactory | None = None,
    prog: str = PROG,
    named_checkpoints: Mapping[str, Path] | None = None,
) -> int:
    """Parse the train command line and train; returns the exit status.

    Args:
        argv: arguments (default ``sys.argv[1:]``).
        make_validation: builds the validation hook of ``--val-every`` (none here: ``--val-every`` > 0 is then a
            usage error pointing to ``python -m workbench.train``, which passes one).
        prog: the command's name in messages.
        named_checkpoints: checkpoints ``--init-from`` also takes by name (``python -m workbench.train`` passes the
            demo models), where no file of that name exists.
    """
    p = build_parser(prog)
    args = parse(p, argv)

    def body() -> int:
        cfg = apply_overrides(preset(args.preset), args.overrides)
        for name in ("batch_size", "workers", "checkpoint_every", "keep_every", "val_every"):
            if getattr(args, name) < (0 if name in ("workers", "keep_every", "val_every") else 1):
                raise UsageError(f"--{name.replace('_', '-')} must be positive")
        if args.val_every and make_validation is None:
            raise UsageError(
                f"--val-every {args.val_every}: {prog} has no validation; use python -m workbench.train (same flags)"
            )
        if (args.epochs is not None and args.epochs < 1) or (args.iters is not None and args.iters < 1):
            raise UsageError("--epochs/--iters must be at least 1")
        if not (math.isfinite(args.lr) and args.lr > 0):
            raise UsageError(f"--lr must be a positive number, got {args.lr}")
        if not (math.isfinite(args.weight_decay) and args.weight_decay >= 0):
            raise UsageError(f"--weight-decay must be >= 0, got {args.weight_decay}")
        if (args.openpcdet_cfg or args.cfg_root) and not args.init_from:
            raise UsageError("--openpcdet-cfg/--cfg-root are for an OpenPCDet --init-from checkpoint (.pth)")
        if not Path(args.data).is_dir():
            raise UsageError(f"--data {args.data}: the data folder does not exist (not a KITTI dataset folder)")
        check_output_folder(args.out)
        check_device(args.device)
        aug = AugmentConfig(gt_sampling=not args.no_gt_sampling)
        if args.no_augment:
            aug = AugmentConfig(gt_sampling=False, flip=False, rotation=0.0, scaling=(1.0, 1.0))
        tc = TrainConfig(
            iters=args.iters,
            batch_size=args.batch_size,
            lr=args.lr,
            weight_decay=args.weight_decay,
            seed=args.seed,
            num_workers=args.workers,
            checkpoint_every=args.checkpoint_every,
            keep_every=args.keep_every,
            val_every=args.val_every,
            augment=aug,
        )
        if args.epochs is not None:
            tc = replace(tc, epochs=args.epochs)
        validate = make_validation(args.data, tc) if make_validation is not None and tc.val_every else None
        init_from = args.init_from
        names = named_checkpoints or {}
        if init_from is not None and not Path(init_from).is_file():
            if init_from in names:
                init_from = str(names[init_from])
            elif names:
                raise UsageError(
                    f"--init-from {init_from}: no such checkpoint file, nor a model name ({', '.join(sorted(names))})"
                )
        try:
            train(
                cfg,
                args.data,
                args.out,
                tc,
                resume=args.resume,
                device=args.device,
                gt_database=args.gt_database,
                validate=validate,
                init_from=init_from,
                init_openpcdet_cfg=args.openpcdet_cfg,
                init_cfg_root=args.cfg_root,
            )
        except KeyboardInterrupt as e:
            if (Path(args.out) / "state.pt").is_file():  # a resume point was written: the run folder is kept
                e.note = f"{args.out} keeps its last resume point; add --resume to continue"  # type: ignore[attr-defined]
            raise
        if int(os.environ.get("RANK", "0")) == 0:
            print(f"wrote {Path(args.out) / 'model.safetensors'}")
        return 0

    return run_guarded(p.prog, body)
