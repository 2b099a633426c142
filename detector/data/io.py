"""Frame and label I/O: point files, KITTI ``label_2`` and ``calib`` files.

Point layouts read by :func:`read_points` (all float32 rows; the first four columns are returned as x, y, z, intensity):

========================  =======  ==================================================  ==========================
source                    columns  content                                              intensity rule
========================  =======  ==================================================  ==========================
KITTI ``.bin``            4        x, y, z, reflectance                                 already in [0, 1]; clipped
nuScenes ``.pcd.bin``     5        x, y, z, intensity (0-255), ring                     divided by 255
Waymo-style ``.bin/.npy`` 6        x, y, z, intensity, elongation, NLZ flag/timestamp   ``tanh`` (as OpenPCDet)
``.npy`` (other widths)   3, 4+    x, y, z[, intensity, ...]                            as KITTI (0 when absent)
``.pcd`` / ``.ply``       –        positions + ``intensity``/``reflectance`` field      > 1 anywhere: divided by max
========================  =======  ==================================================  ==========================

Columns past the fourth are kept in :attr:`PointCloud.extra`. Rows with a non-finite value are dropped and counted.
A ``.bin`` must look like points in the layout it is read with, and one whose byte size fits several layouts is
resolved by plausibility (see :func:`read_points`): a truncated or foreign file is refused, never read as another
layout. nuScenes points stay in the LiDAR_TOP frame as stored (x right, y forward): this reader never moves points
between frames.

Errors are :class:`DataError` subclasses with a one-line message naming the file (and line); CLIs print the message and
exit with status 2. Writers go through a temporary file in the same folder and ``os.replace``, so a failed write never
leaves a half-written file.
"""

from __future__ import annotations

import logging
import math
import os
import tempfile
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Literal

import numpy as np

__all__ = [
    "KITTI_LABEL_CLASSES",
    "KITTI_POINT_DIRS",
    "MAX_LABEL_DISTANCE_M",
    "MAX_LABEL_SIZE_M",
    "MAX_POINT_COORD_M",
    "MIN_PLAUSIBLE_FRACTION",
    "Calibration",
    "CalibrationError",
    "DataError",
    "FrameFormatError",
    "KittiObject",
    "LabelError",
    "PointCloud",
    "atomic_write",
    "read_calib",
    "read_label",
    "read_points",
    "read_text",
    "unknown_classes",
    "warn_unknown_classes",
    "write_calib",
    "write_label",
    "write_points",
]

log = logging.getLogger(__name__)

Layout = Literal["auto", "kitti", "nuscenes", "waymo"] | int

#: Folders of a KITTI dataset whose ``.bin`` files are KITTI points (4 float32 per point) whatever their size.
KITTI_POINT_DIRS: tuple[str, ...] = ("velodyne", "velodyne_reduced")


class DataError(ValueError):
    """Bad input data; the message is one line that names the file (and line) and what is wrong."""


class FrameFormatError(DataError):
    """A point file that cannot be read as any supported layout."""


class LabelError(DataError):
    """A malformed KITTI label file."""


class CalibrationError(DataError):
    """A malformed or incomplete KITTI calibration file."""


def read_text(path: str | os.PathLike[str]) -> str | None:
    """A small text file's contents, or None when it is not text (not UTF-8, or holding NUL bytes): the one check that
    label, calibration and split files share, so a binary file is refused instead of parsed."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except UnicodeDecodeError:
        return None
    return None if "\0" in text else text


@contextmanager
def atomic_write(path: str | os.PathLike[str], mode: str = "w") -> Iterator[IO]:
    """Open a temporary file beside ``path`` and move it onto ``path`` only if the block finishes without error."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode) as f:
            yield f
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; give the file the usual permissions
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


# ----------------------------------------------------------------------------------------------------------------------
# Points
# ----------------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PointCloud:
    """One LiDAR frame as read from disk."""

    points: np.ndarray
    """(N, 4) float32: x, y, z in the file's sensor frame (metres) and intensity normalised to [0, 1]."""
    extra: np.ndarray
    """(N, K) float32: the file's columns past the fourth (K may be 0)."""
    extra_names: tuple[str, ...]
    """Names of the ``extra`` columns, e.g. ``("ring",)`` for nuScenes."""
    source: str
    """The layout that was read: ``kitti``, ``nuscenes``, ``waymo``, ``npy``, ``pcd`` or ``ply``."""
    path: str
    """The file read."""
    num_nonfinite_dropped: int = 0
    """Rows dropped because a value was NaN or infinite."""

    def __len__(self) -> int:
        return int(self.points.shape[0])


_LAYOUTS = {"kitti": 4, "nuscenes": 5, "waymo": 6}
_LAYOUT_NAMES = {4: "kitti", 5: "nuscenes", 6: "waymo"}
_EXTRA_NAMES = {4: (), 5: ("ring",), 6: ("elongation", "flag_or_time")}

