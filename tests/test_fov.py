"""``detector.data.fov.fov_mask`` against OpenPCDet's ``KittiDataset.get_fov_flag`` (FOV_POINTS_ONLY).

Reference: ``../shared/interop/openpcdet/frame_fov_flag.safetensors``, OpenPCDet's own flags for ``frame.bin`` with
``frame_calib.txt`` (README.md §7 there gives the rule: u = h₀ / z_rect, not h₀ / h₂).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from detector.data.fov import fov_mask
from detector.data.io import Calibration, read_calib

DATA = Path(__file__).resolve().parents[2] / "shared" / "interop" / "openpcdet"
IMAGE_SIZE = (1242, 375)  # (W, H) of the simulator's camera

pytestmark = pytest.mark.skipif(
    not (DATA / "frame_fov_flag.safetensors").is_file(), reason=f"OpenPCDet reference data not found at {DATA}"
)


@pytest.fixture(scope="module")
def frame() -> tuple[np.ndarray, Calibration, np.ndarray]:
    from safetensors.numpy import load_file

    points = np.fromfile(DATA / "frame.bin", dtype=np.float32).reshape(-1, 4)
    calib = read_calib(DATA / "frame_calib.txt")
    flag = load_file(str(DATA / "frame_fov_flag.safetensors"))["fov_flag"]
    return points, calib, flag


def _f32(m: np.ndarray) -> list[list[float]]:
    """A matrix as OpenPCDet reads it (float32), as nested Python floats."""
    return np.asarray(m, dtype=np.float32).astype(np.float64).tolist()


def oracle(p: tuple[float, ...], calib: Calibration, image_size: tuple[int, int], rule: str = "z_rect") -> bool:
    """README §7 for one point, in plain Python float math (``rule="h2"`` divides by the homogeneous h₂ instead)."""
    v2c, r0, p2 = _f32(calib.Tr_velo_to_cam), _f32(calib.R0_rect), _f32(calib.P2)
    hom = [p[0], p[1], p[2], 1.0]
    cam = [sum(v2c[i][k] * hom[k] for k in range(4)) for i in range(3)]  # [p, 1] · V2C^T
    rect = [sum(r0[i][k] * cam[k] for k in range(3)) for i in range(3)]  # · R0^T
    rh = [*rect, 1.0]
    h = [sum(p2[i][k] * rh[k] for k in range(4)) for i in range(3)]  # [p_rect, 1] · P2^T
    div = rect[2] if rule == "z_rect" else h[2]
    if div == 0:
        return False
    u, v = h[0] / div, h[1] / div
    depth = h[2] - p2[2][3]
    w, hgt = image_size
    return 0 <= u < w and 0 <= v < hgt and depth >= 0


def h2_rule(points: np.ndarray, calib: Calibration) -> np.ndarray:
    """The rule with the other divisor (u = h₀ / h₂), vectorised in float32: what OpenPCDet does *not* compute."""
    pts = points[:, :3].astype(np.float32)
    hom = np.concatenate([pts, np.ones((len(pts), 1), np.float32)], axis=1)
    rect = hom @ (calib.Tr_velo_to_cam.astype(np.float32).T @ calib.R0_rect.astype(np.float32).T)
    p2 = calib.P2.astype(np.float32)
    h = np.concatenate([rect, np.ones((len(rect), 1), np.float32)], axis=1) @ p2.T
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = h[:, 0] / h[:, 2], h[:, 1] / h[:, 2]
    return (u >= 0) & (u < IMAGE_SIZE[0]) & (v >= 0) & (v < IMAGE_SIZE[1]) & (h[:, 2] - p2[2, 3] >= 0)


def test_fov_mask_equals_openpcdet_flags(frame):
    points, calib, flag = frame
    mask = fov_mask(points, calib, IMAGE_SIZE)
    assert mask.shape == (points.shape[0],) and mask.dtype == np.bool_, (mask.shape, mask.dtype)
    assert int(flag.sum()) == 17_525, f"reference has {int(flag.sum())} points in the FOV (README: 17,525)"
    bad = np.nonzero(mask != flag.astype(bool))[0]
    assert bad.size == 0, f"{bad.size} flags differ from OpenPCDet's, first at points {bad[:10].tolist()}"
    assert int(mask.sum()) == 17_525
    in_range = (points[:, 0] >= 0) & (points[:, 0] <= 70.4) & (points[:, 1] >= -40) & (points[:, 1] <= 40)
    assert int((mask & in_range).sum()) == 16_852, "FOV ∩ range should hold 16,852 points (README §7)"


def test_fov_mask_agrees_with_a_per_point_oracle(frame):
    points, calib, flag = frame
    rng = np.random.default_rng(7)
    subset = rng.choice(points.shape[0], size=2000, replace=False)
    # add the 17 points whose flag depends on the divisor (z_rect vs h2): the ones most likely to catch a wrong rule
    sensitive = np.nonzero(h2_rule(points, calib) != flag.astype(bool))[0]
    assert sensitive.size == 17
    idx = np.unique(np.concatenate([subset, sensitive]))
    mask = fov_mask(points[idx], calib, IMAGE_SIZE)
    want = np.array([oracle(tuple(map(float, points[i, :3])), calib, IMAGE_SIZE) for i in idx])
    bad = idx[mask != want]
    assert bad.size == 0, f"fov_mask and the per-point oracle disagree on points {bad[:10].tolist()}"
    assert np.array_equal(want, flag[idx].astype(bool)), "the oracle itself disagrees with OpenPCDet's flags"
    assert want.sum() > 100, f"only {want.sum()} of the sampled points are in the FOV: the check is too weak"


def test_divisor_is_z_rect_on_the_fixture_frame(frame):
    """Dividing by h₂ changes 17 flags of this frame (README §7); OpenPCDet's flags follow z_rect."""
    points, calib, flag = frame
    changed = int((h2_rule(points, calib) != flag.astype(bool)).sum())
    assert changed == 17, f"the h2 rule changes {changed} flags of this frame (README: 17)"


