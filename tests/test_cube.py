"""The paper's perspective cube, as the baseline: good inside the cube, lost below it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from evls.geometry import rpy_to_matrix
from evls.optics.camera import RefractiveCamera, look_down_rotation
from evls.optics.cube import CubeError, CubeLocalizer
from evls.optics.led_pose import LED_GREEN, LED_RED, solve_pose
from evls.optics.lens import Lens
from evls.optics.markers import MARKER_NAMES, MarkerSpec

LENS = Lens("fisheye", (1920, 1080), K=[[647, 0, 961.3], [0, 647, 538.2], [0, 0, 1]],
            D=[0.021, -0.006, 0.0015, -0.0003])
CORNERS = [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
WORLD = np.array([(x, y, 0.0) for x, y in CORNERS] + [(x, y, -1.0) for x, y in CORNERS])
AXIS = RefractiveCamera(LENS, look_down_rotation(), np.array([0.0, 0.0, 3.0]))
TILTED = RefractiveCamera(LENS, look_down_rotation(math.radians(22), 0.0),
                          np.array([-1.2, 0.0, 3.2]))


def cube_for(cam: RefractiveCamera) -> CubeLocalizer:
    px = cam.project(WORLD)
    ms = [MarkerSpec(n, tuple(w), (float(p[0]), float(p[1])))
          for n, w, p in zip(MARKER_NAMES, WORLD, px, strict=True)]
    return CubeLocalizer(LENS, ms, 1.0)


def errors_mm(cube: CubeLocalizer, cam: RefractiveCamera, pts: np.ndarray) -> np.ndarray:
    xy = cube.locate(cam.project(pts), -pts[:, 2])
    return 1e3 * np.hypot(*(xy - pts[:, :2]).T)


def grid(half: float, step: float, depths: np.ndarray, disc: bool = False) -> np.ndarray:
    g = np.arange(-half, half + 1e-9, step)
    X, Y = np.meshgrid(g, g)
    keep = np.hypot(X, Y) <= half if disc else np.ones(X.shape, bool)
    return np.vstack([np.c_[X[keep], Y[keep], np.full(keep.sum(), -d)] for d in depths])


def test_markers_map_onto_themselves() -> None:
    # At d = 0 and d = D the interpolated corners are the clicked markers: exact.
    for cam in (AXIS, TILTED):
        cube = cube_for(cam)
        xy = cube.locate(cam.project(WORLD), -WORLD[:, 2])
        assert np.abs(xy - WORLD[:, :2]).max() < 1e-9


def test_inside_the_cube_it_is_good_to_about_a_centimetre() -> None:
    """localization.md §3(b): mean ≈ 7 mm, max ≈ 15 mm with the camera 3 m up on the axis."""
    pts = grid(1.0, 0.05, np.arange(0.0, 1.0 + 1e-9, 0.05))
    e = errors_mm(cube_for(AXIS), AXIS, pts)
    print(f"\ncube, camera on the axis 3 m up, inside 2×2×1 m: mean {e.mean():.1f} mm, "
          f"p95 {np.percentile(e, 95):.1f} mm, max {e.max():.1f} mm")
    print("  depth m   mean mm   max mm")
    for d in (0.0, 0.25, 0.5, 0.75, 1.0):
        sel = np.isclose(pts[:, 2], -d)
        print(f"  {d:7.2f} {e[sel].mean():9.1f} {e[sel].max():8.1f}")
    assert 5.0 <= e.mean() <= 10.0
    assert 12.0 <= e.max() <= 20.0
    et = errors_mm(cube_for(TILTED), TILTED, pts)
    print(f"cube, camera tilted 22° from (−1.2, 0, 3.2): mean {et.mean():.1f} mm, "
          f"max {et.max():.1f} mm")
    assert et.mean() <= 15.0


def test_below_the_cube_it_is_lost() -> None:
    depths = np.array([3.0, 4.0, 5.0])
    pts = grid(2.5, 0.25, depths, disc=True)
    print("\ncube below the lower square (r ≤ 2.5 m):  depth m   mean mm   max mm")
    for cam, name in ((AXIS, "axis"), (TILTED, "tilted")):
        e = errors_mm(cube_for(cam), cam, pts)
        for d in depths:
            sel = np.isclose(pts[:, 2], -d)
            print(f"  {name:6s} {d:5.1f} {e[sel].mean():10.0f} {e[sel].max():10.0f}")
        assert e.mean() >= 100.0
        assert e[np.isclose(pts[:, 2], -3.0)].mean() >= 100.0


def test_vehicle_pose_through_the_cube() -> None:
    cube = cube_for(AXIS)
    rng = np.random.default_rng(9)
    worst_in = 0.0
    for _ in range(50):
        t = np.r_[rng.uniform(-0.8, 0.8, 2), -rng.uniform(0.2, 0.9)]
        yaw, roll, pitch = rng.uniform(-3, 3), *np.radians(rng.uniform(-5, 5, 2))
        R = rpy_to_matrix(roll, pitch, yaw)
        px = AXIS.project(t + np.array([LED_RED, LED_GREEN]) @ R.T)
        depth = -t[2]
        pose = cube.solve_pose(px[0], px[1], depth, roll, pitch)
        exact = solve_pose(AXIS, px[0], px[1], depth, roll, pitch)
        assert np.abs(np.array(exact[:3]) - t).max() < 1e-6
        assert pose.z == pytest.approx(exact.z, abs=1e-12)  # z comes from the depth sensor
        worst_in = max(worst_in, float(np.hypot(pose.x - t[0], pose.y - t[1])))
        assert abs((pose.yaw - yaw + math.pi) % (2 * math.pi) - math.pi) < math.radians(5)
    assert 1e-4 < worst_in < 0.02


def test_missing_markers_are_an_error() -> None:
    px = AXIS.project(WORLD)
    ms = [MarkerSpec(n, tuple(w), (float(p[0]), float(p[1])))
          for n, w, p in zip(MARKER_NAMES, WORLD, px, strict=True)]
    with pytest.raises(CubeError, match="P3'"):
        CubeLocalizer(LENS, [m for m in ms if m.name != "P3'"], 1.0)
    with pytest.raises(CubeError, match="positive"):
        CubeLocalizer(LENS, ms, 0.0)
