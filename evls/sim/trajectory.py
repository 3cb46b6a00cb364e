"""The vehicle's true motion in a simulated dive: smooth, slow, inside the tank.

The path is a sum of a few slow sinusoids (so it is smooth to every derivative and can be
evaluated at any time — the camera frames, the serial samples and every sonar ping ask for
different instants), with:

* horizontal position within ``r ≤ 1.8 m`` of the tank axis, speed ≲ 0.2 m/s;
* depth sweeping 0.3–4.5 m and back (every depth band is visited in a 60 s dive);
* yaw held, then turned through 180° in a few seconds, again and again (the sonar's vertical
  slice needs the vehicle to rotate to cover the tank);
* the small roll and pitch of a ballasted vehicle, pitch following the vertical speed.

Units: metres, radians, seconds; pose of ``base_link`` in ``map`` (REP-103).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from evls.sim.scene import Box, Dome, Pipe, Scene

FloatArray = npt.NDArray[np.float64]

DEPTH_MIN_M = 0.3
DEPTH_MAX_M = 4.5
RADIUS_MAX_M = 1.8


@dataclass(frozen=True)
class Poses:
    """Vectorised poses: each field (N,) float64. Angles rad, positions m (``map``)."""

    t: FloatArray
    x: FloatArray
    y: FloatArray
    z: FloatArray
    yaw: FloatArray
    roll: FloatArray
    pitch: FloatArray

    def position(self) -> FloatArray:
        """(N, 3) positions of ``base_link`` in ``map``."""
        return np.stack([self.x, self.y, self.z], axis=1)


class Trajectory:
    """A seeded smooth trajectory lasting ``duration_s`` seconds (it is defined beyond too)."""

    def __init__(self, seed: int, duration_s: float) -> None:
        rng = np.random.default_rng([seed, 0x7EA])
        self.duration_s = float(duration_s)
        # Horizontal: three sinusoids per axis with periods 40–120 s.
        self._wx = rng.uniform(2 * math.pi / 120, 2 * math.pi / 40, size=(2, 3))
        self._ph = rng.uniform(0, 2 * math.pi, size=(2, 3))
        amp = rng.uniform(0.3, 1.0, size=(2, 3))
        self._amp = amp / amp.sum(axis=1, keepdims=True) * RADIUS_MAX_M * 1.1
        # Depth: a full down-and-up cycle over the dive (at most 120 s), plus a slow wiggle.
        self._t_cycle = max(min(self.duration_s, 120.0), 30.0)
        self._depth_phase = rng.uniform(-0.3, 0.3)
        self._wiggle = (rng.uniform(2 * math.pi / 20, 2 * math.pi / 10), rng.uniform(0, 6.3))
        # Yaw: a hold of 6–9 s, then a 180° turn over 6–9 s, alternating direction at random.
        self._yaw0 = rng.uniform(-math.pi, math.pi)
        self._hold = rng.uniform(6.0, 9.0)
        self._turn = rng.uniform(6.0, 9.0)
        self._turn_sign = rng.choice([-1.0, 1.0], size=1000)
        self._att = rng.uniform(0, 2 * math.pi, size=4)

    def _xy(self, t: FloatArray) -> tuple[FloatArray, FloatArray]:
        arg = self._wx[:, :, None] * t[None, None, :] + self._ph[:, :, None]
        xy = np.sum(self._amp[:, :, None] * np.sin(arg), axis=1)
        r = np.hypot(xy[0], xy[1])
        # A soft radial limit keeps the path smooth and inside RADIUS_MAX_M.
        scale = np.where(r > 0, np.tanh(r / RADIUS_MAX_M) * RADIUS_MAX_M / np.maximum(r, 1e-12), 1)
        return xy[0] * scale, xy[1] * scale

    def _depth(self, t: FloatArray) -> FloatArray:
        u = 0.5 - 0.5 * np.cos(2 * math.pi * t / self._t_cycle + self._depth_phase)
        w = 0.08 * np.sin(self._wiggle[0] * t + self._wiggle[1])
        span = DEPTH_MAX_M - DEPTH_MIN_M - 0.2
        return np.clip(DEPTH_MIN_M + 0.1 + span * u + w, DEPTH_MIN_M, DEPTH_MAX_M)

    def _yaw(self, t: FloatArray) -> FloatArray:
        period = self._hold + self._turn
        k = np.floor(t / period).astype(np.int64)
        frac = np.clip((t - k * period - self._hold) / self._turn, 0.0, 1.0)
        smooth = frac * frac * (3.0 - 2.0 * frac)  # smoothstep: zero rate at both ends
        signs = self._turn_sign[np.mod(k, self._turn_sign.size)]
        cum = np.cumsum(np.concatenate([[0.0], self._turn_sign]))
        done = cum[np.mod(k, self._turn_sign.size)]
        yaw = self._yaw0 + math.pi * (done + signs * smooth)
        return (yaw + math.pi) % (2 * math.pi) - math.pi

    def poses(self, t: npt.ArrayLike) -> Poses:
        """True poses at times ``t`` (s)."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        x, y = self._xy(t)
        z = -self._depth(t)
        dt = 1e-3
        vz = (-self._depth(t + dt) + self._depth(t - dt)) / (2 * dt)
        a = self._att
        roll = np.radians(1.5 * np.sin(2 * math.pi * t / 7.3 + a[0]) + 0.7 * np.sin(
            2 * math.pi * t / 3.1 + a[1]))
        pitch = np.radians(np.clip(-12.0 * vz, -4.0, 4.0) + 1.0 * np.sin(
            2 * math.pi * t / 5.7 + a[2]))
        return Poses(t, x, y, z, self._yaw(t), roll, pitch)


