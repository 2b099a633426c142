"""Simulated datasets on disk: frames written as a KITTI-layout dataset folder, resumable and reproducible.

Layout (:func:`write_dataset`): ``ROOT/training/{velodyne,label_2,calib,sim_info}/<id>.*``,
``ROOT/ImageSets/{train,val}.txt`` and ``ROOT/sim_config.json``: the parameters (``preset``, ``seed``, ``frames``,
``split_val``) and the preset's full settings. Each frame's files are written atomically by :func:`write_frame`, the
side file (format in :mod:`detector.data.sim.dataset`) last, so its presence marks a complete frame
(:func:`frame_is_complete`) and an interrupted run resumes where it stopped; frames are a pure function of
``(preset, seed, frame index)`` (:func:`detector.data.sim.dataset.simulate_frame`), so the files do not depend on the
number of worker processes. The train/val split (:func:`split_ids`) draws one key per frame from its own generator.

A run on a folder holding a dataset resumes it only with exactly those parameters (:func:`check_config`); any other
value (fewer or more frames, another val share, seed or preset) is refused, naming the first that differs, because it
would rewrite the splits of (or orphan frames in) the existing dataset. Records written before ``frames``/``split_val``
were stored are checked against the ``ImageSets`` files instead.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from detector.config import ConfigError
from detector.data.calibration import write_calib
from detector.data.files import atomic_write
from detector.data.labels import write_label
from detector.data.points import write_points
from detector.data.sim.dataset import SimConfig, SimFrame, simulate_frame
from detector.progress import progress as progress_bar

__all__ = [
    "CONFIG_FORMAT",
    "MAX_FRAMES",
    "check_config",
    "frame_is_complete",
    "split_ids",
    "write_dataset",
    "write_frame",
]

CONFIG_FORMAT = "pop-rcnn-sim-config/1"
#: Most frames a dataset may have (ids are six digits; the split alone holds one key per frame in memory).
MAX_FRAMES = 1_000_000
_SUBDIRS = ("velodyne", "label_2", "calib", "sim_info")


def _frame_paths(root: Path, frame_id: str) -> dict[str, Path]:
    t = root / "training"
    return {
        "velodyne": t / "velodyne" / f"{frame_id}.bin",
        "label_2": t / "label_2" / f"{frame_id}.txt",
        "calib": t / "calib" / f"{frame_id}.txt",
        "sim_info": t / "sim_info" / f"{frame_id}.json",
    }


def frame_is_complete(root: str | os.PathLike[str], frame_id: str) -> bool:
    """True when all four files of a frame exist (the side file is written last)."""
    return all(p.is_file() for p in _frame_paths(Path(root), frame_id).values())


def _json_text(obj: object) -> str:
    return json.dumps(obj, indent=1) + "\n"


def write_frame(root: str | os.PathLike[str], frame: SimFrame) -> None:
    """Write one frame's ``.bin``, label, calib and (last) side file, each atomically."""
    paths = _frame_paths(Path(root), frame.frame_id)
    write_points(paths["velodyne"], frame.points)
    write_label(paths["label_2"], frame.labels)
    write_calib(paths["calib"], frame.calib)
    with atomic_write(paths["sim_info"], "w") as f:
        f.write(_json_text(frame.info))


def split_ids(num_frames: int, seed: int, val_fraction: float) -> tuple[list[str], list[str]]:
    """Deterministic train/val split: the ``round(num_frames * val_fraction)`` frames with the smallest per-frame key.

    Each frame's key is drawn from its own generator ``default_rng([seed, index, 1])``, so a frame's key does not depend
    on how many frames there are.
    """
    if not 0.0 <= val_fraction <= 1.0:
        raise ValueError(f"val fraction must be in [0, 1], got {val_fraction}")
    keys = np.array([np.random.default_rng([seed, i, 1]).random() for i in range(num_frames)])
    n_val = round(num_frames * val_fraction)
    order = np.argsort(keys, kind="stable")
    val = set(order[:n_val].tolist())
    ids = [f"{i:06d}" for i in range(num_frames)]
    return [f for i, f in enumerate(ids) if i not in val], [f for i, f in enumerate(ids) if i in val]


def _config_record(
    config: SimConfig, seed: int, num_frames: int | None = None, val_fraction: float | None = None
) -> dict[str, object]:
    rec: dict[str, object] = {"format": CONFIG_FORMAT, "preset": config.name, "seed": int(seed)}
    if num_frames is not None:
        rec["frames"] = int(num_frames)
    if val_fraction is not None:
        rec["split_val"] = float(val_fraction)
    rec["config"] = config.to_dict()
    return rec


#: The parameters a resumed run must repeat, in the order they are checked: record key, option, what it is.
_PARAMETERS = (
    ("preset", "--preset", "preset"),
    ("seed", "--seed", "seed"),
    ("frames", "--frames", "number of frames"),
    ("split_val", "--split-val", "val share"),
)


def _same(key: str, stored: object, given: object) -> bool:
    if key != "split_val":
        return stored == given
    try:
        return float(stored) == float(given)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return False


def _refuse(root: Path, what: str, flag: str, stored: object, given: object, where: str) -> ValueError:
    return ValueError(
        f"{root} holds a dataset generated with another {what}: {flag} {stored} ({where}), {flag} {given} given; "
        "rerun with the same parameters to resume it, or use a fresh --out"
    )


def _read_split(path: Path) -> list[str] | None:
    try:
        return [line.strip() for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]
    except (OSError, UnicodeDecodeError):
        return None


