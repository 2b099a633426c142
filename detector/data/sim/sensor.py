"""Spinning-LiDAR sensor models for the simulator: beam tables, ray grids and the return model.

A sensor is a :class:`SensorConfig` (frozen); three presets are provided:

* ``hdl64e`` (KITTI): the Velodyne HDL-64E S2 nominal beam layout, an upper block of 32 lasers from +2.0 deg down to
  -8.33 deg in 1/3 deg steps and a lower block of 32 lasers from -8.83 deg to -24.33 deg in 1/2 deg steps (denser near
  the horizon), 0.17 deg azimuth steps (2118 columns), mounted 1.73 m above the ground (KITTI's Velodyne height),
  120 m maximum range, 2 cm range noise.
* ``hdl32e`` (nuScenes-like): 32 lasers from +10.67 deg to -30.67 deg in 4/3 deg steps, 0.16 deg azimuth, 1.84 m high.
* ``waymo_top``: a Waymo-like 64-beam top LiDAR, +2.4 deg to -17.6 deg with the spacing growing away from the
  horizon, 0.1358 deg azimuth (2650 columns), 2.1 m high, 75 m maximum range.
* ``hdl64e_kitti``: the HDL-64E as the real KITTI scans show it (:func:`hdl64e_kitti`: coarser azimuth, 80 m, less
  dropout, the intensity fade, the hood's shadow).

Return model (applied by :func:`simulate_returns` to the first hit of every ray):

* received power ``P = rho * g(theta) / r^2`` with ``rho`` the surface reflectance in [0, 1], ``theta`` the incidence
  angle and ``g(theta) = cos(theta) ** incidence_exponent`` (0.7: rough surfaces fade less than Lambertian ones);
* a return is detected with probability ``(1 - dropout) * sigmoid(ln(P / P50) / detection_softness)``, where
  ``P50 = reference_reflectance / detection_range_m^2``: a target of ``reference_reflectance`` at normal incidence is
  seen half of the time at ``detection_range_m``. The HDL-64E default (0.8 at 260 m) sees a 10 % target at normal
  incidence to about 90 m and pavement at grazing incidence to about 50 m, as its datasheet promises ("50 m for
  pavement, 120 m for cars and foliage"); returns outside ``[min_range_m, max_range_m]`` are dropped;
* range noise is Gaussian (``range_noise_std_m``); the intensity is
  ``rho * (intensity_floor + (1 - intensity_floor) * g(theta))`` times a fixed per-laser gain and log-normal speckle,
  clipped to [0, 1] and quantised to 0.01 like KITTI's reflectance column (a share ``zero_intensity_prob`` of returns
  reads 0, as in KITTI); specular materials (glass) lose a further share of their returns;
* optionally (``intensity_fade_width`` > 0) the intensity fades with the detection margin ``ln(P / P50)``, so weak
  returns read 0 as in KITTI, and rays that cross the vehicle's own body (``ego_occluder``) return nothing.

Points are produced in the LiDAR frame (x forward, y left, z up, origin at the optical centre), ordered like a KITTI
scan: ring by ring from the top beam down, each ring by increasing azimuth starting behind the sensor (-180 deg).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, fields, replace

import numpy as np

__all__ = [
    "FOLIAGE_DEPTH_M",
    "SENSOR_PRESETS",
    "SensorConfig",
    "blocked_rays",
    "hdl32e",
    "hdl64e",
    "hdl64e_kitti",
    "ray_directions",
    "ring_and_column",
    "sensor_preset",
    "simulate_returns",
]


@dataclass(frozen=True)
class SensorConfig:
    """A spinning LiDAR: beam elevations, azimuth resolution, mounting and the return model (module docstring)."""

    name: str
    """Preset name (informational; written to the side files)."""
    elevation_deg: tuple[float, ...]
    """Beam elevation angles in degrees, one per ring, strictly decreasing from the top beam (ring 0)."""
    azimuth_step_deg: float = 0.17
    """Horizontal angle between two firings of a laser, degrees; the number of columns is ``round(360 / step)``."""
    mount_height_m: float = 1.73
    """Height of the optical centre above the ground at the sensor's foot (the ground is at z = -mount_height_m)."""
    min_range_m: float = 1.0
    """Returns closer than this are dropped (the sensor's blind zone)."""
    max_range_m: float = 120.0
    """Returns farther than this are dropped."""
    range_noise_std_m: float = 0.02
    """Standard deviation of the Gaussian range noise, metres."""
    dropout_prob: float = 0.03
    """Probability that a return is lost regardless of its strength."""
    detection_range_m: float = 260.0
    """Range at which a ``reference_reflectance`` target at normal incidence is detected with probability 1/2."""
    reference_reflectance: float = 0.8
    """Reflectance of the target that defines ``detection_range_m``."""
    detection_softness: float = 0.5
    """Width of the detection sigmoid in natural-log units of received power."""
    incidence_exponent: float = 0.7
    """``g(theta) = cos(theta) ** incidence_exponent`` (1 is Lambertian)."""
    intensity_floor: float = 0.6
    """Part of the intensity that does not depend on the incidence angle (KITTI reflectance is nearly calibrated)."""
    intensity_noise_std: float = 0.25
    """Standard deviation of the log-normal intensity speckle."""
    zero_intensity_prob: float = 0.07
    """Share of returns reported with intensity 0 (real KITTI scans hold about 8 % exact zeros)."""
    ring_gain_std: float = 0.15
    """Spread (log-normal std) of the fixed per-laser intensity gains (lasers are calibrated individually)."""
    intensity_fade_margin: float = 0.0
    """With ``intensity_fade_width > 0``: the detection margin ``ln(P / P50)`` below which the intensity reads 0."""
    intensity_fade_width: float = 0.0
    """``> 0``: the intensity is multiplied by ``clip((ln(P / P50) - intensity_fade_margin) / intensity_fade_width,
    0, 1)``, so weak returns (far, dark or grazing) read dim and then 0, as in real KITTI scans, where most points
    beyond 50 m and most of the ground beyond 30 m read 0 (``benchmarks/sim_vs_real.py``); 0 turns the fade off."""
    foliage_depth_m: float = 0.0
    """``> 0``: a return from foliage comes from this far (mean of an exponential draw, metres) behind the foliage
    mesh's surface, as the beam passes leaves before enough light comes back: real bushes and crowns give a volume of
    points, not a shell (``clutter_surface_cm_r8-25`` of ``benchmarks/sim_vs_real.py``); 0 turns it off."""
    ego_occluder: tuple[tuple[float, float, float, float, float, float], ...] = ()
    """Boxes ``(x_min, x_max, y_min, y_max, z_min, z_max)`` (LiDAR frame) of the vehicle's own body that block the
    sensor's rays (KITTI: windscreen and hood hide the lowest beams ahead); rays that cross one return nothing."""

    def __post_init__(self) -> None:
        if len(self.elevation_deg) < 1:
            raise ValueError("a sensor needs at least one beam")
        if any(a <= b for a, b in zip(self.elevation_deg, self.elevation_deg[1:], strict=False)):
            raise ValueError("elevation_deg must be strictly decreasing (ring 0 is the top beam)")
        if not 0.01 <= self.azimuth_step_deg <= 10.0:
            raise ValueError(f"azimuth_step_deg must be in [0.01, 10], got {self.azimuth_step_deg}")
        if not 0 <= self.min_range_m < self.max_range_m:
            raise ValueError("need 0 <= min_range_m < max_range_m")
        if not 0.0 <= self.dropout_prob < 1.0:
            raise ValueError("dropout_prob must be in [0, 1)")
        if self.mount_height_m <= 0:
            raise ValueError("mount_height_m must be positive")
        if self.foliage_depth_m < 0:
            raise ValueError("foliage_depth_m must be >= 0 (0: returns from the foliage surface)")
        if self.intensity_fade_width < 0:
            raise ValueError("intensity_fade_width must be >= 0 (0: no fade)")
        for b in self.ego_occluder:
            if len(b) != 6 or not (b[0] < b[1] and b[2] < b[3] and b[4] < b[5]):
                raise ValueError(f"ego_occluder boxes are (x_min, x_max, y_min, y_max, z_min, z_max), min < max: {b}")

    @property
    def num_rings(self) -> int:
        """Number of beams (rings)."""
        return len(self.elevation_deg)

    @property
    def num_columns(self) -> int:
        """Number of firings per ring and revolution."""
        return round(360.0 / self.azimuth_step_deg)

    @property
    def num_rays(self) -> int:
        """Rays per full revolution (``num_rings * num_columns``)."""
        return self.num_rings * self.num_columns

    def to_dict(self) -> dict[str, object]:
        """Plain-JSON form (elevations as a list)."""
        out: dict[str, object] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = list(v) if isinstance(v, tuple) else v
        return out

    def with_(self, **changes: object) -> SensorConfig:
        """A copy with some fields changed (the config itself is never mutated)."""
        return replace(self, **changes)  # type: ignore[arg-type]