#: The plausibility gate of :func:`read_points`: at least this fraction of the finite rows must pass every rule.
MIN_PLAUSIBLE_FRACTION = 0.9
#: Largest plausible |x|, |y|, |z| of a LiDAR point (metres); no automotive LiDAR reaches this far.
MAX_POINT_COORD_M = 500.0
_MAX_INTENSITY = 65535.0  # 16-bit raw intensities are the largest in use
_TEXT_BYTES = np.zeros(256, bool)
_TEXT_BYTES[[9, 10, 13, *range(32, 127)]] = True


def _layout_columns(layout: Layout) -> int | None:
    if layout == "auto":
        return None
    if isinstance(layout, int) and not isinstance(layout, bool):
        if layout < 3:
            raise ValueError(f"layout must have at least 3 columns, got {layout}")
        return layout
    if layout in _LAYOUTS:
        return _LAYOUTS[layout]
    raise ValueError(f"unknown layout {layout!r}: use 'auto', 'kitti', 'nuscenes', 'waymo' or a column count")


def _layout_label(ncol: int) -> str:
    name = _LAYOUT_NAMES.get(ncol)
    return f"{name} ({ncol} floats)" if name else f"{ncol} floats per point"


def _row_rules(rows: np.ndarray, specific: bool) -> list[tuple[str, np.ndarray]]:
    """``(rule, per-row bool)`` that rows of a point file read with ``rows.shape[1]`` columns must pass.

    The generic rules (every layout): |x|, |y|, |z| below :data:`MAX_POINT_COORD_M` and |intensity| <= 65535. With
    ``specific``, the rules of the named layout too (calibrated on real KITTI, nuScenes and Waymo scans, where every
    row passes them, and on misaligned reads of the same files, where at most 60 % of rows pass):

    * KITTI: intensity in [0, 255] (KITTI's own reflectance is in [0, 1]; 8-bit intensities also occur);
    * nuScenes: intensity in [0, 255] and a ring index that is a whole number in [0, 127];
    * Waymo-style: intensity >= 0, elongation in [0, 10] and a 6th column that is a flag (-1, 0 or 1) or a
      timestamp (>= 1e9).
    """
    ncol = rows.shape[1]
    xyz = rows[:, :3]
    rules = [(f"|x|, |y|, |z| < {MAX_POINT_COORD_M:g} m", (np.abs(xyz) < MAX_POINT_COORD_M).all(axis=1))]
    if ncol < 4:
        return rules
    inten = rows[:, 3]
    if not specific or ncol not in _LAYOUT_NAMES:
        rules.append((f"|intensity| <= {_MAX_INTENSITY:g}", np.abs(inten) <= _MAX_INTENSITY))
        return rules
    if ncol in (4, 5):
        rules.append(("intensity in [0, 255]", (inten >= 0) & (inten <= 255)))
    else:
        rules.append((f"intensity in [0, {_MAX_INTENSITY:g}]", (inten >= 0) & (inten <= _MAX_INTENSITY)))
    if ncol == 5:
        ring = rows[:, 4]
        rules.append(("a ring index 0-127 (a whole number)", (ring >= 0) & (ring < 128) & (ring == np.round(ring))))
    elif ncol == 6:
        elong, last = rows[:, 4], rows[:, 5]
        rules.append(("elongation in [0, 10]", (elong >= 0) & (elong <= 10)))
        flag = (last == np.round(last)) & (np.abs(last) <= 1)
        rules.append(("a 6th column that is a flag (-1, 0, 1) or a timestamp (>= 1e9)", flag | (last >= 1e9)))
    return rules


@dataclass(frozen=True)
class _Verdict:
    """How well a file's rows look like points when read with ``columns`` columns."""

    columns: int
    fraction: float
    """Fraction of the finite rows that pass every rule."""
    reason: str
    """Why the rows fail (empty when they pass)."""

    @property
    def ok(self) -> bool:
        return not self.reason


def _assess(flat: np.ndarray, ncol: int, specific: bool) -> _Verdict:
    """Judge ``flat`` read as ``ncol`` float32 columns (all rows; rows with a NaN or infinity take no part)."""
    rows = flat.reshape(-1, ncol)
    if rows.shape[0] == 0:
        return _Verdict(ncol, 1.0, "")
    with np.errstate(invalid="ignore", over="ignore"):
        finite = np.isfinite(rows).all(axis=1)
        n = int(finite.sum())
        if n == 0:
            return _Verdict(ncol, 0.0, "every row holds a NaN or an infinity")
        rows = rows[finite]
        rules = _row_rules(rows, specific)
        passed = np.logical_and.reduce([ok for _, ok in rules])
    frac = float(passed.mean())
    if frac >= MIN_PLAUSIBLE_FRACTION:
        return _Verdict(ncol, frac, "")
    worst, worst_ok = min(rules, key=lambda r: float(r[1].mean()))
    return _Verdict(
        ncol, frac, f"only {100 * frac:.0f}% of rows look like points ({worst}: {100 * float(worst_ok.mean()):.0f}%)"
    )


