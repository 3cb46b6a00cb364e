"""Fusion of vision, pressure depth and IMU into the vehicle's pose at any time t.

Inputs arrive as timestamped samples (host clock, s); nothing here reads a clock, so a replay
reproduces a live run exactly.

* **Depth** from absolute pressure (INTERFACES.md §5):
  ``depth = (p − surface) · 100 / (density · g)``; ``surface_mbar = 0`` zeroes on the first
  reading — unless the vehicle's own ``depth_m`` in it says it is already below the surface
  (powered up submerged, or a recording that starts mid-dive): zeroing there would put every
  depth off by that much, so the surface is taken as ``p − depth_m · density · g / 100``, the
  vehicle's own zero (:attr:`Fusion.surface_from` says which).
* **Attitude**: FRD/NED from the IMU → REP-103 FLU (``roll``, ``−pitch``, ``−yaw + offset``). The
  offset between the IMU's yaw zero and the map's +x (and its slow drift) is estimated against
  the yaw that vision measures from the two LEDs: a line ``offset(t) = a + b·t`` fitted to the
  last :attr:`FusionSettings.offset_window_s` of (vision yaw − IMU yaw) differences.
* **Position**: each vision fix (both LEDs → x, y, z, yaw) enters a constant-velocity Kalman
  filter on x, y (it smooths ripple without lagging a vehicle that moves steadily); z comes from
  the depth sensor itself, which is better than anything vision can do vertically.
* ``pose_at(t)`` interpolates between filtered states for times inside the fixes (every sonar
  beam asks for its own t), propagates past the last fix with status ``predicted`` for up to
  :attr:`FusionSettings.predict_s`, then answers ``lost``.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np
import numpy.typing as npt

from evls.geometry import rpy_to_matrix, wrap_angle

G = 9.80665
Status = Literal["ok", "predicted", "lost"]


class Localizer(Protocol):
    """LED pixels → vehicle pose, given the depth sensor and IMU (the pose method)."""

    def both(self, red_px: tuple[float, float], green_px: tuple[float, float], depth_m: float,
             roll: float, pitch: float) -> tuple[float, float, float, float]:
        """Both LEDs → ``(x, y, z, yaw)`` of ``base_link`` in ``map`` (m, rad)."""
        ...

    def one(self, px: tuple[float, float], which: Literal["red", "green"], depth_m: float,
            roll: float, pitch: float, yaw: float) -> tuple[float, float, float]:
        """One LED plus a known yaw → ``(x, y, z)``."""
        ...


@dataclass(frozen=True)
class Pose:
    """The pose of ``base_link`` in ``map`` at time ``t`` (m, rad) and how it was obtained."""

    t: float
    x: float
    y: float
    z: float
    yaw: float
    roll: float
    pitch: float
    status: Status

    def R_map_base(self) -> npt.NDArray[np.float64]:
        """3×3 rotation base_link → map."""
        return rpy_to_matrix(self.roll, self.pitch, self.yaw)

    def position(self) -> npt.NDArray[np.float64]:
        """(3,) position in ``map``, m."""
        return np.array([self.x, self.y, self.z])


@dataclass(frozen=True)
class FusionSettings:
    """Tuning of the filter (SI units)."""

    density_kg_m3: float = 997.0
    surface_mbar: float = 0.0  # 0: zero on the first reading (see surface_zero_max_m)
    surface_zero_max_m: float = 0.1  # a first reading whose own depth_m is deeper than this
    # is not at the surface: its depth_m gives the surface instead
    depth_sensor: tuple[float, float, float] = (0.0, 0.0, 0.0)
    accel_noise_m_s2: float = 0.05  # process noise of the constant-velocity model
    vision_noise_m: float = 0.003  # σ of one vision fix, horizontal
    fix_gap_s: float = 0.2  # a fix older than this at time t makes the pose "predicted"
    predict_s: float = 0.6  # how long to bridge a gap in the fixes before "lost": with no LED
    # at all the constant-velocity guess drifts ~10 cm in 1 s when the vehicle starts or stops
    offset_window_s: float = 120.0  # window of the yaw-offset line fit
    offset_outlier_rad: float = math.radians(3.0)  # a sample this far off the line is dropped
    attitude_gap_s: float = 0.1  # the offset learns only where IMU samples are this close
    history_s: float = 30.0  # how far back pose_at(t) can interpolate
    depth_window_s: float = 0.25  # half-width of the depth line fit
    depth_stale_s: float = 0.3  # no depth reading for this long: the pose is "predicted"
    depth_lost_s: float = 0.6  # ... and for this long: "lost" (z would be a guess)


class _Series:
    """A time series of rows, appended in time order, interpolated at any t."""

    def __init__(self, width: int, keep_s: float) -> None:
        self.t: deque[float] = deque()
        self.v: deque[tuple[float, ...]] = deque()
        self.keep_s = keep_s
        self.width = width

    def add(self, t: float, row: tuple[float, ...]) -> None:
        if self.t and t < self.t[-1]:
            return  # out of order: stamps are monotonic, so this is a duplicate or a fault
        self.t.append(t)
        self.v.append(row)
        while self.t and self.t[0] < t - self.keep_s:
            self.t.popleft()
            self.v.popleft()

    def gap(self, t: float) -> float:
        """How far (s) the value at t is from a sample: the span of the two samples around t
        (interpolated across it), or the distance to the nearest end (held); ∞ when empty."""
        if not self.t:
            return math.inf
        times = self.t
        if t <= times[0]:
            return times[0] - t
        if t >= times[-1]:
            return t - times[-1]
        i = bisect.bisect_right(times, t)
        return times[i] - times[i - 1]

    def at(self, t: float) -> tuple[float, ...] | None:
        """Linear interpolation (held at the ends); None when empty."""
        if not self.t:
            return None
        times = self.t
        if t <= times[0]:
            return self.v[0]
        if t >= times[-1]:
            return self.v[-1]
        i = bisect.bisect_right(times, t)
        t0, t1 = times[i - 1], times[i]
        a = (t - t0) / (t1 - t0) if t1 > t0 else 0.0
        v0, v1 = self.v[i - 1], self.v[i]
        return tuple(x0 + a * (x1 - x0) for x0, x1 in zip(v0, v1, strict=True))


@dataclass
class FusionCounters:
    """What the fusion has seen (for the panel and summary.json)."""

    depth_samples: int = 0
    attitude_samples: int = 0
    fixes_both: int = 0
    fixes_one: int = 0
    fixes_rejected: int = 0
    offset_outliers: int = 0


@dataclass
class _State:
    t: float
    x: npt.NDArray[np.float64]  # [x, y, vx, vy]
    P: npt.NDArray[np.float64]
    yaw: float
    fix: Literal["both", "one"]


class Fusion:
    """Vision + depth + IMU → ``pose_at(t)``."""

    def __init__(self, localizer: Localizer, settings: FusionSettings | None = None) -> None:
        self.loc = localizer
        self.s = settings or FusionSettings()
        self.counters = FusionCounters()
        self._surface = self.s.surface_mbar if self.s.surface_mbar > 0 else None
        self.surface_from = "config" if self._surface is not None else ""
        """Where the surface pressure came from: ``config``, ``first reading`` or ``vehicle
        depth_m`` ('' before the first reading)."""
        self._depth = _Series(1, self.s.history_s)
        # roll, pitch, IMU yaw as a FLU angle (−yaw_frd), unwrapped so it interpolates.
        self._att = _Series(3, self.s.history_s)
        self._yaw_unwrap = 0.0
        self._offset_samples: deque[tuple[float, float]] = deque()
        self._offset: tuple[float, float] | None = None  # a, b of offset(t) = a + b·(t − t_ref)
        self._offset_tref = 0.0
        self._states: list[_State] = []
        self._last_vision_yaw: float | None = None

    # ---------------------------------------------------------------- inputs
    @property
    def surface_mbar(self) -> float | None:
        """The surface pressure in use, mbar (None before the first reading, if zeroing)."""
        return self._surface

    def add_pressure(self, t: float, p_mbar: float, vehicle_depth_m: float | None = None,
                     ) -> float:
        """A pressure reading (mbar) → the depth it means (m, positive down), stored.

        ``vehicle_depth_m`` is the vehicle's own depth estimate sent with it (m), used only to
        tell whether a first reading to zero on is at the surface.
        """
        if self._surface is None:
            own = vehicle_depth_m
            if own is not None and math.isfinite(own) and own > self.s.surface_zero_max_m:
                self._surface = p_mbar - own * self.s.density_kg_m3 * G / 100.0
                self.surface_from = "vehicle depth_m"
            else:
                self._surface = p_mbar
                self.surface_from = "first reading"
        depth = (p_mbar - self._surface) * 100.0 / (self.s.density_kg_m3 * G)
        self._depth.add(t, (depth,))
        self.counters.depth_samples += 1
        return depth

    def add_attitude(self, t: float, roll_deg: float, pitch_deg: float, yaw_deg: float) -> None:
        """An IMU reading in FRD/NED degrees (INTERFACES.md §5)."""
        yaw = -math.radians(yaw_deg)
        if self._att.v:
            prev = self._att.v[-1][2]
            yaw = prev + float(wrap_angle(yaw - prev))
        self._att.add(t, (math.radians(roll_deg), -math.radians(pitch_deg), yaw))
        self.counters.attitude_samples += 1

    def depth_at(self, t: float) -> float | None:
        """Depth of the depth sensor at t (m), or None before the first reading.

        A straight line fitted to the readings within :attr:`FusionSettings.depth_window_s` of t:
        the pressure sensor's ~2 mm noise averages down over the ~10 readings while a steady
        descent (a line) is followed without lag.
        """
        series = self._depth
        if not series.t:
            return None
        w = self.s.depth_window_s
        lo = bisect.bisect_left(series.t, t - w)
        hi = bisect.bisect_right(series.t, t + w)
        if hi - lo < 3:
            # A gap in the serial stream: extrapolate the line through the last readings (the
            # pose is marked "predicted" meanwhile, see pose_at).
            hi = bisect.bisect_right(series.t, t)
            lo = bisect.bisect_left(series.t, series.t[hi - 1] - 2 * w) if hi else 0
            if hi - lo < 3:
                d = series.at(t)
                return None if d is None else d[0]
        # Least-squares line in closed form (np.polyfit costs ~10× more per frame).
        n = sx = sy = sxx = sxy = 0.0
        for i in range(lo, hi):
            x = series.t[i] - t
            y = series.v[i][0]
            n += 1.0
            sx += x
            sy += y
            sxx += x * x
            sxy += x * y
        det = n * sxx - sx * sx
        if det <= 1e-12:
            return sy / n
        return (sy * sxx - sx * sxy) / det

    def depth_age(self, t: float) -> float:
        """How long before t the last depth reading was taken (s; ∞ before the first)."""
        i = bisect.bisect_right(self._depth.t, t)
        return t - self._depth.t[i - 1] if i else math.inf

    def attitude_at(self, t: float) -> tuple[float, float, float | None]:
        """``(roll, pitch, imu_yaw_flu)`` at t (rad); zeros/None before the first reading."""
        a = self._att.at(t)
        if a is None:
            return 0.0, 0.0, None
        return a[0], a[1], a[2]

    def yaw_offset_at(self, t: float) -> float | None:
        """The estimated IMU→map yaw offset at t (rad), or None until vision has seen both
        LEDs."""
        if self._offset is None:
            return None
        a, b = self._offset
        return a + b * (t - self._offset_tref)

    def add_vision(self, t: float, red_px: tuple[float, float] | None,
                   green_px: tuple[float, float] | None) -> bool:
        """A camera frame's LED detections (raw px, None if not seen). Returns True if it gave a
        position fix."""
        depth = self.depth_at(t)
        if depth is None or (red_px is None and green_px is None):
            return False
        roll, pitch, imu_yaw = self.attitude_at(t)
        if red_px is not None and green_px is not None:
            x, y, z, yaw = self.loc.both(red_px, green_px, depth, roll, pitch)
            if not all(math.isfinite(v) for v in (x, y, z, yaw)):
                self.counters.fixes_rejected += 1
                return False
            self._last_vision_yaw = yaw
            # Learn the IMU's yaw offset only from an attitude measured at the frame's time:
            # across a silence of the serial line the interpolated (or held) IMU yaw is
            # minutes-of-turn stale, and a few such pairs bend the offset line for a minute.
            if imu_yaw is not None and self._att.gap(t) <= self.s.attitude_gap_s:
                self._learn_offset(t, float(wrap_angle(yaw - imu_yaw)))
            self._update(t, x, y, self._yaw_at(t, imu_yaw, yaw), "both")
            self.counters.fixes_both += 1
            return True
        # One LED: position from it plus the best yaw we have — never a yaw from one LED.
        yaw_known = self._yaw_at(t, imu_yaw, None)
        if yaw_known is None:
            return False
        which: Literal["red", "green"] = "red" if red_px is not None else "green"
        px = red_px if red_px is not None else green_px
        assert px is not None
        x, y, z = self.loc.one(px, which, depth, roll, pitch, yaw_known)
        if not all(math.isfinite(v) for v in (x, y, z)):
            self.counters.fixes_rejected += 1
            return False
        self._update(t, x, y, yaw_known, "one")
        self.counters.fixes_one += 1
        return True

    # ---------------------------------------------------------------- internals
    def _yaw_at(self, t: float, imu_yaw: float | None, vision_yaw: float | None) -> float | None:
        off = self.yaw_offset_at(t)
        if imu_yaw is not None and off is not None:
            return float(wrap_angle(imu_yaw + off))
        if vision_yaw is not None:
            return vision_yaw
        return self._last_vision_yaw

    def _learn_offset(self, t: float, sample: float) -> None:
        q = self._offset_samples
        if self._offset is not None:
            # Keep samples continuous with the current line so the fit never sees a 2π jump.
            pred = self.yaw_offset_at(t)
            assert pred is not None
            sample = pred + float(wrap_angle(sample - pred))
            if len(q) >= 30 and abs(sample - pred) > self.s.offset_outlier_rad:
                self.counters.offset_outliers += 1
                return  # a wrong vision yaw (a mismatched pair) must not bend the line
        elif q:
            sample = q[-1][1] + float(wrap_angle(sample - q[-1][1]))
        q.append((t, sample))
        while q and q[0][0] < t - self.s.offset_window_s:
            q.popleft()
        ts = np.fromiter((p[0] for p in q), float, len(q))
        vs = np.fromiter((p[1] for p in q), float, len(q))
        self._offset_tref = float(ts[-1])
        if ts.size >= 30 and ts[-1] - ts[0] > 10.0:
            b, a = np.polyfit(ts - self._offset_tref, vs, 1)
            self._offset = (float(a), float(b))
        else:
            self._offset = (float(np.median(vs)), 0.0)

    def _update(self, t: float, x: float, y: float, yaw: float | None,
                fix: Literal["both", "one"]) -> None:
        r2 = self.s.vision_noise_m**2 * (4.0 if fix == "one" else 1.0)
        z = np.array([x, y])
        last = self._states[-1] if self._states else None
        if last is None or t - last.t > self.s.predict_s:
            X = np.array([x, y, 0.0, 0.0])
            P = np.diag([r2, r2, 0.25, 0.25])
        else:
            dt = t - last.t
            F = np.eye(4)
            F[0, 2] = F[1, 3] = dt
            q = self.s.accel_noise_m_s2**2
            Q1 = q * np.array([[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt**2]])
            Q = np.zeros((4, 4))
            Q[np.ix_([0, 2], [0, 2])] = Q1
            Q[np.ix_([1, 3], [1, 3])] = Q1
            X = F @ last.x
            P = F @ last.P @ F.T + Q
            S = P[:2, :2] + np.eye(2) * r2
            K = P[:, :2] @ np.linalg.inv(S)
            X = X + K @ (z - X[:2])
            P = P - K @ P[:2, :]
        self._states.append(_State(t, X, P, yaw if yaw is not None else math.nan, fix))
        while self._states and self._states[0].t < t - self.s.history_s:
            self._states.pop(0)

    # ---------------------------------------------------------------- output
    def pose_at(self, t: float) -> Pose:
        """The best pose at time ``t`` from what has arrived so far."""
        roll, pitch, imu_yaw = self.attitude_at(t)
        depth = self.depth_at(t)
        st = self._states
        if not st or depth is None:
            return Pose(t, math.nan, math.nan, math.nan, math.nan, roll, pitch, "lost")
        times = [s.t for s in st]
        i = bisect.bisect_right(times, t)
        if 0 < i < len(st):
            a, b = st[i - 1], st[i]
            w = (t - a.t) / (b.t - a.t) if b.t > a.t else 0.0
            xy = a.x[:2] + w * (b.x[:2] - a.x[:2])
            age = min(t - a.t, b.t - t)
            fix_kind = a.fix if w < 0.5 else b.fix
        else:
            ref = st[-1] if i == len(st) else st[0]
            age = abs(t - ref.t)
            if i == len(st) and age > self.s.predict_s:
                return Pose(t, math.nan, math.nan, math.nan, math.nan, roll, pitch, "lost")
            xy = ref.x[:2] + ref.x[2:] * (t - ref.t)
            fix_kind = ref.fix
        yaw = self._yaw_at(t, imu_yaw, None)
        if yaw is None:
            yaw = st[-1].yaw
        status: Status = "ok" if age <= self.s.fix_gap_s and fix_kind == "both" else "predicted"
        depth_age = self.depth_age(t)
        if depth_age > self.s.depth_lost_s:
            return Pose(t, math.nan, math.nan, math.nan, math.nan, roll, pitch, "lost")
        if depth_age > self.s.depth_stale_s:
            status = "predicted"  # the serial line has gone quiet: z is extrapolated
        # z of base_link from the depth sensor's depth and where the sensor sits on the body.
        R = rpy_to_matrix(roll, pitch, yaw)
        z = -depth - float((R @ np.asarray(self.s.depth_sensor))[2])
        return Pose(t, float(xy[0]), float(xy[1]), z, float(yaw), roll, pitch, status)

