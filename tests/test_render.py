"""The simulated camera: exact LED geometry, honest photometry, disturbances, determinism.

Frames are rendered at 960×540 (a lens scaled from the 1080p default) to keep the file fast; one
test checks the LED centroids at the full 1920×1080 as well.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
import pytest

from evls.optics.camera import RefractiveCamera, look_down_rotation
from evls.optics.lens import Lens
from evls.sim.render import Pose, Renderer
from evls.sim.scene import SCENARIOS, Scenario, make_scene

Frame = npt.NDArray[np.uint8]


def make_camera(scenario: Scenario, width: int = 960) -> RefractiveCamera:
    """The default 170° fisheye (1080p: fx = fy = 647 px), scaled to ``width`` px, on the
    scenario's camera rig."""
    s = width / 1920
    lens = Lens(
        "fisheye",
        (width, round(1080 * s)),
        K=np.array([[647 * s, 0, 961.3 * s], [0, 647 * s, 538.2 * s], [0, 0, 1]]),
        D=np.array([0.021, -0.006, 0.0015, -0.0003]),
    )
    rig = scenario.camera
    R = look_down_rotation(math.radians(rig.tilt_deg), math.radians(rig.tilt_azimuth_deg),
                           math.radians(rig.yaw_deg))
    return RefractiveCamera(lens, R, np.array(rig.position, dtype=float))


def make_renderer(name: str, width: int = 960, seed: int = 1) -> Renderer:
    scenario = SCENARIOS[name]
    return Renderer(make_scene(scenario, seed), scenario, make_camera(scenario, width), seed=seed)


@pytest.fixture(scope="module")
def clean() -> Renderer:
    return make_renderer("clean")


@pytest.fixture(scope="module")
def naraha() -> Renderer:
    return make_renderer("naraha")


# Poses (x, y, z, yaw, roll, pitch) at 0.5, 2.5 and 4.4 m, clear of the markers' columns.
POSES: list[Pose] = [
    (0.0, 0.0, -0.5, 0.0, 0.0, 0.0),
    (0.4, -0.3, -0.5, 1.0, 0.08, -0.05),
    (-1.6, 0.3, -0.5, 2.5, -0.05, 0.10),
    (0.5, 0.5, -2.5, -0.7, 0.10, 0.05),
    (1.7, -0.2, -2.5, 3.0, 0.0, -0.08),
    (-0.2, -1.5, -2.5, 1.9, -0.10, 0.0),
    (0.3, -0.6, -4.4, 0.3, 0.05, 0.10),
    (-1.2, 0.0, -4.4, -2.2, -0.08, -0.04),
    (0.0, 1.6, -4.4, 1.2, 0.10, 0.10),
]


def led_signal(frame: Frame, background: Frame, truth: npt.NDArray[np.float64], channel: int,
               radius: int) -> tuple[npt.NDArray[np.float64], float, int]:
    """Intensity-weighted centroid (px), summed signal (DN) and peak (DN) of one LED.

    A simple detector: in a square window around ``truth``, the background-subtracted pixels
    dominated by ``channel`` (2 = red, 1 = green, BGR) weigh by their signal in that channel.
    """
    x0, y0 = round(float(truth[0])), round(float(truth[1]))
    sl = np.s_[y0 - radius:y0 + radius + 1, x0 - radius:x0 + radius + 1]
    diff = frame[sl].astype(np.int32) - background[sl].astype(np.int32)
    sig = diff[..., channel]
    others = np.max(np.delete(diff, channel, axis=2), axis=2)
    w = np.where((sig > others) & (sig > 0), sig, 0).astype(np.float64)
    yy, xx = np.mgrid[sl]
    total = float(w.sum())
    if total == 0:
        return np.full(2, np.nan), 0.0, 0
    c = np.array([(w * xx).sum() / total, (w * yy).sum() / total])
    return c, total, int(sig.max())


