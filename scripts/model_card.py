"""Export the demo models and write their model card: ``assets/models/{<preset>.safetensors,.json,README.md,*.png}``.

``python scripts/model_card.py --work ../runs [--iteration N] [--frames-limit K]``

Reads the run folders of ``scripts/train_demo_models.sh`` (``WORK/run_<preset>/``): the final ``model.safetensors`` of
each run, or with ``--iteration N`` the snapshot ``iter_<N>.safetensors`` of both (an interim model, labelled so in
the card). By default the exported weights are the average of the run's kept snapshots from half the shipped
iteration on (SWA, ``python -m detector.train.swa``; ``--swa-from K`` moves the start, ``--swa-from 0`` exports the
snapshot alone), and every export gets its BatchNorm statistics recomputed (precise BN). For the final models both
candidates, the final weights and SWA, are scored on a selection set (``WORK/sim_select``, its own seed) and the one
with the higher mean 3D AP R40 Moderate over Car, Pedestrian and Cyclist ships (a tie ships the final weights): a rule
fixed before any validation number of these runs was seen (:func:`choose`).

Sim-to-real step (final models, when ``WORK/sim_measured`` exists; the recipe makes it): the chosen weights of both
presets are fine-tuned on simulated frames of the ``kitti_measured`` preset (the sensor and scene fitted to the real
KITTI scans by ``benchmarks/sim_vs_real.py``): ``--finetune-iters`` iterations (300), batch 2, one-cycle peak LR
``--finetune-lr`` (5e-4), seed 0, into ``WORK/run_<preset>_measured/``. The fine-tuned pair replaces the pair it
started from only if, for both presets, its mean Moderate AP on the nominal selection set is at most
:data:`FT_TOLERANCE` (1.0) below and on the ``kitti_measured`` selection set ``WORK/sim_select_measured`` above
(:func:`ship_finetuned`, fixed before any fine-tuned number was seen; the real scans never choose). Then, for both
presets side by side, it

1. evaluates each exported checkpoint on ``WORK/sim_val`` with ``python -m workbench.evaluate`` (kept in
   ``WORK/eval_<export>/``; skipped when its ``metrics.csv`` exists), and the candidates not shipped (the snapshot
   alone or SWA, the weights before or after fine-tuning) too, for reference;
2. measures CPU inference time per frame with ``benchmarks/bench_detector.py`` on the shipped demo frame;
3. plots the training curves from ``train_log.csv`` (``training_curves.png``) and the Waymo-style AP by range
   (``range_breakdown.png``);
4. runs ``benchmarks/real_scans.py`` on the real labelled scans of ``../shared/data`` (when present): the models before
   and after fine-tuning beside the ones they replace (``--previous``, default the checkpoints in ``--out``);
5. copies the checkpoints into ``assets/models/`` and writes ``README.md``: data, commands, training time, the choice
   between final weights and SWA, the KITTI 3D AP R40 table, the Waymo-style range breakdown with POP − Voxel per
   cell, the real-scan report, timings, and where the acceptance targets of issue 19 stand.
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import shutil
import subprocess
import sys
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from detector.checkpoint import load_checkpoint
from detector.data.io import atomic_write
from workbench.analysis.breakdown import compare_runs
from workbench.analysis.matching import MATCH_IOU
from workbench.analysis.plots import plot_range_comparison, save_figure

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "assets" / "models"
PRESETS = {"pop_rcnn_v_lite": "POP-RCNN-V lite", "voxel_rcnn_lite": "Voxel-RCNN lite"}
TARGETS = {"Car": 85.0, "Pedestrian": 58.0, "Cyclist": 78.0}  # issue 19: POP-RCNN-V lite, 3D AP R40 Moderate
LIMIT_MB = 25.0
FT_TOLERANCE = 1.0  # mean Moderate AP points the fine-tuned models may lose on the nominal selection set
STAGES = ("backbone3d", "bev", "rpn", "pop_pool", "pop_fuse", "roi_head")


def fmt(v: float, n_gt: int | None = None) -> str:
    if v is None or (isinstance(v, float) and np.isnan(v)):
        return "n/a"
    return f"{v:.2f}" + ("†" if n_gt is not None and 0 < n_gt < 41 else "")


OTHER_SETS = (  # (role, folder, split, preset option) of the sets beside train and validation, when present
    ("selection (final or SWA)", "sim_select", "val", ""),
    ("sim-to-real fine-tuning", "sim_measured", "train", "--preset kitti_measured "),
    ("sim-to-real selection", "sim_select_measured", "val", "--preset kitti_measured "),
)


def data_row(work: Path, role: str, folder: str, split: str, option: str) -> str:
    """A row of the card's data table: the command that makes ``WORK/folder`` and its labels per class."""
    n = len((work / folder / "ImageSets" / f"{split}.txt").read_text().split())
    c = class_counts(work / folder, split)
    other = sum(c.values()) - sum(c[k] for k in TARGETS)
    cmd = f"python -m detector.data.sim --out WORK/{folder} {option}--frames {n} --seed {sim_seed(work / folder)} "
    cmd += f"--split-val {1 if split == 'val' else 0}"
    return f"| {role} | `{cmd}` | {n} | {c['Car']} | {c['Pedestrian']} | {c['Cyclist']} | {other} |"