def _is_text(raw: np.ndarray) -> bool:
    """Whether the bytes are (almost all) printable ASCII: a text file, never raw float32 rows (~40% printable)."""
    return raw.size > 0 and not np.any(raw == 0) and float(_TEXT_BYTES[raw].mean()) >= 0.98


def _normalise_intensity(values: np.ndarray, source: str) -> np.ndarray:
    if values.size == 0:
        return values.astype(np.float32)
    if source == "nuscenes":
        return np.clip(values / 255.0, 0.0, 1.0).astype(np.float32)
    if source == "waymo":
        return np.tanh(np.clip(values, 0.0, None)).astype(np.float32)
    if source in ("pcd", "ply"):
        vmax = float(values.max())
        return np.clip(values / vmax if vmax > 1.0 else values, 0.0, 1.0).astype(np.float32)
    return np.clip(values, 0.0, 1.0).astype(np.float32)


def _finish(raw: np.ndarray, source: str, path: Path, extra_names: tuple[str, ...] = ()) -> PointCloud:
    raw = np.asarray(raw, dtype=np.float32)
    if raw.ndim != 2 or raw.shape[1] < 3:
        raise FrameFormatError(f"{path}: expected an (N, >=3) array of points, got shape {raw.shape}")
    finite = np.isfinite(raw).all(axis=1)
    dropped = int((~finite).sum())
    if dropped:
        log.warning("%s: dropped %d of %d points with non-finite values", path, dropped, raw.shape[0])
        raw = raw[finite]
    n = raw.shape[0]
    pts = np.zeros((n, 4), dtype=np.float32)
    pts[:, :3] = raw[:, :3]
    if raw.shape[1] >= 4:
        pts[:, 3] = _normalise_intensity(raw[:, 3], source)
    extra = np.ascontiguousarray(raw[:, 4:], dtype=np.float32)
    if len(extra_names) != extra.shape[1]:
        extra_names = tuple(f"col{i + 4}" for i in range(extra.shape[1]))
    return PointCloud(pts, extra, extra_names, source, str(path), dropped)


def _read_bin(path: Path, ncol: int | None, layout: Layout = "auto") -> PointCloud:
    size = path.stat().st_size
    why = f"layout={layout!r} says so" if ncol is not None else ""
    explicit = ncol is not None
    if ncol is None and path.name.endswith(".pcd.bin"):
        ncol, why = 5, "its name ends in .pcd.bin (nuScenes)"
    elif ncol is None and path.parent.name in KITTI_POINT_DIRS:
        ncol, why = 4, f"it lies in a KITTI {path.parent.name}/ folder"
    raw = np.fromfile(path, dtype=np.uint8)
    if _is_text(raw):
        considered = _layout_label(ncol) if ncol is not None else "kitti, nuscenes and waymo"
        raise FrameFormatError(
            f"{path}: {size} bytes of plain text, not binary float32 point rows (considered {considered}: "
            "a text file is none of them)"
        )
    if ncol is None:
        fits = [c for c in (4, 5, 6) if size % (4 * c) == 0]
        if not fits:
            raise FrameFormatError(
                f"{path}: {size} bytes is not a whole number of float32 points for any known layout "
                f"(KITTI 4, nuScenes 5, Waymo 6 floats per point); pass layout=<columns> if it is another layout"
            )
    elif size % (4 * ncol):
        fits = [c for c in (3, 4, 5, 6, 7, 8) if size % (4 * c) == 0]
        hint = ", ".join(str(c) for c in fits) if fits else "none of 3-8"
        because = "" if explicit else f", as {why}; truncated?"
        raise FrameFormatError(
            f"{path}: {size} bytes is not a multiple of {4 * ncol} ({ncol} float32 per point{because}); "
            f"column counts that fit this size: {hint}"
        )
    flat = raw.view(np.float32)
    if size == 0:
        ncol = ncol or 4
    elif ncol is not None:
        ncol = _check_decided(path, flat, ncol, why, explicit)
    else:
        verdicts = {c: _assess(flat, c, specific=True) for c in fits}
        good = [v for v in verdicts.values() if v.ok]
        if not good:
            parts = [
                f"{_layout_label(c)}: "
                + (verdicts[c].reason if c in verdicts else f"the size is not a multiple of {4 * c} bytes")
                for c in (4, 5, 6)
            ]
            forced = [c for c in fits if _assess(flat, c, specific=False).ok]
            hint = f"; layout={_LAYOUT_NAMES[forced[0]]!r} reads it anyway" if forced else ""
            raise FrameFormatError(
                f"{path}: {size} bytes do not look like LiDAR points in any layout: {'; '.join(parts)}{hint}"
            )
        # The most plausible layout; ties go to KITTI (4), then nuScenes (5), then Waymo (6).
        ncol = max(good, key=lambda v: (v.fraction, -v.columns)).columns
    source = _LAYOUT_NAMES.get(ncol, "bin")
    return _finish(flat.reshape(-1, ncol), source, path, _EXTRA_NAMES.get(ncol, ()))


