"""KITTI ``label_2`` files (ground truth and detector results): the classes, one line as an object, reading, writing.

:func:`read_label` checks every line (field count, numbers, occlusion, plausible sizes and locations) and refuses a
malformed one with a :class:`~detector.data.files.LabelError` naming ``file:line``; class names are kept as written,
and names KITTI does not know are counted by :func:`unknown_classes` and reported once per process by
:func:`warn_unknown_classes` (the tools ignore them like DontCare). :func:`write_label` writes KITTI's own number
formatting, atomically. The camera-frame conventions of a label line are in `../shared/reference/VISUALIZATION.md` §4.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from detector.data.files import LabelError, atomic_write, read_text

__all__ = [
    "KITTI_LABEL_CLASSES",
    "MAX_LABEL_DISTANCE_M",
    "MAX_LABEL_SIZE_M",
    "KittiObject",
    "read_label",
    "unknown_classes",
    "warn_unknown_classes",
    "write_label",
]

log = logging.getLogger(__name__)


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