def _check_legacy_splits(root: Path, num_frames: int, seed: int, val_fraction: float) -> None:
    """A record without ``frames``/``split_val``: compare the ``ImageSets`` files with what this run would write."""
    train = _read_split(root / "ImageSets" / "train.txt")
    val = _read_split(root / "ImageSets" / "val.txt")
    if train is None or val is None:
        return  # an interrupted first run: the splits were not written yet
    stored_n = len(train) + len(val)
    if stored_n != num_frames:
        raise _refuse(root, "number of frames", "--frames", stored_n, num_frames, "ImageSets/train.txt + val.txt")
    new_train, new_val = split_ids(num_frames, seed, val_fraction)
    if new_val != val or new_train != train:
        share = f"{len(val) / stored_n:.4g}" if stored_n else "?"
        raise _refuse(
            root, "val share", "--split-val", share, val_fraction, f"{len(val)} of {stored_n} in ImageSets/val.txt"
        )


def check_config(
    root: Path, config: SimConfig, seed: int, num_frames: int | None = None, val_fraction: float | None = None
) -> None:
    """Raise ``ValueError`` if ``root`` holds a dataset generated with other parameters or settings.

    The message names the first parameter that differs (preset, seed, frames, val share, then the settings) with the
    stored and the given value. ``num_frames`` / ``val_fraction`` None: not checked.
    """
    path = root / "sim_config.json"
    if not path.is_file():
        return
    try:
        old = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: unreadable ({e}); remove it or use a fresh --out") from None
    if not isinstance(old, dict):
        raise ValueError(f"{path}: not a sim_config.json of detector.data.sim; remove it or use a fresh --out")
    given = {"preset": config.name, "seed": int(seed), "frames": num_frames, "split_val": val_fraction}
    for key, flag, what in _PARAMETERS:
        if given[key] is None or key not in old:
            continue
        if not _same(key, old[key], given[key]):
            raise _refuse(root, what, flag, old[key], given[key], "sim_config.json")
    if old.get("format") != CONFIG_FORMAT or not _same_settings(old.get("config"), config):
        raise ValueError(
            f"{root} holds a dataset generated with other settings of preset {old.get('preset')!r} (another sensor "
            "or scene in sim_config.json, e.g. from another version); use a fresh --out to generate a new one"
        )
    if num_frames is not None and val_fraction is not None and ("frames" not in old or "split_val" not in old):
        _check_legacy_splits(root, num_frames, seed, val_fraction)


def _same_settings(stored: object, config: SimConfig) -> bool:
    """Whether the stored ``config`` of a sim_config.json describes ``config`` (settings added since it was written
    take their defaults, which leave the frames as they were)."""
    if not isinstance(stored, dict):
        return False
    try:
        return SimConfig.from_dict(stored) == config
    except (ConfigError, TypeError, ValueError):
        return False


def _generate_one(args: tuple[str, SimConfig, int, int]) -> str:
    root, config, seed, index = args
    write_frame(root, simulate_frame(config, seed, index))
    return f"{index:06d}"


def write_dataset(
    root: str | os.PathLike[str],
    num_frames: int,
    seed: int,
    config: SimConfig,
    val_fraction: float = 0.2,
    workers: int = 1,
    progress: bool = True,
) -> dict[str, int]:
    """Write (or complete) a KITTI-layout dataset of ``num_frames`` simulated frames.

    Frames already complete (:func:`frame_is_complete`) are skipped, so an interrupted run resumes where it stopped
    (with the same parameters: :func:`check_config`); ``sim_config.json`` is written first, ``ImageSets`` at the end.

    Args:
        root: dataset folder (created).
        num_frames: frames ``000000 .. num_frames-1`` (at most :data:`MAX_FRAMES`).
        seed: dataset seed (non-negative).
        config: the preset.
        val_fraction: share of frames in ``ImageSets/val.txt``.
        workers: processes to generate frames with (1 = in this process); the output does not depend on it.
        progress: show a tqdm progress bar.

    Returns:
        ``{"generated": n, "skipped": m}``.

    Raises:
        ValueError: bad arguments, or ``root`` holds a dataset generated with other parameters or settings.
    """
    if not 0 <= num_frames <= MAX_FRAMES:
        raise ValueError(f"number of frames must be in [0, {MAX_FRAMES}], got {num_frames}")
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    train, val = split_ids(num_frames, seed, val_fraction)
    root = Path(root)
    check_config(root, config, seed, num_frames, val_fraction)
    for sub in _SUBDIRS:
        (root / "training" / sub).mkdir(parents=True, exist_ok=True)
    (root / "ImageSets").mkdir(parents=True, exist_ok=True)
    with atomic_write(root / "sim_config.json", "w") as f:
        f.write(_json_text(_config_record(config, seed, num_frames, val_fraction)))
    todo = [i for i in range(num_frames) if not frame_is_complete(root, f"{i:06d}")]
    bar = progress_bar(total=len(todo), desc=f"sim {config.name}", unit="frame", enabled=progress)
    try:
        if workers == 1 or len(todo) <= 1:
            for i in todo:
                _generate_one((str(root), config, seed, i))
                bar.update(1)
        else:
            ctx = mp.get_context("spawn")
            with ProcessPoolExecutor(max_workers=min(workers, len(todo)), mp_context=ctx) as pool:
                jobs = [(str(root), config, seed, i) for i in todo]
                for _ in pool.map(_generate_one, jobs, chunksize=max(1, len(jobs) // (8 * workers))):
                    bar.update(1)
    finally:
        bar.close()
    for name, ids in (("train", train), ("val", val)):
        with atomic_write(root / "ImageSets" / f"{name}.txt", "w") as f:
            f.write("".join(f"{i}\n" for i in ids))
    return {"generated": len(todo), "skipped": num_frames - len(todo)}