def _check_decided(path: Path, flat: np.ndarray, ncol: int, why: str, explicit: bool) -> int:
    """The plausibility gate of a layout decided by ``layout=``, a ``.pcd.bin`` name or a ``velodyne/`` folder.

    What a name or a folder claims must hold completely: the rows must pass every rule of that layout
    (:func:`_row_rules`). ``layout=`` forces the column count: the rows must then only look like points (the generic
    rules), so it reads unusual files (negative intensities, a ring column that is not a whole number) on purpose.
    A refusal names the layouts that fit the file cleanly instead.
    """
    size = flat.size * 4
    verdict = _assess(flat, ncol, specific=not explicit)
    if verdict.ok:
        return ncol
    others = [c for c in (4, 5, 6) if c != ncol and flat.size % c == 0]
    clean = [c for c in others if _assess(flat, c, specific=True).ok]
    if clean:
        alt = clean[0]
        hint = f"; it reads cleanly as {_layout_label(alt)}: pass layout={_LAYOUT_NAMES[alt]!r} if it is that"
    elif not explicit and _assess(flat, ncol, specific=False).ok:
        hint = f"; layout={_LAYOUT_NAMES.get(ncol, ncol)!r} reads it anyway"
    else:
        hint = ""
    label = _layout_label(ncol)
    raise FrameFormatError(f"{path}: {size} bytes read as {label}, as {why}: {verdict.reason}{hint}")


def _read_npy(path: Path, ncol: int | None) -> PointCloud:
    try:
        arr = np.load(path, allow_pickle=False)
    except ValueError as e:
        raise FrameFormatError(f"{path}: not a plain numeric .npy array ({e})") from None
    if arr.ndim == 1 and ncol is not None and arr.size % ncol == 0:
        arr = arr.reshape(-1, ncol)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise FrameFormatError(f"{path}: expected an (N, >=3) array of points, got shape {arr.shape}")
    if ncol is not None and arr.shape[1] != ncol:
        raise FrameFormatError(f"{path}: layout asks for {ncol} columns but the array has {arr.shape[1]}")
    source = "waymo" if arr.shape[1] == 6 else "npy"
    return _finish(arr, source, path, _EXTRA_NAMES.get(arr.shape[1], ()))


def _read_open3d(path: Path) -> PointCloud:
    import open3d as o3d  # lazy: open3d is heavy and only needed for these formats

    if path.stat().st_size == 0:
        return _finish(np.zeros((0, 4), np.float32), path.suffix[1:], path)
    pcd = o3d.t.io.read_point_cloud(str(path))
    if "positions" not in pcd.point:
        raise FrameFormatError(f"{path}: Open3D found no points in this file")
    xyz = pcd.point.positions.numpy().astype(np.float32)
    inten = np.zeros((xyz.shape[0], 1), np.float32)
    for key in ("intensity", "reflectance", "scalar_intensity", "remission"):
        if key in pcd.point:
            inten = pcd.point[key].numpy().astype(np.float32).reshape(-1, 1)
            break
    return _finish(np.concatenate([xyz, inten], axis=1), path.suffix[1:], path)


def read_points(path: str | os.PathLike[str], layout: Layout = "auto") -> PointCloud:
    """Read a LiDAR frame.

    Args:
        path: a ``.bin`` (KITTI 4 floats, nuScenes ``.pcd.bin`` 5 floats, Waymo-style 6 floats), ``.npy``, ``.pcd`` or
            ``.ply`` file.
        layout: ``"auto"`` (default), a named layout (``"kitti"``, ``"nuscenes"``, ``"waymo"``) or a column count.

    How a ``.bin`` is read:

    * The layout is decided by ``layout=``, else by a name ending in ``.pcd.bin`` (nuScenes, 5 floats), else by a
      folder named ``velodyne``/``velodyne_reduced`` (KITTI, 4 floats). The size must then be a multiple of that
      record, and at least 90 % of the finite rows must pass that layout's rules (:func:`_row_rules`): |x|, |y|,
      |z| < 500 m; KITTI and nuScenes intensity in [0, 255], a nuScenes ring index 0-127, Waymo elongation in
      [0, 10] and a flag or timestamp column. ``layout=`` relaxes the rules to "rows look like points" (|xyz| <
      500 m, |intensity| <= 65535), to read an unusual file on purpose.
    * Otherwise every layout whose record size divides the file size is tried with its rules; of the layouts that
      pass, the one with most plausible rows wins, ties going to the narrowest (KITTI). A file that passes none is
      refused, never read as the least bad layout.
    * A text file is never read as points.

    Returns:
        A :class:`PointCloud` with float32 (N, 4) points, extra columns and the count of dropped non-finite rows.
        An empty file is a valid empty cloud.

    Raises:
        FrameFormatError: missing file, unknown extension, a size that fits no layout, or rows that do not look like
            points in any layout considered (the message names the size, each layout considered and why it was
            refused).
    """
    path = Path(path)
    ncol = _layout_columns(layout)
    if not path.exists():
        raise FrameFormatError(f"{path}: no such file")
    if path.is_dir():
        raise FrameFormatError(f"{path}: is a directory, expected a point file")
    suffix = path.suffix.lower()
    if suffix == ".bin":
        return _read_bin(path, ncol, layout)
    if suffix == ".npy":
        return _read_npy(path, ncol)
    if suffix in (".pcd", ".ply"):
        return _read_open3d(path)
    raise FrameFormatError(f"{path}: unknown point-file extension {suffix!r} (expected .bin, .npy, .pcd or .ply)")


