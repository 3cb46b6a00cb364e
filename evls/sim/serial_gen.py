"""The vehicle's serial line in a simulated dive: ``$PAVXD`` depth and ``$PAVXA`` attitude.

What the sensors would report, per INTERFACES.md §5:

* **Depth** at ~20 Hz: the absolute pressure at the depth sensor (MS5837-like, σ ≈ 0.2 mbar,
  i.e. ≈ 2 mm of water), computed from the true sensor depth with the tank's true density and
  surface pressure; the vehicle's own ``depth_m`` (zeroed at power-up, so it carries a small
  bias) for display.
* **Attitude** at ~50 Hz in FRD/NED: roll, pitch with σ ≈ 0.05°; yaw = an unknown offset minus
  the true map yaw, drifting slowly (0.2–0.6 °/min), σ ≈ 0.1°; body rates.
* Each line reaches the host a few ms after it was sampled (it takes ~6 ms to send at
  115200 baud); ``t`` in ``serial.log`` is that host receive time.
* Faults (when the scenario has them): lines with a corrupted character (bad checksum), lines
  cut short, a burst of binary garbage, and a silence of ~2 s.

``serial.log`` is bytes: ``b"<t> <line as received>\\n"``; a garbage burst is split on LF as a
receiver would split it, and CR is stripped.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from evls.geometry import rpy_to_matrix
from evls.sim.trajectory import SurveyTrajectory, Trajectory
from evls.wire.nmea import AttitudeSentence, DepthSentence, format_attitude, format_depth

G = 9.80665
SILENCE_S = 2.0
"""How long the serial line goes quiet in a faulted dive, s."""


@dataclass(frozen=True)
class SerialTruth:
    """The hidden constants of one dive's sensors (recorded in ``truth/serial.json``)."""

    surface_mbar: float
    density_kg_m3: float
    yaw_offset_deg: float  # IMU yaw = offset − map yaw (deg), at t = 0
    yaw_drift_deg_per_min: float
    boot_ms: int
    silence_s: tuple[float, float] | None = None  # the line went quiet from .. to (host s)


