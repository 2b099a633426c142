"""``python -m workbench.evaluate``: score a split's predictions with KITTI AP and Waymo-style AP/APH, and report.

Usage::

    python -m workbench.evaluate --data DATASET_DIR --split val --predictions PRED_DIR --out OUT_DIR

``PRED_DIR`` holds one KITTI-format result file per frame (``<id>.txt``, 16 fields with the score last, as OpenPCDet's
``--save_to_file`` writes); a frame without a file counts as a frame without detections and is listed in the report.
``OUT_DIR`` receives ``metrics.csv`` (columns ``metric, category, difficulty, range, iou, value, num_gt``),
``report.md`` (tables laid out like the POP-RCNN paper's Tables I-IV and its KITTI val table, with the published rows
beside ours, labelled as numbers from a different dataset) and three figures (``ap_vs_range.png``,
``pr_curves.png``, ``recall_vs_points.png``). Definitions: `../shared/reference/EVALUATION.md` §1 (KITTI) and §2
(Waymo); implementations in :mod:`workbench.analysis`.

Every output path and option is checked before any work, and the outputs are written into a hidden staging folder
(``.OUT_DIR.partial-*`` beside ``OUT_DIR``, or ``OUT_DIR/.partial-*`` when it exists) that is moved into place only
when the run is complete: bad input, a full disk, Ctrl-C or SIGTERM give one line on stderr (exit status 2, 130 or
143) and no output; a folder the user already had keeps its other files. A run replaces the outputs of an earlier
run in the same ``OUT_DIR``: ``report.md`` embeds only the figures this run drew, and the figures (and, when the
detector ran, the ``predictions/<id>.txt`` files) of an earlier run that this run did not write are removed, so the
folder never mixes two runs. Without ``--predictions`` the detector runs over the split
(``--checkpoint``, ``--preset``, or by default the demo model in ``assets/models``) and writes its KITTI result files
(with scores, the 2D box projected through ``P2``) to ``OUT_DIR/predictions`` first, so other tools can read them;
:func:`predict_split` runs any ``predict(frame) -> list[KittiObject]`` and
:func:`detector.data.predictions.detections_to_kitti` turns LiDAR
boxes + scores into such lines. ``torchrun --nproc_per_node=N -m workbench.evaluate ...`` shards the inference: every
rank predicts its share of the frames and rank 0 scores the whole split.

KITTI-layout labels exist only for objects inside the front camera image. Before the KITTI metrics, predictions whose
projected box lies outside the image are removed, as mmdetection3d's ``KittiMetric`` does
(:func:`detector.data.predictions.in_image_mask`; the rule and the number removed, per class, are stated in
``report.md`` and printed); ``--keep-outside-image`` scores every prediction. The Waymo-style metrics always score
every prediction (:func:`evaluate_split`), and on a dataset whose ``sim_config.json`` says its labels are 360°
(``label_fov: all``, the simulator's ``waymo`` preset) the rule is not applied at all.
"""

from __future__ import annotations

import io
import os
import sys
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import torch

from detector.cli import (
    ArgumentParser,
    UsageError,
    add_ids_argument,
    check_device,
    check_output_folder,
    exit_process,
    frame_ids,
    parse,
    run_guarded,
    staged_output,
)
from detector.data.fov import image_size_of
from detector.data.io import Calibration, KittiObject, LabelError, atomic_write, write_label
from detector.data.kitti import KittiDataset, KittiFrame
from detector.data.predictions import detections_to_kitti, load_predictions
from detector.progress import progress as progress_bar
from workbench import session
from workbench.analysis import breakdown as bd
from workbench.analysis.camera_fov import FovFilter, filter_inputs, labels_cover_all_around
from workbench.analysis.kitti_ap import KittiResult, evaluate_kitti
from workbench.analysis.matching import EvalInputs, FrameRecord, build_inputs
from workbench.analysis.paper import published_table
from workbench.analysis.plots import plot_ap_vs_range, plot_pr_curves, plot_recall_vs_points
from workbench.analysis.waymo_ap import WaymoResult, evaluate_waymo
from workbench.session import DetectedFrame, add_model_arguments, detect_points, open_model_from_args

if TYPE_CHECKING:
    import pandas as pd

