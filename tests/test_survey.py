"""The simulated debris survey: the path flies slowly over every object, 1 m above the floor,
and the sonar sweeps a sector straight down, back and forth."""

from __future__ import annotations

import math

import numpy as np

from evls.sim.scene import SCENARIOS, Box, Dome, Pipe, make_scene
from evls.sim.sonar_gen import SonarSim, simulate_sonar
from evls.sim.trajectory import (
    SURVEY_DEPTH_M,
    SURVEY_SPEED_M_S,
    TRANSIT_SPEED_M_S,
    SurveyTrajectory,
    Trajectory,
)


def _centre(d: Box | Pipe | Dome) -> np.ndarray:
    if isinstance(d, Pipe):
        return (np.array(d.start_xy) + np.array(d.end_xy)) / 2
    return np.array(d.center_xy)


def test_the_survey_passes_slowly_over_every_object() -> None:
    scene = make_scene(SCENARIOS["naraha"], 7)
    tr = SurveyTrajectory.over(scene, 7)
    t = np.arange(0.0, tr.duration_s, 0.05)
    p = tr.poses(t)
    xy = np.c_[p.x, p.y]
    speed = np.hypot(np.gradient(p.x, t), np.gradient(p.y, t))
    assert np.hypot(p.x, p.y).max() < scene.tank.radius_m - 0.3  # clear of the wall
    assert speed.max() <= TRANSIT_SPEED_M_S * 1.05
    assert -p.z.max() >= 0.3 and -p.z.min() <= SURVEY_DEPTH_M + 0.05
    for d in scene.debris:
        near = np.hypot(*(xy - _centre(d)).T) < 0.05
        assert near.any(), d.name  # the pass crosses the object's middle
        assert np.allclose(-p.z[near], SURVEY_DEPTH_M, atol=0.03)
        assert speed[near].max() <= SURVEY_SPEED_M_S * 1.05  # slowly
    # Heading follows the motion over the objects (the slice is across the pass).
    moving = speed > 0.5 * SURVEY_SPEED_M_S
    heading = np.arctan2(np.gradient(p.y, t), np.gradient(p.x, t))
    err = np.abs((p.yaw - heading + math.pi) % (2 * math.pi) - math.pi)
    assert np.median(err[moving]) < math.radians(3)


def test_sector_scan_sweeps_back_and_forth_across_the_sector() -> None:
    scene = make_scene(SCENARIOS["clean"], 1)
    sim = SonarSim(sector_deg=90.0, train_deg=0.0)
    dive = simulate_sonar(scene, Trajectory(1, 10.0), sim, 0.05, 6.0, 1, False)
    h = np.asarray(dive.pings["head_angle_deg"])
    assert h.min() == -45.0 and h.max() == 45.0
    steps = np.diff(h)
    assert set(np.round(np.abs(steps), 6)) == {0.9}
    turns = np.flatnonzero(np.sign(steps[1:]) != np.sign(steps[:-1]))
    assert len(turns) >= 4  # ~1.1 s a sweep over 6 s
    assert all(abs(h[i + 1]) == 45.0 for i in turns)  # it turns at the edges only
    # The full circle is unchanged: continuous, one way.
    full = simulate_sonar(scene, Trajectory(1, 10.0), SonarSim(), 0.05, 2.0, 1, False)
    d = np.diff(np.asarray(full.pings["head_angle_deg"])) % 360
    assert np.allclose(d, 0.9)
