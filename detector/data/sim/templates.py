"""Object templates for the simulator: a triangle mesh per class (and variant) that looks like its class.

Object templates (built once, cached) are normalised to the unit box ``[-0.5, 0.5]^3`` of their own frame (x along
the heading, y to the left, z up, centre at the box centre), so that the tight axis-aligned bounds of every template
are exactly the unit box. :func:`instance` scales a template by the object's ``(dx, dy, dz)`` (less a small slack on
the sides and the top), rotates it by the heading and moves it to the box centre, so the mesh of a placed object fills
its labelled 3D box as tightly as a careful KITTI annotation does.

* **Car** (4 shapes: sedan, hatchback, wagon, SUV): a lower body extruded from a side profile (bumpers, hood, trunk), a
  tapered cabin with glass sides, windscreens and a painted roof, four wheels and retro-reflective plates and lights.
* **Van**: a tall body with a sloping bonnet and windscreen, wheels, plates.
* **Truck** (box truck, tanker): cab with windscreen, chassis, cargo box or tank, three axles.
* **Pedestrian** (8 walking phases, 2 standing poses): legs (thigh, shin, foot), hips, tapered torso, swinging arms,
  neck and head.
* **Cyclist** (4 pedal phases): a bicycle (tyres, frame tubes, fork, handlebar, saddle) and a rider leaning forward with
  legs on the pedals and hands on the bars.

Reflectance comes from the per-triangle material (:data:`~detector.data.sim.materials.MATERIAL_REFLECTANCE`); paint,
clothing and cargo materials are tinted per instance. Templates are built with
:class:`~detector.data.sim.meshes.MeshBuilder`.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from detector.data.sim.materials import Material
from detector.data.sim.meshes import MeshBuilder, TriMesh

__all__ = ["OBJECT_TEMPLATES", "instance", "object_template", "parked_bicycle", "template_count"]


def _normalised(mesh: TriMesh) -> TriMesh:
    """Map the mesh's axis-aligned bounds onto the unit box [-0.5, 0.5]^3."""
    lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
    v = (mesh.vertices - (lo + hi) / 2) / (hi - lo)
    v.setflags(write=False)
    return TriMesh(v, mesh.triangles, mesh.materials)


# ----------------------------------------------------------------------------------------------------------------------
# Vehicles
# ----------------------------------------------------------------------------------------------------------------------

P, G, T, R = Material.PAINT, Material.CAR_GLASS, Material.TIRE, Material.RETRO


def _wheels(mb: MeshBuilder, xs: list[float], half_track: float, radius: float, width: float) -> None:
    for x in xs:
        for s in (-1, 1):
            y = s * half_track
            mb.cylinder((x, y - width / 2, radius), (x, y + width / 2, radius), radius, segments=8, mat=T)


