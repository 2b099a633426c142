"""KITTI ``calib`` files: the camera projections and the LiDAR -> rectified camera transform.

:class:`Calibration` maps between the LiDAR, rectified camera and image frames; :func:`read_calib` reads a file by key
(never by line index) and refuses, with a :class:`~detector.data.files.CalibrationError`, one that could not place
labels or project points (a missing key, a wrong value count, a singular transform, a degenerate ``P2``);
:func:`write_calib` writes one atomically. :meth:`Calibration.kitti_like` is the fixed calibration of the simulator.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from detector.data.files import CalibrationError, atomic_write, read_text

__all__ = ["Calibration", "read_calib", "write_calib"]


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
