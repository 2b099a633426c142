"""LiDAR point files: reading every supported layout (with layout detection for ``.bin``) and writing KITTI ``.bin``.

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
between frames. ``.pcd`` and ``.ply`` files are read with Open3D, imported only when one is read.

Errors are :class:`~detector.data.files.FrameFormatError`; :func:`write_points` writes atomically
(:func:`~detector.data.files.atomic_write`).
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from detector.data.files import FrameFormatError, atomic_write

__all__ = [
    "KITTI_POINT_DIRS",
    "MAX_POINT_COORD_M",
    "MIN_PLAUSIBLE_FRACTION",
    "Layout",
    "PointCloud",
    "read_points",
    "write_points",
]

log = logging.getLogger(__name__)

#: The ``layout`` argument of :func:`read_points`: ``"auto"``, a named layout or a column count.
Layout = Literal["auto", "kitti", "nuscenes", "waymo"] | int

#: Folders of a KITTI dataset whose ``.bin`` files are KITTI points (4 float32 per point) whatever their size.
KITTI_POINT_DIRS: tuple[str, ...] = ("velodyne", "velodyne_reduced")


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
