"""What the simulated tank contains, and the scenarios that vary it.

Everything is in the ``map`` frame (z up, z = 0 at the water surface), metres and radians. The
tank is a vertical cylinder centred on the map origin. Debris lies on the floor. A
:class:`Scenario` fixes the camera rig, the disturbances (ripple, glare, a red tape, LED
occlusions) and the device faults; a :class:`Scene` is one concrete, seeded draw of it and is
what ``truth/scene.json`` holds.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np

# --------------------------------------------------------------------------- primitives


@dataclass(frozen=True)
class Tank:
    """A vertical cylinder: wall at ``radius``, floor at ``z = -depth``, rim top at ``rim_m``."""

    radius_m: float = 2.5
    depth_m: float = 5.0
    rim_m: float = 0.4


@dataclass(frozen=True)
class Box:
    """A box standing on the floor: centre of its footprint ``(x, y)``, size, yaw about z."""

    kind: Literal["box"]
    name: str
    center_xy: tuple[float, float]
    size_lwh: tuple[float, float, float]  # length (along yaw), width, height, m
    yaw_rad: float


@dataclass(frozen=True)
class Pipe:
    """A pipe lying on the floor between two floor points, radius ``radius_m``."""

    kind: Literal["pipe"]
    name: str
    start_xy: tuple[float, float]
    end_xy: tuple[float, float]
    radius_m: float


@dataclass(frozen=True)
class Dome:
    """A dome-shaped pile: a spherical cap on the floor, base radius and height, m."""

    kind: Literal["dome"]
    name: str
    center_xy: tuple[float, float]
    base_radius_m: float
    height_m: float

    @property
    def sphere_radius_m(self) -> float:
        """Radius of the sphere the cap is cut from."""
        a, h = self.base_radius_m, self.height_m
        return (a * a + h * h) / (2.0 * h)


Debris = Box | Pipe | Dome


@dataclass(frozen=True)
class Marker:
    """A blue disc marker: name (P1..P4 at the surface, P1'..P4' below), centre, diameter."""

    name: str
    world: tuple[float, float, float]
    diameter_m: float = 0.3


def default_markers(side_m: float = 2.0, depth_m: float = 1.0) -> list[Marker]:
    """The eight markers of INTERFACES.md §3: a square of side ``side_m`` centred on the tank
    axis at the surface (P1..P4, counter-clockwise from (−, −)) and the same square ``depth_m``
    below (P1'..P4')."""
    h = side_m / 2.0
    corners = [(-h, -h), (h, -h), (h, h), (-h, h)]
    top = [Marker(f"P{i + 1}", (x, y, 0.0)) for i, (x, y) in enumerate(corners)]
    bottom = [Marker(f"P{i + 1}'", (x, y, -depth_m)) for i, (x, y) in enumerate(corners)]
    return top + bottom


# --------------------------------------------------------------------------- scenarios


@dataclass(frozen=True)
class CameraRig:
    """Where the camera hangs: centre in ``map`` (m) and tilt off the nadir (deg)."""

    position: tuple[float, float, float] = (0.0, 0.0, 3.0)
    tilt_deg: float = 0.0
    tilt_azimuth_deg: float = 0.0
    yaw_deg: float = 0.0


@dataclass(frozen=True)
class Scenario:
    """The knobs a scenario turns. All amplitudes in SI units unless the name says otherwise."""

    name: str
    description: str
    camera: CameraRig = field(default_factory=CameraRig)
    ripple_slope_deg: float = 0.0  # RMS surface slope of the ripple
    glare_spots: int = 0  # moving specular reflections of ceiling lights
    tape: bool = False  # a red-and-white measuring tape across the tank at the surface
    occlusions: bool = False  # LEDs hidden for 1–2 s spells
    noise_dn: float = 2.0  # sensor noise σ, digital numbers (0–255)
    ambient: float = 1.0  # brightness of the tank lighting, relative
    serial_faults: bool = True  # bad checksums, truncated lines, garbage, a silence
    sonar_faults: bool = True  # the odd ghost echo and garbage on the socket


SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in [
        Scenario(
            "clean",
            "Still water, no glare, camera 3 m above the tank axis looking straight down.",
            serial_faults=False,
            sonar_faults=False,
        ),
        Scenario(
            "naraha",
            "As at Naraha: camera 3 m up, ripple on the surface, moving glare from the hall's "
            "lights, a red-and-white measuring tape across the tank, noisier sensor.",
            camera=CameraRig((0.05, -0.03, 3.0), tilt_deg=2.0, tilt_azimuth_deg=30.0),
            ripple_slope_deg=0.5,
            glare_spots=12,
            tape=True,
            noise_dn=4.0,
            ambient=0.8,
        ),
        Scenario(
            "tilted",
            "Camera hung off to one side, 3.2 m up and tilted 22° towards the tank axis.",
            camera=CameraRig((-1.2, 0.0, 3.2), tilt_deg=22.0, tilt_azimuth_deg=0.0),
            noise_dn=3.0,
        ),
        Scenario(
            "occluded",
            "Clean water, but the LEDs are hidden (one or both) for 1–2 s spells.",
            occlusions=True,
        ),
    ]
}


# --------------------------------------------------------------------------- scene draw


@dataclass(frozen=True)
class Scene:
    """One concrete tank for one seed: what ``truth/scene.json`` records."""

    scenario: str
    seed: int
    tank: Tank
    markers: list[Marker]
    debris: list[Debris]
    camera: CameraRig
    water_n: float = 1.333
    tape: tuple[tuple[float, float], tuple[float, float]] | None = None  # end points at z = 0
    tape_width_m: float = 0.025

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict (tuples become lists)."""
        return asdict(self)


