"""Fusion: the IMU's yaw offset is learnt only from attitude measured at the frame's time; the
surface pressure is zeroed on the vehicle's own zero when the first reading is below it."""

from __future__ import annotations

import math

import numpy as np

from evls.config import Config
from evls.fusion import Fusion, FusionSettings
from evls.geometry import rpy_to_matrix
from evls.optics.camera import RefractiveCamera, look_down_rotation
from evls.optics.lens import Lens
from evls.pipeline import RefractiveLocalizer

LENS = Lens("fisheye", (1920, 1080), K=[[647, 0, 961.3], [0, 647, 538.2], [0, 0, 1]],
            D=[0.021, -0.006, 0.0015, -0.0003])
OFFSET_DEG = 123.0  # IMU yaw (FRD) = offset − map yaw


def _run(silence: tuple[float, float]) -> tuple[Fusion, float]:
    """A vehicle turning on the spot at 2 m, 20°/s, seen at 15 fps, serial at 50 Hz with the
    line silent over ``silence`` (s). Returns the fusion and the largest offset error (deg)
    over the last 10 s."""
    cfg = Config()
    cam = RefractiveCamera(LENS, look_down_rotation(), np.array([0.0, 0.0, 3.0]))
    fusion = Fusion(RefractiveLocalizer(cam, cfg), FusionSettings(
        density_kg_m3=1000.0, surface_mbar=1000.0, depth_sensor=cfg.vehicle.depth_sensor))
    depth = 2.0
    rate = math.radians(20.0)

    def yaw(t: float) -> float:
        return rate * t

    worst = 0.0
    events = [(k / 50.0, "serial") for k in range(1, 50 * 40)]
    events += [(k / 15.0 + 0.003, "frame") for k in range(1, 15 * 40)]
    for t, kind in sorted(events):
        if kind == "serial":
            if silence[0] <= t < silence[1]:
                continue
            fusion.add_pressure(t, 1000.0 + depth * 1000.0 * 9.80665 / 100.0)
            fusion.add_attitude(t, 0.0, 0.0, OFFSET_DEG - math.degrees(yaw(t)))
            continue
        R = rpy_to_matrix(0.0, 0.0, yaw(t))
        sensor = np.asarray(cfg.vehicle.depth_sensor)
        base = np.array([0.3, -0.2, -depth - float((R @ sensor)[2])])
        leds = base + np.array([cfg.vehicle.led_red, cfg.vehicle.led_green]) @ R.T
        red, green = cam.project(leds)
        fusion.add_vision(t, (float(red[0]), float(red[1])), (float(green[0]), float(green[1])))
        off = fusion.yaw_offset_at(t)
        if t > 30.0 and off is not None:
            # map yaw = imu_flu + offset, imu_flu = −(OFFSET − yaw): offset = OFFSET (rad)
            err = (off - math.radians(OFFSET_DEG) + math.pi) % (2 * math.pi) - math.pi
            worst = max(worst, abs(math.degrees(err)))
    return fusion, worst


def test_a_serial_silence_during_a_turn_does_not_bend_the_yaw_offset() -> None:
    _, worst = _run((20.0, 22.0))
    _, calm = _run((100.0, 100.0))
    print(f"\nyaw offset error over the last 10 s: ≤ {worst:.3f}° after a 2 s silence "
          f"mid-turn, ≤ {calm:.3f}° without (3.1° when it learnt across the silence)")
    assert worst < 0.5
    assert calm < 0.5


def _fusion(surface_mbar: float = 0.0) -> Fusion:
    cam = RefractiveCamera(LENS, look_down_rotation(), np.array([0.0, 0.0, 3.0]))
    return Fusion(RefractiveLocalizer(cam, Config()),
                  FusionSettings(density_kg_m3=1000.0, surface_mbar=surface_mbar))


def _mbar(depth_m: float, surface: float = 1013.0) -> float:
    return surface + depth_m * 1000.0 * 9.80665 / 100.0


def test_zeroing_on_a_first_reading_below_the_surface_uses_the_vehicles_own_zero() -> None:
    # Powered up (or the recording starting) 0.46 m down; the vehicle zeroed itself at the
    # surface, 0.5 mbar off the true 1013 mbar (5 mm).
    f = _fusion()
    own_zero = 1013.5
    for k in range(10):
        p = _mbar(0.46)
        f.add_pressure(0.05 * k, p, (p - own_zero) * 100.0 / (1000.0 * 9.80665))
    assert f.surface_from == "vehicle depth_m"
    assert f.surface_mbar is not None and abs(f.surface_mbar - own_zero) < 1e-9
    depth = f.depth_at(0.3)
    assert depth is not None and abs(depth - 0.46) < 0.01  # zeroing there: 0.46 m off


def test_zeroing_at_the_surface_and_a_configured_surface_ignore_depth_m() -> None:
    f = _fusion()
    f.add_pressure(0.0, _mbar(0.03), 0.03)  # at the surface (within 0.1 m): zero here
    assert f.surface_from == "first reading" and f.surface_mbar == _mbar(0.03)
    g = _fusion(surface_mbar=1013.0)
    g.add_pressure(0.0, _mbar(2.0), 0.5)  # a configured surface wins over any depth_m
    assert g.surface_from == "config" and g.surface_mbar == 1013.0
    assert abs(g.add_pressure(0.1, _mbar(2.0), 0.5) - 2.0) < 1e-9