# ----------------------------------------------------------------------------- debris survey

SURVEY_DEPTH_M = 4.0
"""Depth of the survey passes (1 m above the 5 m floor: the floor within the sonar's reach,
the LEDs still well seen)."""
SURVEY_SPEED_M_S = 0.04
"""Speed over an object: with a 90° sector swept in ~1.1 s the slices lie ~45 mm apart."""
TRANSIT_SPEED_M_S = 0.2
SURVEY_MARGIN_M = 0.35
"""A pass starts and ends this far beyond the object's extent along the pass."""


class SurveyTrajectory:
    """A debris survey: descend, then one slow pass over each object, then climb back.

    What an operator flies to measure debris: the sonar's vertical slice (across the vehicle)
    sweeps each object at ``SURVEY_SPEED_M_S`` along its long axis, ``SURVEY_DEPTH_M`` deep,
    objects visited nearest first; transits and descent at ``TRANSIT_SPEED_M_S``, heading
    along the motion (turns in place between legs), small seeded roll/pitch/heave as in
    :class:`Trajectory`. The path is built as a polyline, sampled at 100 Hz and smoothed
    (σ 0.4 s), so it is smooth and can be evaluated at any time; past its end the vehicle
    holds still. Units: metres, radians, seconds (``map``).

    Args:
        passes: ``((x0, y0), (x1, y1))`` per object: where its pass starts and ends, m.
        seed: seeds the start point and the attitude wiggle.
    """

    def __init__(self, passes: list[tuple[tuple[float, float], tuple[float, float]]],
                 seed: int) -> None:
        rng = np.random.default_rng([seed, 0x5A5E])
        a0 = rng.uniform(-math.pi, math.pi)
        start = np.array([1.2 * math.cos(a0), 1.2 * math.sin(a0)])
        # Waypoints: (x, y), depth, speed on the way to it.
        legs: list[tuple[FloatArray, float, float]] = [(start, DEPTH_MIN_M + 0.1, 0.0)]
        here = start
        todo = list(passes)
        # Descend on the spot first.
        legs.append((start, SURVEY_DEPTH_M, TRANSIT_SPEED_M_S))
        while todo:
            # Nearest pass next, flown from its nearer end.
            ends = [(float(np.hypot(*(np.array(pp[e]) - here))), k, e)
                    for k, pp in enumerate(todo) for e in (0, 1)]
            _, k, e = min(ends)
            p0, p1 = np.array(todo[k][e]), np.array(todo[k][1 - e])
            del todo[k]
            legs.append((p0, SURVEY_DEPTH_M, TRANSIT_SPEED_M_S))
            legs.append((p1, SURVEY_DEPTH_M, SURVEY_SPEED_M_S))
            here = p1
        legs.append((here, DEPTH_MIN_M + 0.1, TRANSIT_SPEED_M_S))
        # Sample the polyline in time: straight segments at constant speed; a change of
        # heading between segments is a turn in place (1 rad per 3 s).
        dt = 0.01
        xs, ys, ds, hs = [legs[0][0][0]], [legs[0][0][1]], [legs[0][1]], []
        heading = a0 + math.pi  # facing the tank centre
        for (p_prev, d_prev, _), (p, d, v) in itertools.pairwise(legs):
            step = p - p_prev
            dist = math.hypot(float(step[0]), float(step[1]))
            if dist > 1e-6:
                new = math.atan2(float(step[1]), float(step[0]))
                turn = (new - heading + math.pi) % (2 * math.pi) - math.pi
                n_turn = max(1, round(abs(turn) * 3.0 / dt))
                for i in range(n_turn):
                    xs.append(xs[-1])
                    ys.append(ys[-1])
                    ds.append(ds[-1])
                    hs.append(heading + turn * (i + 1) / n_turn)
                heading = new
            span = max(dist, abs(d - d_prev))
            n = max(1, round(span / v / dt))
            for i in range(1, n + 1):
                f = i / n
                xs.append(float(p_prev[0] + f * step[0]))
                ys.append(float(p_prev[1] + f * step[1]))
                ds.append(d_prev + f * (d - d_prev))
                hs.append(heading)
        hs.append(heading)
        k = np.arange(len(xs))
        sig = 0.4 / dt
        self._t = k * dt
        self._x = ndimage.gaussian_filter1d(np.asarray(xs, float), sig, mode="nearest")
        self._y = ndimage.gaussian_filter1d(np.asarray(ys, float), sig, mode="nearest")
        self._d = ndimage.gaussian_filter1d(np.asarray(ds, float), sig, mode="nearest")
        self._h = ndimage.gaussian_filter1d(np.unwrap(np.asarray(hs, float)), sig,
                                            mode="nearest")
        self.duration_s = float(self._t[-1])
        self._att = rng.uniform(0, 2 * math.pi, size=4)

    @classmethod
    def over(cls, scene: Scene, seed: int) -> SurveyTrajectory:
        """The survey of ``scene``'s debris: each object passed along its longest extent."""
        passes = []
        for d in scene.debris:
            c, L = _extent(d)
            u = np.array([math.cos(c[2]), math.sin(c[2])])
            half = L / 2 + SURVEY_MARGIN_M
            centre = np.array(c[:2])
            a, b = centre - half * u, centre + half * u
            passes.append(((float(a[0]), float(a[1])), (float(b[0]), float(b[1]))))
        return cls(passes, seed)

    def poses(self, t: npt.ArrayLike) -> Poses:
        """True poses at times ``t`` (s)."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        x = np.interp(t, self._t, self._x)
        y = np.interp(t, self._t, self._y)
        depth = np.interp(t, self._t, self._d)
        heave = 0.01 * np.sin(2 * math.pi * t / 6.1 + self._att[3])
        dd = (np.interp(t + 1e-3, self._t, self._d) - np.interp(t - 1e-3, self._t, self._d))
        vz = -dd / 2e-3
        yaw = (np.interp(t, self._t, self._h) + math.pi) % (2 * math.pi) - math.pi
        a = self._att
        roll = np.radians(1.5 * np.sin(2 * math.pi * t / 7.3 + a[0]) + 0.7 * np.sin(
            2 * math.pi * t / 3.1 + a[1]))
        pitch = np.radians(np.clip(-12.0 * vz, -4.0, 4.0) + 1.0 * np.sin(
            2 * math.pi * t / 5.7 + a[2]))
        return Poses(t, x, y, -(depth + heave), yaw, roll, pitch)


def _extent(d: Box | Pipe | Dome) -> tuple[tuple[float, float, float], float]:
    """An object's plan centre, the direction of its longest extent (rad) and that extent, m."""
    if isinstance(d, Box):
        length, width = d.size_lwh[0], d.size_lwh[1]
        yaw = d.yaw_rad if length >= width else d.yaw_rad + math.pi / 2
        return (d.center_xy[0], d.center_xy[1], yaw), max(length, width)
    if isinstance(d, Pipe):
        (x0, y0), (x1, y1) = d.start_xy, d.end_xy
        return ((x0 + x1) / 2, (y0 + y1) / 2, math.atan2(y1 - y0, x1 - x0)), math.hypot(
            x1 - x0, y1 - y0) + 2 * d.radius_m
    return (d.center_xy[0], d.center_xy[1], 0.0), 2 * d.base_radius_m