__all__ = [
    "FIGURES",
    "Evaluation",
    "Predictor",
    "add_data_arguments",
    "add_fov_argument",
    "camera_fov_off_reason",
    "check_data_arguments",
    "detector_predictor",
    "evaluate_split",
    "main",
    "model_description",
    "predict_split",
    "select_ids",
    "write_outputs",
]

Predictor = Callable[[KittiFrame], Sequence[KittiObject]]
PROG = "python -m workbench.evaluate"
#: The figures of a report: file name and caption.
FIGURES = {
    "ap_vs_range.png": "AP vs range",
    "pr_curves.png": "Precision-recall curves",
    "recall_vs_points.png": "Recall vs points in box",
}


# ----------------------------------------------------------------------------------------------------------------------
# Predictions on disk
# ----------------------------------------------------------------------------------------------------------------------


def predict_split(
    dataset: KittiDataset,
    ids: Sequence[str],
    predict: Predictor,
    *,
    out_dir: str | Path | None = None,
    progress: bool = True,
) -> dict[str, list[KittiObject]]:
    """Run ``predict`` over the frames and (optionally) write one KITTI result file per frame to ``out_dir``.

    ``predict`` takes a :class:`detector.data.kitti.KittiFrame` and returns result lines, e.g. built with
    :func:`detections_to_kitti` from the detector's LiDAR boxes. Every line must carry a score.
    """
    out = {}
    for frame_id in progress_bar(ids, desc="predict", enabled=progress, unit="frame"):
        objs = list(predict(dataset.frame(frame_id)))
        if any(o.score is None for o in objs):
            raise ValueError(f"frame {frame_id}: the predictor returned a line without a score")
        if out_dir is not None:
            write_label(Path(out_dir) / f"{frame_id}.txt", objs)
        out[frame_id] = objs
    return out


NO_MODEL = "give --predictions, --checkpoint or --preset (there is no demo model in assets/models yet)"
"""The error of a scoring tool asked to run the detector when there are no weights to run (no demo model yet)."""


AMP_CHOICES = ("none", "bf16")
"""``--amp``: the detector in float32, or its forward under ``torch.autocast`` to bfloat16."""


def detector_predictor(
    model: Any,
    *,
    trace: bool = False,
    on_detect: Callable[[DetectedFrame], None] | None = None,
    amp: Literal["none", "bf16"] = "none",
) -> Predictor:
    """A :data:`Predictor` that runs ``model`` on a frame (:func:`workbench.session.detect_points`: the camera-FOV crop
    of its data config, class names) and writes its detections as KITTI result lines (:func:`detections_to_kitti`).

    ``on_detect`` sees each frame's :class:`~workbench.session.DetectedFrame` (named by its frame id; with its trace
    when ``trace``), e.g. to keep the DADCS numbers of every line. ``amp="bf16"`` runs the detector under
    ``torch.autocast`` to bfloat16 on the model's device (matmuls and convolutions in bfloat16; the boxes come back in
    float32), which is how its effect on the metrics is measured. Measured on the shipped demo models (the first 50
    frames of their validation set, CPU, 2026-12-25), 3D AP R40 Moderate Car / Pedestrian / Cyclist against float32:
    −0.3 / +2.6 / +4.3 (POP-RCNN-V lite) and −0.1 / −1.4 / −0.4 (Voxel-RCNN lite; Cyclist has few boxes in 50
    frames); −5.7 / −2.3 / −2.2 and +0.2 / −3.8 / −3.8 before the sparse convs kept their float32 sums for the
    BatchNorm after them (:func:`detector.ops.sparse_conv.apply_rulebook`).
    """
    if amp not in AMP_CHOICES:
        raise ValueError(f"amp must be one of {', '.join(AMP_CHOICES)}, got {amp!r}")
    device = next(iter(model.parameters())).device.type if amp != "none" else "cpu"

    def predict(frame: KittiFrame) -> list[KittiObject]:
        if frame.calib is None:
            raise LabelError(f"frame {frame.frame_id}: no calibration file; predictions need one for the 2D box")
        with torch.autocast(device, dtype=torch.bfloat16, enabled=amp == "bf16"):
            d = detect_points(model, frame.points, frame.calib, frame.files.points, trace=trace, name=frame.frame_id)
        if on_detect is not None:
            on_detect(d)
        det = d.detections
        boxes, scores = det.boxes.float().cpu().numpy(), det.scores.float().cpu().numpy()  # bf16 under --amp
        return detections_to_kitti(boxes, scores, d.names, frame.calib)

    return predict


