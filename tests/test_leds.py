"""LED detector and tracker (evls.vision.leds) on frames from the simulator's renderer.

Truth is the renderer's own: ``Renderer.led_centres_px`` projects the strip centres through
the flat surface; with ripple the surface moves the image (up to ~1–2 px at depth), so the
naraha checks also trace the strip centres through the rippled surface (``_rippled_truth``)
and compare with that, tightly. "Visible" is decided from the scene's geometry: a strip whose
image (grown by 3 px) meets the tape's image or white saturation (glare) is not visible.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator

import cv2
import numpy as np
import numpy.typing as npt
import pytest

from evls.geometry import rpy_to_matrix
from evls.optics.refraction import refract
from evls.sim.render import Pose, Renderer, Ripple, VehicleLook
from evls.sim.scene import SCENARIOS, make_scene
from evls.sim.simulate import sim_camera
from evls.sim.trajectory import Trajectory
from evls.vision.leds import Detections, ExpectedLeds, LedTracker, TrackerSettings

FloatArray = npt.NDArray[np.float64]

pytestmark = pytest.mark.slow


# ----------------------------------------------------------------------------- helpers


def _renderer(name: str, seed: int) -> Renderer:
    scenario = SCENARIOS[name]
    return Renderer(make_scene(scenario, seed), scenario, sim_camera(scenario), VehicleLook(),
                    seed)


@pytest.fixture(scope="module")
def clean() -> Iterator[Renderer]:
    yield _renderer("clean", 1)


@pytest.fixture(scope="module")
def naraha() -> Iterator[Renderer]:
    yield _renderer("naraha", 1)


@pytest.fixture(scope="module")
def tape_mask(naraha: Renderer) -> npt.NDArray[np.uint8]:
    """The tape's image (flat surface), 0/1, drawn from the scene's tape geometry."""
    r = naraha
    m = np.zeros((r.height, r.width), np.uint8)
    assert r.scene.tape is not None
    (x0, y0), (x1, y1) = r.scene.tape
    a = np.array([x1 - x0, y1 - y0])
    length = float(np.linalg.norm(a))
    a /= length
    n = np.array([-a[1], a[0]])
    hw = r.scene.tape_width_m / 2
    s = np.linspace(0.0, length, max(2, int(length / 0.02)))
    for s0, s1 in itertools.pairwise(s):
        quad = [np.r_[np.array([x0, y0]) + ss * a + sg * hw * n, 0.002]
                for ss, sg in ((s0, 1), (s1, 1), (s1, -1), (s0, -1))]
        px = r.camera.project(np.array(quad))
        cv2.fillConvexPoly(m, np.round(px * 16).astype(np.int32), 1, cv2.LINE_8, 4)
    return m


def _pose(traj: Trajectory, t: float) -> Pose:
    p = traj.poses([t])
    return (float(p.x[0]), float(p.y[0]), float(p.z[0]), float(p.yaw[0]), float(p.roll[0]),
            float(p.pitch[0]))


def _ripple_of(r: Renderer) -> Ripple | None:
    """The renderer's water surface (a private attribute: None if it is not there)."""
    ripple = getattr(r, "_ripple", None)
    return ripple if isinstance(ripple, Ripple) else None


def _tol(r: Renderer) -> float:
    """Error allowed against :func:`_rippled_truth`, px: tight when the ripple is traced."""
    return 1.0 if _ripple_of(r) is not None else 2.0