def sim_seed(root: Path) -> object:
    """The simulator seed of a dataset (``sim_config.json``), ``"?"`` when it has none."""
    cfg_file = root / "sim_config.json"
    return json.loads(cfg_file.read_text())["seed"] if cfg_file.is_file() else "?"


def class_counts(root: Path, split: str) -> Counter:
    """Labelled objects per class in a split."""
    ids = (root / "ImageSets" / f"{split}.txt").read_text().split()
    counts: Counter = Counter()
    for i in ids:
        for line in (root / "training" / "label_2" / f"{i}.txt").read_text().splitlines():
            if line.strip():
                counts[line.split()[0]] += 1
    return counts


def moderate_ap(m: pd.DataFrame, category: str) -> float:
    """KITTI 3D AP R40 Moderate of ``category`` at its matching IoU in a ``metrics.csv`` table (NaN when absent)."""
    sel = m[
        (m.metric == "kitti_3d_r40")
        & (m.category == category)
        & (m.difficulty == "Moderate")
        & (m.iou == MATCH_IOU[category])
    ]
    return float(sel.value.iloc[0]) if len(sel) else float("nan")


def mean_moderate(m: pd.DataFrame) -> float:
    """Mean 3D AP R40 Moderate over the classes of :data:`TARGETS` (a missing class counts 0)."""
    return float(np.mean([np.nan_to_num(moderate_ap(m, c)) for c in TARGETS]))


def choose(scores: dict[str, pd.DataFrame]) -> tuple[str, dict[str, float]]:
    """The rule that picks the shipped weights among candidates (``{"final": metrics, "SWA": metrics}`` on the
    selection set): the highest mean 3D AP R40 Moderate over the classes of :data:`TARGETS` (a missing class counts 0);
    a tie goes to the first candidate. Returns the chosen name and every candidate's mean."""
    means = {k: mean_moderate(m) for k, m in scores.items()}
    best = max(means.values())
    return next(k for k, v in means.items() if v == best), means


def ship_finetuned(means: dict[str, dict[str, float]]) -> bool:
    """The rule that decides whether the fine-tuned models replace the ones they started from. ``means[preset]`` holds
    the mean Moderate AP (:func:`mean_moderate`) of ``"before"``/``"after"`` fine-tuning on the nominal selection set
    (keys ``"before"``, ``"after"``) and on the ``kitti_measured`` one (``"before measured"``, ``"after measured"``).
    True when, for every preset, the fine-tuned model loses at most :data:`FT_TOLERANCE` on the nominal set and gains
    on the measured one: both presets change together, so the POP − Voxel comparison stays between equals."""
    return all(
        m["after"] >= m["before"] - FT_TOLERANCE and m["after measured"] > m["before measured"] for m in means.values()
    )


def finetune(ckpt: Path, preset: str, work: Path, iters: int, lr: float) -> Path:
    """``ckpt`` fine-tuned on ``WORK/sim_measured`` (resumable, kept in ``WORK/run_<preset>_measured``), exported as
    ``WORK/export/<ckpt stem>_ft_measured.safetensors`` (+ ``.json``). A run folder that started from other weights
    (its ``init_from.json``) is an error, not a result."""
    from detector.checkpoint import read_checkpoint_config
    from detector.train.loop import TrainConfig, train

    run = work / f"run_{preset}_measured"
    export = work / "export" / f"{ckpt.stem}_ft_measured.safetensors"
    record = run / "init_from.json"
    if record.is_file() and json.loads(record.read_text())["sha256"] != sha256(ckpt):
        raise SystemExit(f"model_card: {run} was fine-tuned from other weights than {ckpt} (move it away to redo it)")
    if not export.is_file():
        if not (run / "model.safetensors").is_file():
            resume = (run / "state.pt").is_file()
            tc = TrainConfig(iters=iters, batch_size=2, lr=lr, seed=0)
            cfg = read_checkpoint_config(ckpt)
            train(cfg, work / "sim_measured", run, tc, resume=resume, init_from=None if resume else ckpt)
        for ext in (".safetensors", ".json"):
            shutil.copy((run / "model").with_suffix(ext), export.with_suffix(ext))
    return export