def led_errors(r: Renderer, pose: Pose, t: float = 1.0) -> tuple[float, float]:
    """Distances (px) of the rendered red and green centroids from ``led_centres_px``."""
    on = r.render(t, pose)
    off = r.render(t, pose, red_on=False, green_on=False)  # same t and seed: same noise
    red, green = r.led_centres_px(pose)
    radius = int(min(12 * r.width / 960, 0.45 * float(np.linalg.norm(red - green))))
    c_red, _, _ = led_signal(on, off, red, 2, radius)
    c_green, _, _ = led_signal(on, off, green, 1, radius)
    return float(np.linalg.norm(c_red - red)), float(np.linalg.norm(c_green - green))


# ----------------------------------------------------------------------------- geometry


def test_led_centroids_land_on_the_projected_strip_centres(clean: Renderer) -> None:
    errors = np.array([led_errors(clean, pose, t=1.0 + k) for k, pose in enumerate(POSES)])
    # INTERFACES-level criterion: 0.5 px. Measured: max ≈ 0.06 px, mean ≈ 0.02 px.
    assert errors.max() < 0.5
    assert errors.max() < 0.15
    assert errors.mean() < 0.06


def test_led_centroids_at_full_resolution_and_on_a_tilted_camera() -> None:
    for name, width, poses in (("clean", 1920, POSES[::2]), ("tilted", 960, POSES[1::2])):
        r = make_renderer(name, width)
        errors = np.array([led_errors(r, pose) for pose in poses])
        assert errors.max() < 0.15, (name, errors)


def test_marker_centres_are_the_camera_projection(clean: Renderer) -> None:
    px = clean.marker_centres_px()
    assert sorted(px) == sorted(m.name for m in clean.scene.markers)
    for m in clean.scene.markers:
        np.testing.assert_allclose(px[m.name], clean.camera.project([m.world])[0], atol=1e-9)


def test_frame_size_follows_the_lens() -> None:
    r = make_renderer("clean", 640)
    img = r.render(0.0, POSES[0])
    assert img.shape == (360, 640, 3)
    assert img.dtype == np.uint8


# ----------------------------------------------------------------------------- photometry


def test_red_led_dims_with_depth_but_stays_detectable(clean: Renderer) -> None:
    def red_at(depth: float) -> tuple[float, int, int]:
        pose: Pose = (0.3, -0.2, -depth, 0.4, 0.0, 0.0)
        on = clean.render(2.0, pose)
        off = clean.render(2.0, pose, red_on=False, green_on=False)
        red, _ = clean.led_centres_px(pose)
        _, total, peak = led_signal(on, off, red, 2, 6)
        x, y = (round(float(v)) for v in red)
        return total, peak, int(on[y - 2:y + 3, x - 2:x + 3, 2].max())

    shallow, deep = red_at(0.5), red_at(4.4)
    assert deep[0] < 0.5 * shallow[0]  # absorbed (0.35 /m in red)
    assert shallow[2] == 255  # the core saturates near the surface
    assert deep[1] > 25  # still far above the noise (σ = 2 DN) at 4.4 m
    assert deep[2] < 255


def test_hidden_led_leaves_no_red_strip(clean: Renderer) -> None:
    pose: Pose = (0.4, -0.3, -1.5, 1.0, 0.05, 0.0)
    red, green = clean.led_centres_px(pose)

    def reddish(img: Frame) -> int:
        x, y = (round(float(v)) for v in red)
        win = img[y - 8:y + 9, x - 8:x + 9].astype(np.int32)
        return int(np.sum(win[..., 2] - np.maximum(win[..., 0], win[..., 1]) > 25))

    assert reddish(clean.render(3.0, pose)) > 5
    hidden = clean.render(3.0, pose, red_on=False)
    assert reddish(hidden) == 0
    x, y = (round(float(v)) for v in green)  # the green LED is still there
    assert hidden[y - 3:y + 4, x - 3:x + 4, 1].max() > 150


