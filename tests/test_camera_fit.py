"""The 8-marker refractive camera fit: exact recovery, Monte-Carlo accuracy, clicks, diagnosis."""

from __future__ import annotations

import math

import numpy as np
import pytest

from evls.optics.camera import RefractiveCamera, look_down_rotation
from evls.optics.camera_fit import (
    CameraFitError,
    camera_pose_error,
    cast_to_plane,
    fit_camera,
)
from evls.optics.lens import Lens
from evls.optics.markers import MARKER_NAMES, MarkerSpec

LENS = Lens("fisheye", (1920, 1080), K=[[647, 0, 961.3], [0, 647, 538.2], [0, 0, 1]],
            D=[0.021, -0.006, 0.0015, -0.0003])
CORNERS = [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
WORLD = np.array([(x, y, 0.0) for x, y in CORNERS] + [(x, y, -1.0) for x, y in CORNERS])

# (tilt deg, tilt azimuth deg, centre): on the axis, Naraha-like, and hung off to the side.
RIGS = [
    (0.0, 0.0, (0.0, 0.0, 3.0)),
    (2.0, 30.0, (0.05, -0.03, 3.0)),
    (12.0, 135.0, (0.6, -0.6, 3.1)),
    (22.0, 0.0, (-1.2, 0.0, 3.2)),
    (25.0, 200.0, (0.8, 0.9, 3.0)),
]


def make_camera(tilt_deg: float, az_deg: float, centre: tuple[float, float, float],
                n: float = 1.333) -> RefractiveCamera:
    return RefractiveCamera(LENS, look_down_rotation(math.radians(tilt_deg), math.radians(az_deg)),
                            np.array(centre, dtype=float), n)


def markers_from(px: np.ndarray, world: np.ndarray = WORLD) -> list[MarkerSpec]:
    return [MarkerSpec(name, tuple(w), (float(p[0]), float(p[1])))
            for name, w, p in zip(MARKER_NAMES, world, px, strict=True)]


@pytest.mark.parametrize("rig", RIGS, ids=[f"tilt{r[0]:.0f}" for r in RIGS])
def test_exact_pixels_recover_the_pose(rig: tuple) -> None:
    cam = make_camera(*rig)
    fit = fit_camera(LENS, markers_from(cam.project(WORLD)))
    dc, dr = camera_pose_error(fit.camera, cam)
    assert fit.converged
    assert dc <= 1e-6 and dr <= 1e-6, (dc, dr)
    assert fit.rms_px < 1e-6 and fit.error_mm.max() < 1e-3
    assert fit.diagnose().ok


def test_initial_camera_is_used_and_fits_without_the_surface_four() -> None:
    cam = make_camera(*RIGS[1])
    ms = markers_from(cam.project(WORLD))
    start = make_camera(3.0, 0.0, (0.2, 0.1, 2.8))
    fit = fit_camera(LENS, ms, initial=start)
    assert max(camera_pose_error(fit.camera, cam)) < 1e-6
    # Only two surface markers clicked: the SQPnP start (apparent depths) still converges.
    partial = [m if m.name not in ("P1", "P3") else MarkerSpec(m.name, m.world) for m in ms]
    fit = fit_camera(LENS, partial)
    assert len(fit.markers) == 6 and max(camera_pose_error(fit.camera, cam)) < 1e-6


def test_refractive_index_and_water_level_can_be_fitted() -> None:
    cam = make_camera(*RIGS[1], n=1.343)
    ms = markers_from(cam.project(WORLD))
    fixed = fit_camera(LENS, ms)  # wrong n: the pose absorbs part of it, pixels do not fit
    fitted = fit_camera(LENS, ms, fit_n=True)
    assert fixed.rms_px > 0.1
    assert abs(fitted.n - 1.343) < 1e-9 and max(camera_pose_error(fitted.camera, cam)) < 1e-6
    # The refracting surface 20 mm above the markers' z = 0 (the floats sit 2 cm deep).
    level = 0.02
    cam_s = make_camera(*RIGS[1])
    cam_s = RefractiveCamera(LENS, cam_s.R_map_cam, cam_s.center - [0, 0, level])
    ms = markers_from(cam_s.project(WORLD - [0, 0, level]))
    fit = fit_camera(LENS, ms, fit_water_level=True)
    assert abs(fit.water_level_m - level) < 1e-9
    assert max(camera_pose_error(fit.camera, cam_s)) < 1e-6


def test_residual_mm_is_the_miss_in_the_markers_own_plane() -> None:
    cam = make_camera(*RIGS[2])
    px = cam.project(WORLD)
    # Mark P3' 10 mm off in x in the world: its pixel then looks 10 mm off once the pose is
    # held fixed (a fit from the exact camera, one iteration-free check through cast_to_plane).
    hit = cast_to_plane(cam, px, WORLD[:, 2])
    assert np.abs(hit - WORLD).max() < 1e-9
    moved = WORLD.copy()
    moved[6, 0] += 0.010
    fit = fit_camera(LENS, markers_from(px, moved))
    assert fit.error_mm[6] == max(fit.error_mm) and 2.0 < fit.error_mm[6] < 10.0


def test_monte_carlo_accuracy_over_the_tank() -> None:
    """σ = 0.2 px marker noise, 50 trials: camera centre error and LED ray-cast error."""
    cam = make_camera(*RIGS[1])
    px = cam.project(WORLD)
    xs = np.arange(-2.5, 2.51, 0.25)
    X, Y = np.meshgrid(xs, xs)
    inside = np.hypot(X, Y) <= 2.5
    depths = (0.0, 1.0, 2.5, 5.0)
    grid = np.vstack([np.c_[X[inside], Y[inside], np.full(inside.sum(), -d)] for d in depths])
    grid_px = cam.project(grid)
    rng = np.random.default_rng(2024)
    centre_err, ang_err, errs = [], [], []
    for _ in range(50):
        fit = fit_camera(LENS, markers_from(px + rng.normal(0.0, 0.2, px.shape)))
        assert fit.converged
        dc, dr = camera_pose_error(fit.camera, cam)
        centre_err.append(dc)
        ang_err.append(dr)
        hit = cast_to_plane(fit.camera, grid_px, grid[:, 2])
        errs.append(np.hypot(*(hit[:, :2] - grid[:, :2]).T))
    E = np.array(errs) * 1e3
    c_mm = np.array(centre_err) * 1e3
    print(f"\ncamera centre error: mean {c_mm.mean():.2f} mm, max {c_mm.max():.2f} mm; "
          f"rotation mean {np.degrees(np.mean(ang_err)):.4f}°")
    print(f"ray-cast error, whole tank (r ≤ 2.5 m, 0–5 m): mean {E.mean():.2f} mm, "
          f"p95 {np.percentile(E, 95):.2f} mm, max {E.max():.2f} mm")
    for d in depths:
        sel = grid[:, 2] == -d
        print(f"  depth {d:3.1f} m: mean {E[:, sel].mean():.2f} mm, "
              f"p95 {np.percentile(E[:, sel], 95):.2f} mm")
    assert c_mm.mean() < 8.0 and c_mm.max() < 25.0
    assert E.mean() < 3.0
    assert E[:, grid[:, 2] == 0.0].mean() < 2.0


@pytest.mark.parametrize("rig", [RIGS[0], RIGS[3]], ids=["axis", "tilted"])
def test_converges_from_operator_clicks(rig: tuple) -> None:
    cam = make_camera(*rig)
    px = cam.project(WORLD)
    rng = np.random.default_rng(7)
    for _ in range(4):
        fit = fit_camera(LENS, markers_from(px + rng.uniform(-3.0, 3.0, px.shape)))
        dc, dr = camera_pose_error(fit.camera, cam)
        assert fit.converged and fit.rms_px < 3.0
        assert dc < 0.2 and math.degrees(dr) < 2.0, (dc, math.degrees(dr))


def test_noisy_clicks_are_diagnosed_as_noisy_not_as_a_swap() -> None:
    cam = make_camera(*RIGS[1])
    px = cam.project(WORLD)
    rng = np.random.default_rng(0)
    fit = fit_camera(LENS, markers_from(px + rng.uniform(-3.0, 3.0, px.shape)))
    d = fit.diagnose()
    assert not d.ok and d.swapped is None and d.outlier is None
    assert "noisy" in str(d)


@pytest.mark.parametrize("pair", [(1, 2), (5, 6), (0, 4)], ids=["P2-P3", "P2'-P3'", "P1-P1'"])
def test_a_swapped_pair_is_diagnosed(pair: tuple[int, int]) -> None:
    cam = make_camera(*RIGS[1])
    px = cam.project(WORLD) + np.random.default_rng(1).normal(0.0, 0.2, (8, 2))
    i, j = pair
    px[[i, j]] = px[[j, i]]
    fit = fit_camera(LENS, markers_from(px))
    d = fit.diagnose()
    print(d)
    assert not d.ok
    assert d.swapped == (MARKER_NAMES[i], MARKER_NAMES[j])
    assert f"{MARKER_NAMES[i]} and {MARKER_NAMES[j]} look swapped" in str(d)


def test_one_bad_click_is_named() -> None:
    cam = make_camera(*RIGS[2])
    px = cam.project(WORLD) + np.random.default_rng(3).normal(0.0, 0.2, (8, 2))
    px[7] += (7.0, -5.0)  # P4' clicked 8.6 px off
    d = fit_camera(LENS, markers_from(px)).diagnose()
    print(d)
    assert d.outlier == "P4'" and abs(d.outlier_px - math.hypot(7, 5)) < 1.0
    assert str(d).startswith("P4' is off by 8.")


def test_too_few_markers_is_an_error() -> None:
    cam = make_camera(*RIGS[0])
    ms = markers_from(cam.project(WORLD))
    with pytest.raises(CameraFitError, match="at least 4"):
        fit_camera(LENS, [m if i < 3 else MarkerSpec(m.name, m.world) for i, m in enumerate(ms)])
