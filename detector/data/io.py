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
A ``.bin`` whose byte size fits several layouts is resolved by plausibility (see :func:`read_points`). nuScenes points
stay in the LiDAR_TOP frame as stored (x right, y forward): this reader never moves points between frames.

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
    "write_calib",
    "write_label",
    "write_points",
]

log = logging.getLogger(__name__)

Layout = Literal["auto", "kitti", "nuscenes", "waymo"] | int


class DataError(ValueError):
    """Bad input data; the message is one line that names the file (and line) and what is wrong."""


class FrameFormatError(DataError):
    """A point file that cannot be read as any supported layout."""


class LabelError(DataError):
    """A malformed KITTI label file."""


class CalibrationError(DataError):
    """A malformed or incomplete KITTI calibration file."""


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
_EXTRA_NAMES = {4: (), 5: ("ring",), 6: ("elongation", "flag_or_time")}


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


def _plausibility(flat: np.ndarray, ncol: int) -> float:
    """Fraction of sampled rows that look like LiDAR points when ``flat`` is read with ``ncol`` columns."""
    rows = flat.reshape(-1, ncol)
    if rows.shape[0] > 4096:
        rows = rows[:: rows.shape[0] // 4096]
    with np.errstate(invalid="ignore", over="ignore"):
        xyz_ok = np.all(np.abs(rows[:, :3]) < 500.0, axis=1)
        inten = rows[:, 3]
        int_ok = (inten >= 0) & (inten <= 65535)
    return float(np.mean(xyz_ok & int_ok)) if rows.shape[0] else 1.0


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


def _read_bin(path: Path, ncol: int | None) -> PointCloud:
    size = path.stat().st_size
    nuscenes_name = path.name.endswith(".pcd.bin")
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
        raise FrameFormatError(
            f"{path}: {size} bytes is not a multiple of {4 * ncol} ({ncol} float32 per point); "
            f"column counts that fit this size: {hint}"
        )
    flat = np.fromfile(path, dtype=np.float32)
    if ncol is None:
        if nuscenes_name and 5 in fits:
            ncol = 5
        elif size == 0:
            ncol = 4
        else:
            # Prefer the most plausible layout; ties go to KITTI (4), then nuScenes (5), then Waymo (6).
            scores = {c: _plausibility(flat, c) for c in fits}
            ncol = max(fits, key=lambda c: (scores[c], -c))
    source = {4: "kitti", 5: "nuscenes", 6: "waymo"}.get(ncol, "bin")
    return _finish(flat.reshape(-1, ncol), source, path, _EXTRA_NAMES.get(ncol, ()))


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
        layout: ``"auto"`` (default), a named layout (``"kitti"``, ``"nuscenes"``, ``"waymo"``) or a column count. In
            ``auto`` mode a ``.bin`` is read with the layouts whose record size divides the file size; a name ending in
            ``.pcd.bin`` means nuScenes; otherwise the layout whose rows look most like points (|xyz| < 500 m,
            intensity in [0, 65535]) wins, ties going to the narrowest (KITTI).

    Returns:
        A :class:`PointCloud` with float32 (N, 4) points, extra columns and the count of dropped non-finite rows.
        An empty file is a valid empty cloud.

    Raises:
        FrameFormatError: missing file, unknown extension, or a size that fits no layout (the message names the size and
            the layouts that would fit).
    """
    path = Path(path)
    ncol = _layout_columns(layout)
    if not path.exists():
        raise FrameFormatError(f"{path}: no such file")
    if path.is_dir():
        raise FrameFormatError(f"{path}: is a directory, expected a point file")
    suffix = path.suffix.lower()
    if suffix == ".bin":
        return _read_bin(path, ncol)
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

    Raises:
        LabelError: missing or non-text file, or a malformed line (the message names ``file:line``).
    """
    path = Path(path)
    if not path.is_file():
        raise LabelError(f"{path}: no such label file")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise LabelError(f"{path}: not a text file (expected KITTI label lines)") from None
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

    def rect_to_lidar(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) rectified camera points -> (N, 3) LiDAR points (float64), exact inverse of :meth:`lidar_to_rect`."""
        t = np.linalg.inv(self._rect_from_lidar())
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


def read_calib(path: str | os.PathLike[str]) -> Calibration:
    """Read a KITTI ``calib`` file by key (never by line index); ``P2``, ``R0_rect`` and ``Tr_velo_to_cam`` are
    required.

    Accepts the aliases ``R_rect``, ``Tr_velo_cam`` and ``Tr_imu_velo`` used by some KITTI releases.

    Raises:
        CalibrationError: missing file, a missing required key (named), or a matrix with the wrong number of values.
    """
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"{path}: no such calibration file")
    mats: dict[str, np.ndarray] = {}
    with open(path, encoding="utf-8") as f:
        for lineno, line in enumerate(f, start=1):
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
                    raise CalibrationError(
                        f"{path}:{lineno}: {key} needs {shape[0] * shape[1]} values, got {vals.size}"
                    )
                vals = vals.reshape(shape)
            if not np.all(np.isfinite(vals)):
                raise CalibrationError(f"{path}:{lineno}: {key} has non-finite values")
            mats[key] = vals
    for key in _CALIB_REQUIRED:
        if key not in mats:
            raise CalibrationError(f"{path}: calibration is missing the key {key!r}")
    p2, r0, tr = mats.pop("P2"), mats.pop("R0_rect"), mats.pop("Tr_velo_to_cam")
    return Calibration(P2=p2, R0_rect=r0, Tr_velo_to_cam=tr, extra=mats)


def write_calib(path: str | os.PathLike[str], calib: Calibration) -> None:
    """Write a KITTI calibration file atomically (keys in the usual order, ``%.12e`` numbers)."""
    mats = calib.matrices()
    order = ["P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo"]
    keys = [k for k in order if k in mats] + [k for k in mats if k not in order]
    text = "".join(f"{k}: " + " ".join(f"{v:.12e}" for v in np.asarray(mats[k]).ravel()) + "\n" for k in keys)
    with atomic_write(path, "w") as f:
        f.write(text)
