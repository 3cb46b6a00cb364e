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

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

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
