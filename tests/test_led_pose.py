"""LED pixels → vehicle pose through the refraction: exact round trips, one-LED fallback, speed."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from evls.geometry import rpy_to_matrix
from evls.optics.camera import RefractiveCamera, look_down_rotation
from evls.optics.led_pose import (
    LED_GREEN,
    LED_RED,
    cast_pixel,
    compose_pose,
    compose_pose_one,
    led_height,
    solve_pose,
    solve_poses,
    solve_position_one_led,
)
from evls.optics.lens import Lens

FISHEYE = Lens("fisheye", (1920, 1080), K=[[647, 0, 961.3], [0, 647, 538.2], [0, 0, 1]],
               D=[0.021, -0.006, 0.0015, -0.0003])
PINHOLE = Lens("pinhole", (1920, 1080), K=[[700, 0, 955], [0, 700, 545], [0, 0, 1]],
               D=[-0.05, 0.01, 0.0005, -0.0003, 0.0])

CAMERAS = {
    "axis": RefractiveCamera(FISHEYE, look_down_rotation(), np.array([0.0, 0.0, 3.0])),
    "tilted": RefractiveCamera(FISHEYE, look_down_rotation(math.radians(22), 0.0),
                               np.array([-1.2, 0.0, 3.2])),
    "skew": RefractiveCamera(FISHEYE, look_down_rotation(math.radians(12), math.radians(135),
                                                         math.radians(30)),
                             np.array([0.6, -0.6, 3.1])),
}
SENSOR = (0.03, -0.01, -0.04)  # a pressure port off the origin, so every offset term counts


def random_poses(n: int, seed: int, max_depth: float = 5.0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    r = 1.6 * np.sqrt(rng.uniform(size=n))
    a = rng.uniform(-math.pi, math.pi, n)
    return {
        "t": np.c_[r * np.cos(a), r * np.sin(a), -rng.uniform(0.1, max_depth, n)],
        "yaw": rng.uniform(-math.pi, math.pi, n),
        "roll": np.radians(rng.uniform(-5, 5, n)),
        "pitch": np.radians(rng.uniform(-5, 5, n)),
    }


def observe(cam: RefractiveCamera, p: dict[str, np.ndarray], i: int,
            led_red=LED_RED, led_green=LED_GREEN, sensor=SENSOR):
    """The two strips' pixels and the depth reading of pose ``i``."""
    R = rpy_to_matrix(p["roll"][i], p["pitch"][i], p["yaw"][i])
    t = p["t"][i]
    pts = t + np.array([led_red, led_green, sensor]) @ R.T
    px = cam.project(pts[:2])
    return px[0], px[1], float(-pts[2, 2])


def yaw_err(a: float, b: float) -> float:
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


@pytest.mark.parametrize("name", list(CAMERAS))
def test_round_trip_is_exact(name: str) -> None:
    cam = CAMERAS[name]
    p = random_poses(300, seed=list(CAMERAS).index(name))
    worst_t, worst_yaw = 0.0, 0.0
    for i in range(300):
        red, green, depth = observe(cam, p, i)
        pose = solve_pose(cam, red, green, depth, p["roll"][i], p["pitch"][i],
                          depth_sensor=SENSOR)
        worst_t = max(worst_t, float(np.abs(np.array(pose[:3]) - p["t"][i]).max()))
        worst_yaw = max(worst_yaw, yaw_err(pose.yaw, p["yaw"][i]))
    assert worst_t < 1e-6 and worst_yaw < 1e-6, (worst_t, worst_yaw)


def test_offsets_matter_and_are_modelled() -> None:
    # Asymmetric strips (one higher, one off to the side): still exact, and ignoring roll
    # and pitch would not be (so the test can fail).
    cam = CAMERAS["skew"]
    red, green = (0.12, 0.01, 0.10), (-0.09, -0.02, 0.06)
    p = random_poses(100, seed=5)
    naive = 0.0
    for i in range(100):
        r_px, g_px, depth = observe(cam, p, i, red, green)
        pose = solve_pose(cam, r_px, g_px, depth, p["roll"][i], p["pitch"][i], red, green, SENSOR)
        assert np.abs(np.array(pose[:3]) - p["t"][i]).max() < 1e-6
        assert yaw_err(pose.yaw, p["yaw"][i]) < 1e-6
        flat = solve_pose(cam, r_px, g_px, depth, 0.0, 0.0, red, green, SENSOR)
        naive = max(naive, float(np.abs(np.array(flat[:3]) - p["t"][i]).max()))
    assert naive > 3e-3  # 5° of tilt on ~0.1 m lever arms


def test_at_the_surface_the_strips_are_in_air() -> None:
    # Depth 2 cm: the strips (8 cm up) are 6 cm above the water, seen without refraction.
    cam = CAMERAS["tilted"]
    p = random_poses(20, seed=12)
    p["t"][:, 2] = -0.02
    obs = [observe(cam, p, i) for i in range(20)]
    for i, (red, green, depth) in enumerate(obs):
        pose = solve_pose(cam, red, green, depth, p["roll"][i], p["pitch"][i],
                          depth_sensor=SENSOR)
        assert np.abs(np.array(pose[:3]) - p["t"][i]).max() < 1e-6
    x, y, z, _ = solve_poses(cam, np.array([o[0] for o in obs]), np.array([o[1] for o in obs]),
                             np.array([o[2] for o in obs]), p["roll"], p["pitch"],
                             depth_sensor=SENSOR)
    assert np.abs(np.c_[x, y, z] - p["t"]).max() < 1e-6