# ----------------------------------------------------------------------------------------------------------------------
# Evaluation
# ----------------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Evaluation:
    """Everything the report is made of."""

    inputs: EvalInputs
    kitti: KittiResult
    waymo: WaymoResult
    table: pd.DataFrame
    """Tidy :func:`workbench.analysis.breakdown.metrics_table` (2D rows included; ``metrics.csv`` drops them)."""
    info: dict[str, Any] = field(default_factory=dict)
    """Run facts for the report (dataset, split, missing prediction files, ...)."""
    fov: FovFilter | None = None
    """The camera-FOV rule applied to the predictions before the KITTI metrics (None: not computed)."""


def _records(
    dataset: KittiDataset,
    ids: Sequence[str],
    preds: dict[str, list[KittiObject]],
    cameras: list[tuple[Calibration | None, tuple[int, int]]],
) -> Iterator[FrameRecord]:
    """The frames as :class:`FrameRecord`; appends each frame's calibration and image size to ``cameras``."""
    for frame_id in ids:
        frame = dataset.frame(frame_id)
        if frame.objects is None:
            raise LabelError(f"{dataset.label_dir / (frame_id + '.txt')}: frame {frame_id} has no label file")
        if frame.calib is None:
            raise LabelError(f"{dataset.calib_dir / (frame_id + '.txt')}: frame {frame_id} has no calibration file")
        cameras.append((frame.calib, image_size_of(frame.files.points, frame_id)))
        yield FrameRecord(frame_id, frame.objects, preds.get(frame_id, []), frame.calib, frame.points)


def evaluate_split(
    dataset: KittiDataset,
    ids: Sequence[str],
    predictions: dict[str, list[KittiObject]],
    *,
    range_mode: Literal["3d", "bev"] = "3d",
    progress: bool = True,
    info: dict[str, Any] | None = None,
    camera_fov_off: str | None = None,
) -> Evaluation:
    """Load ground truth and points of the frames, then compute every KITTI and Waymo-style cell.

    The KITTI metrics (camera-FOV labels) see only the predictions that
    :func:`detector.data.predictions.in_image_mask` keeps (:attr:`Evaluation.fov` says which and how many were
    removed); the Waymo-style metrics see every prediction. ``camera_fov_off``: a reason to keep every prediction for
    the KITTI metrics too (e.g. ``"--keep-outside-image"``).
    """
    cameras: list[tuple[Calibration | None, tuple[int, int]]] = []
    inputs = build_inputs(_records(dataset, ids, predictions, cameras), progress=progress, total=len(ids))
    kitti_inputs, fov = filter_inputs(inputs, [c for c, _ in cameras], [s for _, s in cameras], camera_fov_off)
    kitti = evaluate_kitti(kitti_inputs, metrics=("bbox", "bev", "3d"), progress=progress)
    waymo = evaluate_waymo(inputs, range_mode=range_mode, progress=progress)
    table = bd.metrics_table(kitti, waymo, include_2d=True)
    return Evaluation(inputs, kitti, waymo, table, dict(info or {}), fov)


# ----------------------------------------------------------------------------------------------------------------------
# Report
# ----------------------------------------------------------------------------------------------------------------------

_NOTE = (
    "> **Published numbers are not ours.** Rows marked *published* are copied from the POP-RCNN paper: measured on "
    "the Waymo Open Dataset validation split (Tables I-IV) and on KITTI val (Table V) with the official tools. This "
    "run uses a different dataset, labels and a re-implemented protocol; the rows sit side by side for orientation "
    "only and cannot be compared as equals.\n>\n"
    "> † marks a cell resting on fewer than 41 ground-truth boxes: KITTI R40 is biased low there by construction "
    "(a perfect detector scores (n - 1)/40, EVALUATION.md §1.5) and any AP is noisy."
)