# ----------------------------------------------------------------------------- determinism


def test_same_seed_and_time_give_the_same_frame(clean: Renderer) -> None:
    pose = POSES[3]
    a = clean.render(4.0, pose)
    assert np.array_equal(a, clean.render(4.0, pose))
    assert np.array_equal(a, make_renderer("clean", seed=1).render(4.0, pose))
    other = make_renderer("clean", seed=2).render(4.0, pose)
    assert not np.array_equal(a, other)  # different noise
    assert not np.array_equal(a, clean.render(4.0 + 1 / 15, pose))  # next frame: new noise
    noise = a.astype(np.int32) - clean.background.astype(np.int32)
    assert 1.7 < float(np.std(noise[380:480, 60:200])) < 2.3  # σ = 2 DN in "clean"


# ----------------------------------------------------------------------------- disturbances


def test_naraha_has_the_tape_and_glare(naraha: Renderer) -> None:
    img = naraha.render(20.0, POSES[4]).astype(np.int32)
    assert naraha.scene.tape is not None
    (x0, y0), (x1, y1) = naraha.scene.tape
    s = np.linspace(0.05, 0.95, 400)
    line = np.stack([x0 + s * (x1 - x0), y0 + s * (y1 - y0), np.full_like(s, 0.002)], axis=1)
    px = np.round(naraha.camera.project(line)).astype(int)
    b, g, r = (img[px[:, 1], px[:, 0], c] for c in range(3))
    strongly_red = (r > 60) & (r - np.maximum(g, b) > 40)
    white = np.minimum(np.minimum(r, g), b) > 80
    assert strongly_red.sum() > 100  # half the bands are red...
    assert white.sum() > 60  # ...and the rest white (or under a glint)
    saturated_white = np.all(img >= 250, axis=2)
    assert saturated_white.sum() > 50  # glare: specular images of the ceiling lights
    assert not saturated_white[:, :150].any()  # only on the water, not on the hall floor


def test_glare_drifts_and_ripple_shimmers_the_bottom_markers(naraha: Renderer) -> None:
    pose = POSES[4]
    a = naraha.render(10.0, pose).astype(np.int32)
    b = naraha.render(12.0, pose).astype(np.int32)
    sat_a = np.all(a >= 250, axis=2)
    sat_b = np.all(b >= 250, axis=2)
    assert (sat_a != sat_b).sum() > 20
    # A bottom marker seen through the rippled surface moves a little from frame to frame.
    name = "P2'"
    cx, cy = naraha.marker_centres_px()[name]
    centres = []
    for t in (10.0, 10.3, 10.6):
        img = naraha.render(t, pose).astype(np.float64)
        sl = np.s_[int(cy) - 30:int(cy) + 31, int(cx) - 30:int(cx) + 31]
        blue = np.clip(img[sl][..., 0] - img[sl][..., 2] - 30.0, 0.0, None)
        yy, xx = np.mgrid[sl]
        centres.append([(blue * xx).sum() / blue.sum(), (blue * yy).sum() / blue.sum()])
    spread = np.ptp(np.array(centres), axis=0).max()
    assert 0.005 < spread < 3.0


def test_ripple_moves_the_leds_honestly(naraha: Renderer) -> None:
    pose: Pose = (0.4, -0.3, -3.0, 1.0, 0.0, 0.0)
    red, _ = naraha.led_centres_px(pose)
    centres = []
    for t in np.linspace(5.0, 6.0, 6):
        on = naraha.render(float(t), pose)
        off = naraha.render(float(t), pose, red_on=False, green_on=False)
        c, _, _ = led_signal(on, off, red, 2, 6)
        centres.append(c)
    dev = np.linalg.norm(np.array(centres) - red, axis=1)
    # 0.5° RMS slope at 3 m deep: a few mm, i.e. a fraction of a pixel to ~2 px at 960 px.
    assert dev.max() < 3.0
    assert np.ptp(dev) > 0.01
