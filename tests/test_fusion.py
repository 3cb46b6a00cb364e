"""Fusion: the IMU's yaw offset is learnt only from attitude measured at the frame's time."""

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