def _hdl64e_elevations() -> tuple[float, ...]:
    upper = [2.0 - i / 3.0 for i in range(32)]  # +2.00 .. -8.33, 1/3 deg
    lower = [-8.83 - 0.5 * i for i in range(32)]  # -8.83 .. -24.33, 1/2 deg
    return tuple(round(v, 4) for v in upper + lower)


def hdl64e() -> SensorConfig:
    """KITTI's Velodyne HDL-64E (module docstring)."""
    return SensorConfig(name="hdl64e", elevation_deg=_hdl64e_elevations())


INTENSITY_FADE = (1.75, 1.0)
"""``(intensity_fade_margin, intensity_fade_width)`` of :func:`hdl64e_kitti`, fitted to the real scans' intensity and
share of zeros by range, on the ground and off it (``benchmarks/sim_vs_real.py``)."""
FOLIAGE_DEPTH_M = 0.25
"""``foliage_depth_m`` of :func:`hdl64e_kitti`: simulated foliage at 8-25 m in view then lies a median 5.3 cm off the
plane of its 8 neighbours (returns from the mesh's surface: 1.9 cm), in the range of the real scans' vegetation near
the road (unlabelled points 0.3 m or more above the ground: medians 2.2-4.8 cm by height band in the two scans with
vegetation, 45-70 % of them more than 2.5 cm off; hard surfaces 0.8-1.3 cm in sim, 0.8-1.1 cm in real)."""
HOOD_BOXES = ((0.3, 2.61, -0.72, 0.72, -1.73, -1.0),)
"""The KITTI car's windscreen and hood as seen from its LiDAR: ``ego_occluder`` of :func:`hdl64e_kitti` (fitted)."""


