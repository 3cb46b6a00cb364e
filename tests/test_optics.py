"""Lens models and Snell refraction: round trips, Snell's law at the solved point, OpenCV parity."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from evls.geometry import flu_to_frd, frd_to_flu, matrix_to_rpy, rpy_to_matrix
from evls.optics.camera import RefractiveCamera, look_down_rotation
from evls.optics.lens import Lens, LensError
from evls.optics.refraction import N_WATER, refract_into_water, surface_point

FISHEYE = Lens("fisheye", (1920, 1080), np.array([[647.0, 0, 961.3], [0, 647.0, 538.2], [0, 0, 1]]),
               np.array([0.021, -0.006, 0.0015, -0.0003]))
PINHOLE = Lens("pinhole", (640, 480), np.array([[535.9, 0, 342.3], [0, 535.9, 235.6], [0, 0, 1]]),
               np.array([-0.266, -0.0386, 0.0018, -0.0003, 0.238]))


def test_fisheye_projection_matches_opencv() -> None:
    rng = np.random.default_rng(0)
    p = rng.normal(size=(500, 3))
    p[:, 2] = np.abs(p[:, 2]) + 0.1
    ours = FISHEYE.project(p)
    ref = cv2.fisheye.projectPoints(p.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), FISHEYE.K,
                                    FISHEYE.D)[0].reshape(-1, 2)
    assert np.abs(ours - ref).max() < 1e-6


def test_pinhole_projection_matches_opencv() -> None:
    rng = np.random.default_rng(1)
    p = np.c_[rng.uniform(-0.6, 0.6, (500, 2)), np.ones(500)]
    ours = PINHOLE.project(p)
    ref = cv2.projectPoints(p.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), PINHOLE.K,
                            PINHOLE.D)[0].reshape(-1, 2)
    assert np.abs(ours - ref).max() < 1e-6


@pytest.mark.parametrize("lens", [FISHEYE, PINHOLE], ids=["fisheye", "pinhole"])
def test_unproject_gives_unit_rays_that_reproject(lens: Lens) -> None:
    w, h = lens.image_size
    rng = np.random.default_rng(2)
    px = np.c_[rng.uniform(0, w, 2000), rng.uniform(0, h, 2000)]
    rays = lens.unproject(px)
    assert np.allclose(np.linalg.norm(rays, axis=1), 1.0, atol=1e-12)
    assert np.abs(lens.project(rays) - px).max() < 1e-8


def test_fisheye_rim_rays_stay_exact() -> None:
    # 85° off axis: tan θ = 11.4; unit rays keep full precision where z = 1 would not.
    theta = np.radians(np.array([80.0, 84.0, 85.0]))
    rays = np.c_[np.sin(theta), np.zeros(3), np.cos(theta)]
    back = FISHEYE.unproject(FISHEYE.project(rays))
    assert np.abs(back - rays).max() < 1e-12


def test_lens_toml_round_trip(tmp_path) -> None:
    FISHEYE.save(tmp_path / "lens.toml")
    again = Lens.load(tmp_path / "lens.toml")
    assert again.model == "fisheye" and np.array_equal(again.K, FISHEYE.K)
    assert np.array_equal(again.D, FISHEYE.D) and again.image_size == (1920, 1080)


def test_bad_lens_files_name_the_problem(tmp_path) -> None:
    p = tmp_path / "lens.toml"
    p.write_text('model = "fisheye"\nimage_size = [10, 10]\nK = [[1,0,0],[0,1,0],[0,0,1]]\n'
                 "D = [0.1, 0.2]\n")
    with pytest.raises(LensError, match="4 distortion coefficients"):
        Lens.load(p)
    with pytest.raises(LensError, match="not found"):
        Lens.load(tmp_path / "none.toml")


points = st.tuples(st.floats(-2.5, 2.5), st.floats(-2.5, 2.5), st.floats(-5.0, -1e-3))
cams = st.tuples(st.floats(-1.5, 1.5), st.floats(-1.5, 1.5), st.floats(1.0, 4.0))


@settings(max_examples=300, deadline=None)
@given(cams, points)
def test_surface_point_obeys_snell_and_round_trips(c: tuple, p: tuple) -> None:
    C = np.array(c)
    P = np.array([p])
    S = surface_point(C, P, N_WATER)[0]
    assert S[2] == 0.0
    d_air = (S - C) / np.linalg.norm(S - C)
    d_wat = (P[0] - S) / np.linalg.norm(P[0] - S)
    # Snell: n_air sin θa = n_water sin θw, and the three points are coplanar with the normal.
    sin_a = math.hypot(d_air[0], d_air[1])
    sin_w = math.hypot(d_wat[0], d_wat[1])
    assert abs(sin_a - N_WATER * sin_w) < 1e-9
    assert abs(np.dot(np.cross(d_air, d_wat), [0, 0, 1])) < 1e-9
    # The refracted camera ray passes through P (round trip project → unproject) to 1e-9 m.
    w = refract_into_water(d_air[None, :])[0]
    back = S + w * (P[0, 2] / w[2])
    assert np.abs(back - P[0]).max() < 1e-9


def test_refractive_camera_round_trip_over_the_tank() -> None:
    for tilt in (0.0, 22.0):
        cam = RefractiveCamera(FISHEYE, look_down_rotation(math.radians(tilt), 0.0),
                               np.array([-1.2 if tilt else 0.0, 0.0, 3.2]))
        rng = np.random.default_rng(3)
        r, a = 2.5 * np.sqrt(rng.uniform(size=5000)), rng.uniform(0, 2 * np.pi, 5000)
        P = np.c_[r * np.cos(a), r * np.sin(a), -rng.uniform(0, 5, 5000)]
        px = cam.project(P)
        back = cam.point_at_height(px, P[:, 2])
        assert np.abs(back - P).max() < 1e-9


def test_refraction_is_not_a_pinhole() -> None:
    # Ignoring refraction would put a point 1 m down at 30° off axis ~17 cm off (localization §3).
    cam = RefractiveCamera(FISHEYE, look_down_rotation(), np.array([0.0, 0.0, 3.0]))
    P = np.array([[3.0 * math.tan(math.radians(30)) + 0.1732, 0.0, -1.0]])
    px = cam.project(P)
    straight = cam.rays(px)[0]
    naive = cam.center + straight * ((-1.0 - 3.0) / straight[2])
    assert 0.12 < abs(naive[0] - P[0, 0]) < 0.25


@settings(max_examples=200, deadline=None)
@given(st.floats(-3.1, 3.1), st.floats(-1.5, 1.5), st.floats(-3.1, 3.1))
def test_euler_round_trip(roll: float, pitch: float, yaw: float) -> None:
    R = rpy_to_matrix(roll, pitch, yaw)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.allclose(rpy_to_matrix(*matrix_to_rpy(R)), R, atol=1e-9)


def test_frd_to_flu_conventions() -> None:
    # Bow up is +pitch in FRD and −pitch in FLU; clockwise yaw is −yaw in FLU.
    roll, pitch, yaw = frd_to_flu(2.0, 5.0, 30.0)
    assert math.isclose(pitch, math.radians(-5.0)) and math.isclose(yaw, math.radians(-30.0))
    assert math.isclose(roll, math.radians(2.0))
    back = flu_to_frd(roll, pitch, yaw)
    assert np.allclose(back, (2.0, 5.0, 30.0))
    R = rpy_to_matrix(0.0, pitch, 0.0)
    assert (R @ [1.0, 0, 0])[2] > 0  # bow up: the body's x axis points up in map