def model_description(checkpoint: str | None, preset: str | None) -> str:
    """What a run that ran the detector scored, in words: ``checkpoint `PATH```, ``preset `NAME` (untrained
    weights)``, or the demo model (:data:`workbench.session.DEMO_CHECKPOINT`, the untrained default preset while it
    does not exist), as :func:`workbench.session.resolve_model` picks it."""
    if checkpoint is not None:
        return f"checkpoint `{checkpoint}`"
    if preset is not None:
        return f"preset `{preset}` (untrained weights)"
    demo = session.DEMO_CHECKPOINT
    if not demo.is_file():
        return f"preset `{session.DEFAULT_PRESET}` (untrained weights; no demo model yet)"
    shown = demo.relative_to(session.REPO) if demo.is_relative_to(session.REPO) else demo
    return f"demo model `{shown}`"


def _run_label(info: dict[str, Any]) -> str:
    """The ``source`` cell of this run's row in the paper-layout tables: what it scored (the model that wrote the
    predictions, else the predictions folder)."""
    if info.get("model"):
        return f"{bd.THIS_RUN}: {info['model']}"
    return f"{bd.THIS_RUN}: predictions `{info.get('predictions')}`"


def _report(ev: Evaluation, figures: Sequence[str] = tuple(FIGURES)) -> str:
    """``report.md``; ``figures``: the PNG names (of :data:`FIGURES`) written beside it, the only ones it embeds.
    This run's row in each paper-layout table names what it scored (:func:`_run_label`)."""
    info = ev.info
    label = _run_label(info)
    ours = ev.table
    pub = published_table()
    inputs = ev.inputs
    gt_names = inputs.gt.name.astype(str)
    counts = {n: int((gt_names == n).sum()) for n in dict.fromkeys(sorted(gt_names.tolist()))}
    missing = [str(m) for m in info.get("missing", [])]
    lines = [
        "# Evaluation report",
        "",
        f"- Dataset: `{info.get('data')}`, split `{info.get('split')}`: {inputs.num_frames} frames evaluated"
        + (f" (of {info['split_frames']})" if info.get("split_frames") != inputs.num_frames else ""),
        f"- Predictions: `{info.get('predictions')}`: {len(inputs.pred)} lines"
        + (f", written by the detector run here ({info['model']})" if info.get("model") else "")
        + (f"; {info.get('others')} files for frames outside the evaluated set ignored" if info.get("others") else ""),
        f"- Frames without a prediction file (scored as no detections): {len(missing)}"
        + (": " + ", ".join(missing[:20]) + (" ..." if len(missing) > 20 else "") if missing else ""),
        "- Ground truth lines: " + ", ".join(f"{k} {v}" for k, v in counts.items()),
        *([f"- {note}"] if (note := bd.unknown_classes_note(inputs.unknown_classes)) else []),
        f"- Waymo-style range: centre distance `{info.get('range_mode')}` "
        "(`3d` = official Hypot3, `bev` = hypot(x, y)); Vehicle = KITTI Car",
        *([f"- {_fov_line(ev.fov)}"] if ev.fov is not None else []),
        *([f"- {note}"] if ev.fov is not None and (note := ev.fov.calib_note()) else []),
        "",
        _NOTE,
        "",
        "## Waymo-style by object type (layout of the paper's Table I)",
        "",
        bd.to_markdown(bd.table_i(ours, pub, label=label)),
        "",
    ]
    for cat, no in (("Car", "II"), ("Pedestrian", "III"), ("Cyclist", "IV")):
        name = "Vehicle (Car)" if cat == "Car" else cat
        lines += [
            f"## {name} by range, mAP/mAPH (layout of Table {no})",
            "",
            bd.to_markdown(bd.table_range(ours, pub, cat, label=label)),
            "",
        ]
    lines += [
        "## KITTI 3D AP R40, IoU 0.7 Car / 0.5 Cyclist (layout of the KITTI val table)",
        "",
        bd.to_markdown(bd.table_kitti_val(ours, pub, label=label)),
        "",
        "## All KITTI metrics of this run",
        "",
        "R40 and R11, 2D (bbox, with DontCare regions), AOS (when the predictions carry alpha), BEV and 3D; IoU set "
        "`strict` = 0.7/0.5/0.5, `loose` = 0.5/0.25/0.25 for BEV/3D (the 2D loose set is the official 0.7/0.5/0.5).",
        "",
        bd.to_markdown(bd.kitti_summary_table(ours)),
        "",
        "## All Waymo-style metrics of this run (AP/APH, number of ground-truth boxes)",
        "",
        bd.to_markdown(bd.waymo_summary_table(ours)),
        "",
        "## Figures",
        "",
        *(
            [line for name in figures for line in (f"![{FIGURES[name]}]({name})", "")]
            if figures
            else ["No figures were drawn in this run (`--no-figures`).", ""]
        ),
        "## Protocol",
        "",
        "- KITTI: the official `eval.py` algorithm (clean_data, 41 thresholds, Van/Person_sitting ignored, min-height "
        "rule on detections, DontCare for the 2D metric), IoU exact in the camera frame; see "
        "`workbench/analysis/kitti_ap.py`.",
        "- Waymo-style: ground truth with 0 points dropped, <= 5 points LEVEL_2; Hungarian matching on 3D IoU >= "
        "0.7/0.5/0.5 per range shard (predictions by their own centre); IoU 0 for a box with a side <= 1 cm (as the "
        "official `ComputeIoU`); 101 score cutoffs; APH weight 1 - |d heading|/pi; every prediction is scored (no "
        "camera-FOV rule); see `workbench/analysis/waymo_ap.py`.",
        f"- Camera field of view (KITTI metrics only): {FovFilter.rule()}; see "
        "`detector/data/predictions.py:in_image_mask`. `--keep-outside-image` turns it off.",
        "",
    ]
    return "\n".join(lines)


