"""The debris report (evls.mapping.debris): synthetic clouds of known objects, then a simulated
dive mapped with its true poses."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from evls.evaluate_cloud import debris_truth
from evls.mapping.debris import DebrisSettings, estimate_floor, find_debris, write_debris_report
from evls.mapping.mapper import MapSettings
from evls.mapping.scene_distance import load_scene
from evls.mapping.truth import make_sonar_dive, map_dive
from evls.mapping.voxels import TankBounds
from evls.sim.scene import Box, Dome, Pipe

FLOOR = -5.0
STEP = 0.02


def grid(lo: float, hi: float, step: float = STEP) -> np.ndarray:
    n = max(2, round((hi - lo) / step) + 1)
    return np.linspace(lo, hi, n)


def box_points(b: Box, floor: float = FLOOR) -> np.ndarray:
    """Top and sides of a box, sampled every 2 cm."""
    L, W, H = b.size_lwh
    uu, vv = np.meshgrid(grid(-L / 2, L / 2), grid(-W / 2, W / 2))
    top = np.column_stack([uu.ravel(), vv.ravel(), np.full(uu.size, H)])
    sides = []
    for z in grid(0.0, H):
        for u in grid(-L / 2, L / 2):
            sides += [(u, -W / 2, z), (u, W / 2, z)]
        for v in grid(-W / 2, W / 2):
            sides += [(-L / 2, v, z), (L / 2, v, z)]
    local = np.vstack([top, np.array(sides)])
    c, s = math.cos(b.yaw_rad), math.sin(b.yaw_rad)
    x = b.center_xy[0] + c * local[:, 0] - s * local[:, 1]
    y = b.center_xy[1] + s * local[:, 0] + c * local[:, 1]
    return np.column_stack([x, y, floor + local[:, 2]])


def pipe_points(p: Pipe, floor: float = FLOOR) -> np.ndarray:
    """The upper half of a lying cylinder, every 2 cm."""
    a, b = np.array(p.start_xy), np.array(p.end_xy)
    length = float(np.linalg.norm(b - a))
    u = (b - a) / length
    n = np.array([-u[1], u[0]])
    out = []
    for t in grid(0.0, length):
        for phi in np.linspace(0.0, math.pi, 40):
            xy = a + t * u + p.radius_m * math.cos(phi) * n
            out.append((xy[0], xy[1], floor + p.radius_m * (1 + math.sin(phi))))
    return np.array(out)


def dome_points(d: Dome, floor: float = FLOOR) -> np.ndarray:
    rs = d.sphere_radius_m
    gx, gy = np.meshgrid(grid(-d.base_radius_m, d.base_radius_m),
                         grid(-d.base_radius_m, d.base_radius_m))
    rho2 = gx**2 + gy**2
    keep = rho2 <= d.base_radius_m**2
    z = d.height_m - rs + np.sqrt(rs * rs - rho2[keep])
    return np.column_stack([gx[keep] + d.center_xy[0], gy[keep] + d.center_xy[1], floor + z])


def floor_points(floor: float = FLOOR, step: float = 0.05) -> np.ndarray:
    g = grid(-2.45, 2.45, step)
    gx, gy = np.meshgrid(g, g)
    keep = np.hypot(gx, gy) < 2.45
    rng = np.random.default_rng(0)
    z = floor + rng.normal(0, 0.002, keep.sum())
    return np.column_stack([gx[keep], gy[keep], z])


def scene_cloud(objs: list[np.ndarray], floor: float = FLOOR) -> np.ndarray:
    # The floor under an object is hidden by it: drop floor points inside the objects' plans.
    f = floor_points(floor)
    for o in objs:
        near = np.min(np.hypot(f[:, None, 0] - o[None, ::7, 0], f[:, None, 1] - o[None, ::7, 1]),
                      axis=1)
        f = f[near > 0.03]
    return np.vstack([f, *objs])


def nearest(report, xy):  # type: ignore[no-untyped-def]
    return min(report.objects, key=lambda o: math.dist(o.centroid_xy, xy))


def test_boxes_footprint_height_orientation() -> None:
    boxes = [Box("box", "a", (0.8, -0.6), (0.62, 0.33, 0.27), math.radians(25.0)),
             Box("box", "b", (-0.9, 0.5), (0.45, 0.3, 0.22), math.radians(-60.0))]
    rep = find_debris(scene_cloud([box_points(b) for b in boxes]))
    assert len(rep.objects) == 2
    assert rep.floor_z == pytest.approx(FLOOR, abs=0.003)
    for b in boxes:
        t = debris_truth(b)
        o = nearest(rep, b.center_xy)
        assert o.shape == "flat"
        assert math.dist(o.centroid_xy, b.center_xy) < 0.02
        assert o.length_m == pytest.approx(t["length_m"], abs=0.03)
        assert o.width_m == pytest.approx(t["width_m"], abs=0.03)
        assert o.height_m == pytest.approx(t["height_m"], abs=0.01)
        err = abs((o.orientation_deg - t["orientation_deg"] + 90) % 180 - 90)
        assert err < 3.0
        assert o.volume_m3 == pytest.approx(t["volume_m3"], rel=0.12)


def test_pipe_and_dome_are_recognised() -> None:
    pipe = Pipe("pipe", "pipe", (0.3, 0.9), (1.0, 1.3), 0.11)
    dome = Dome("dome", "pile", (-0.8, -0.9), 0.42, 0.28)
    rep = find_debris(scene_cloud([pipe_points(pipe), dome_points(dome)]))
    assert len(rep.objects) == 2
    tp, td = debris_truth(pipe), debris_truth(dome)
    op = nearest(rep, tp["centroid_xy"])
    assert op.shape == "cylinder"
    assert op.width_m == pytest.approx(tp["width_m"], abs=0.01)
    assert op.height_m == pytest.approx(tp["height_m"], abs=0.01)
    assert op.length_m == pytest.approx(tp["length_m"], abs=0.03)
    assert abs((op.orientation_deg - tp["orientation_deg"] + 90) % 180 - 90) < 2.0
    # A heightmap cannot see under a pipe's equator: it counts the undercut as solid, so its
    # volume is L·r²·(2 + π/2), ~14 % more than the cylinder's π·r²·L.
    r = pipe.radius_m
    assert op.volume_m3 == pytest.approx(tp["length_m"] * r * r * (2 + math.pi / 2), rel=0.06)
    od = nearest(rep, td["centroid_xy"])
    assert od.shape == "mound"
    assert od.length_m == pytest.approx(td["length_m"], abs=0.02)
    assert od.height_m == pytest.approx(td["height_m"], abs=0.01)
    assert od.volume_m3 == pytest.approx(td["volume_m3"], rel=0.1)
    assert math.dist(od.centroid_xy, td["centroid_xy"]) < 0.02


def test_floor_level_from_the_cloud() -> None:
    b = Box("box", "a", (0.5, 0.5), (0.5, 0.4, 0.3), 0.3)
    cloud = scene_cloud([box_points(b, -4.9)], -4.9)
    # The wall (which reaches far below any floor estimate's band) must not matter.
    a = np.linspace(0, 2 * np.pi, 400)
    wall = np.column_stack([2.5 * np.cos(a), 2.5 * np.sin(a), np.linspace(-4.9, 0, 400)])
    assert estimate_floor(np.vstack([cloud, wall])) == pytest.approx(-4.9, abs=0.003)
    rep = find_debris(np.vstack([cloud, wall]))
    assert len(rep.objects) == 1 and rep.objects[0].height_m == pytest.approx(0.3, abs=0.01)


def test_nothing_on_an_empty_floor_and_speckle_is_no_object() -> None:
    f = floor_points()
    fish = np.array([[0.2, 0.1, -4.5], [0.21, 0.1, -4.52]])  # two stray points above the floor
    rep = find_debris(np.vstack([f, fish]))
    assert rep.objects == []
    assert find_debris(np.zeros((0, 3))).objects == []


def test_report_files(tmp_path: Path) -> None:
    boxes = [Box("box", "a", (0.8, -0.6), (0.62, 0.33, 0.27), 0.4)]
    rep = find_debris(scene_cloud([box_points(b) for b in boxes]), TankBounds())
    js, png = write_debris_report(rep, tmp_path)
    data = json.loads(js.read_text())
    assert data["frame"] == "map" and data["floor_z_m"] == pytest.approx(-5.0, abs=0.003)
    (o,) = data["objects"]
    for key in ("id", "centroid_xy", "length_m", "width_m", "orientation_deg", "height_m",
                "volume_m3", "shape", "corners_xy"):
        assert key in o
    img = cv2.imread(str(png))
    assert img is not None and img.shape[0] > 500 and img.shape[1] > 700
    # Coloured, not a blank page: the heightmap's colours and the footprint's red outline.
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 50
    assert ((img[:, :, 2] > 200) & (img[:, :, 1] < 40) & (img[:, :, 0] < 40)).any()


# --------------------------------------------------------------------------- a simulated dive


@pytest.fixture(scope="module")
def dive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_sonar_dive(tmp_path_factory.mktemp("dive") / "d", seed=12, duration_s=60.0)


def test_every_debris_object_found_in_a_simulated_dive(dive: Path, tmp_path: Path) -> None:
    mapper = map_dive(dive, MapSettings())
    cloud = mapper.cloud()
    rep = find_debris(cloud.xyz, mapper.settings.bounds(), DebrisSettings())
    tank, debris = load_scene(dive / "truth" / "scene.json")
    assert rep.floor_z == pytest.approx(-tank.depth_m, abs=0.005)
    assert len(rep.objects) == len(debris) == 3
    for d in debris:
        t = debris_truth(d)
        o = nearest(rep, t["centroid_xy"])
        assert math.dist(o.centroid_xy, t["centroid_xy"]) < 0.15, d.name
        # Heights are seen on every object; footprints only where the scan lines crossed.
        assert o.height_m == pytest.approx(t["height_m"], abs=0.05), d.name
    dome = next(d for d in debris if isinstance(d, Dome))
    od = nearest(rep, dome.center_xy)
    assert od.shape == "mound"
    assert od.length_m == pytest.approx(2 * dome.base_radius_m, abs=0.05)
    write_debris_report(rep, tmp_path)
    assert (tmp_path / "debris.png").stat().st_size > 10_000