def write_points(path: str | os.PathLike[str], points: np.ndarray) -> None:
    """Write points as a flat float32 ``.bin`` (KITTI layout for (N, 4)), atomically."""
    arr = np.ascontiguousarray(points, dtype=np.float32)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise ValueError(f"points must have shape (N, >=3), got {arr.shape}")
    with atomic_write(path, "wb") as f:
        f.write(arr.tobytes())


# ----------------------------------------------------------------------------------------------------------------------
# KITTI labels
# ----------------------------------------------------------------------------------------------------------------------


#: Every class of KITTI's object labels (devkit ``readme.txt``), spelled as KITTI does: names are case-sensitive.
KITTI_LABEL_CLASSES: tuple[str, ...] = (
    "Car",
    "Van",
    "Truck",
    "Pedestrian",
    "Person_sitting",
    "Cyclist",
    "Tram",
    "Misc",
    "DontCare",
)
#: Largest plausible box dimension of a label or prediction line (metres); a tram is about 30 m long.
MAX_LABEL_SIZE_M = 50.0
#: A label or prediction whose location has a coordinate this far away (metres) or further is refused.
MAX_LABEL_DISTANCE_M = 1000.0

_warned_classes: set[str] = set()


def unknown_classes(names: Iterable[str], known: Iterable[str] = KITTI_LABEL_CLASSES) -> dict[str, int]:
    """``{name: count}`` of the names that are not in ``known`` (exact, case-sensitive comparison), sorted."""
    allowed = set(known)
    counts: dict[str, int] = {}
    for n in names:
        if n not in allowed:
            counts[n] = counts.get(n, 0) + 1
    return dict(sorted(counts.items()))


def warn_unknown_classes(counts: dict[str, int], where: str) -> None:
    """One warning line (through :mod:`logging`, so stderr by default) naming the classes of ``counts`` that have
    not been warned about yet in this process; the rule every tool applies to them is in the message."""
    new = {k: v for k, v in counts.items() if k not in _warned_classes}
    if not new:
        return
    _warned_classes.update(new)
    listed = ", ".join(f"{k!r} ({v} line{'s' if v > 1 else ''})" for k, v in new.items())
    what = f"class {listed} is not a KITTI class" if len(new) == 1 else f"classes {listed} are not KITTI classes"
    known = ", ".join(KITTI_LABEL_CLASSES)
    log.warning("warning: %s: %s (names are case-sensitive: %s); ignored like DontCare", where, what, known)


@dataclass(frozen=True)
class KittiObject:
    """One line of a KITTI ``label_2`` file (camera frame; see `../shared/reference/VISUALIZATION.md` §4)."""

    type: str
    """Class name: Car, Van, Truck, Pedestrian, Person_sitting, Cyclist, Tram, Misc or DontCare."""
    truncated: float
    """Fraction of the object outside the image, in [0, 1]."""
    occluded: int
    """0 fully visible, 1 partly occluded, 2 largely occluded, 3 unknown."""
    alpha: float
    """Observation angle in [-pi, pi]."""
    bbox: tuple[float, float, float, float]
    """2D box in the left colour image: left, top, right, bottom (pixels)."""
    dimensions: tuple[float, float, float]
    """Height, width, length (metres) — the file order."""
    location: tuple[float, float, float]
    """Bottom centre in the rectified camera frame (x right, y down, z forward; metres)."""
    rotation_y: float
    """Yaw about the camera y axis in [-pi, pi]."""
    score: float | None = None
    """Detection confidence (prediction files only)."""

    @property
    def is_dontcare(self) -> bool:
        """True for ``DontCare`` regions (kept in the list, ignored by the metrics)."""
        return self.type == "DontCare"

    def to_line(self) -> str:
        """The label line, in KITTI's own number formatting (two decimals, four for scores)."""
        vals = [
            self.type,
            f"{self.truncated:.2f}",
            str(int(self.occluded)),
            f"{self.alpha:.2f}",
            *(f"{v:.2f}" for v in self.bbox),
            *(f"{v:.2f}" for v in self.dimensions),
            *(f"{v:.2f}" for v in self.location),
            f"{self.rotation_y:.2f}",
        ]
        if self.score is not None:
            vals.append(f"{self.score:.4f}")
        return " ".join(vals)