def _rippled_truth(r: Renderer, t: float, pose: Pose) -> tuple[FloatArray, FloatArray]:
    """Where the strip centres appear through the rippled surface at time t (raw px).

    Fixed-point iteration: trace the pixel's ray through the rippled surface to the strip's
    height, project that point through the flat surface, and move the pixel by the miss.
    Falls back to the flat-surface truth if the renderer has no ripple.
    """
    flat = r.led_centres_px(pose)
    ripple = _ripple_of(r)
    if ripple is None:
        return flat
    x, y, z, yaw, roll, pitch = pose
    R = rpy_to_matrix(roll, pitch, yaw)
    C = np.asarray(r.camera.center, dtype=float)
    out = []
    for centre, p0 in zip((r.look.led_red, r.look.led_green), flat, strict=True):
        X = np.array([x, y, z]) + R @ np.array(centre)
        p = np.array(p0, dtype=float)
        for _ in range(6):
            v = r.camera.rays(p[None, :])
            S = C - (C[2] / v[:, 2])[:, None] * v
            S[:, 2] = 0.0
            w = refract(v, ripple.normals(S[:, 0], S[:, 1], t), 1.0 / r.camera.n)
            hit = S + ((X[2] - S[:, 2]) / w[:, 2])[:, None] * w
            p = p + (p0 - r.camera.project(hit)[0])
        out.append(p)
    return out[0], out[1]


def _visible(r: Renderer, tape: npt.NDArray[np.uint8] | None, img: npt.NDArray[np.uint8],
             pose: Pose, colour: str, margin: int = 3) -> bool:
    """No tape and no glare within ``margin`` px of the strip's image."""
    lk = r.look
    c = np.array(lk.led_red if colour == "red" else lk.led_green)
    hw, hl = lk.strip_width_m / 2, lk.strip_length_m / 2
    corners = c + np.array([[hw, hl, 0], [hw, -hl, 0], [-hw, -hl, 0], [-hw, hl, 0]])
    x, y, z, yaw, roll, pitch = pose
    poly = r.camera.project(np.array([x, y, z]) + corners @ rpy_to_matrix(roll, pitch, yaw).T)
    x0, y0 = (np.floor(poly.min(axis=0)) - margin - 2).astype(int)
    x1, y1 = (np.ceil(poly.max(axis=0)) + margin + 3).astype(int)
    m = np.zeros((y1 - y0, x1 - x0), np.uint8)
    cv2.fillConvexPoly(m, np.round((poly - [x0, y0]) * 16).astype(np.int32), 1, cv2.LINE_8, 4)
    near = cv2.dilate(m, np.ones((2 * margin + 1,) * 2, np.uint8)) > 0
    if tape is not None and np.any(tape[y0:y1, x0:x1][near]):
        return False
    return not np.any(img[y0:y1, x0:x1].min(axis=2)[near] >= 235)


def _err(det: Detections, colour: str, truth: FloatArray) -> float:
    b = det.red if colour == "red" else det.green
    assert b is not None
    return float(np.hypot(*(np.asarray(b.px) - truth)))


def _next_to_tape(r: Renderer, depth: float, dist_px: float, frac: float) -> Pose:
    """A pose whose red strip centre appears ``dist_px`` from the tape's image centre line,
    the vehicle pointing at the tape (so the strips lie parallel to it, the green behind)."""
    assert r.scene.tape is not None
    (x0, y0), (x1, y1) = r.scene.tape
    s = np.linspace(0.0, 1.0, 401)
    line = np.stack([x0 + s * (x1 - x0), y0 + s * (y1 - y0), np.full_like(s, 0.002)], axis=1)
    px = r.camera.project(line)
    i = round(frac * 400)
    tang = px[i + 1] - px[i - 1]
    tang /= np.linalg.norm(tang)
    target = px[i] + dist_px * np.array([-tang[1], tang[0]])
    led = np.array(r.look.led_red)
    P = r.camera.point_at_height(target[None, :], np.array([-depth + led[2]]))[0]
    # Bow towards the tape: along the horizontal from P to its foot on the tape's line.
    a = np.array([x1 - x0, y1 - y0]) / math.hypot(x1 - x0, y1 - y0)
    foot = np.array([x0, y0]) + a * float(np.dot(P[:2] - [x0, y0], a))
    to_tape = foot - P[:2]
    yaw = math.atan2(to_tape[1], to_tape[0])
    p = P - rpy_to_matrix(0.0, 0.0, yaw) @ led
    return (float(p[0]), float(p[1]), -depth, yaw, 0.0, 0.0)


# ----------------------------------------------------------------------------- clean water