def make_scene(scenario: Scenario, seed: int) -> Scene:
    """Draw the debris (a box, a pipe and a dome-shaped pile, placed apart) for ``seed``."""
    rng = np.random.default_rng([seed, 0x5CE7E])
    tank = Tank()
    debris: list[Debris] = []
    # Three sectors of the floor, one object each, so they never overlap.
    base = rng.uniform(0, 2 * math.pi)
    angles = [base + k * 2 * math.pi / 3 + rng.uniform(-0.3, 0.3) for k in range(3)]
    radii = rng.uniform(0.7, 1.3, size=3)
    (ax, ay), (bx, by), (cx, cy) = [
        (float(r * math.cos(a)), float(r * math.sin(a))) for r, a in zip(radii, angles, strict=True)
    ]
    debris.append(
        Box(
            "box",
            "box",
            (ax, ay),
            (float(rng.uniform(0.4, 0.7)), float(rng.uniform(0.25, 0.45)),
             float(rng.uniform(0.2, 0.35))),
            float(rng.uniform(-math.pi, math.pi)),
        )
    )
    half = float(rng.uniform(0.35, 0.55))
    pa = float(rng.uniform(-math.pi, math.pi))
    debris.append(
        Pipe(
            "pipe",
            "pipe",
            (bx - half * math.cos(pa), by - half * math.sin(pa)),
            (bx + half * math.cos(pa), by + half * math.sin(pa)),
            float(rng.uniform(0.08, 0.14)),
        )
    )
    debris.append(
        Dome("dome", "pile", (cx, cy), float(rng.uniform(0.35, 0.5)), float(rng.uniform(0.2, 0.35)))
    )
    tape = None
    if scenario.tape:
        a = float(rng.uniform(0, math.pi))
        off = float(rng.uniform(-0.6, 0.6))
        nx, ny = -math.sin(a), math.cos(a)
        half_len = math.sqrt(max(tank.radius_m**2 - off**2, 0.0)) - 0.02
        c = (off * nx, off * ny)
        tape = (
            (c[0] - half_len * math.cos(a), c[1] - half_len * math.sin(a)),
            (c[0] + half_len * math.cos(a), c[1] + half_len * math.sin(a)),
        )
    return Scene(
        scenario=scenario.name,
        seed=seed,
        tank=tank,
        markers=default_markers(),
        debris=debris,
        camera=scenario.camera,
        tape=tape,
    )


def debris_top_z(scene: Scene, x: float, y: float, margin_m: float = 0.0) -> float:
    """Height of the highest debris surface within ``margin_m`` of (x, y), or the floor."""
    floor = -scene.tank.depth_m
    top = floor
    for d in scene.debris:
        if isinstance(d, Box):
            c, s = math.cos(d.yaw_rad), math.sin(d.yaw_rad)
            dx, dy = x - d.center_xy[0], y - d.center_xy[1]
            u, v = c * dx + s * dy, -s * dx + c * dy
            if abs(u) <= d.size_lwh[0] / 2 + margin_m and abs(v) <= d.size_lwh[1] / 2 + margin_m:
                top = max(top, floor + d.size_lwh[2])
        elif isinstance(d, Pipe):
            p0, p1 = np.array(d.start_xy), np.array(d.end_xy)
            seg = p1 - p0
            tt = float(np.clip(np.dot(np.array([x, y]) - p0, seg) / np.dot(seg, seg), 0, 1))
            if np.linalg.norm(np.array([x, y]) - (p0 + tt * seg)) <= d.radius_m + margin_m:
                top = max(top, floor + 2 * d.radius_m)
        else:
            if math.hypot(x - d.center_xy[0], y - d.center_xy[1]) <= d.base_radius_m + margin_m:
                top = max(top, floor + d.height_m)
    return top
