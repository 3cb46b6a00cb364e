"""Disc-marker refinement: sub-pixel centres with the perspective/refraction bias removed."""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np
import pytest

from evls.optics.camera import RefractiveCamera, look_down_rotation
from evls.optics.camera_fit import camera_pose_error
from evls.optics.disc import MarkerAverager, disc_image, refine_disc, refine_markers
from evls.optics.lens import Lens
from evls.optics.markers import MARKER_NAMES, MarkerSpec

LENS = Lens("fisheye", (1920, 1080), K=[[647, 0, 961.3], [0, 647, 538.2], [0, 0, 1]],
            D=[0.021, -0.006, 0.0015, -0.0003])
CORNERS = [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
WORLD = np.array([(x, y, 0.0) for x, y in CORNERS] + [(x, y, -1.0) for x, y in CORNERS])
CAMERAS = {
    "axis": RefractiveCamera(LENS, look_down_rotation(), np.array([0.0, 0.0, 3.0])),
    "tilted": RefractiveCamera(LENS, look_down_rotation(math.radians(22), 0.0),
                               np.array([-1.2, 0.0, 3.2])),
}
GREY = np.array([110.0, 112.0, 108.0])  # BGR background
BLUE = np.array([200.0, 70.0, 45.0])  # BGR disc
DIAMETER = 0.3


def render(cam: RefractiveCamera, centres: np.ndarray, ss: int = 6, noise: float = 2.0,
           seed: int = 0) -> np.ndarray:
    """Horizontal blue discs on grey by supersampled inverse mapping: each sub-pixel's ray is
    cast (refracted for discs below the surface) to the disc's plane and tested against the
    circle. Deeper discs are painted first, so a disc nearer the camera hides them. Then the
    lens blur (σ 0.7 px, symmetric) and sensor noise."""
    img = np.broadcast_to(GREY, (1080, 1920, 3)).copy()
    o = (np.arange(ss) + 0.5) / ss - 0.5
    for w in sorted(np.asarray(centres, float), key=lambda c: c[2]):
        b = disc_image(cam, w, DIAMETER)[0]
        x0, y0 = np.floor(b.min(axis=0)).astype(int) - 2
        x1, y1 = np.ceil(b.max(axis=0)).astype(int) + 2
        ys, xs = np.mgrid[y0:y1 + 1, x0:x1 + 1]
        shape = (*ys.shape, ss, ss)
        sx = np.broadcast_to(xs[..., None, None] + o[None, None, None, :], shape)
        sy = np.broadcast_to(ys[..., None, None] + o[None, None, :, None], shape)
        P = cam.point_at_height(np.c_[sx.ravel(), sy.ravel()], w[2])
        inside = np.hypot(P[:, 0] - w[0], P[:, 1] - w[1]) <= DIAMETER / 2
        cov = inside.reshape(shape).mean(axis=(-1, -2))[..., None]
        patch = img[y0:y1 + 1, x0:x1 + 1]
        img[y0:y1 + 1, x0:x1 + 1] = patch * (1.0 - cov) + BLUE * cov
    img = cv2.GaussianBlur(img, (0, 0), 0.7)
    img += np.random.default_rng(seed).normal(0.0, noise, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def separate() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per camera: an image of the four surface discs and one of the four bottom discs (in
    this layout a disc and the one below it image ~1 px apart; see the neighbour test)."""
    return {name: (render(cam, WORLD[:4], seed=1), render(cam, WORLD[4:], seed=2))
            for name, cam in CAMERAS.items()}


@pytest.mark.parametrize("name", list(CAMERAS))
def test_refined_centre_within_a_tenth_of_a_pixel(name: str, separate) -> None:
    cam = CAMERAS[name]
    true = cam.project(WORLD)
    print(f"\n{name}: marker  raw-centroid error  refined error  bias (px)")
    for k, w in enumerate(WORLD):
        img = separate[name][0 if k < 4 else 1]
        fit = refine_disc(img, true[k] + (1.5, -1.0), cam, w, DIAMETER)
        assert fit is not None
        raw = float(np.hypot(*(np.array(fit.centroid_px) - true[k])))
        ref = float(np.hypot(*(np.array(fit.center_px) - true[k])))
        bias = float(np.hypot(*fit.bias_px))
        print(f"  {MARKER_NAMES[k]:4s} {raw:10.3f} {ref:14.3f} {bias:12.3f}")
        assert ref < 0.1
        assert raw > 0.15 and raw > ref + 0.1  # the bias is real, and removed
        assert fit.quality > 0.8
        assert fit.predicted_area_px == pytest.approx(fit.area_px, rel=0.03)


def test_a_click_five_pixels_off_still_refines(separate) -> None:
    cam = CAMERAS["tilted"]
    true = cam.project(WORLD)
    for k in (0, 6):
        img = separate["tilted"][0 if k < 4 else 1]
        a = refine_disc(img, true[k], cam, WORLD[k])
        for off in ((5.0, 0.0), (-3.5, 3.5), (0.0, -5.0)):
            b = refine_disc(img, true[k] + off, cam, WORLD[k])
            assert a is not None and b is not None
            assert np.hypot(*(np.array(a.center_px) - b.center_px)) < 0.01


def test_no_disc_gives_none_with_a_reason(separate) -> None:
    cam = CAMERAS["axis"]
    img = separate["axis"][0]
    why: list[str] = []
    assert refine_disc(img, (300.0, 300.0), cam, WORLD[0], reasons=why) is None
    assert why and "no blue" in why[0]
    # A click 50 px from the nearest disc's edge is not "near" it.
    true = cam.project(WORLD[:1])[0]
    r = float(np.max(np.hypot(*(disc_image(cam, WORLD[0], DIAMETER)[0] - true).T)))
    why.clear()
    assert refine_disc(img, true + np.array([r + 50.0, 0.0]), cam, WORLD[0], reasons=why) is None
    assert why


def test_without_a_camera_the_raw_centroid_is_returned(separate) -> None:
    cam = CAMERAS["axis"]
    true = cam.project(WORLD[:1])[0]
    fit = refine_disc(separate["axis"][0], true + np.array([2.0, 2.0]), None, WORLD[0])
    with_cam = refine_disc(separate["axis"][0], true + np.array([2.0, 2.0]), cam, WORLD[0])
    assert fit is not None and with_cam is not None
    assert fit.bias_px == (0.0, 0.0) and fit.center_px == fit.centroid_px
    assert np.hypot(*(np.array(fit.centroid_px) - with_cam.centroid_px)) < 0.05
    assert fit.quality > 0.8


@pytest.fixture(scope="module")
def together() -> np.ndarray:
    """All eight discs in one frame from the tilted camera: P1'/P4' are partly hidden behind
    P1/P4, P2'/P3' touch P2/P3."""
    return render(CAMERAS["tilted"], WORLD, seed=3)


def test_neighbouring_and_hidden_discs(together: np.ndarray) -> None:
    cam = CAMERAS["tilted"]
    true = cam.project(WORLD)
    others = [(w, DIAMETER) for w in WORLD]
    for k, w in enumerate(WORLD):
        fit = refine_disc(together, true[k] + (2.0, 1.0), cam, w, others=others)
        assert fit is not None
        err = float(np.hypot(*(np.array(fit.center_px) - true[k])))
        print(f"{MARKER_NAMES[k]}: raw {np.hypot(*(np.array(fit.centroid_px) - true[k])):.3f} "
              f"px, refined {err:.3f} px")
        assert err < 0.1
    # Without the neighbours, the merged blob of P1 + P1' is taken for one disc.
    alone = refine_disc(together, true[4], cam, WORLD[4])
    assert alone is None or np.hypot(*(np.array(alone.center_px) - true[4])) > 1.0


def test_refine_markers_converges_from_clicks(together: np.ndarray) -> None:
    cam = CAMERAS["tilted"]
    true = cam.project(WORLD)
    clicks = true + np.random.default_rng(5).uniform(-5.0, 5.0, true.shape)
    ms = [MarkerSpec(n, tuple(w), (float(p[0]), float(p[1])))
          for n, w, p in zip(MARKER_NAMES, WORLD, clicks, strict=True)]
    refined, fit = refine_markers(together, ms, LENS, iterations=2)
    err = np.hypot(*(np.array([m.pixel for m in refined]) - true).T)
    dc, dr = camera_pose_error(fit.camera, cam)
    print(f"\nrefine_markers: pixel errors {np.round(err, 3)}, camera centre {dc * 1e3:.2f} mm, "
          f"rotation {math.degrees(dr):.4f}°, RMS {fit.rms_px:.3f} px")
    assert err.max() < 0.1
    assert dc < 3e-3 and fit.diagnose().ok


@pytest.fixture(scope="module")
def half_res() -> tuple[Any, Lens, RefractiveCamera, Any]:
    """The simulator's clean tank at 960×540 (keeps the renderer's set-up short): scene, lens,
    camera and renderer."""
    render_mod = pytest.importorskip("evls.sim.render")
    from evls.sim.scene import SCENARIOS, make_scene

    scenario = SCENARIOS["clean"]
    scene = make_scene(scenario, 1)
    rig = scenario.camera
    s = 0.5
    lens = Lens("fisheye", (960, 540), K=[[647 * s, 0, 961.3 * s], [0, 647 * s, 538.2 * s],
                                          [0, 0, 1]], D=[0.021, -0.006, 0.0015, -0.0003])
    cam = RefractiveCamera(lens, look_down_rotation(math.radians(rig.tilt_deg),
                                                    math.radians(rig.tilt_azimuth_deg),
                                                    math.radians(rig.yaw_deg)),
                           np.array(rig.position, dtype=float), scene.water_n)
    return scene, lens, cam, render_mod.Renderer(scene, scenario, cam, seed=1)


def test_on_the_simulator_frames(half_res: tuple[Any, Lens, RefractiveCamera, Any]
                                 ) -> None:
    scene, lens, cam, renderer = half_res
    frame = renderer.render(0.0, (0.0, 0.3, -2.5, 0.5, 0.0, 0.0))
    true = renderer.marker_centres_px()
    rng = np.random.default_rng(0)
    ms = [MarkerSpec(m.name, m.world, tuple(float(v) for v in true[m.name] + rng.uniform(-2, 2, 2)))
          for m in scene.markers]
    refined, fit = refine_markers(frame, ms, lens, scene.water_n,
                                  diameter_m=scene.markers[0].diameter_m)
    err = np.array([np.hypot(*(np.array(m.pixel) - true[m.name])) for m in refined])
    dc, _ = camera_pose_error(fit.camera, cam)
    print(f"\nrenderer 960×540: pixel errors {np.round(err, 3)}, camera centre {dc * 1e3:.2f} mm")
    assert err.max() < 0.3 and dc < 5e-3


def test_averager_ignores_the_vehicle_passing_over_a_lower_disc(
        half_res: tuple[Any, Lens, RefractiveCamera, Any]) -> None:
    """Over the frames the markers are averaged on, the vehicle (shallow, above the hanging
    square) hovers over P3' and covers part of it on 12 of 16: the averaged centre stays on
    the disc (the median over the frames of typical area was 2.9 px off here, 7 px on a dive).
    """
    scene, lens, _, renderer = half_res
    true = renderer.marker_centres_px()
    ms = [MarkerSpec(m.name, m.world, tuple(float(v) for v in true[m.name] + 1.5))
          for m in scene.markers]
    avg = MarkerAverager(ms, lens, scene.water_n, diameter_m=scene.markers[0].diameter_m)
    for k in range(16):
        # Clear of P3' (1, 1, −1) on the first 4 frames, then over it, 0.4 m deep.
        x = 0.4 if k < 4 else 0.9 + 0.01 * k
        avg.add(renderer.render(0.1 * k, (x, 0.95, -0.4, 0.3, 0.0, 0.0)))
    refined, fit = avg.result()
    got = {m.name: m.pixel for m in refined}
    err = float(np.hypot(*(np.array(got["P3'"]) - true["P3'"])))
    print(f"\nP3' averaged centre off by {err:.3f} px; fit RMS {fit.rms_px:.3f} px")
    assert err < 0.3
    assert fit.rms_px < 0.3