def test_clean_trajectory_subpixel(clean: Renderer) -> None:
    """60 frames, 1 s apart, over the whole depth cycle: both LEDs every time, ≤ 0.3 px."""
    traj = Trajectory(1, 60.0)
    tracker = LedTracker()
    errs: list[float] = []
    depths: list[float] = []
    for t in np.arange(0.5, 60.0, 1.0):
        pose = _pose(traj, float(t))
        det = tracker.detect(float(t), clean.render(float(t), pose))
        assert det.both, det.reason
        red, green = clean.led_centres_px(pose)
        errs += [_err(det, "red", red), _err(det, "green", green)]
        depths.append(-pose[2])
    assert max(depths) > 4.0 and min(depths) < 1.0
    e = np.array(errs)
    print(f"clean centroid error: mean {e.mean():.3f} px, max {e.max():.3f} px")
    assert e.max() <= 0.3
    assert e.mean() <= 0.1


def test_track_mode_is_used(clean: Renderer) -> None:
    """At 15 fps the first frame is searched, every later one tracked in small windows."""
    traj = Trajectory(2, 60.0)
    tracker = LedTracker()
    modes = []
    for k in range(30):
        t = 30.0 + k / 15
        pose = _pose(traj, t)
        det = tracker.detect(t, clean.render(t, pose))
        assert det.both, det.reason
        red, green = clean.led_centres_px(pose)
        assert max(_err(det, "red", red), _err(det, "green", green)) <= 0.3
        modes.append(det.mode)
    assert modes[0] == "acquire"
    assert modes[1:] == ["track"] * 29


def test_red_hidden_then_back(clean: Renderer) -> None:
    """Red hidden: red=None, green still right; red back: found on that very frame."""
    traj = Trajectory(3, 60.0)
    tracker = LedTracker()
    for k in range(40):
        t = 10.0 + k / 15
        pose = _pose(traj, t)
        red_on = not 10 <= k < 28
        det = tracker.detect(t, clean.render(t, pose, red_on=red_on))
        red, green = clean.led_centres_px(pose)
        assert det.green is not None, (k, det.reason)
        assert _err(det, "green", green) <= 0.3
        assert det.mode == ("acquire" if k == 0 else "track")
        if red_on:
            assert det.red is not None, (k, det.reason)
            assert _err(det, "red", red) <= 0.3
        else:
            assert det.red is None, k
            assert "red" in det.reason


def test_both_hidden_then_one_back(clean: Renderer) -> None:
    """Both hidden: nothing reported; then the green alone is reported where it was."""
    traj = Trajectory(4, 60.0)
    tracker = LedTracker()
    for k in range(30):
        t = 20.0 + k / 15
        pose = _pose(traj, t)
        on = not 8 <= k < 20
        det = tracker.detect(t, clean.render(t, pose, red_on=on and k < 20, green_on=on))
        red, green = clean.led_centres_px(pose)
        if not on:
            assert det.red is None and det.green is None
        elif k >= 20:
            assert det.red is None
            assert det.green is not None, (k, det.reason)
            assert _err(det, "green", green) <= 0.3
        else:
            assert det.both
            assert _err(det, "red", red) <= 0.3


def test_lone_red_from_scratch_is_not_reported(clean: Renderer) -> None:
    """Without history, a red blob without a matching green is never reported."""
    pose = (0.4, -0.3, -1.5, 0.3, 0.0, 0.0)
    det = LedTracker().detect(0.0, clean.render(0.0, pose, green_on=False))
    assert det.red is None and det.green is None
    assert det.mode == "acquire"


def test_expected_leds_are_used(clean: Renderer) -> None:
    """The fusion's prediction starts tracking without a full-frame search, and its
    expected separation rejects a pair of the wrong size."""
    pose = (-0.6, 0.8, -2.5, 1.0, 0.0, 0.0)
    img = clean.render(0.0, pose)
    red, green = clean.led_centres_px(pose)
    sep = float(np.hypot(*(red - green)))
    good = ExpectedLeds(red_px=(red[0] + 2.0, red[1] - 1.5), green_px=(green[0] - 1.0, green[1]),
                        separation_px=sep, separation_tol_px=2.0, strip_length_px=0.4 * sep)
    det = LedTracker(expect=lambda t: good).detect(0.0, img)
    assert det.both and det.mode == "track"
    assert max(_err(det, "red", red), _err(det, "green", green)) <= 0.3
    wrong = ExpectedLeds(separation_px=1.5 * sep, separation_tol_px=2.0)
    det = LedTracker(expect=lambda t: wrong).detect(0.0, img)
    assert det.red is None and det.green is None
    assert "separation" in det.reason