def hdl64e_kitti() -> SensorConfig:
    """The HDL-64E as KITTI's scans show it (measured on the real scans with ``benchmarks/sim_vs_real.py``).

    Against :func:`hdl64e`: 0.18 deg azimuth steps (the real median is 0.179-0.180); returns to 80 m (the real scans
    end at 78.5-80.0 m); 1 % isolated dropout (real single-firing gaps: 0.2-1.4 % of the firings within 25 m in
    front; 4 % with 3 % dropout, 2.4 % with 1 %, as glass, foliage and weak returns add theirs); the intensity fade
    (``intensity_fade_margin`` / ``intensity_fade_width``) fitted to the real mean intensity and share of zeros by
    range (real: 54 % zeros off the ground at 40-50 m, 79 % at 50-70 m; the nominal sensor: 7 %); and the hood
    ahead (``ego_occluder``, fitted), which the seven lowest lasers do not see past: nothing within +-10 deg
    (laser 57) to +-20 deg (laser 63) of straight ahead; and returns from inside foliage (``foliage_depth_m``,
    :data:`FOLIAGE_DEPTH_M`).

    The nominal elevations stay: beyond 30 m the real lasers lie 0.1-0.3 deg above them; nearer, their apparent
    elevation (seen from the LiDAR origin) rises by up to 1.2 deg at 10 m, as the lasers sit some 0.27 m above the
    origin of KITTI's LiDAR frame, which rays cast from one origin do not model.
    """
    return replace(
        hdl64e(),
        name="hdl64e_kitti",
        azimuth_step_deg=0.18,
        max_range_m=80.0,
        dropout_prob=0.01,
        intensity_fade_margin=INTENSITY_FADE[0],
        intensity_fade_width=INTENSITY_FADE[1],
        ego_occluder=HOOD_BOXES,
        foliage_depth_m=FOLIAGE_DEPTH_M,
    )