def _car(shape: str) -> TriMesh:
    # Nominal metric car (l 4.2, w 1.75, h 1.5); normalised afterwards. Parameters per shape.
    p = {
        "sedan": dict(h=1.45, belt=0.78, hood=1.05, trunk=0.85, ws=0.75, rw=0.55, clear=0.16, wr=0.31, roofw=0.24),
        "hatchback": dict(h=1.48, belt=0.8, hood=0.95, trunk=0.12, ws=0.7, rw=0.3, clear=0.16, wr=0.30, roofw=0.24),
        "wagon": dict(h=1.5, belt=0.8, hood=1.0, trunk=0.1, ws=0.72, rw=0.12, clear=0.17, wr=0.31, roofw=0.22),
        "suv": dict(h=1.7, belt=0.95, hood=0.95, trunk=0.1, ws=0.6, rw=0.15, clear=0.24, wr=0.36, roofw=0.2),
    }[shape]
    L, W = 4.2, 1.75
    h, belt = p["h"], p["belt"]
    mb = MeshBuilder()
    body = np.array(
        [
            [-L / 2 + 0.12, p["clear"]],
            [L / 2 - 0.14, p["clear"]],
            [L / 2, 0.36],
            [L / 2 - 0.03, 0.62],
            [L / 2 - p["hood"], belt],
            [-L / 2 + max(p["trunk"], 0.02), belt],
            [-L / 2, belt - 0.08],
            [-L / 2, 0.36],
        ]
    )
    mb.prism_y(body, -W / 2, W / 2, P, P)
    # Cabin: glass sides and windscreens, painted roof and floor.
    cab_bot = (-L / 2 + p["trunk"] + 0.02, L / 2 - p["hood"] + 0.02, -W / 2 + 0.06, W / 2 - 0.06)
    cab_top = (
        -L / 2 + p["trunk"] + p["rw"],
        L / 2 - p["hood"] - p["ws"],
        -W / 2 + p["roofw"],
        W / 2 - p["roofw"],
    )
    mb.tapered_box(cab_bot, cab_top, belt - 0.02, h, (P, P, G, G, G, G))
    wb = 0.6 * L
    _wheels(mb, [wb / 2 + 0.05, -wb / 2 + 0.05], W / 2 - 0.115, p["wr"], 0.22)
    # Plates and lights, 5 mm proud of the body so that they never share a plane with it.
    mb.box((L / 2, -0.26, 0.3), (L / 2 + 0.005, 0.26, 0.42), R)
    mb.box((-L / 2 - 0.005, -0.26, 0.44), (-L / 2, 0.26, 0.56), R)
    for s in (-1, 1):
        mb.box((-L / 2 - 0.005, s * 0.62 - 0.12, belt - 0.2), (-L / 2, s * 0.62 + 0.12, belt - 0.1), R)
        mb.box((L / 2 - 0.025, s * 0.6 - 0.13, 0.5), (L / 2 - 0.02, s * 0.6 + 0.13, 0.58), R)
    return mb.build()


def _van() -> TriMesh:
    L, W, H = 5.0, 1.95, 2.2
    mb = MeshBuilder()
    prof = np.array(
        [
            [-L / 2, 0.22],
            [L / 2 - 0.12, 0.22],
            [L / 2, 0.45],
            [L / 2 - 0.05, 0.95],
            [L / 2 - 0.85, 1.15],
            [L / 2 - 1.55, H],
            [-L / 2 + 0.02, H],
            [-L / 2, H - 0.05],
        ]
    )
    mb.prism_y(prof, -W / 2, W / 2, [P, P, P, P, G, P, P, P], P)
    # Side windows of the cab as thin glass panes just outside the body.
    for s in (-1, 1):
        y = s * (W / 2 + 0.004)
        mb.box((L / 2 - 1.55, min(y, y - s * 0.004), 1.2), (L / 2 - 0.95, max(y, y - s * 0.004), 1.85), G)
    _wheels(mb, [L / 2 - 0.95, -L / 2 + 1.0], W / 2 - 0.13, 0.34, 0.24)
    mb.box((L / 2, -0.26, 0.32), (L / 2 + 0.005, 0.26, 0.44), R)
    mb.box((-L / 2 - 0.005, -0.26, 0.45), (-L / 2, 0.26, 0.57), R)
    for s in (-1, 1):
        mb.box((-L / 2 - 0.005, s * 0.78 - 0.1, 0.8), (-L / 2, s * 0.78 + 0.1, 1.1), R)
    return mb.build()