def test_bad_input() -> None:
    with pytest.raises(ValueError):
        LedTracker().detect(0.0, np.zeros((10, 10), np.uint8))
    det = LedTracker().detect(0.0, np.zeros((270, 480, 3), np.uint8))
    assert det.red is None and det.green is None and det.centre_px is None


# ----------------------------------------------------------------------------- naraha


def test_naraha_sequence(naraha: Renderer, tape_mask: npt.NDArray[np.uint8]) -> None:
    """8 s at 15 fps with ripple, glare and the tape (the vehicle leaves from under it): every
    report is right (vs the rippled truth), and both LEDs are found on ≥ 99 % of the frames
    where both are visible."""
    traj = Trajectory(1, 60.0)
    tracker = LedTracker()
    both_visible = found = 0
    errs: list[float] = []
    flat_errs: list[float] = []
    modes = []
    for k in range(120):
        t = 13.0 + k / 15
        pose = _pose(traj, t)
        img = naraha.render(t, pose)
        det = tracker.detect(t, img)
        modes.append(det.mode)
        truth = _rippled_truth(naraha, t, pose)
        flat = naraha.led_centres_px(pose)
        for colour, tr, fl in zip(("red", "green"), truth, flat, strict=True):
            if (det.red if colour == "red" else det.green) is not None:
                errs.append(_err(det, colour, tr))
                flat_errs.append(_err(det, colour, fl))
        if (_visible(naraha, tape_mask, img, pose, "red")
                and _visible(naraha, tape_mask, img, pose, "green")):
            both_visible += 1
            found += det.both
    e, fe = np.array(errs), np.array(flat_errs)
    print(f"naraha: both found on {found}/{both_visible} visible frames; error vs rippled "
          f"truth mean {e.mean():.3f} max {e.max():.3f} px; vs flat truth max {fe.max():.2f}")
    # Never on the tape or glare; against the traced truth the ripple is accounted for.
    assert e.max() <= _tol(naraha)
    assert fe.max() <= 2.0
    assert both_visible >= 60  # the sequence does pass under the tape
    assert found >= 0.99 * both_visible
    # Searched only while lost under the tape, and on the frame the LEDs come out.
    assert modes.count("track") >= 60


def test_naraha_acquisition_from_scratch(naraha: Renderer,
                                         tape_mask: npt.NDArray[np.uint8]) -> None:
    """A fresh tracker on single frames (tape and glare in view) finds the right pair."""
    traj = Trajectory(2, 60.0)
    n = 0
    for t in np.linspace(2.0, 58.0, 9):
        pose = _pose(traj, float(t))
        img = naraha.render(float(t), pose)
        if not (_visible(naraha, tape_mask, img, pose, "red")
                and _visible(naraha, tape_mask, img, pose, "green")):
            continue
        det = LedTracker().detect(float(t), img)
        assert det.mode == "acquire"
        assert det.both, (t, det.reason)
        red, green = _rippled_truth(naraha, float(t), pose)
        assert max(_err(det, "red", red), _err(det, "green", green)) <= _tol(naraha)
        n += 1
    assert n >= 6