def _parse_label_line(line: str, where: str) -> KittiObject:
    fields = line.split()
    if len(fields) not in (15, 16):
        raise LabelError(f"{where}: expected 15 fields (16 with a score), got {len(fields)}")
    try:
        nums = [float(v) for v in fields[1:]]
    except ValueError:
        bad = next(v for v in fields[1:] if not _is_float(v))
        raise LabelError(f"{where}: field {bad!r} is not a number") from None
    if not all(math.isfinite(v) for v in nums):
        raise LabelError(f"{where}: non-finite value in label line")
    if nums[1] != int(nums[1]) or not -1 <= nums[1] <= 3:  # -1 = unknown (DontCare, and detector result files)
        raise LabelError(f"{where}: occluded must be an integer 0-3 (or -1 for unknown), got {fields[2]!r}")
    if fields[0] != "DontCare":  # DontCare regions carry placeholder sizes (-1) and locations (-1000)
        dims, loc = nums[7:10], nums[10:13]
        if min(dims) <= 0 or max(dims) > MAX_LABEL_SIZE_M:
            hwl = " ".join(fields[8:11])
            raise LabelError(
                f"{where}: {fields[0]} has dimensions (h w l) {hwl}: each must be > 0 and <= {MAX_LABEL_SIZE_M:g} m"
            )
        if max(abs(v) for v in loc) >= MAX_LABEL_DISTANCE_M:
            xyz = " ".join(fields[11:14])
            raise LabelError(
                f"{where}: {fields[0]} has location (x y z) {xyz}: each must lie within {MAX_LABEL_DISTANCE_M:g} m"
            )
    return KittiObject(
        type=fields[0],
        truncated=nums[0],
        occluded=int(nums[1]),
        alpha=nums[2],
        bbox=(nums[3], nums[4], nums[5], nums[6]),
        dimensions=(nums[7], nums[8], nums[9]),
        location=(nums[10], nums[11], nums[12]),
        rotation_y=nums[13],
        score=nums[14] if len(nums) == 15 else None,
    )


def _is_float(v: str) -> bool:
    try:
        float(v)
    except ValueError:
        return False
    return True


def read_label(path: str | os.PathLike[str], *, require_score: bool = False) -> list[KittiObject]:
    """Read a KITTI ``label_2`` or result file; blank lines are skipped, DontCare objects kept.

    Args:
        path: the file.
        require_score: a detector's result file: every line must have the 16th (score) field.

    Class names are kept as written (a class KITTI does not know is not an error here: the tools report it and ignore
    it like DontCare, see :func:`warn_unknown_classes`).

    Raises:
        LabelError: missing or non-text file, or a malformed line (the message names ``file:line``): not 15/16
            fields, a field that is not a number, a NaN or infinity, an occlusion outside -1..3, and (except on
            DontCare lines) a dimension <= 0 or > :data:`MAX_LABEL_SIZE_M`, or a location coordinate at or beyond
            :data:`MAX_LABEL_DISTANCE_M`.
    """
    path = Path(path)
    if not path.is_file():
        raise LabelError(f"{path}: no such label file")
    text = read_text(path)
    if text is None:
        raise LabelError(f"{path}: not a text file (expected KITTI label lines)")
    objects = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        where = f"{path}:{lineno}"
        if require_score and len(line.split()) != 16:
            n = len(line.split())
            if n == 15:
                raise LabelError(f"{where}: prediction has no score (KITTI result lines need 16 fields, got 15)")
            raise LabelError(f"{where}: expected 16 fields (type, 14 numbers, score), got {n}")
        objects.append(_parse_label_line(line, where))
    return objects


def write_label(path: str | os.PathLike[str], objects: Iterable[KittiObject]) -> None:
    """Write a KITTI label file atomically (the score column only for objects that have a score)."""
    text = "".join(o.to_line() + "\n" for o in objects)
    with atomic_write(path, "w") as f:
        f.write(text)


# ----------------------------------------------------------------------------------------------------------------------
# KITTI calibration
# ----------------------------------------------------------------------------------------------------------------------

_CALIB_SHAPES = {
    "P0": (3, 4),
    "P1": (3, 4),
    "P2": (3, 4),
    "P3": (3, 4),
    "R0_rect": (3, 3),
    "Tr_velo_to_cam": (3, 4),
    "Tr_imu_to_velo": (3, 4),
}
_CALIB_ALIASES = {"R_rect": "R0_rect", "Tr_velo_cam": "Tr_velo_to_cam", "Tr_imu_velo": "Tr_imu_to_velo"}
_CALIB_REQUIRED = ("P2", "R0_rect", "Tr_velo_to_cam")