def simulate_serial(
    trajectory: Trajectory | SurveyTrajectory,
    depth_sensor_base: tuple[float, float, float],
    t_start: float,
    t_end: float,
    seed: int,
    faults: bool,
    density_kg_m3: float = 997.0,
) -> tuple[list[tuple[float, bytes]], SerialTruth]:
    """All the lines the host receives between ``t_start`` and ``t_end`` (s), in order.

    Returns ``[(t_host, raw_line_without_crlf)]`` and the sensors' hidden constants.
    """
    rng = np.random.default_rng([seed, 0x5E1A1])
    truth = SerialTruth(
        surface_mbar=float(1013.25 + rng.uniform(-8, 8)),
        density_kg_m3=density_kg_m3,
        yaw_offset_deg=float(rng.uniform(0, 360)),
        yaw_drift_deg_per_min=float(rng.uniform(0.2, 0.6) * rng.choice([-1, 1])),
        boot_ms=int(rng.integers(10_000, 4_000_000)),
    )
    lines: list[tuple[float, bytes]] = []

    # --- depth, ~20 Hz
    td = np.arange(t_start, t_end, 1 / 20.0) + rng.normal(0, 0.002, size=1)
    td = td[(td >= t_start) & (td < t_end)]
    p = trajectory.poses(td)
    offs = np.asarray(depth_sensor_base, dtype=np.float64)
    z_sensor = np.array(
        [
            p.z[i] + (rpy_to_matrix(p.roll[i], p.pitch[i], p.yaw[i]) @ offs)[2]
            for i in range(td.size)
        ]
    )
    depth = -z_sensor
    mbar = truth.surface_mbar + density_kg_m3 * G * depth / 100.0 + rng.normal(0, 0.2, td.size)
    own_zero = truth.surface_mbar + rng.normal(0, 0.6)  # the vehicle zeroed itself at power-up
    own_depth = (mbar - own_zero) * 100.0 / (density_kg_m3 * G)
    temp = 18.0 + 0.4 * np.sin(td / 90.0) + rng.normal(0, 0.02, td.size)
    for k, t in enumerate(td):
        s = DepthSentence(
            seq=k % 65536,
            t_ms=_vehicle_ms(truth, t),
            p_mbar=round(float(mbar[k]), 2),
            temp_c=round(float(temp[k]), 2),
            depth_m=round(float(own_depth[k]), 4),
            status=0,
        )
        lines.append((float(t), format_depth(s).encode()))

    # --- attitude, ~50 Hz
    ta = np.arange(t_start, t_end, 1 / 50.0) + rng.normal(0, 0.001, size=1)
    ta = ta[(ta >= t_start) & (ta < t_end)]
    pa = trajectory.poses(ta)
    dt = 1e-3
    pp, pm = trajectory.poses(ta + dt), trajectory.poses(ta - dt)
    roll_rate = (pp.roll - pm.roll) / (2 * dt)
    pitch_rate = (pp.pitch - pm.pitch) / (2 * dt)
    yaw_rate = np.angle(np.exp(1j * (pp.yaw - pm.yaw))) / (2 * dt)
    drift = truth.yaw_drift_deg_per_min * ta / 60.0
    yaw_imu = (truth.yaw_offset_deg - np.degrees(pa.yaw) + drift + rng.normal(0, 0.1, ta.size))
    yaw_imu = np.mod(yaw_imu, 360.0)
    roll_frd = np.degrees(pa.roll) + rng.normal(0, 0.05, ta.size)
    pitch_frd = -np.degrees(pa.pitch) + rng.normal(0, 0.05, ta.size)
    for k, t in enumerate(ta):
        s = AttitudeSentence(
            seq=k % 65536,
            t_ms=_vehicle_ms(truth, t),
            roll_deg=round(float(roll_frd[k]), 2),
            pitch_deg=round(float(pitch_frd[k]), 2),
            yaw_deg=round(float(yaw_imu[k]) % 360.0, 2) % 360.0,
            # FRD body rates: y and z point the other way from FLU's.
            p_rad_s=round(float(roll_rate[k] + rng.normal(0, 0.002)), 3),
            q_rad_s=round(float(-pitch_rate[k] + rng.normal(0, 0.002)), 3),
            r_rad_s=round(float(-yaw_rate[k] + rng.normal(0, 0.002)), 3),
            status=0,
        )
        lines.append((float(t), format_attitude(s).encode()))

    # Transmission: ~6 ms per line at 115200 baud, plus jitter; the host stamps on receipt.
    lines = [(t + 0.006 + abs(rng.normal(0, 0.001)), raw) for t, raw in lines]
    lines.sort(key=lambda x: x[0])
    if faults:
        lines, silence_at = _inject_faults(lines, rng, t_start, t_end)
        truth = dataclasses.replace(truth, silence_s=(silence_at, silence_at + SILENCE_S))
    return lines, truth


def _vehicle_ms(truth: SerialTruth, t: float) -> int:
    """The vehicle's clock (ms since boot, 40 ppm fast, wrapping at 2³²) at host time t."""
    return int(truth.boot_ms + t * 1000.0 * (1 + 40e-6)) % (1 << 32)


def _inject_faults(
    lines: list[tuple[float, bytes]], rng: np.random.Generator, t_start: float, t_end: float
) -> tuple[list[tuple[float, bytes]], float]:
    out: list[tuple[float, bytes]] = []
    dur = t_end - t_start
    silence_at = t_start + dur * float(rng.uniform(0.3, 0.7))
    n_bursts = max(1, round(dur / 40)) if dur > 4.0 else 0
    bursts = sorted(float(t) for t in rng.uniform(t_start + 1, t_end - 1, n_bursts)) if n_bursts \
        else []
    for t, raw in lines:
        if silence_at <= t < silence_at + SILENCE_S:
            continue  # the line went quiet (a loose connector)
        while bursts and t >= bursts[0]:
            tb = bursts.pop(0)
            junk = rng.integers(0, 256, int(rng.integers(40, 200)), dtype=np.uint8).tobytes()
            for piece in junk.split(b"\n"):
                piece = piece.rstrip(b"\r")
                if piece:
                    out.append((tb, piece))
        u = rng.uniform()
        if u < 0.005:  # one character changed in transit: the checksum catches it
            i = int(rng.integers(1, len(raw) - 3))
            raw = raw[:i] + bytes([raw[i] ^ 0x04]) + raw[i + 1 :]
        elif u < 0.008:  # bytes lost: the line is cut short
            raw = raw[: int(rng.integers(3, len(raw) - 1))]
        out.append((t, raw))
    return out, silence_at


def depth_from_pressure(p_mbar: float, surface_mbar: float, density_kg_m3: float) -> float:
    """INTERFACES.md §5: ``depth = (p − surface) · 100 / (density · g)``, m."""
    return (p_mbar - surface_mbar) * 100.0 / (density_kg_m3 * G)