def test_points_behind_the_camera_are_never_kept(frame):
    points, calib, _ = frame
    mask = fov_mask(points, calib, IMAGE_SIZE)
    rect = calib.lidar_to_rect(points[:, :3])
    behind = rect[:, 2] < 0
    assert behind.sum() > 1000, "the frame should have points behind the camera"
    assert not mask[behind].any(), f"{int(mask[behind].sum())} points behind the camera kept"
    # a point straight behind the camera projects (through the negative depth) into the image, and is still refused
    cal = _synthetic_calib(tz=0.0)
    p = np.array([[-10.0, 0.0, 0.0]], np.float32)  # rect (0, 0, -10)
    u = (cal.P2[0] @ [0.0, 0.0, -10.0, 1.0]) / -10.0
    v = (cal.P2[1] @ [0.0, 0.0, -10.0, 1.0]) / -10.0
    assert 0 <= u < IMAGE_SIZE[0] and 0 <= v < IMAGE_SIZE[1], (u, v)
    assert not fov_mask(p, cal, IMAGE_SIZE)[0], "a point behind the camera projecting into the image was kept"
    assert not oracle((-10.0, 0.0, 0.0), cal, IMAGE_SIZE)
    assert fov_mask(-p, cal, IMAGE_SIZE)[0], "its mirror image in front of the camera should be kept"


def _synthetic_calib(tz: float) -> Calibration:
    """LiDAR (x fwd, y left, z up) → camera (x right, y down, z fwd), no rectification, P2[2, 3] = ``tz``."""
    tr = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0]])
    p2 = np.array([[700.0, 0.0, 600.0, 0.0], [0.0, 700.0, 180.0, 0.0], [0.0, 0.0, 1.0, tz]])
    return Calibration(P2=p2, R0_rect=np.eye(3), Tr_velo_to_cam=tr)


@pytest.mark.parametrize(
    ("tz", "u_zrect", "kept"),
    [
        (5.0, 1500.0, False),  # h2 = 15: u_h2 = 1000 inside, u_zrect = 1500 outside
        (-5.0, 1000.0, True),  # h2 = 5: u_h2 = 2000 outside, u_zrect = 1000 inside
    ],
)
def test_divisor_is_z_rect_not_h2(tz, u_zrect, kept):
    cal = _synthetic_calib(tz)
    z = 10.0  # rect depth = LiDAR x
    x_rect = (u_zrect * z - 600.0 * z) / 700.0  # h0 = 700·x + 600·z = u_zrect · z
    point = (z, -x_rect, 0.0)  # LiDAR y = −x_rect; v = 180 (inside) under both rules
    u_h2 = u_zrect * z / (z + tz)
    inside = [0 <= u < IMAGE_SIZE[0] for u in (u_zrect, u_h2)]
    assert inside == [kept, not kept], "the point must be inside the image under exactly one of the two rules"
    assert not math.isclose(u_zrect, u_h2)
    got = bool(fov_mask(np.array([point], np.float32), cal, IMAGE_SIZE)[0])
    assert got == kept, f"u = h0 / z_rect = {u_zrect} → kept {kept}; fov_mask gave {got} (the h2 rule's answer)"
    assert oracle(point, cal, IMAGE_SIZE) == kept
    assert oracle(point, cal, IMAGE_SIZE, "h2") == (not kept)