def hdl32e() -> SensorConfig:
    """A Velodyne HDL-32E (nuScenes' LiDAR): 32 beams +10.67..-30.67 deg, 0.16 deg azimuth, 1.84 m high, 100 m range."""
    elev = tuple(round(10.67 - i * 4.0 / 3.0, 4) for i in range(32))
    return SensorConfig(
        name="hdl32e",
        elevation_deg=elev,
        azimuth_step_deg=0.16,
        mount_height_m=1.84,
        max_range_m=100.0,
        detection_range_m=110.0,
    )


def waymo_top() -> SensorConfig:
    """A Waymo-like top LiDAR: 64 beams +2.4..-17.6 deg (finer near the horizon), 2650 columns, 2.1 m, 75 m range."""
    u = np.linspace(0.0, 1.0, 64)
    elev = 2.4 - 20.0 * (0.6 * u + 0.4 * u**2)
    return SensorConfig(
        name="waymo_top",
        elevation_deg=tuple(round(float(v), 4) for v in elev),
        azimuth_step_deg=360.0 / 2650,
        mount_height_m=2.1,
        max_range_m=75.0,
        detection_range_m=140.0,
    )


SENSOR_PRESETS = {"hdl64e": hdl64e, "hdl64e_kitti": hdl64e_kitti, "hdl32e": hdl32e, "waymo_top": waymo_top}
"""Sensor presets by name."""


def sensor_preset(name: str) -> SensorConfig:
    """A sensor preset by name (``hdl64e``, ``hdl32e``, ``waymo_top``).

    Raises:
        ValueError: unknown name (the message lists the known ones).
    """
    if name not in SENSOR_PRESETS:
        raise ValueError(f"unknown sensor preset {name!r}; known: {', '.join(SENSOR_PRESETS)}")
    return SENSOR_PRESETS[name]()


@functools.lru_cache(maxsize=8)
def _directions_cached(elevation_deg: tuple[float, ...], num_columns: int) -> np.ndarray:
    elev = np.radians(np.asarray(elevation_deg, dtype=np.float64))
    az = -math.pi + np.arange(num_columns, dtype=np.float64) * (2 * math.pi / num_columns)
    ce, se = np.cos(elev)[:, None], np.sin(elev)[:, None]
    d = np.empty((len(elev), num_columns, 3), dtype=np.float64)
    d[..., 0] = ce * np.cos(az)[None]
    d[..., 1] = ce * np.sin(az)[None]
    d[..., 2] = np.broadcast_to(se, (len(elev), num_columns))
    d = d.reshape(-1, 3).astype(np.float32)
    d.setflags(write=False)
    return d


def ray_directions(sensor: SensorConfig) -> np.ndarray:
    """Unit ray directions of one revolution, (num_rings * num_columns, 3) float32, ring-major (KITTI scan order).

    Ray ``i`` belongs to ring ``i // num_columns`` and column ``i % num_columns``; column ``j`` points at azimuth
    ``-180 deg + j * 360 deg / num_columns``. The array is cached and read-only.
    """
    return _directions_cached(tuple(sensor.elevation_deg), sensor.num_columns)


def ring_and_column(ray_index: np.ndarray, sensor: SensorConfig) -> tuple[np.ndarray, np.ndarray]:
    """Ring and azimuth column of ray indices into :func:`ray_directions`."""
    ray_index = np.asarray(ray_index)
    return ray_index // sensor.num_columns, ray_index % sensor.num_columns


def blocked_rays(sensor: SensorConfig) -> np.ndarray | None:
    """(num_rays,) bool: rays of :func:`ray_directions` that cross a box of ``sensor.ego_occluder`` (None if none)."""
    if not sensor.ego_occluder:
        return None
    return _blocked_cached(tuple(sensor.elevation_deg), sensor.num_columns, tuple(map(tuple, sensor.ego_occluder)))