def test_vectorised_solver_matches() -> None:
    cam = CAMERAS["tilted"]
    p = random_poses(200, seed=11)
    obs = [observe(cam, p, i) for i in range(200)]
    red = np.array([o[0] for o in obs])
    green = np.array([o[1] for o in obs])
    depth = np.array([o[2] for o in obs])
    x, y, z, yaw = solve_poses(cam, red, green, depth, p["roll"], p["pitch"], depth_sensor=SENSOR)
    assert np.abs(np.c_[x, y, z] - p["t"]).max() < 1e-6
    assert max(yaw_err(a, b) for a, b in zip(yaw, p["yaw"], strict=True)) < 1e-6


def test_fast_cast_equals_the_camera_model() -> None:
    rng = np.random.default_rng(4)
    for cam in CAMERAS.values():
        px = np.c_[rng.uniform(300, 1600, 200), rng.uniform(150, 950, 200)]
        z = -rng.uniform(0, 5, 200)
        ref = cam.point_at_height(px, z)
        ours = np.array([cast_pixel(cam, q, zz) for q, zz in zip(px, z, strict=True)])
        assert np.abs(ours - ref).max() < 1e-9
        # Above the surface: a straight ray to the plane.
        above = cast_pixel(cam, px[0], 0.05)
        v = cam.rays(px[:1])[0]
        assert np.allclose(above, cam.center + v * (0.05 - cam.center[2]) / v[2], atol=1e-12)


def test_pinhole_lens_goes_through_the_camera() -> None:
    cam = RefractiveCamera(PINHOLE, look_down_rotation(math.radians(5), 1.0),
                           np.array([0.1, 0.2, 3.0]))
    p = random_poses(50, seed=8, max_depth=3.0)
    for i in range(50):
        red, green, depth = observe(cam, p, i)
        pose = solve_pose(cam, red, green, depth, p["roll"][i], p["pitch"][i],
                          depth_sensor=SENSOR)
        assert np.abs(np.array(pose[:3]) - p["t"][i]).max() < 1e-6


@pytest.mark.parametrize("which", ["red", "green"])
def test_one_led_with_the_true_yaw(which: str) -> None:
    cam = CAMERAS["skew"]
    p = random_poses(200, seed=3)
    for i in range(200):
        red, green, depth = observe(cam, p, i)
        px = red if which == "red" else green
        pos = solve_position_one_led(cam, px, which, depth, p["roll"][i], p["pitch"][i],
                                     p["yaw"][i], depth_sensor=SENSOR)
        assert np.abs(np.array(pos) - p["t"][i]).max() < 1e-6
        assert len(pos) == 3  # a position, never a yaw
    with pytest.raises(ValueError, match="red"):
        solve_position_one_led(cam, red, "blue", 1.0, 0, 0, 0)  # type: ignore[arg-type]


def test_led_heights_do_not_depend_on_yaw() -> None:
    # z of Rz(yaw)·v is v_z: no fixed-point iteration on yaw is needed for the LED planes.
    for yaw in np.linspace(-3, 3, 7):
        R = rpy_to_matrix(0.07, -0.04, yaw)
        z = -1.5 + (R @ (np.array(LED_RED) - SENSOR))[2]
        assert abs(led_height(1.5, 0.07, -0.04, LED_RED, SENSOR)[0] - z) < 1e-15


def test_yaw_hint_unwraps_and_covers_a_vertical_baseline() -> None:
    pr, pg = np.array([0.1 * math.cos(3.13), 0.1 * math.sin(3.13)]), np.zeros(2)
    pg = -pr
    assert abs(compose_pose_one(pr, pg, 1.0, 0.0, 0.0).yaw - 3.13) < 1e-12
    near = compose_pose_one(pr, pg, 1.0, 0.0, 0.0, yaw_hint=-3.1).yaw
    assert abs(near - (3.13 - 2 * math.pi)) < 1e-12
    x, _, _, yaw = compose_pose(pr, pg, 1.0, 0.0, 0.0, yaw_hint=-3.1)
    assert abs(yaw[0] - near) < 1e-12 and abs(x[0]) < 1e-12
    # Pitched 90°: both strips over the origin, yaw undefined.
    with pytest.raises(ValueError, match="undefined"):
        compose_pose_one(np.zeros(2), np.zeros(2), 1.0, 0.0, math.pi / 2)
    hinted = compose_pose_one(np.zeros(2), np.zeros(2), 1.0, 0.0, math.pi / 2, yaw_hint=0.4)
    assert hinted.yaw == 0.4


def test_one_frame_is_fast() -> None:
    cam = CAMERAS["tilted"]
    p = random_poses(1, seed=1)
    red, green, depth = observe(cam, p, 0)
    best = math.inf
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(500):
            solve_pose(cam, red, green, depth, 0.01, -0.02, depth_sensor=SENSOR)
        best = min(best, (time.perf_counter() - t0) / 500)
    print(f"\nsolve_pose: {best * 1e6:.1f} µs per frame")
    assert best < 100e-6
