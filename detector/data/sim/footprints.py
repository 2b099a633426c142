"""Footprints for the no-overlap rule of scene generation: rotated rectangles with a separating-axis overlap test.

The ego vehicle, the static clutter an object could run into (façades, walls, trees, bushes, poles, bins) and every
labelled object record their footprints ``(cx, cy, dx, dy, heading)`` in one :class:`Occupancy`; an object is placed
only where its footprint, grown by a margin, touches nothing recorded. That is why objects never intersect each other,
the static clutter or the ego vehicle. :func:`wrap_angle` keeps headings in [-pi, pi).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["Occupancy", "wrap_angle"]


class Occupancy:
    """Placed footprints (cx, cy, dx, dy, heading) with a fast separating-axis overlap test."""

    def __init__(self) -> None:
        self._rects = np.zeros((64, 5))
        self._rad = np.zeros(64)
        self._n = 0

    @property
    def rects(self) -> np.ndarray:
        """(K, 5) placed rectangles."""
        return self._rects[: self._n]

    def add(self, cx: float, cy: float, dx: float, dy: float, heading: float) -> None:
        """Record a footprint."""
        if self._n == self._rects.shape[0]:
            self._rects = np.concatenate([self._rects, np.zeros_like(self._rects)])
            self._rad = np.concatenate([self._rad, np.zeros_like(self._rad)])
        self._rects[self._n] = (cx, cy, dx, dy, heading)
        self._rad[self._n] = 0.5 * math.hypot(dx, dy)
        self._n += 1

    def free(self, cx: float, cy: float, dx: float, dy: float, heading: float, margin: float) -> bool:
        """True when the rectangle, grown by ``margin`` (and each placed one too), touches nothing placed."""
        n = self._n
        if n == 0:
            return True
        r = self._rects[:n]
        lim = self._rad[:n] + (0.5 * math.hypot(dx, dy) + 2 * margin)
        ddx, ddy = r[:, 0] - cx, r[:, 1] - cy
        near = np.nonzero(ddx * ddx + ddy * ddy < lim * lim)[0]
        a = (cx, cy, dx + margin, dy + margin, heading)
        for i in near.tolist():
            b = r[i]
            if _sat_overlap(a, (float(b[0]), float(b[1]), float(b[2]) + margin, float(b[3]) + margin, float(b[4]))):
                return False
        return True


def _rect_corners(r: tuple[float, ...]) -> list[tuple[float, float]]:
    c, s = math.cos(r[4]), math.sin(r[4])
    hx, hy = r[2] / 2, r[3] / 2
    return [(r[0] + c * lx - s * ly, r[1] + s * lx + c * ly) for lx, ly in ((hx, hy), (-hx, hy), (-hx, -hy), (hx, -hy))]


def _sat_overlap(a: tuple[float, ...], b: tuple[float, ...]) -> bool:
    """Separating-axis test of two rectangles (cx, cy, dx, dy, heading); touching counts as separated."""
    ca, cb = _rect_corners(a), _rect_corners(b)
    for ang in (a[4], a[4] + math.pi / 2, b[4], b[4] + math.pi / 2):
        ux, uy = math.cos(ang), math.sin(ang)
        pa = [x * ux + y * uy for x, y in ca]
        pb = [x * ux + y * uy for x, y in cb]
        if max(pa) <= min(pb) or max(pb) <= min(pa):
            return False
    return True


def wrap_angle(a: float) -> float:
    """``a`` wrapped to [-pi, pi)."""
    return (a + math.pi) % (2 * math.pi) - math.pi