@pytest.mark.parametrize("depth", [0.4, 2.0, 4.4])
def test_next_to_the_tape(naraha: Renderer, tape_mask: npt.NDArray[np.uint8],
                          depth: float) -> None:
    """The red strip ~5 px from the tape's edge, parallel to it: found, from scratch and
    while tracking along the tape, and never pulled onto it."""
    checked = 0
    for frac in (0.35, 0.45, 0.55, 0.65, 0.3, 0.4, 0.5, 0.6):
        tracker = LedTracker()
        for k in range(6):
            t = 3.0 + k / 15
            pose = _next_to_tape(naraha, depth, 10.0, frac + 0.004 * k)
            img = naraha.render(t, pose)
            if not (_visible(naraha, tape_mask, img, pose, "red", 2)
                    and _visible(naraha, tape_mask, img, pose, "green", 2)):
                break  # glare over an LED here: try another stretch of the tape
            det = tracker.detect(t, img)
            assert det.both, (frac, k, det.reason)
            red, green = _rippled_truth(naraha, t, pose)
            assert max(_err(det, "red", red), _err(det, "green", green)) <= _tol(naraha)
            assert det.mode == ("acquire" if k == 0 else "track")
            checked += 1
        if checked >= 6:
            break
    assert checked >= 6


def test_settings_scale() -> None:
    s = TrackerSettings().scaled(0.5)
    assert s.coarse_factor == 1 and s.max_sep_px == 30.0 and s.window_px == 24
    assert s.max_width_px == TrackerSettings().max_width_px


def test_against_the_static_background_a_strip_touching_the_tape_is_measured(
        naraha: Renderer) -> None:
    """The red strip 6 px from the tape's centre line (its bloom over the tape's red band):
    against a window's single level the band and the strip run together and the tracker
    refuses most frames; against the static background built from frames with the vehicle
    elsewhere (glare and the vehicle left out) the band cancels, and the strip is measured
    right on ≥ 40 of the 48 frames (no-background: 16)."""
    from evls.vision.background import StaticBackground

    bgm = StaticBackground()
    for k in range(10):
        t = 0.5 + k
        img = naraha.render(t, (-1.5 + 0.1 * k, -1.2, -2.0, 0.3, 0.0, 0.0))
        bgm.add(img, LedTracker().detect(t, img))  # taken where an LED shows where it is
    bg = bgm.result()
    assert bg is not None
    found = frames = 0
    for frac in (0.3, 0.35, 0.4, 0.45, 0.5, 0.55, 0.6, 0.65):
        tracker = LedTracker()
        tracker.set_background(*bg)
        for k in range(6):
            t = 13.0 + k / 15
            pose = _next_to_tape(naraha, 1.5, 6.0, frac + 0.004 * k)
            img = naraha.render(t, pose)
            if not (_visible(naraha, None, img, pose, "red", 2)
                    and _visible(naraha, None, img, pose, "green", 2)):
                continue
            frames += 1
            det = tracker.detect(t, img)
            if det.both:
                found += 1
                red, green = _rippled_truth(naraha, t, pose)
                assert max(_err(det, "red", red), _err(det, "green", green)) <= _tol(naraha)
    print(f"\nbeside the tape against the background: {found}/{frames} frames")
    assert frames >= 40 and found >= frames - 8


def test_static_background_leaves_the_vehicle_out(clean: Renderer) -> None:
    """The median of frames with the vehicle moving through is the scene without it (within
    the noise); where it sat still in more than half of the frames there is no background."""
    from evls.vision.background import StaticBackground

    bgm = StaticBackground()
    parked = (0.5, -0.5, -1.0, 1.0, 0.0, 0.0)
    poses = [parked] * 5 + [(-1.5 + 0.8 * k, 0.0, -1.0, 0.0, 0.0, 0.0) for k in range(4)]
    for k, pose in enumerate(poses):
        img = clean.render(0.2 * k, pose)
        det = LedTracker().detect(0.2 * k, img)
        assert det.both, det.reason
        assert bgm.add(img, det)
    result = bgm.result()
    assert result is not None
    bg, valid = result
    still = cv2.blur(clean.background, (3, 3))
    diff = np.abs(bg.astype(int) - still.astype(int))[valid > 0]
    assert np.percentile(diff, 99.9) <= 6  # sensor noise, and nothing of the vehicle
    r_px, _ = clean.led_centres_px(poses[6])
    assert valid[round(r_px[1]), round(r_px[0])] > 0  # passed through: background there
    p_px, _ = clean.led_centres_px(parked)
    assert valid[round(p_px[1]), round(p_px[0])] == 0  # parked on 5 of 9: none