def _truck(shape: str) -> TriMesh:
    L, W, H = 10.0, 2.55, 3.3
    mb = MeshBuilder()
    cab_len = 2.2
    # Cab with a glass windscreen on its upper front.
    mb.box((L / 2 - cab_len, -W / 2 + 0.05, 0.55), (L / 2, W / 2 - 0.05, 1.75), (P, P, P, P, P, P))
    mb.tapered_box(
        (L / 2 - cab_len, L / 2, -W / 2 + 0.05, W / 2 - 0.05),
        (L / 2 - cab_len, L / 2 - 0.25, -W / 2 + 0.1, W / 2 - 0.1),
        1.75,
        2.9,
        (P, P, G, P, G, G),
    )
    mb.box((-L / 2 + 0.3, -W / 2 + 0.35, 0.55), (L / 2 - 0.3, W / 2 - 0.35, 0.95), Material.METAL)
    if shape == "box":
        mb.box((-L / 2, -W / 2, 0.95), (L / 2 - cab_len - 0.25, W / 2, H), Material.CARGO)
    else:  # tanker
        mb.cylinder((-L / 2, 0, 2.05), (L / 2 - cab_len - 0.3, 0, 2.05), W / 2 - 0.02, segments=14, mat=Material.CARGO)
        mb.box((-L / 2 + 0.4, -0.3, 2.05 + W / 2 - 0.04), (-L / 2 + 1.4, 0.3, H), Material.METAL)
    _wheels(mb, [L / 2 - 1.3, -L / 2 + 1.4, -L / 2 + 2.55], W / 2 - 0.18, 0.5, 0.34)
    mb.box((L / 2, -0.3, 0.45), (L / 2 + 0.005, 0.3, 0.58), R)
    for s in (-1, 1):
        mb.box((-L / 2 - 0.005, s * (W / 2 - 0.25) - 0.12, 0.7), (-L / 2, s * (W / 2 - 0.25) + 0.12, 0.85), R)
    return mb.build()


# ----------------------------------------------------------------------------------------------------------------------
# People
# ----------------------------------------------------------------------------------------------------------------------

C, S = Material.CLOTH, Material.SKIN


def _limb(mb: MeshBuilder, a: np.ndarray, b: np.ndarray, r0: float, r1: float, mat: int) -> None:
    mb.cylinder(tuple(a), tuple(b), r0, r1, segments=6, mat=mat, caps=False)


def _swing(length: float, ang: float) -> np.ndarray:
    """Offset of a hanging limb of ``length`` swung forward by ``ang`` (0 = straight down)."""
    return np.array([length * math.sin(ang), 0.0, -length * math.cos(ang)])


def _person(mb: MeshBuilder, pose: str, phase: float) -> None:
    """A standing/walking person, feet on z = 0, facing +x (height about 1.75 m)."""
    hip_z, hip_w = 0.93, 0.1
    thigh, shin = 0.45, 0.43
    if pose == "walk":
        amp = 0.42
        leg = [amp * math.sin(phase), -amp * math.sin(phase)]
        knee = [0.35 * max(0.0, math.sin(phase + 1.4)), 0.35 * max(0.0, math.sin(phase + 1.4 + math.pi))]
        arm = [-0.5 * math.sin(phase), 0.5 * math.sin(phase)]
        lean = 0.06
    elif pose == "stand_arms_down":
        leg, knee, arm, lean = [0.04, -0.04], [0.0, 0.0], [0.05, -0.05], 0.0
    else:  # "stand_phone": one forearm raised to the face
        leg, knee, arm, lean = [0.0, 0.08], [0.05, 0.0], [0.1, 0.05], 0.02
    for side, s in enumerate((1, -1)):
        hip = np.array([0.0, s * hip_w, hip_z])
        kn = hip + _swing(thigh, leg[side])
        ank = kn + _swing(shin, leg[side] - knee[side])
        ank[2] = max(ank[2], 0.07)
        _limb(mb, hip, kn, 0.075, 0.06, C)
        _limb(mb, kn, ank, 0.055, 0.045, C)
        mb.box((ank[0] - 0.07, s * hip_w - 0.045, 0.0), (ank[0] + 0.18, s * hip_w + 0.045, 0.08), C)
    # Hips and torso (tapered, leaning forward slightly).
    mb.tapered_box((-0.11, 0.1, -0.17, 0.17), (-0.11, 0.1, -0.17, 0.17), hip_z - 0.08, hip_z + 0.08, C)
    sh_z = 1.44
    mb.tapered_box((-0.11, 0.1, -0.17, 0.17), (-0.12 + lean, 0.1 + lean, -0.21, 0.21), hip_z + 0.08, sh_z, C)
    shoulder_x = lean
    for side, s in enumerate((1, -1)):
        sh = np.array([shoulder_x, s * 0.24, sh_z - 0.04])
        el = sh + _swing(0.3, arm[side])
        if pose == "stand_phone" and side == 0:
            wr = el + np.array([0.12, -0.06, 0.22])
        else:
            wr = el + _swing(0.27, arm[side] + 0.25)
        _limb(mb, sh, el, 0.05, 0.045, C)
        _limb(mb, el, wr, 0.04, 0.035, S)
    mb.cylinder((lean, 0, sh_z), (lean, 0, sh_z + 0.08), 0.055, segments=6, mat=S)
    mb.ellipsoid((lean + 0.01, 0.0, 1.63), (0.1, 0.085, 0.115), mat=S)