def _fov_line(fov: FovFilter) -> str:
    """The report's / stdout's line on the camera-FOV rule."""
    text = fov.summary("the KITTI metrics")
    return text[0].upper() + text[1:] + ("; the Waymo-style metrics score every prediction" if fov.applied else "")


def _render(ev: Evaluation, figures: bool) -> dict[str, bytes]:
    """Every output file in memory: ``report.md`` and the PNGs (``metrics.csv`` is written by its own writer)."""
    pngs: dict[str, bytes] = {}
    if figures:
        for name, fig in (
            ("ap_vs_range.png", plot_ap_vs_range(ev.table, published_table())),
            ("pr_curves.png", plot_pr_curves(ev.kitti, ev.waymo)),
            ("recall_vs_points.png", plot_recall_vs_points(bd.recall_by_points(ev.waymo))),
        ):
            buf = io.BytesIO()
            fig.savefig(buf, format="png", dpi=110)
            pngs[name] = buf.getvalue()
    return {"report.md": _report(ev, list(pngs)).encode(), **pngs}


def _write_files(ev: Evaluation, folder: Path, *, figures: bool) -> list[str]:
    """Render everything in memory, then write ``metrics.csv``, ``report.md`` and the PNGs into ``folder``."""
    files = _render(ev, figures)
    bd.write_metrics_csv(ev.table, folder / "metrics.csv")
    for name, data in files.items():
        with atomic_write(folder / name, "wb") as f:
            f.write(data)
    return ["metrics.csv", *files]


def write_outputs(ev: Evaluation, out_dir: str | Path, *, figures: bool = True) -> list[Path]:
    """Write ``metrics.csv``, ``report.md`` and the PNGs to ``out_dir``: all or none.

    Staged by :func:`detector.cli.staged_output`; figures of an earlier run in ``out_dir`` that this one does not
    write (``figures=False``) are removed.
    """
    out_dir = Path(out_dir)
    with staged_output(out_dir, stale=FIGURES) as stage:
        names = _write_files(ev, stage.root, figures=figures)
    return [out_dir / n for n in names]


# ----------------------------------------------------------------------------------------------------------------------
# CLI
# ----------------------------------------------------------------------------------------------------------------------


def add_data_arguments(p: ArgumentParser) -> None:
    """``--data``, ``--split`` and the prediction source (``--predictions`` | ``--checkpoint`` | ``--preset``),
    shared by the tools that score a split (``evaluate``, ``fp``)."""
    p.add_argument("--data", required=True, help="KITTI-layout dataset folder (holding training/ and ImageSets/)")
    p.add_argument("--split", default="val", help="ImageSets split name, or 'all' (default: val)")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--predictions", help="folder of KITTI result files <id>.txt (16 fields, score last)")
    add_model_arguments(p, src)