@functools.lru_cache(maxsize=8)
def _blocked_cached(
    elevation_deg: tuple[float, ...], num_columns: int, boxes: tuple[tuple[float, ...], ...]
) -> np.ndarray:
    d = _directions_cached(elevation_deg, num_columns).astype(np.float64)
    out = np.zeros(d.shape[0], bool)
    for box in boxes:  # slab test from the origin (0/0, on an axis inside a slab, is ignored by nanmax/nanmin)
        lo, hi = np.array(box[0::2]), np.array(box[1::2])
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = lo[None] / d, hi[None] / d
        t_near = np.nanmax(np.minimum(t1, t2), axis=1)
        t_far = np.nanmin(np.maximum(t1, t2), axis=1)
        out |= (t_far >= np.maximum(t_near, 0.0)) & np.isfinite(t_far)
    out.setflags(write=False)
    return out


@functools.lru_cache(maxsize=8)
def _ring_gains(num_rings: int, std: float) -> np.ndarray:
    """Fixed per-laser intensity gains (log-normal, from a constant seed: a property of the sensor, not the frame)."""
    g = np.exp(np.random.default_rng(64_2007).standard_normal(num_rings) * std).astype(np.float32)
    g.setflags(write=False)
    return g


def simulate_returns(
    t_hit: np.ndarray,
    cos_incidence: np.ndarray,
    reflectance: np.ndarray,
    sensor: SensorConfig,
    rng: np.random.Generator,
    ring: np.ndarray | None = None,
    extra_dropout: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Apply the return model (module docstring) to ray hits.

    Args:
        t_hit: (H,) exact hit distances (metres) along unit rays.
        cos_incidence: (H,) |cos| of the angle between ray and surface normal.
        reflectance: (H,) surface reflectance in [0, 1].
        sensor: the sensor model.
        rng: random generator; one (2, H) uniform and one (2, H) normal draw are taken.
        ring: (H,) ring of each hit, for the per-laser intensity gain (none applied when omitted).
        extra_dropout: (H,) additional loss probability per hit (specular glass, for instance).

    Returns:
        ``(keep (H,) bool, measured_range (H,) float64, intensity (H,) float32 in [0, 1])``.
    """
    h = t_hit.shape[0]
    u = rng.random((2, h), dtype=np.float32)
    u_detect = u[0]
    noise = rng.standard_normal((2, h), dtype=np.float32)
    rho = np.asarray(reflectance, dtype=np.float32)
    cos_i = np.clip(np.asarray(cos_incidence, dtype=np.float32), 1e-4, 1.0)
    g = np.sqrt(cos_i) if sensor.incidence_exponent == 0.5 else np.power(cos_i, np.float32(sensor.incidence_exponent))
    r = np.maximum(np.asarray(t_hit, dtype=np.float32), 1e-3)
    p50 = sensor.reference_reflectance / sensor.detection_range_m**2
    # sigmoid(ln(P / P50) / softness) == 1 / (1 + (P50 / P) ** (1 / softness))
    ratio = (r * r * np.float32(p50)) / np.maximum(rho * g, np.float32(1e-12))
    expo = 1.0 / sensor.detection_softness
    powered = ratio * ratio if expo == 2.0 else np.power(ratio, np.float32(expo))
    p_detect = np.float32(1.0 - sensor.dropout_prob) / (1.0 + powered)
    if extra_dropout is not None:
        p_detect = p_detect * (1.0 - np.asarray(extra_dropout, dtype=np.float32))
    measured = np.asarray(t_hit, dtype=np.float64) + noise[0] * sensor.range_noise_std_m
    keep = (u_detect < p_detect) & (measured >= sensor.min_range_m) & (measured <= sensor.max_range_m)
    floor = np.float32(sensor.intensity_floor)
    inten = rho * (floor + (1 - floor) * g) * np.exp(noise[1] * np.float32(sensor.intensity_noise_std))
    if ring is not None and sensor.ring_gain_std > 0:
        inten = inten * _ring_gains(sensor.num_rings, sensor.ring_gain_std)[ring]
    if sensor.intensity_fade_width > 0:
        margin = -np.log(np.maximum(ratio, np.float32(1e-30)))
        fade = (margin - np.float32(sensor.intensity_fade_margin)) / np.float32(sensor.intensity_fade_width)
        inten = inten * np.clip(fade, 0.0, 1.0)
    inten = np.round(np.clip(inten, 0.0, 1.0) * 100) / 100
    inten[u[1] < sensor.zero_intensity_prob] = 0.0
    return keep, measured, inten.astype(np.float32)