def _pedestrian(pose: str, phase: float) -> TriMesh:
    mb = MeshBuilder()
    _person(mb, pose, phase)
    return mb.build()


def _bicycle(mb: MeshBuilder) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A bicycle along +x, wheels on z = 0 (tyres, frame tubes, fork, handlebar, saddle): (crank, seat, head tube)."""
    B = Material.BIKE
    wr, wb = 0.34, 1.05
    rear, front = np.array([-wb / 2, 0, wr]), np.array([wb / 2, 0, wr])
    for c in (rear, front):
        mb.tyre(tuple(c), wr, 0.035, 0.035, segments=12, mat=T)
        mb.cylinder((c[0], -0.03, c[2]), (c[0], 0.03, c[2]), 0.03, segments=6, mat=B)
    crank = np.array([-0.05, 0, 0.3])
    seat = np.array([-0.22, 0, 0.92])
    head = np.array([0.38, 0, 0.86])
    for a, b in (
        (rear, crank),
        (crank, seat),
        (seat, rear),
        (crank, head),
        (seat, head + np.array([0, 0, 0.02])),
        (head, front),
    ):
        mb.cylinder(tuple(a), tuple(b), 0.018, segments=5, mat=B)
    mb.cylinder((head[0], -0.27, head[2] + 0.1), (head[0], 0.27, head[2] + 0.1), 0.015, segments=5, mat=B)
    mb.cylinder(tuple(head), (head[0], 0, head[2] + 0.1), 0.015, segments=5, mat=B)
    mb.box((seat[0] - 0.12, -0.07, seat[2]), (seat[0] + 0.1, 0.07, seat[2] + 0.04), B)
    return crank, seat, head


@functools.lru_cache(maxsize=1)
def parked_bicycle() -> TriMesh:
    """A bicycle without its rider, in metres (1.75 m long along +x, 1.0 m tall, wheels on z = 0): static clutter.

    KITTI labels a cyclist only with the rider on; parked bicycles are background.
    """
    mb = MeshBuilder()
    _bicycle(mb)
    return mb.build()


def _cyclist(phase: float) -> TriMesh:
    mb = MeshBuilder()
    crank, seat, head = _bicycle(mb)
    # Rider: hips on the saddle, torso leaning to the bars, feet on the pedals.
    hip = seat + np.array([0.0, 0, 0.1])
    shoulder = np.array([0.22, 0, 1.45])
    mb.tapered_box(
        (hip[0] - 0.1, hip[0] + 0.1, -0.16, 0.16),
        (hip[0] - 0.08, hip[0] + 0.08, -0.17, 0.17),
        hip[2] - 0.05,
        hip[2] + 0.08,
        C,
    )
    for side, s in enumerate((1, -1)):
        ang = phase + side * math.pi
        pedal = crank + np.array([0.17 * math.cos(ang), s * 0.14, 0.17 * math.sin(ang)])
        h = hip + np.array([0, s * 0.1, 0])
        d = pedal - h
        dist = float(np.linalg.norm(d))
        # Knee from the two-link leg (thigh 0.45, shin 0.45), bending forward.
        lt = 0.45
        half = min(dist / 2, lt - 1e-3)
        up = math.sqrt(max(lt * lt - half * half, 0.0))
        mid = h + d / 2
        perp = np.array([-d[2], 0, d[0]]) / max(dist, 1e-6)
        if perp[0] < 0:
            perp = -perp
        kn = mid + perp * up
        _limb(mb, h, kn, 0.07, 0.055, C)
        _limb(mb, kn, pedal, 0.05, 0.04, C)
        mb.box(
            (pedal[0] - 0.08, s * 0.14 - 0.04, pedal[2] - 0.03), (pedal[0] + 0.12, s * 0.14 + 0.04, pedal[2] + 0.03), C
        )
    # Torso as a slanted hexahedron from hips to shoulders.
    c8 = []
    for base, hw, hd in ((hip + np.array([0, 0, 0.05]), 0.16, 0.1), (shoulder, 0.2, 0.1)):
        for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1)):
            c8.append(base + np.array([sx * hd, sy * hw, 0]))
    mb.hexahedron(np.array(c8), C)
    hand = np.array([head[0], 0, head[2] + 0.1])
    for s in (1, -1):
        sh = shoulder + np.array([0, s * 0.22, -0.03])
        hd = hand + np.array([0, s * 0.24, 0])
        el = (sh + hd) / 2 + np.array([0.0, 0, 0.06])
        _limb(mb, sh, el, 0.045, 0.04, C)
        _limb(mb, el, hd, 0.04, 0.035, S)
    mb.ellipsoid((shoulder[0] + 0.1, 0, shoulder[2] + 0.2), (0.11, 0.09, 0.12), mat=Material.CLOTH)  # helmeted head
    return mb.build()


OBJECT_TEMPLATES: dict[str, tuple[str, ...]] = {
    "Car": ("sedan", "hatchback", "wagon", "suv"),
    "Van": ("van",),
    "Truck": ("box", "tanker"),
    "Pedestrian": (*(f"walk{i}" for i in range(8)), "stand_arms_down", "stand_phone"),
    "Cyclist": tuple(f"pedal{i}" for i in range(4)),
}
"""Template variants per object class."""


def template_count(cls: str) -> int:
    """Number of template variants of a class."""
    return len(OBJECT_TEMPLATES[cls])


@functools.lru_cache(maxsize=64)
def object_template(cls: str, variant: int) -> TriMesh:
    """The unit-box template ``variant`` of class ``cls`` (see :data:`OBJECT_TEMPLATES`); cached.

    Raises:
        KeyError: unknown class; IndexError: variant out of range.
    """
    name = OBJECT_TEMPLATES[cls][variant]
    if cls == "Car":
        mesh = _car(name)
    elif cls == "Van":
        mesh = _van()
    elif cls == "Truck":
        mesh = _truck(name)
    elif cls == "Pedestrian":
        if name.startswith("walk"):
            mesh = _pedestrian("walk", int(name[4:]) * math.pi / 4)
        else:
            mesh = _pedestrian(name, 0.0)
    elif cls == "Cyclist":
        mesh = _cyclist(int(name[5:]) * math.pi / 2 + 0.3)
    else:  # pragma: no cover - OBJECT_TEMPLATES lookup above raises first
        raise KeyError(cls)
    return _normalised(mesh)


def instance(template: TriMesh, box: np.ndarray, slack_m: float = 0.0) -> np.ndarray:
    """Vertices of a unit-box template placed in the 7-DoF ``box`` (x, y, z, dx, dy, dz, heading), (V, 3) float64.

    ``slack_m`` insets the mesh from the four sides and the top of the box (the bottom stays on the box's bottom face,
    i.e. on the ground), like the small margin an annotator leaves around an object.
    """
    b = np.asarray(box, dtype=np.float64)
    size = np.maximum(b[3:6] - np.array([2 * slack_m, 2 * slack_m, slack_m]), 1e-3)
    v = template.vertices * size
    c, s = math.cos(b[6]), math.sin(b[6])
    out = np.empty_like(v)
    out[:, 0] = c * v[:, 0] - s * v[:, 1] + b[0]
    out[:, 1] = s * v[:, 0] + c * v[:, 1] + b[1]
    out[:, 2] = v[:, 2] + (b[2] - (b[5] - size[2]) / 2)
    return out
