"""Exact distances from points to the surfaces of the simulated tank (``truth/scene.json``).

Each function takes (N, 3) points in ``map`` (m) and returns (N,) unsigned distances (m) to one
surface, exactly (no sampling): the tank wall (the cylinder ``r = R`` between floor and surface),
the floor and the water surface (discs of radius R), and each debris solid's whole boundary — an
oriented box standing on the floor, a capped cylinder lying on it, a spherical cap on it. A point
inside a solid gets its distance to the solid's nearest face. :func:`scene_distance` is the
minimum over all of them; :func:`load_scene` reads ``scene.json`` (``Scene.to_json()``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from evls.sim.scene import Box, Debris, Dome, Pipe, Tank

__all__ = [
    "box_distance",
    "debris_from_json",
    "disc_distance",
    "dome_distance",
    "load_scene",
    "pipe_distance",
    "scene_distance",
    "surface_distances",
    "wall_distance",
]

FloatArray = npt.NDArray[np.float64]


def _p(points: npt.ArrayLike) -> FloatArray:
    return np.asarray(points, dtype=np.float64).reshape(-1, 3)


def wall_distance(points: npt.ArrayLike, radius_m: float, z_bottom: float,
                  z_top: float) -> FloatArray:
    """Distance to the lateral surface of the vertical cylinder ``x² + y² = R²``,
    ``z_bottom ≤ z ≤ z_top``, axis on the map's z axis.

    Args:
        points: (N, 3) points, m.
        radius_m: Cylinder radius R, m.
        z_bottom: Lower edge (the floor), m.
        z_top: Upper edge (the water surface), m.

    Returns:
        (N,) distances, m.
    """
    p = _p(points)
    r = np.hypot(p[:, 0], p[:, 1])
    dz = np.maximum(np.maximum(z_bottom - p[:, 2], p[:, 2] - z_top), 0.0)
    return np.hypot(r - radius_m, dz)


def disc_distance(points: npt.ArrayLike, radius_m: float, z0: float) -> FloatArray:
    """Distance to the horizontal disc of radius R at height ``z0`` centred on the z axis.

    Args:
        points: (N, 3) points, m.
        radius_m: Disc radius, m.
        z0: Disc height, m.

    Returns:
        (N,) distances, m.
    """
    p = _p(points)
    r = np.hypot(p[:, 0], p[:, 1])
    return np.hypot(np.maximum(r - radius_m, 0.0), p[:, 2] - z0)


def box_distance(points: npt.ArrayLike, box: Box, z_floor: float) -> FloatArray:
    """Distance to the surface of a box standing on the floor (all six faces).

    Args:
        points: (N, 3) points, m.
        box: Footprint centre, size (length along yaw, width, height), yaw.
        z_floor: Floor height, m.

    Returns:
        (N,) distances, m (inside: to the nearest face).
    """
    p = _p(points)
    c, s = math.cos(box.yaw_rad), math.sin(box.yaw_rad)
    dx = p[:, 0] - box.center_xy[0]
    dy = p[:, 1] - box.center_xy[1]
    half = np.array(box.size_lwh, dtype=np.float64) / 2.0
    q = np.stack([np.abs(c * dx + s * dy), np.abs(-s * dx + c * dy),
                  np.abs(p[:, 2] - (z_floor + half[2]))], axis=1) - half
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    inside = np.minimum(q.max(axis=1), 0.0)
    return np.abs(outside + inside)


def pipe_distance(points: npt.ArrayLike, pipe: Pipe, z_floor: float) -> FloatArray:
    """Distance to the surface of a capped cylinder lying on the floor (side and both caps).

    Args:
        points: (N, 3) points, m.
        pipe: Axis end points (on the floor's plan), radius.
        z_floor: Floor height, m (the axis is at ``z_floor + radius``).

    Returns:
        (N,) distances, m.
    """
    p = _p(points)
    r = pipe.radius_m
    a = np.array([pipe.start_xy[0], pipe.start_xy[1], z_floor + r])
    b = np.array([pipe.end_xy[0], pipe.end_xy[1], z_floor + r])
    length = float(np.linalg.norm(b - a))
    u = (b - a) / length
    w = p - (a + b) / 2.0
    along = w @ u
    radial = np.linalg.norm(w - along[:, None] * u, axis=1)
    d = np.stack([radial - r, np.abs(along) - length / 2.0], axis=1)
    outside = np.linalg.norm(np.maximum(d, 0.0), axis=1)
    inside = np.minimum(d.max(axis=1), 0.0)
    return np.abs(outside + inside)


def dome_distance(points: npt.ArrayLike, dome: Dome, z_floor: float) -> FloatArray:
    """Distance to the surface of a spherical cap standing on the floor (cap and base disc).

    The nearest point of the curved part is the radial projection onto the sphere when that lies
    above the floor, else a point of the base circle (the cap is a convex patch of the sphere).

    Args:
        points: (N, 3) points, m.
        dome: Centre, base radius a, height h.
        z_floor: Floor height, m.

    Returns:
        (N,) distances, m.
    """
    p = _p(points)
    rs = dome.sphere_radius_m
    c = np.array([dome.center_xy[0], dome.center_xy[1], z_floor + dome.height_m - rs])
    w = p - c
    norm = np.linalg.norm(w, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        proj_z = c[2] + rs * w[:, 2] / norm
    rho = np.hypot(w[:, 0], w[:, 1])
    a = dome.base_radius_m
    to_rim = np.hypot(rho - a, p[:, 2] - z_floor)
    curved = np.where((norm > 0) & (proj_z >= z_floor), np.abs(norm - rs), to_rim)
    base = np.hypot(np.maximum(rho - a, 0.0), p[:, 2] - z_floor)
    return np.minimum(curved, base)


def debris_from_json(items: list[dict[str, Any]]) -> list[Debris]:
    """Debris dataclasses from the ``debris`` list of ``scene.json``."""
    out: list[Debris] = []
    for d in items:
        kind = d.get("kind")
        if kind == "box":
            out.append(Box("box", d["name"], tuple(d["center_xy"]), tuple(d["size_lwh"]),
                           float(d["yaw_rad"])))
        elif kind == "pipe":
            out.append(Pipe("pipe", d["name"], tuple(d["start_xy"]), tuple(d["end_xy"]),
                            float(d["radius_m"])))
        elif kind == "dome":
            out.append(Dome("dome", d["name"], tuple(d["center_xy"]), float(d["base_radius_m"]),
                            float(d["height_m"])))
        else:
            raise ValueError(f"scene.json: unknown debris kind {kind!r}")
    return out


def load_scene(path: Path | str) -> tuple[Tank, list[Debris]]:
    """The tank and debris of a ``truth/scene.json``."""
    data = json.loads(Path(path).read_text())
    t = data["tank"]
    tank = Tank(float(t["radius_m"]), float(t["depth_m"]), float(t.get("rim_m", 0.0)))
    return tank, debris_from_json(data.get("debris", []))


def surface_distances(points: npt.ArrayLike, tank: Tank,
                      debris: list[Debris]) -> dict[str, FloatArray]:
    """Distance of each point to each surface, by name (``wall``, ``floor``, ``surface``, then
    each debris name)."""
    p = _p(points)
    zf = -tank.depth_m
    out = {
        "wall": wall_distance(p, tank.radius_m, zf, 0.0),
        "floor": disc_distance(p, tank.radius_m, zf),
        "surface": disc_distance(p, tank.radius_m, 0.0),
    }
    for d in debris:
        if isinstance(d, Box):
            out[d.name] = box_distance(p, d, zf)
        elif isinstance(d, Pipe):
            out[d.name] = pipe_distance(p, d, zf)
        else:
            out[d.name] = dome_distance(p, d, zf)
    return out


def scene_distance(points: npt.ArrayLike, tank: Tank,
                   debris: list[Debris]) -> tuple[FloatArray, npt.NDArray[np.str_]]:
    """Distance of each point to the nearest true surface, and which surface that is.

    Args:
        points: (N, 3) points, ``map``, m.
        tank: The tank.
        debris: Its debris.

    Returns:
        ``(distance, nearest)``: (N,) m and (N,) surface names.
    """
    per = surface_distances(points, tank, debris)
    names = list(per)
    if len(_p(points)) == 0:
        return np.zeros(0), np.array([], dtype=str)
    stack = np.stack([per[n] for n in names], axis=1)
    k = np.argmin(stack, axis=1)
    return stack[np.arange(len(k)), k], np.array(names)[k]