def _rot(axis: str, deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


@dataclass(frozen=True)
class Calibration:
    """A KITTI calibration: camera projections and the LiDAR -> rectified camera transform.

    ``lidar_to_rect(p) = R0_rect @ (Tr_velo_to_cam @ [p, 1])``; ``rect_to_image`` projects with ``P2``.
    """

    P2: np.ndarray
    """(3, 4) projection of the rectified left colour camera."""
    R0_rect: np.ndarray
    """(3, 3) rectifying rotation."""
    Tr_velo_to_cam: np.ndarray
    """(3, 4) LiDAR -> reference camera transform."""
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    """Other matrices of the file by key (P0, P1, P3, Tr_imu_to_velo, ...)."""

    def _rect_from_lidar(self) -> np.ndarray:
        r0 = np.eye(4)
        r0[:3, :3] = self.R0_rect
        v2c = np.eye(4)
        v2c[:3, :4] = self.Tr_velo_to_cam
        return r0 @ v2c

    def lidar_to_rect(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) LiDAR points -> (N, 3) rectified camera points (float64)."""
        t = self._rect_from_lidar()
        return np.asarray(points, dtype=np.float64)[:, :3] @ t[:3, :3].T + t[:3, 3]

    def lidar_from_rect(self) -> np.ndarray:
        """(4, 4) rectified camera -> LiDAR transform, the inverse of ``R0_rect @ Tr_velo_to_cam``.

        Raises:
            CalibrationError: ``R0_rect`` or the rotation of ``Tr_velo_to_cam`` is singular or not finite (a
                calibration built in code; :func:`read_calib` refuses such files).
        """
        problem = _transform_problem(self.R0_rect, self.Tr_velo_to_cam)
        if problem:
            raise CalibrationError(f"calibration: {problem}")
        return np.linalg.inv(self._rect_from_lidar())

    def rect_to_lidar(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) rectified camera points -> (N, 3) LiDAR points (float64), exact inverse of :meth:`lidar_to_rect`.

        Raises:
            CalibrationError: the transform cannot be inverted (see :meth:`lidar_from_rect`).
        """
        t = self.lidar_from_rect()
        return np.asarray(points, dtype=np.float64)[:, :3] @ t[:3, :3].T + t[:3, 3]

    def rect_to_image(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project (N, 3) rectified camera points with ``P2``: ``(pixels (N, 2), depth (N,))``."""
        p = np.asarray(points, dtype=np.float64)[:, :3]
        uvw = p @ self.P2[:, :3].T + self.P2[:, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = uvw[:, :2] / uvw[:, 2:3]
        return uv, p[:, 2]

    def lidar_to_image(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project (N, 3) LiDAR points into the image: ``(pixels (N, 2), depth (N,))``."""
        return self.rect_to_image(self.lidar_to_rect(points))

    def matrices(self) -> dict[str, np.ndarray]:
        """All matrices by KITTI key, required ones first."""
        return {"P2": self.P2, "R0_rect": self.R0_rect, "Tr_velo_to_cam": self.Tr_velo_to_cam, **self.extra}

    @classmethod
    def kitti_like(cls) -> Calibration:
        """A fixed, realistic KITTI-like calibration built from this project's own parameters.

        A 1242x375 image with a 721 px focal length, the camera 0.27 m ahead of and 0.08 m below the LiDAR, and small
        (about a degree) mounting and rectification rotations, like a real KITTI calibration. Exactly invertible.
        """
        f, cx, cy = 721.5, 609.6, 172.9
        k = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
        # LiDAR (x fwd, y left, z up) -> camera (x right, y down, z fwd), then a small mounting rotation.
        axes = np.array([[0, -1.0, 0], [0, 0, -1.0], [1.0, 0, 0]])
        r_v2c = _rot("x", 0.85) @ _rot("y", 0.43) @ _rot("z", -0.05) @ axes
        t_v2c = np.array([-0.004, -0.076, -0.272])
        tr_v2c = np.concatenate([r_v2c, t_v2c[:, None]], axis=1)
        r0 = _rot("x", 0.25) @ _rot("y", -0.42) @ _rot("z", 0.56)

        def proj(baseline_m: float, ty: float = 0.0, tz: float = 0.0) -> np.ndarray:
            return np.concatenate([k, (k @ np.array([-baseline_m, ty, tz]))[:, None]], axis=1)

        p0 = proj(0.0)
        extra = {
            "P0": p0,
            "P1": proj(0.537),
            "P3": proj(0.597, 0.0, 0.0048),
            "Tr_imu_to_velo": np.concatenate([np.eye(3), np.array([[-0.81], [0.32], [-0.80]])], axis=1),
        }
        return cls(P2=proj(-0.06, 0.0003, 0.0027), R0_rect=r0, Tr_velo_to_cam=tr_v2c, extra=extra)


#: A 3x3 matrix whose ``|det| / (product of its row norms)`` is below this is singular for our purposes (1 for a
#: rotation, 0.74 for KITTI's camera matrix; a rank-deficient matrix gives 0 up to rounding).
_MIN_HADAMARD_RATIO = 1e-6


def _hadamard_ratio(m: np.ndarray) -> float:
    """``|det m| / prod(row norms)`` of a square matrix: scale-free, 1 for orthogonal rows, 0 when singular."""
    norms = np.linalg.norm(m, axis=1)
    if not np.all(np.isfinite(m)) or np.any(norms == 0):
        return 0.0
    return float(abs(np.linalg.det(m)) / np.prod(norms))


def _transform_problem(r0_rect: np.ndarray, tr_velo_to_cam: np.ndarray) -> str:
    """Why the LiDAR -> rectified camera transform cannot be used (empty when it can)."""
    for key, m in (("R0_rect", r0_rect), ("Tr_velo_to_cam", tr_velo_to_cam)):
        m = np.asarray(m, dtype=np.float64)
        if not np.all(np.isfinite(m)):
            return f"{key} has non-finite values"
        if _hadamard_ratio(m[:3, :3]) < _MIN_HADAMARD_RATIO:
            what = key if key == "R0_rect" else f"the rotation part of {key}"
            return f"{what} is singular, so the LiDAR -> camera transform has no inverse"
    return ""


def _calibration_problem(calib: Calibration) -> str:
    """Why ``calib`` cannot place labels or project points (empty when it can)."""
    problem = _transform_problem(calib.R0_rect, calib.Tr_velo_to_cam)
    if problem:
        return problem
    k = np.asarray(calib.P2, dtype=np.float64)[:, :3]
    if not np.all(np.isfinite(k)):
        return "P2 has non-finite values"
    if not (k[0, 0] > 0 and k[1, 1] > 0):
        return f"P2 is degenerate: focal lengths fx {k[0, 0]:g}, fy {k[1, 1]:g} must both be > 0"
    if _hadamard_ratio(k) < _MIN_HADAMARD_RATIO:
        return "P2 is degenerate: its 3x3 camera matrix is singular"
    return ""


def read_calib(path: str | os.PathLike[str]) -> Calibration:
    """Read a KITTI ``calib`` file by key (never by line index); ``P2``, ``R0_rect`` and ``Tr_velo_to_cam`` are
    required.

    Accepts the aliases ``R_rect``, ``Tr_velo_cam`` and ``Tr_imu_velo`` used by some KITTI releases.

    Raises:
        CalibrationError: missing or non-text file, a missing required key (named), a matrix with the wrong number of
            values or a non-finite one, a singular ``R0_rect`` or ``Tr_velo_to_cam`` rotation (the LiDAR -> camera
            transform could not be inverted), or a degenerate ``P2`` (a focal length <= 0, a singular camera matrix).
    """
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"{path}: no such calibration file")
    mats: dict[str, np.ndarray] = {}
    text = read_text(path)
    if text is None:
        raise CalibrationError(f"{path}: not a text file (expected KITTI calibration lines 'KEY: values')")
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        if ":" not in line:
            raise CalibrationError(f"{path}:{lineno}: expected 'KEY: values', got {line.strip()[:40]!r}")
        key, _, rest = line.partition(":")
        key = _CALIB_ALIASES.get(key.strip(), key.strip())
        try:
            vals = np.array([float(v) for v in rest.split()], dtype=np.float64)
        except ValueError:
            raise CalibrationError(f"{path}:{lineno}: {key} has a value that is not a number") from None
        shape = _CALIB_SHAPES.get(key)
        if shape is not None:
            if vals.size != shape[0] * shape[1]:
                raise CalibrationError(f"{path}:{lineno}: {key} needs {shape[0] * shape[1]} values, got {vals.size}")
            vals = vals.reshape(shape)
        if not np.all(np.isfinite(vals)):
            raise CalibrationError(f"{path}:{lineno}: {key} has non-finite values")
        mats[key] = vals
    for key in _CALIB_REQUIRED:
        if key not in mats:
            raise CalibrationError(f"{path}: calibration is missing the key {key!r}")
    p2, r0, tr = mats.pop("P2"), mats.pop("R0_rect"), mats.pop("Tr_velo_to_cam")
    calib = Calibration(P2=p2, R0_rect=r0, Tr_velo_to_cam=tr, extra=mats)
    problem = _calibration_problem(calib)
    if problem:
        raise CalibrationError(f"{path}: {problem}")
    return calib


def write_calib(path: str | os.PathLike[str], calib: Calibration) -> None:
    """Write a KITTI calibration file atomically (keys in the usual order, ``%.12e`` numbers)."""
    mats = calib.matrices()
    order = ["P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo"]
    keys = [k for k in order if k in mats] + [k for k in mats if k not in order]
    text = "".join(f"{k}: " + " ".join(f"{v:.12e}" for v in np.asarray(mats[k]).ravel()) + "\n" for k in keys)
    with atomic_write(path, "w") as f:
        f.write(text)