def check_data_arguments(args: Any) -> None:
    """Checks of :func:`add_data_arguments`' options made before any work: the device when the detector runs here;
    ``--set`` only then (it changes the detector's config; result files have none).

    Raises:
        UsageError: a bad ``--device``, or ``--set`` with ``--predictions``.
    """
    if args.predictions is not None:
        if args.overrides:
            raise UsageError("--set changes the detector's config: it needs the detector (not --predictions)")
        if getattr(args, "amp", "none") != "none":
            raise UsageError("--amp sets how the detector runs: it needs the detector (not --predictions)")
        return
    check_device(args.device)


def add_fov_argument(p: ArgumentParser, scope: str) -> None:
    """``--keep-outside-image``, shared by ``evaluate`` and ``fp``; ``scope`` names what the rule applies to."""
    p.add_argument(
        "--keep-outside-image",
        action="store_true",
        help=f"score every prediction in {scope} (default: off, i.e. predictions whose 8 corners project, through "
        "P2, to a box outside the camera image or whose centre lies outside the point-cloud range are removed "
        "first, as mmdetection3d's KittiMetric does; never applied to a dataset whose sim_config.json declares "
        "360° labels)",
    )


def camera_fov_off_reason(args: Any) -> str | None:
    """Why the camera-FOV rule is off (``--keep-outside-image``, or 360° labels); None when it applies."""
    if args.keep_outside_image:
        return "--keep-outside-image"
    if labels_cover_all_around(args.data):
        return "the dataset's labels are 360° (sim_config.json label_fov: all)"
    return None


def select_ids(args: Any, dataset: KittiDataset) -> list[str]:
    """The frames of ``dataset`` chosen by ``--ids`` (:func:`detector.cli.frame_ids`; in the split, each once) and
    ``--frames-limit``.

    Raises:
        UsageError: ``--frames-limit`` below 1, an id given twice or not in the split, or no frame left.
    """
    ids = list(dataset.ids)
    if args.frames_limit is not None and args.frames_limit < 1:
        raise UsageError(f"--frames-limit must be >= 1, got {args.frames_limit}")
    if args.ids is not None:
        wanted = frame_ids(args.ids) or []
        repeated = [i for i in dict.fromkeys(wanted) if wanted.count(i) > 1]
        if repeated:
            raise UsageError(f"--ids: {', '.join(repeated[:5])} given more than once")
        unknown = [i for i in wanted if i not in set(ids)]
        if unknown:
            raise UsageError(f"--ids: {', '.join(unknown[:5])} not in split {args.split!r}")
        ids = wanted
    if args.frames_limit is not None:
        ids = ids[: args.frames_limit]
    if not ids:
        raise UsageError(f"split {args.split!r} of {args.data} has no frames")
    return ids