def kitti_table(metrics: dict[str, pd.DataFrame]) -> str:
    rows = ["| model | " + " | ".join(f"{c} {d}" for c in TARGETS for d in ("Easy", "Mod.", "Hard")) + " |"]
    rows.append("|---|" + "---:|" * 9)
    for title, m in metrics.items():
        cells = []
        for c in TARGETS:
            for d in ("Easy", "Moderate", "Hard"):
                sel = m[
                    (m.metric == "kitti_3d_r40") & (m.category == c) & (m.difficulty == d) & (m.iou == MATCH_IOU[c])
                ]
                cells.append(fmt(float(sel.value.iloc[0]), int(sel.num_gt.iloc[0])) if len(sel) else "n/a")
        rows.append(f"| {title} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def range_table(cmp: pd.DataFrame, a: str, b: str) -> str:
    head = (
        f"| class | level | range | GT | AP {a} | AP {b} | **AP {a} − {b}** | APH {a} | APH {b} | **APH {a} − {b}** |"
    )
    rows = [head, "|---|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for d in cmp.to_dict("records"):
        vals = [d[k] for k in (f"AP {a}", f"AP {b}", f"AP {a} − {b}", f"APH {a}", f"APH {b}", f"APH {a} − {b}")]
        n = int(d["num_gt"])
        cells = [fmt(v, n) if i % 3 != 2 else (f"{v:+.2f}" if not np.isnan(v) else "n/a") for i, v in enumerate(vals)]
        rows.append(f"| {d['category']} | {d['level']} | {d['range']} | {n} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def plot_curves(logs: dict[str, pd.DataFrame], total: int, path: Path) -> None:
    from matplotlib.figure import Figure  # optional heavy dependency: loaded only when the card is drawn

    fig = Figure(figsize=(13, 3.6), layout="constrained")
    axes = fig.subplots(1, 4)
    for k, (title, log) in enumerate(logs.items()):
        colour = f"C{k}"
        w = max(1, min(50, len(log) // 20))
        for ax, col, name in (
            (axes[0], "total", "total loss"),
            (axes[1], ["rpn_cls", "rpn_loc", "rpn_dir"], "RPN loss"),
            (axes[2], ["rcnn_cls", "rcnn_reg", "rcnn_corner"], "RoI-head loss"),
        ):
            y = log[col].sum(axis=1) if isinstance(col, list) else log[col]
            ax.plot(log["iteration"], y, color=colour, alpha=0.15, lw=0.6)
            ax.plot(log["iteration"], y.rolling(w, min_periods=1).mean(), color=colour, label=title)
            ax.set_title(f"{name} (moving mean of {w})")
        axes[3].plot(log["iteration"], log["lr"], color=colour, label=title)
    axes[3].set_title(f"learning rate (one cycle, {total} it.)")
    for ax in axes:
        ax.set_xlabel("iteration")
        ax.grid(alpha=0.3)
        ax.set_xlim(0, total)
    axes[0].legend()
    save_figure(fig, path)


def precise(ckpt: Path, work: Path, out: Path, frames: int) -> Path:
    """``ckpt`` with its BatchNorm statistics recomputed on the first ``frames`` training frames (kept in ``out``)."""
    if not out.is_file():
        cmd = [sys.executable, "-m", "detector.train.precise_bn", "--checkpoint", str(ckpt), "--data",
               str(work / "sim_train"), "--frames", str(frames), "--out", str(out)]  # fmt: skip
        subprocess.run(cmd, check=True, cwd=REPO)
    return out


def snapshots(run: Path, start: int, stop: int) -> list[Path]:
    """The kept snapshots ``iter_<N>.safetensors`` of a run with ``start <= N <= stop``, in order."""
    found = sorted((int(p.stem.split("_")[1]), p) for p in run.glob("iter_*.safetensors") if p.stem[5:].isdigit())
    return [p for n, p in found if start <= n <= stop]


def swa(ckpts: list[Path], work: Path, out: Path, frames: int) -> Path:
    """The mean of ``ckpts`` with recomputed BatchNorm statistics (``python -m detector.train.swa``; kept in ``out``)."""
    if not out.is_file():
        cmd = [sys.executable, "-m", "detector.train.swa", "--checkpoints", *map(str, ckpts), "--data",
               str(work / "sim_train"), "--frames", str(frames), "--out", str(out)]  # fmt: skip
        subprocess.run(cmd, check=True, cwd=REPO)
    return out


def real_scans(models: dict[str, Path], previous: Path, out: Path) -> str | None:
    """``benchmarks/real_scans.py`` on the real labelled scans of ``../shared/data``: ``models`` (column title ->
    checkpoint) beside the checkpoints in ``previous`` (the previous demo models, before they are replaced); None
    when the real scans are absent."""
    if not (REPO.parent / "shared" / "data" / "kitti").is_dir():
        return None
    if not out.is_file():
        cols = [f"{k}={p}" for k, p in models.items()]
        cols += [f"{PRESETS[k]} (previous)={previous / f'{k}.safetensors'}" for k in PRESETS
                 if (previous / f"{k}.safetensors").is_file()]  # fmt: skip
        cmd = [sys.executable, str(REPO / "benchmarks" / "real_scans.py"), "--models", *cols, "--out", str(out)]
        subprocess.run(cmd, check=True, cwd=REPO)
    return out.read_text()


def evaluate(ckpt: Path, data: Path, out: Path, frames_limit: int | None) -> pd.DataFrame:
    if not (out / "metrics.csv").is_file():
        cmd = [sys.executable, "-m", "workbench.evaluate", "--data", str(data), "--split", "val", "--checkpoint",
               str(ckpt), "--out", str(out)]  # fmt: skip
        if frames_limit:
            cmd += ["--frames-limit", str(frames_limit)]
        subprocess.run(cmd, check=True, cwd=REPO)
    return pd.read_csv(out / "metrics.csv")


def bench(ckpts: dict[str, Path], out: Path, threads: int) -> dict:
    if not out.is_file():
        cmd = [sys.executable, str(REPO / "benchmarks" / "bench_detector.py"), "--presets",
               ",".join(f"{k}={p}" for k, p in ckpts.items()), "--repeat", "5", "--threads", str(threads), "--no-spconv",
               "--json", str(out)]  # fmt: skip
        subprocess.run(cmd, check=True, cwd=REPO)
    return json.loads(out.read_text())


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--work", type=Path, default=REPO.parent / "runs", help="WORK_DIR of scripts/train_demo_models.sh")
    p.add_argument("--iteration", type=int, help="export the iter_<N> snapshots (interim models), not the final")
    p.add_argument("--frames-limit", type=int, help="evaluate only the first K validation frames")
    p.add_argument("--threads", type=int, default=2, help="threads of the inference-time benchmark (2)")
    p.add_argument("--out", type=Path, default=OUT)
    p.add_argument("--precise-bn", type=int, default=64, help="training frames for precise BN (0 = keep the EMA)")
    p.add_argument("--swa-from", type=int, help="average the snapshots from this iteration on (default: half the "
                   "shipped iteration; 0 = the snapshot alone)")  # fmt: skip
    p.add_argument("--select", type=Path, help="selection set that picks final weights or SWA (default: "
                   "WORK/sim_select; the final models need it)")  # fmt: skip
    p.add_argument("--finetune-iters", type=int, default=300, help="sim-to-real fine-tuning iterations (300)")
    p.add_argument("--finetune-lr", type=float, default=0.0005, help="its one-cycle peak learning rate (5e-4)")
    p.add_argument("--previous", type=Path, help="the demo models the new ones replace, for the real-scan report "
                   "(default: the checkpoints in --out)")  # fmt: skip
    args = p.parse_args(argv)
    work: Path = args.work
    tag = f"iter_{args.iteration:06d}" if args.iteration else "model"
    select: Path = args.select or work / "sim_select"
    ckpts, logs, metrics, train_cfgs, alone, averaged, chosen = {}, {}, {}, {}, {}, {}, {}
    for preset, title in PRESETS.items():
        run = work / f"run_{preset}"
        ckpt = run / f"{tag}.safetensors"
        if not ckpt.is_file():
            raise SystemExit(f"model_card: {ckpt} not found (train first: bash scripts/train_demo_models.sh)")
        log = pd.read_csv(run / "train_log.csv")
        it = args.iteration or int(log["iteration"].max())
        logs[title] = log[log["iteration"] <= it]
        train_cfgs[preset] = json.loads((run / "train_config.json").read_text())
        swa_from = it // 2 if args.swa_from is None else args.swa_from
        snaps = snapshots(run, swa_from, it) if swa_from else []
        if tag == "model" and snaps and snaps[-1].stem != f"iter_{it:06d}":
            snaps.append(ckpt)  # the final weights, when --keep-every does not divide the schedule
        plain = ckpt
        if args.precise_bn:
            name = f"{preset}_{tag}_pbn{args.precise_bn}.safetensors"
            plain = precise(ckpt, work, work / "export" / name, args.precise_bn)
        if len(snaps) > 1:
            if not args.precise_bn:
                raise SystemExit("model_card: averaged weights need recomputed BatchNorm statistics (--precise-bn > 0)")
            name = f"{preset}_{tag}_swa{swa_from}_pbn{args.precise_bn}.safetensors"
            averaged_ckpt = swa(snaps, work, work / "export" / name, args.precise_bn)
            ckpt, other = averaged_ckpt, plain
            if tag == "model":  # the final models: final weights or SWA, by the selection rule
                if not (select / "ImageSets" / "val.txt").is_file():
                    raise SystemExit(f"model_card: no selection set {select} (bash scripts/train_demo_models.sh makes it)")
                cands = {"final": plain, "SWA": averaged_ckpt}
                pick, means = choose(
                    {k: evaluate(c, select, work / f"select_{c.stem}", args.frames_limit) for k, c in cands.items()}
                )
                chosen[preset] = (pick, means)
                ckpt, other = cands[pick], cands["SWA" if pick == "final" else "final"]
            if ckpt == averaged_ckpt:
                averaged[preset] = [int(p.stem.split("_")[1]) if p.stem.startswith("iter_") else it for p in snaps]
            label = f"iteration {it} alone" if other == plain else "SWA"
            alone[f"{title}, {label} (not shipped)"] = evaluate(
                other, work / "sim_val", work / f"eval_{other.stem}", args.frames_limit
            )
        else:
            ckpt = plain
        ckpts[preset] = ckpt
        metrics[title] = evaluate(ckpt, work / "sim_val", work / f"eval_{ckpt.stem}", args.frames_limit)
    real_models = {f"{PRESETS[k]} (new)": c for k, c in ckpts.items()}
    ft_means: dict[str, dict[str, float]] = {}
    ship_ft = False
    if tag == "model" and (work / "sim_measured").is_dir():  # sim-to-real fine-tuning (module docstring)
        select_m = work / "sim_select_measured"
        for need in (work / "sim_measured" / "gt_database" / "index.json", select_m / "ImageSets" / "val.txt"):
            if not need.is_file():
                raise SystemExit(f"model_card: {need} not found (bash scripts/train_demo_models.sh makes it)")
        ft = {k: finetune(c, k, work, args.finetune_iters, args.finetune_lr) for k, c in ckpts.items()}
        for k in PRESETS:
            ft_means[k] = {
                f"{when}{suffix}": mean_moderate(evaluate(c, data, work / f"{prefix}_{c.stem}", args.frames_limit))
                for when, c in (("before", ckpts[k]), ("after", ft[k]))
                for suffix, data, prefix in (("", select, "select"), (" measured", select_m, "select_measured"))
            }
        ship_ft = ship_finetuned(ft_means)
        real_models = {f"{PRESETS[k]} (before fine-tuning)": c for k, c in ckpts.items()}
        real_models |= {f"{PRESETS[k]} (fine-tuned kitti_measured)": c for k, c in ft.items()}
        for k, title in PRESETS.items():
            other, label = (ckpts[k], "before fine-tuning") if ship_ft else (ft[k], "fine-tuned on kitti_measured")
            alone[f"{title}, {label} (not shipped)"] = evaluate(
                other, work / "sim_val", work / f"eval_{other.stem}", args.frames_limit
            )
            if ship_ft:
                ckpts[k] = ft[k]
                metrics[title] = evaluate(ft[k], work / "sim_val", work / f"eval_{ft[k].stem}", args.frames_limit)
    iteration = args.iteration or int(min(int(lg["iteration"].max()) for lg in logs.values()))
    n_train = len((work / "sim_train" / "ImageSets" / "train.txt").read_text().split())
    n_val = len((work / "sim_val" / "ImageSets" / "val.txt").read_text().split())
    seeds = {name: sim_seed(work / name) for name in ("sim_train", "sim_val")}
    per_epoch = -(-n_train // train_cfgs["pop_rcnn_v_lite"]["batch_size"])
    tc = train_cfgs["pop_rcnn_v_lite"]
    total = tc["iters"] or tc["epochs"] * per_epoch
    timing = bench(ckpts, work / f"bench_{ckpts['pop_rcnn_v_lite'].stem}.json", args.threads)

    args.out.mkdir(parents=True, exist_ok=True)
    previous = args.previous or args.out
    real_out = work / f"real_scans_{ckpts['pop_rcnn_v_lite'].stem}{'_ft' if ft_means else ''}.md"
    real = real_scans(real_models, previous, real_out)
    plot_curves(logs, total, args.out / "training_curves.png")
    save_figure(plot_range_comparison(metrics), args.out / "range_breakdown.png")
    for preset, ckpt in ckpts.items():
        for ext in (".safetensors", ".json"):
            src = ckpt.with_suffix(ext)
            size_mb = src.stat().st_size / 1e6
            if size_mb > LIMIT_MB:
                raise SystemExit(f"model_card: {src} is {size_mb:.1f} MB, over the {LIMIT_MB:.0f} MB budget")
            shutil.copy(src, args.out / f"{preset}{ext}")

    (a, ma), (b, mb) = metrics.items()
    short = {a: "POP", b: "Voxel"}
    cmp = compare_runs({short[a]: ma, short[b]: mb})
    train_counts, val_counts = class_counts(work / "sim_train", "train"), class_counts(work / "sim_val", "val")
    hours = {t: lg["seconds"].sum() / 3600 for t, lg in logs.items()}
    status = []
    for c, target in TARGETS.items():
        v = moderate_ap(ma, c)
        status.append(f"| {c} | {target:.0f} | {fmt(v)} | {'**met**' if v >= target else 'not yet'} |")
    res = timing["results"]
    time_rows = "\n".join(
        f"| {PRESETS[k]} | {r['timings']['total']:.2f} | "
        + " | ".join(f"{r['timings'].get(s, 0.0):.3f}" for s in STAGES)
        + f" | {r['peak_rss_mb']:.0f} |"
        for k, r in res.items()
    )
    state = (
        "final models at the end of the schedule"
        if tag == "model"
        else f"**interim snapshots at iteration {iteration} of {total}** — training is not finished"
    )
    if "pop_rcnn_v_lite" in averaged:
        state += "; weights averaged over the snapshots at iterations " + ", ".join(
            map(str, averaged["pop_rcnn_v_lite"])
        )
    if ship_ft:
        state += ", then fine-tuned on frames of the simulator's `kitti_measured` preset, fitted to real KITTI scans"
    frames_note = f"the first {args.frames_limit} frames of " if args.frames_limit else ""
    swa_text = ""
    if chosen:
        n_select = len((select / "ImageSets" / "val.txt").read_text().split())
        select_seed = sim_seed(select)
        swa_text = f"""### Final weights or SWA

Two candidates per model: the final weights, and the mean of the snapshots from half the schedule on (stochastic weight
averaging, Izmailov et al. 2018: `python -m detector.train.swa --checkpoints RUN/iter_*.safetensors --data WORK/sim_train
--frames {args.precise_bn} --out OUT.safetensors`). The rule that picks one was fixed in `scripts/model_card.py`
(`choose`) before the runs ended: the higher mean 3D AP R40 Moderate over Car, Pedestrian and Cyclist on a selection
set of its own ({n_select} frames, `python -m detector.data.sim --out WORK/sim_select --frames {n_select} --seed {select_seed}
--split-val 1`), never on the validation set below; a tie ships the final weights.

| model | final | SWA | shipped |
|---|---:|---:|---|
""" + "\n".join(
            f"| {PRESETS[k]} | {m['final']:.2f} | {m['SWA']:.2f} | {pick} |" for k, (pick, m) in chosen.items()
        ) + "\n\nThe KITTI table lists the candidate not shipped for comparison.\n\n"
    elif averaged:
        snaps_txt = ", ".join(map(str, averaged["pop_rcnn_v_lite"]))
        swa_text = f"""The shipped weights are the mean of each run's snapshots at iterations {snaps_txt} (stochastic weight
averaging, Izmailov et al. 2018: `python -m detector.train.swa --checkpoints RUN/iter_*.safetensors --data WORK/sim_train
--frames {args.precise_bn} --out OUT.safetensors`; the same iterations for both models, chosen by a rule fixed in
`scripts/model_card.py` — every kept snapshot from half the shipped iteration on — not by their validation scores).
At a high learning rate each snapshot carries a bias of its own in z and heading that the average cancels; the KITTI
table lists the last snapshot alone for comparison.

"""
    ft_text = ""
    if ft_means:
        n_m = len((work / "sim_measured" / "ImageSets" / "train.txt").read_text().split())
        n_sm = len((work / "sim_select_measured" / "ImageSets" / "val.txt").read_text().split())
        ft_rows = "\n".join(
            f"| {PRESETS[k]} | {m['before']:.2f} | {m['after']:.2f} | {m['after'] - m['before']:+.2f} | "
            f"{m['before measured']:.2f} | {m['after measured']:.2f} | {m['after measured'] - m['before measured']:+.2f} |"
            for k, m in ft_means.items()
        )
        ft_hours = {
            k: pd.read_csv(work / f"run_{k}_measured" / "train_log.csv")["seconds"].sum() / 3600 for k in PRESETS
        }
        ft_text = f"""### Sim-to-real fine-tuning

The simulator's `kitti_measured` preset is fitted to the real KITTI scans (`python benchmarks/sim_vs_real.py`: the
sensor's intensity fade with range, 80 m range, 0.18° steps, the hood's shadow, returns from inside foliage, a rising
ground, unlabelled roadside clutter). The weights chosen above are fine-tuned on {n_m} frames of it (`python -m detector.data.sim --out
WORK/sim_measured --preset kitti_measured --frames {n_m} --seed {sim_seed(work / 'sim_measured')} --split-val 0`, GT database), both
presets alike ({', '.join(f'{PRESETS[k]} {h:.2f} h' for k, h in ft_hours.items())} of compute; the fine-tuned models keep
their run's BatchNorm moving averages, which by the end of it describe `kitti_measured` frames):

```
python -m detector.train --preset PRESET --data WORK/sim_measured --out WORK/run_PRESET_measured \\
    --init-from WORK/export/CHOSEN.safetensors --iters {args.finetune_iters} --batch-size 2 --lr {args.finetune_lr} --seed 0
```

The rule, fixed in `scripts/model_card.py` (`ship_finetuned`) before any fine-tuned number was seen: the fine-tuned
models ship only if, for both presets, their mean 3D AP R40 Moderate (Car, Pedestrian, Cyclist) on the nominal
selection set drops by at most {FT_TOLERANCE:.1f} and rises on a `kitti_measured` selection set ({n_sm} frames, `--preset
kitti_measured --seed {sim_seed(work / 'sim_select_measured')}`); both presets change together. The real scans never choose.

| model | nominal selection, before | after | Δ | kitti_measured selection, before | after | Δ |
|---|---:|---:|---:|---:|---:|---:|
{ft_rows}

**{'The fine-tuned models ship.' if ship_ft else 'The fine-tuned models do not ship; they are listed below for comparison.'}**

"""
    real_text = (
        "`python benchmarks/real_scans.py` on the labelled real scans of `../shared/data/kitti` (range x 0–70.4 m,\n"
        "|y| < 40 m; recall per class at BEV IoU 0.5 and at the KITTI 3D IoU, confident (score ≥ 0.5) unmatched\n"
        "detections in the camera image per frame), the new models beside the previous ones. Goal of issue 19: Car\n"
        "recall at 3D IoU 0.7 ≥ 50 %, ≤ 2 confident unmatched detections per frame.\n\n" + real
        if real
        else "The real KITTI scans of `../shared/data` were not available: `python benchmarks/real_scans.py` not run."
    )
    card = f"""# Demo models

Two detectors trained by this project on its own simulated LiDAR ({state}), shipped so that `inspect`, `serve`,
`evaluate`, `fp` and the notebooks show a detector that works out of the box. They are the default model of those
commands (`pop_rcnn_v_lite.safetensors`); pass `--checkpoint assets/models/voxel_rcnn_lite.safetensors` for the
baseline. Each checkpoint is `safetensors` weights plus its detector config as JSON (strictly validated on load).

| file | preset | parameters | size | SHA-256 |
|---|---|---:|---:|---|
""" + "\n".join(
        f"| `{k}.safetensors` | `{k}` | {_parameters(ckpts[k]):,} | "
        f"{ckpts[k].stat().st_size / 1e6:.1f} MB | `{sha256(args.out / f'{k}.safetensors')}` |"
        for k in PRESETS
    ) + f"""

Generated by `python scripts/model_card.py{' --iteration ' + str(iteration) if args.iteration else ''}{'' if args.swa_from is None else f' --swa-from {args.swa_from}'}` on
{datetime.date.today().isoformat()}; every number below is read from the files it names.

## Data

Simulated with `detector.data.sim` (ray-cast HDL-64E-like sensor, procedural streets, KITTI layout, labels exact):

| set | command | frames | Car | Pedestrian | Cyclist | other classes |
|---|---|---:|---:|---:|---:|---:|
| train | `python -m detector.data.sim --out WORK/sim_train --frames {n_train} --seed {seeds['sim_train']} --split-val 0` | {n_train} | {train_counts['Car']} | {train_counts['Pedestrian']} | {train_counts['Cyclist']} | {sum(train_counts.values()) - sum(train_counts[c] for c in TARGETS)} |
| validation | `python -m detector.data.sim --out WORK/sim_val --frames {n_val} --seed {seeds['sim_val']} --split-val 1` | {n_val} | {val_counts['Car']} | {val_counts['Pedestrian']} | {val_counts['Cyclist']} | {sum(val_counts.values()) - sum(val_counts[c] for c in TARGETS)} |
""" + "".join(data_row(work, *row) + "\n" for row in OTHER_SETS if (work / row[1] / "ImageSets" / f"{row[2]}.txt").is_file()) + f"""
The validation set comes from another seed: no frame, street or object is shared with the training set (nor with
the selection sets, which choose among candidate weights and are never reported as accuracy).

## Training

`bash scripts/train_demo_models.sh WORK` runs the whole recipe (resumable; re-run it until both runs are done):
GT database (`python -m detector.train.gt_database --data WORK/sim_train`), then for both presets, with identical data,
schedule and seed,

```
python -m detector.train --preset PRESET --data WORK/sim_train --out WORK/run_PRESET \\
    {f"--iters {tc['iters']}" if tc['iters'] else f"--epochs {tc['epochs']}"} --batch-size {tc['batch_size']} --lr {tc['lr']} --seed {tc['seed']} --checkpoint-every 100 --keep-every 500
```

AdamW + one-cycle (peak LR {tc['lr']}, weight decay {tc['weight_decay']}, gradient clip {tc['grad_clip']}), {total}
iterations of {tc['batch_size']} frames; augmentation: GT sampling ({', '.join(f'{c} {n}' for c, n in tc['augment']['sample_groups'])}),
flip, rotation ±{np.degrees(tc['augment']['rotation']):.0f}°, scaling {tc['augment']['scaling']}. On this project's
2-core CPU machine both runs train side by side with one thread each (`OMP_NUM_THREADS=1`).

| model | iterations shipped | compute time (sum of step times) | mean s / iteration |
|---|---:|---:|---:|
""" + "\n".join(
        f"| {t} | {int(lg['iteration'].max())} / {total} | {hours[t]:.1f} h | {lg['seconds'].mean():.2f} |"
        for t, lg in logs.items()
    ) + """

![training curves](training_curves.png)

""" + swa_text + (
        f"""Before export, each model's BatchNorm statistics are recomputed with its exported weights on the first
{args.precise_bn} training frames (precise BN; `detector.train.swa` does it for an average, and for a snapshot alone
`python -m detector.train.precise_bn --checkpoint RUN/{tag}.safetensors --data WORK/sim_train --frames {args.precise_bn}
--out OUT.safetensors`; the weights are unchanged). Mid-schedule, the
moving averages that BatchNorm keeps lag the weights badly enough to break the eval-mode network; see
`detector/train/precise_bn.py` for the measurement.
"""
        if args.precise_bn
        else "BatchNorm statistics are the training run's moving averages.\n"
    ) + ft_text + f"""

## Accuracy on the validation set

`python -m workbench.evaluate --data WORK/sim_val --split val --checkpoint assets/models/PRESET.safetensors --out EVAL`
on {frames_note}the validation set. † marks cells with fewer than 41 ground-truth boxes (KITTI R40 is biased low
there and every AP is noisy). These are simulated frames: the numbers are not comparable with the paper's KITTI or
Waymo results.

### KITTI-style 3D AP R40 (IoU 0.7 / 0.5 / 0.5)

{kitti_table({**metrics, **alone})}

Acceptance targets of issue 19 (POP-RCNN-V lite, Moderate):

| class | target | measured | |
|---|---:|---:|---|
{chr(10).join(status)}

### Waymo-style range breakdown: POP-RCNN-V lite (POP) against Voxel-RCNN lite (Voxel)

AP / APH (%) at IoU 0.7 / 0.5 / 0.5; LEVEL_1 = boxes with more than 5 points, LEVEL_2 = all boxes with points;
range by the 3D distance of the box centre. The difference POP − Voxel is reported in every cell, whatever its sign.

{range_table(cmp, 'POP', 'Voxel')}

![AP by range](range_breakdown.png)

## Real KITTI scans

{real_text}

## CPU inference time per frame

`python benchmarks/bench_detector.py --presets assets/models/pop_rcnn_v_lite.safetensors,assets/models/voxel_rcnn_lite.safetensors --threads {timing['threads']} --no-spconv`
on the shipped frame `assets/kitti_sim/training/velodyne/000000.bin` (median of 5 runs after a warm-up, {timing['threads']}
threads, this project's 2-core machine; seconds):

| model | total | backbone3d | bev | rpn | pop_pool | pop_fuse | roi_head | peak RSS (MB) |
|---|---:|---:|---:|---:|---:|---:|---:|---:|
{time_rows}

## Limits

- Trained and validated on simulated LiDAR only (the sim-to-real step too: simulated frames made to look like real
  KITTI scans): expect lower accuracy on real KITTI or Waymo frames (other objects, clutter and label conventions;
  the real-scan table above); fine-tune with `python -m detector.train --preset PRESET --init-from
  assets/models/PRESET.safetensors` on your data.
- Narrow `lite` presets sized for CPU training: every stage of the paper's design, far fewer channels than the paper.
"""
    with atomic_write(args.out / "README.md") as f:
        f.write(card)
    print(f"wrote {args.out / 'README.md'} and the checkpoints of iteration {iteration}")
    return 0


def sha256(path: Path) -> str:
    """Hex SHA-256 of a file (the card names the exact files it describes; ``tests/test_demo_models.py`` checks)."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def _parameters(ckpt: Path) -> int:
    return sum(p.numel() for p in load_checkpoint(ckpt).parameters())


if __name__ == "__main__":
    sys.exit(main())