def _parser() -> ArgumentParser:
    p = ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    add_data_arguments(p)
    p.add_argument("--out", required=True, help="output folder for metrics.csv, report.md and the figures")
    add_ids_argument(p, "evaluate only these frame ids (each in the split)")
    p.add_argument("--frames-limit", type=int, help="evaluate only the first N frames of the split")
    p.add_argument(
        "--range-mode",
        choices=("3d", "bev"),
        default="3d",
        help="centre distance for the Waymo range buckets: 3d (official Hypot3, default) or bev",
    )
    add_fov_argument(p, "the KITTI metrics")
    p.add_argument(
        "--amp",
        choices=AMP_CHOICES,
        default="none",
        help="bf16: run the detector under torch.autocast to bfloat16, to measure its effect on the metrics (fast on "
        "GPUs with bfloat16 tensor cores, slow on most CPUs; default none: float32)",
    )
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    args = parse(_parser(), argv)

    def body() -> int:
        out = check_output_folder(args.out)
        run_model = args.predictions is None
        check_data_arguments(args)
        dataset = KittiDataset(args.data, args.split)
        split_frames = len(dataset.ids)
        ids = select_ids(args, dataset)
        if run_model and _world()[1] != 0:  # a non-zero rank of a sharded run: predict its shard, rank 0 scores
            _run_detector(args, dataset, ids, None)
            return 0
        stale = [*FIGURES, *(["predictions/*.txt"] if run_model else [])]
        with staged_output(out, stale=stale) as stage:
            if run_model:
                pred_dir = stage.path("predictions")
                pred_dir.mkdir(exist_ok=True)
                _run_detector(args, dataset, ids, pred_dir)
                shown = out / "predictions"
            else:
                pred_dir = shown = Path(args.predictions)
            preds, missing, others = load_predictions(pred_dir, ids)
            if missing:
                print(
                    f"{PROG}: warning: {len(missing)} of {len(ids)} frames have no prediction file "
                    "(scored as no detections; listed in report.md)",
                    file=sys.stderr,
                )
            info = {
                "data": args.data,
                "split": args.split,
                "split_frames": split_frames,
                "predictions": str(shown),
                "missing": missing,
                "others": others,
                "range_mode": args.range_mode,
                "model": _model_line(args) if run_model else None,
            }
            ev = evaluate_split(
                dataset,
                ids,
                preds,
                range_mode=args.range_mode,
                progress=not args.quiet,
                info=info,
                camera_fov_off=camera_fov_off_reason(args),
            )
            if ev.fov is not None and (note := ev.fov.calib_note()):
                print(f"{PROG}: note: {note}", file=sys.stderr)
            names = _write_files(ev, stage.root, figures=not args.no_figures)
        written = [out / n for n in names] + ([shown] if run_model else [])
        print(f"wrote {', '.join(str(p) for p in written)}")
        if ev.fov is not None:
            print(_fov_line(ev.fov))
        _print_headline(ev)
        return 0

    return run_guarded(PROG, body)


def _world() -> tuple[int, int]:
    """``(world size, rank)`` of a ``torchrun`` launch; ``(1, 0)`` otherwise."""
    return int(os.environ.get("WORLD_SIZE", "1")), int(os.environ.get("RANK", "0"))


def _run_detector(args: Any, dataset: KittiDataset, ids: Sequence[str], pred_dir: Path | None) -> None:
    """Run the detector over ``ids``, writing one result file per frame to ``pred_dir``.

    Under ``torchrun`` (WORLD_SIZE > 1) every rank predicts its shard ``ids[rank::world]`` into rank 0's
    ``pred_dir`` (its staging folder, sent to the other ranks, which pass None), and rank 0 scores once all ranks are
    done (gloo barrier; the result files are the gathered output).
    """
    world, rank = _world()
    if world > 1:
        if not torch.distributed.is_initialized():
            torch.distributed.init_process_group("gloo")
        shared = [str(pred_dir.resolve()) if pred_dir is not None else None]
        torch.distributed.broadcast_object_list(shared, src=0)
        pred_dir = Path(shared[0])
    assert pred_dir is not None
    model = open_model_from_args(args, warn_prefix=f"{PROG}: warning: " if rank == 0 else "", no_demo=NO_MODEL)
    predict = detector_predictor(model, amp=args.amp)
    predict_split(dataset, list(ids)[rank::world], predict, out_dir=pred_dir, progress=not args.quiet and rank == 0)
    if world > 1:
        torch.distributed.barrier()
        if rank != 0:
            torch.distributed.destroy_process_group()


def _model_line(args: Any) -> str:
    """The model as the report names it, with its precision when ``--amp`` is on."""
    line = model_description(args.checkpoint, args.preset)
    return line + (", under bfloat16 autocast (--amp bf16)" if args.amp == "bf16" else "")


def _print_headline(ev: Evaluation) -> None:
    t = ev.table
    sel = t[(t["metric"].isin(["kitti_3d_r40", "waymo_ap", "waymo_aph"])) & (t["range"] == "all")]
    sel = sel[(sel["difficulty"].isin(["Moderate", "LEVEL_1", "LEVEL_2"])) & (sel["overlap_set"] != "loose")]
    for row in sel.itertuples(index=False):
        flag = " (< 41 gt)" if row.low_gt else ""
        print(f"{row.metric:<13} {row.category:<10} {row.difficulty:<8} {row.value:6.2f}  n={row.num_gt}{flag}")


if __name__ == "__main__":
    exit_process(main())
