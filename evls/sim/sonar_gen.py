"""The IMAGENEX 831L in a simulated dive: beams cast into the tank, echoes, packets, socket reads.

What the host would have received from the head during a dive, and the truth behind it.

**Timing** (protocols.md §1.7, §5.1). The host sends a 27-byte switch command; the head fires at
that moment, waits for the ping period ``max(1/190 s, 2R/c + 3 ms)`` (plus ~0.1 ms of jitter)
and sends its 283-byte IMX reply (0.23 ms on 10 Mbit/s). As soon as the reply is complete at the
host, the host sends the next command (0.2–0.8 ms of turnaround), so pings follow each other at
about the ping period: ~90 Hz (~5400 pings a minute) at 5 m. The head steps ``step_deg`` per
ping through a continuous 360° (polar) scan, direction flag "clockwise", head angle increasing.
A reply is stamped with the time of the read that completes it: ≥ ``t_ping + period``, ~0.5 ms
later for most, up to ~4–25 ms later for split or merged ones (``pings["t_read"]``).

**Socket reads.** Each record is what one ``recv()`` returned and when (host time, s). Most
replies come in one read; 15 % are split in 2–3 reads 1–4 ms apart (a delayed TCP segment; the
reply is complete — and the next command goes out — only at the last one); 3 % of the time the
host's reader is late, so one read returns the tail of a reply together with the next one or
two replies (the head's cadence is not affected: the reply was complete in the host's socket
buffer). With ``faults``: 1–2 bursts of random bytes a minute between replies (never containing
``I``, so the parser's resync is the only thing tested, not luck), and ~3 packets a minute
corrupted (bad terminator or bad range code), which a parser must count as bad.

**Beams** (INTERFACES.md §1, sonar frame). The beam axis at head angle θ is
``(0, sin θ, −cos θ)`` in ``sonar``; in ``map`` it is ``R_map_base · R_base_sonar ·`` that, from
``T_map_base · mount_xyz``, with the vehicle pose *at the ping's own time*. The 1.4° conical
beam is sampled by 19 rays (the axis, 6 at 0.35°, 12 at 0.7° off axis), each weighted by its
share of the cone's solid angle times the two-way beam pattern (½ at the −3 dB edge). Every ray
is intersected exactly with the tank wall (cylinder, from inside), the floor, the water surface
(from below) and each debris primitive (oriented box, capped horizontal cylinder, spherical
cap). The **truth hit** of a ping is the first hit of the axis ray within range.

**Echo** (250 samples, sample k centred at ``(k+1)·R/250``). Each ray adds a pulse centred at its
own range: a Gaussian envelope of FWHM ``c·τ/2`` (74 mm for 100 µs), averaged over each sample's
bin. Its peak amplitude (display units, 0–255 scale) is::

    A = K · 10^((gain − 20)/20) · w_ray · (ρ_d · cos i · speckle + ρ_s · exp(−(i/lobe)²))
          · (r / 1 m)^−0.5 · 10^(−2·α·r/20)

``i`` is the incidence angle, ``speckle`` a Rayleigh factor of mean 1 drawn per ray and ping
(each ray is an independent patch of the footprint; the speckle is correlated over the pulse),
``(r/1 m)^−0.5`` what is left of the two-way spreading loss after the head's TVG and the growth
of the footprint, and ``α`` the water's absorption (the TVG's ``2αr`` is assumed to cover half of
it). See :data:`MATERIALS` for ρ_d, ρ_s and the specular lobe of each surface: debris (metal) is
the brightest diffuse scatterer, the wall medium, the concrete floor the weakest; the water
surface seen from below is a mirror (strong when looked at square-on, weak otherwise). Then:

* a weak **multipath ghost**: the axis ray mirrored off the surface or the floor and scattered
  back by what it meets next (apparent range = the whole one-way path), and, at near-normal
  incidence on the surface, floor or wall, the double bounce at twice the range;
* **ring-down** of the transducer, ``200 · exp(−r / 12 mm)`` (gone by ~50 mm);
* a **noise floor**: Rayleigh, mean 4;
* with ``faults``, the odd spurious echo (a bubble or a fish: 60–150 at a random range, ~12 a
  minute);
* rounding to uint8 with saturation at 255.

With the defaults (``K`` = :data:`ECHO_SCALE`, 20 dB, 5 m) the first solid surface a beam meets
peaks at a median of ~145 (5–95 %: ~55–255; square-on returns nearer than ~1.5 m saturate into a
plateau a few samples long, so take the plateau's middle, not its first sample); ~94 % of wall,
floor and debris hits reach :data:`PROFILE_THRESHOLD` (60) — the misses are oblique floor and
wall at long range. The noise floor stays below 20 and the ghosts mostly below 50, so that
threshold picks real surfaces. The surface from below is bright only near square-on (~35 % of
surface hits reach the threshold). The reply's profile range is the first sample at or above the
threshold beyond ``profile_min_range_m`` (0 if none; see :attr:`SonarSim.profile_point`).

Everything is a pure function of its arguments (seeded). Units: metres, seconds, radians unless
a name says ``_deg``; positions and directions in ``map`` unless stated.
"""

from __future__ import annotations

import math
import re
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Final, Literal, Protocol

import numpy as np
import numpy.typing as npt
from scipy.special import ndtr

from evls.geometry import rpy_matrices, rpy_to_matrix
from evls.sim.scene import Box, Dome, Pipe, Scene
from evls.sim.trajectory import Poses
from evls.wire.imagenex import (
    IMX_LEN,
    N_SAMPLES,
    RANGE_CODES,
    SonarReturn,
    encode_return,
    ping_period_s,
    range_code_for,
)

__all__ = [
    "BEAM_RAYS",
    "ECHO_SCALE",
    "MATERIALS",
    "NOISE_MEAN",
    "PING_DTYPE",
    "PROFILE_THRESHOLD",
    "Material",
    "PingBatch",
    "PoseSource",
    "RayHits",
    "SonarDive",
    "SonarFaults",
    "SonarSim",
    "beam_rays_sonar",
    "cast_pings",
    "intersect_scene",
    "ping_period_s",
    "profile_ranges",
    "ray_box",
    "ray_dome",
    "ray_floor",
    "ray_pipe",
    "ray_surface",
    "ray_wall",
    "simulate_sonar",
    "sonar_frames",
    "write_truth",
]

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

#: Peak amplitude (display units) of a full-beam, normal-incidence return of unit strength at
#: 1 m with 20 dB start gain.
ECHO_SCALE: Final = 520.0
#: Echo level a real surface exceeds and noise and ghosts stay below (uint8 units).
PROFILE_THRESHOLD: Final = 60
#: Mean of the Rayleigh noise floor (uint8 units).
NOISE_MEAN: Final = 4.0
#: Rays sampling the conical beam (1 on the axis + 6 + 12).
BEAM_RAYS: Final = 19

_RINGDOWN_AMP: Final = 200.0
_RINGDOWN_LEN_M: Final = 0.012
_RANGE_EXPONENT: Final = 0.5  # residual spreading loss after TVG and footprint growth
_GHOST_MIRROR: Final = 0.25  # extra loss on the mirrored (multipath) path
_GHOST_DOUBLE: Final = 0.06  # double bounce (target → vehicle → target) relative to the primary
_DOUBLE_MAX_INC_RAD: Final = math.radians(10.0)
_RAYLEIGH_UNIT_MEAN: Final = math.sqrt(2.0 / math.pi)  # Rayleigh scale whose mean is 1
_EPS_T: Final = 1e-9
_FAR: Final = np.inf
_TX_S: Final = IMX_LEN * 8 / 10e6  # 283 bytes on 10 Mbit/s
_LAN_S: Final = 0.0001
_SYNC_RE: Final = re.compile(rb"I[MP]X")
_RECORD_HEAD: Final = struct.Struct("<dI")


# --------------------------------------------------------------------------------------------------
# Settings


@dataclass(frozen=True)
class SonarSim:
    """Settings of the simulated head and of its mount on the vehicle.

    Attributes:
        range_m: Full-scale range, m; one of the 831L ranges (0.125 … 6).
        step_deg: Head step per ping, degrees (a multiple of 0.3).
        start_gain_db: Start gain, dB (0–40); 20 is the reference level of :data:`ECHO_SCALE`.
        mount_xyz: Sonar origin in ``base_link``, m.
        mount_rpy_deg: ``R_base_sonar = rpy_to_matrix(radians(roll, pitch, yaw))``, degrees. The
            default (0, 0, 0) puts the sonar x (rotation axis) along body x.
        beam_width_deg: Full width of the conical beam (−3 dB), degrees.
        sound_speed_m_s: Speed of sound in the water (and the head's setting), m/s.
        pulse_us: Transmit pulse length, µs (sets the echo's range spread, c·τ/2).
        absorption_db_m: Absorption of the water, dB/m (one way).
        profile_min_range_m: No profile point is reported nearer than this, m.
        profile_point: Where the reply's profile range sits on the first return at or above
            :data:`PROFILE_THRESHOLD`: ``"start"`` (default) its first sample (the leading
            edge, ~1 σ of the pulse short of the surface), ``"centre"`` its strongest sample,
            the middle one if it saturates (what the head does when command byte 5 bit0 is
            clear).
        sector_deg: 360: continuous scan; less: the head sweeps back and forth across a
            sector this wide (degrees, a multiple of 3) …
        train_deg: … centred on this head angle (degrees; 0 looks straight down).
    """

    range_m: float = 5.0
    step_deg: float = 0.9
    start_gain_db: int = 20
    mount_xyz: tuple[float, float, float] = (0.15, 0.0, 0.0)
    mount_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    beam_width_deg: float = 1.4
    sound_speed_m_s: float = 1480.0
    pulse_us: float = 100.0
    absorption_db_m: float = 0.17
    profile_min_range_m: float = 0.1
    profile_point: Literal["start", "centre"] = "start"
    sector_deg: float = 360.0
    train_deg: float = 0.0

    def __post_init__(self) -> None:
        range_code_for(self.range_m)  # raises for a range the head does not have
        steps = self.step_deg / 0.3
        if not (self.step_deg > 0 and abs(steps - round(steps)) < 1e-6 and round(steps) <= 8):
            raise ValueError(f"step_deg {self.step_deg} is not a positive multiple of 0.3 ≤ 2.4")
        if not 0 <= self.start_gain_db <= 40:
            raise ValueError(f"start_gain_db {self.start_gain_db} not in 0..40")
        if not (self.beam_width_deg > 0 and self.sound_speed_m_s > 0 and self.pulse_us > 0):
            raise ValueError("beam width, sound speed and pulse length must be positive")
        if self.profile_point not in ("start", "centre"):
            raise ValueError(f"profile_point {self.profile_point!r} is not 'start' or 'centre'")

    @property
    def bin_m(self) -> float:
        """Width of one echo sample, m (``R/250``)."""
        return self.range_m / N_SAMPLES

    @property
    def pulse_sigma_m(self) -> float:
        """σ of the Gaussian echo envelope in range, m (FWHM = c·τ/2)."""
        fwhm = self.sound_speed_m_s * self.pulse_us * 1e-6 / 2.0
        return fwhm / (2.0 * math.sqrt(2.0 * math.log(2.0)))

    def R_base_sonar(self) -> FloatArray:
        """Rotation ``sonar`` → ``base_link`` (3×3)."""
        r, p, y = (math.radians(a) for a in self.mount_rpy_deg)
        return rpy_to_matrix(r, p, y)


@dataclass(frozen=True)
class SonarFaults:
    """How often each fault happens when ``faults`` is on (Poisson rates per minute of dive).

    Attributes:
        garbage_per_min: Bursts of 16–300 random bytes between replies (at least one per dive).
        corrupt_per_min: Packets sent with a bad terminator or a bad range code.
        spurious_per_min: Pings with a spurious echo (bubble, fish: 60–150 at a random range).
    """

    garbage_per_min: float = 1.5
    corrupt_per_min: float = 3.0
    spurious_per_min: float = 12.0


@dataclass(frozen=True)
class Material:
    """How a surface returns sound (amplitude factors, dimensionless).

    Attributes:
        diffuse: Lambert-like backscatter, multiplied by cos(incidence) and speckle.
        specular: Peak of the specular lobe (square-on incidence).
        lobe_deg: 1/e half-width of the specular lobe, degrees.
        mirror: Fraction of the amplitude reflected on to the next surface (multipath ghost).
    """

    diffuse: float
    specular: float
    lobe_deg: float
    mirror: float


#: Per-surface acoustic properties. Debris (steel, concrete blocks) > wall > floor (concrete,
#: silted) for diffuse scattering; the water surface from below is a near-perfect mirror.
MATERIALS: Final[dict[str, Material]] = {
    "wall": Material(diffuse=0.60, specular=0.30, lobe_deg=5.0, mirror=0.2),
    "floor": Material(diffuse=0.45, specular=0.20, lobe_deg=5.0, mirror=0.3),
    "surface": Material(diffuse=0.12, specular=1.40, lobe_deg=6.0, mirror=0.9),
    "debris": Material(diffuse=0.85, specular=0.50, lobe_deg=8.0, mirror=0.2),
}


class PoseSource(Protocol):
    """Anything that gives the vehicle's pose at given times (e.g. :class:`Trajectory`)."""

    def poses(self, t: npt.ArrayLike) -> Poses:
        """Poses of ``base_link`` in ``map`` at times ``t`` (s)."""
        ...


# --------------------------------------------------------------------------------------------------
# Frames


def sonar_frames(poses: Poses, sim: SonarSim) -> tuple[FloatArray, FloatArray]:
    """Sonar origins and orientations in ``map`` for vehicle poses.

    Args:
        poses: N poses of ``base_link`` in ``map``.
        sim: The mount (``mount_xyz``, ``mount_rpy_deg``).

    Returns:
        ``(origins, R_map_sonar)``: (N, 3) m and (N, 3, 3).
    """
    R_map_base = rpy_matrices(poses.roll, poses.pitch, poses.yaw)
    mount = np.asarray(sim.mount_xyz, dtype=np.float64)
    origins = poses.position() + R_map_base @ mount
    return origins, R_map_base @ sim.R_base_sonar()


def beam_rays_sonar(
    head_deg: FloatArray, beam_width_deg: float = 1.4
) -> tuple[FloatArray, FloatArray]:
    """The rays sampling the conical beam, in the ``sonar`` frame.

    Ray 0 is the axis ``(0, sin θ, −cos θ)``; rays 1–6 lie at a quarter of the beam width off
    axis, rays 7–18 at half of it (the −3 dB edge), evenly spaced around.

    Args:
        head_deg: (N,) head angles θ, degrees.
        beam_width_deg: Full cone width, degrees.

    Returns:
        ``(dirs, weights)``: (N, 19, 3) unit vectors in ``sonar`` and (19,) weights summing to 1
        (solid-angle share × two-way beam pattern).
    """
    th = np.radians(np.asarray(head_deg, dtype=np.float64))
    axis = np.stack([np.zeros_like(th), np.sin(th), -np.cos(th)], axis=-1)
    e1 = np.broadcast_to(np.array([1.0, 0.0, 0.0]), axis.shape)
    e2 = np.stack([np.zeros_like(th), np.cos(th), np.sin(th)], axis=-1)
    half = math.radians(beam_width_deg) / 2.0
    off = np.concatenate([[0.0], np.full(6, half / 2), np.full(12, half)])
    phi = np.concatenate([[0.0], np.arange(6) * (2 * math.pi / 6),
                          np.arange(12) * (2 * math.pi / 12) + math.pi / 12])
    ca, sa = np.cos(off), np.sin(off)
    dirs = (ca[None, :, None] * axis[:, None, :]
            + (sa * np.cos(phi))[None, :, None] * e1[:, None, :]
            + (sa * np.sin(phi))[None, :, None] * e2[:, None, :])
    # Each ring ray stands for an annulus sector; the axis ray for the central disc.
    edges = np.array([0.0, half / 4, 3 * half / 4, 5 * half / 4])
    area = np.diff(edges**2)
    share = np.concatenate([[area[0]], np.full(6, area[1] / 6), np.full(12, area[2] / 12)])
    pattern = 0.5 ** ((off / half) ** 2)  # two-way amplitude: ½ at the −3 dB edge
    w = share * pattern
    return dirs, w / w.sum()


# --------------------------------------------------------------------------------------------------
# Exact ray–primitive intersections. Every function takes origins (N, 3) and unit directions
# (N, 3) and returns (t, normal): t (N,) the distance to the first hit in front of the origin
# (inf if none), normal (N, 3) the outward unit normal of the surface there (NaN where no hit).


def ray_wall(o: FloatArray, d: FloatArray, radius_m: float) -> tuple[FloatArray, FloatArray]:
    """Ray against the inside of the vertical cylinder ``x² + y² = radius²`` (infinite in z).

    Args:
        o: (N, 3) ray origins, m, inside the cylinder.
        d: (N, 3) unit directions.
        radius_m: Cylinder radius, m.

    Returns:
        ``(t, normal)``: distance, m, and the wall's normal facing into the tank.
    """
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = o[:, 0] * d[:, 0] + o[:, 1] * d[:, 1]
    c = o[:, 0] ** 2 + o[:, 1] ** 2 - radius_m**2
    disc = b * b - a * c
    ok = (a > 1e-18) & (c <= 0) & (disc >= 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.where(ok, (-b + np.sqrt(np.maximum(disc, 0))) / np.where(ok, a, 1.0), _FAR)
    t = np.where(t > _EPS_T, t, _FAR)
    p = o + np.where(np.isfinite(t), t, 0.0)[:, None] * d
    n = np.stack([-p[:, 0], -p[:, 1], np.zeros(len(t))], axis=1) / radius_m
    n[~np.isfinite(t)] = np.nan
    return t, n


def _ray_plane_z(
    o: FloatArray, d: FloatArray, z0: float, upward_normal: bool
) -> tuple[FloatArray, FloatArray]:
    dz = d[:, 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (z0 - o[:, 2]) / dz
    # Only the side the normal faces: from above for the floor, from below for the surface.
    facing = dz < -1e-15 if upward_normal else dz > 1e-15
    t = np.where(facing & (t > _EPS_T), t, _FAR)
    n = np.tile([0.0, 0.0, 1.0 if upward_normal else -1.0], (len(t), 1))
    n[~np.isfinite(t)] = np.nan
    return t, n


def ray_floor(o: FloatArray, d: FloatArray, z_floor: float) -> tuple[FloatArray, FloatArray]:
    """Ray against the floor plane ``z = z_floor``, seen from above.

    Args:
        o: (N, 3) origins, m.
        d: (N, 3) unit directions.
        z_floor: Floor height, m (−5 in the tank).

    Returns:
        ``(t, normal)``; normal (0, 0, 1).
    """
    return _ray_plane_z(o, d, z_floor, upward_normal=True)


def ray_surface(
    o: FloatArray, d: FloatArray, z_surface: float = 0.0
) -> tuple[FloatArray, FloatArray]:
    """Ray against the water surface ``z = z_surface``, seen from below.

    Args:
        o: (N, 3) origins, m.
        d: (N, 3) unit directions.
        z_surface: Surface height, m (0).

    Returns:
        ``(t, normal)``; normal (0, 0, −1) (facing into the water).
    """
    return _ray_plane_z(o, d, z_surface, upward_normal=False)


def ray_box(
    o: FloatArray, d: FloatArray, box: Box, z_floor: float
) -> tuple[FloatArray, FloatArray]:
    """Ray against a box standing on the floor (slab method, in the box's own frame).

    The box spans ``±length/2`` along its yaw, ``±width/2`` across and ``z_floor … z_floor +
    height``.

    Args:
        o: (N, 3) origins, m (outside the box).
        d: (N, 3) unit directions.
        box: The box.
        z_floor: Floor height, m.

    Returns:
        ``(t, normal)``: entry distance, m, and the outward normal of the face entered.
    """
    c, s = math.cos(box.yaw_rad), math.sin(box.yaw_rad)
    Rt = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # map → box
    centre = np.array([box.center_xy[0], box.center_xy[1], z_floor + box.size_lwh[2] / 2])
    half = np.array(box.size_lwh) / 2.0
    ol = (o - centre) @ Rt.T
    dl = d @ Rt.T
    dl = np.where(np.abs(dl) < 1e-300, 1e-300, dl)
    with np.errstate(over="ignore"):
        t1 = (-half - ol) / dl
        t2 = (half - ol) / dl
    tmin = np.minimum(t1, t2)
    tmax = np.maximum(t1, t2)
    axis = np.argmax(tmin, axis=1)
    t_near = np.take_along_axis(tmin, axis[:, None], axis=1)[:, 0]
    t_far = np.min(tmax, axis=1)
    hit = (t_near <= t_far) & (t_near > _EPS_T) & (t_near < 1e9)
    t = np.where(hit, t_near, _FAR)
    nl = np.zeros_like(ol)
    rows = np.arange(len(t))
    nl[rows, axis] = -np.sign(dl[rows, axis])
    n = nl @ Rt  # box → map
    n[~hit] = np.nan
    return t, n


def ray_pipe(
    o: FloatArray, d: FloatArray, pipe: Pipe, z_floor: float
) -> tuple[FloatArray, FloatArray]:
    """Ray against a capped cylinder lying on the floor.

    The axis runs from ``start_xy`` to ``end_xy`` at ``z = z_floor + radius``; both ends are
    closed by flat discs.

    Args:
        o: (N, 3) origins, m (outside the pipe).
        d: (N, 3) unit directions.
        pipe: The pipe.
        z_floor: Floor height, m.

    Returns:
        ``(t, normal)``: entry distance, m, and the outward normal there.
    """
    r = pipe.radius_m
    A = np.array([pipe.start_xy[0], pipe.start_xy[1], z_floor + r])
    B = np.array([pipe.end_xy[0], pipe.end_xy[1], z_floor + r])
    L = float(np.linalg.norm(B - A))
    u = (B - A) / L
    w = o - A
    d_par = d @ u
    w_par = w @ u
    d_perp = d - d_par[:, None] * u
    w_perp = w - w_par[:, None] * u
    a = np.einsum("ij,ij->i", d_perp, d_perp)
    b = np.einsum("ij,ij->i", w_perp, d_perp)
    c = np.einsum("ij,ij->i", w_perp, w_perp) - r * r
    disc = b * b - a * c
    ok = (a > 1e-18) & (disc >= 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        t_side = np.where(ok, (-b - np.sqrt(np.maximum(disc, 0))) / np.where(ok, a, 1.0), _FAR)
    s_side = w_par + t_side * d_par
    t_side = np.where(ok & (t_side > _EPS_T) & (s_side >= 0) & (s_side <= L), t_side, _FAR)
    caps = []
    for s0 in (0.0, L):
        with np.errstate(invalid="ignore", divide="ignore"):
            tc = (s0 - w_par) / d_par
        q = w_perp + np.where(np.isfinite(tc), tc, 0.0)[:, None] * d_perp
        inside = np.einsum("ij,ij->i", q, q) <= r * r
        caps.append(np.where(np.isfinite(tc) & (tc > _EPS_T) & inside, tc, _FAR))
    t_all = np.stack([t_side, caps[0], caps[1]], axis=1)
    which = np.argmin(t_all, axis=1)
    t = t_all[np.arange(len(which)), which]
    radial = (w_perp + np.where(np.isfinite(t), t, 0.0)[:, None] * d_perp) / r
    n = np.where((which == 0)[:, None], radial, np.where((which == 1)[:, None], -u, u))
    n[~np.isfinite(t)] = np.nan
    return t, n


def ray_dome(
    o: FloatArray, d: FloatArray, dome: Dome, z_floor: float
) -> tuple[FloatArray, FloatArray]:
    """Ray against a spherical cap whose base circle lies on the floor.

    The sphere (radius ``(a² + h²) / 2h``) is centred ``h − R`` above the floor under the dome's
    centre; only its part above the floor is solid. The flat base is the floor itself.

    Args:
        o: (N, 3) origins, m (outside the dome, above the floor).
        d: (N, 3) unit directions.
        dome: The dome.
        z_floor: Floor height, m.

    Returns:
        ``(t, normal)``: entry distance, m, and the outward normal there.
    """
    Rs = dome.sphere_radius_m
    C = np.array([dome.center_xy[0], dome.center_xy[1], z_floor + dome.height_m - Rs])
    w = o - C
    b = np.einsum("ij,ij->i", w, d)
    c = np.einsum("ij,ij->i", w, w) - Rs * Rs
    disc = b * b - c
    ok = disc >= 0
    t = np.where(ok, -b - np.sqrt(np.maximum(disc, 0)), _FAR)
    z_hit = o[:, 2] + np.where(np.isfinite(t), t, 0.0) * d[:, 2]
    # Entering the sphere below the floor means the floor was met first.
    t = np.where(ok & (t > _EPS_T) & (z_hit >= z_floor), t, _FAR)
    n = (w + np.where(np.isfinite(t), t, 0.0)[:, None] * d) / Rs
    n[~np.isfinite(t)] = np.nan
    return t, n


@dataclass(frozen=True)
class RayHits:
    """The first surface each ray meets.

    Attributes:
        t: (N,) distance along the ray, m (inf if nothing).
        normal: (N, 3) outward unit normal of the surface hit (NaN if nothing).
        obj: (N,) index into :attr:`names` (−1 if nothing).
        names: Object names: ``"wall"``, ``"floor"``, ``"surface"``, then each debris name.
        material: Material name per object (``"debris"`` for every debris).
    """

    t: FloatArray
    normal: FloatArray
    obj: IntArray
    names: tuple[str, ...]
    material: tuple[str, ...]


def intersect_scene(scene: Scene, o: FloatArray, d: FloatArray) -> RayHits:
    """First hit of each ray among the wall, floor, surface and debris.

    Args:
        scene: The tank and its debris (``map`` frame).
        o: (N, 3) origins, m, in the water inside the tank.
        d: (N, 3) unit directions.

    Returns:
        The hits.
    """
    z_floor = -scene.tank.depth_m
    results = [
        ray_wall(o, d, scene.tank.radius_m),
        ray_floor(o, d, z_floor),
        ray_surface(o, d, 0.0),
    ]
    names = ["wall", "floor", "surface"]
    material = ["wall", "floor", "surface"]
    for deb in scene.debris:
        if isinstance(deb, Box):
            results.append(ray_box(o, d, deb, z_floor))
        elif isinstance(deb, Pipe):
            results.append(ray_pipe(o, d, deb, z_floor))
        elif isinstance(deb, Dome):
            results.append(ray_dome(o, d, deb, z_floor))
        else:  # pragma: no cover - the Debris union is closed
            raise TypeError(f"unknown debris {deb!r}")
        names.append(deb.name)
        material.append("debris")
    ts = np.stack([r[0] for r in results], axis=1)
    obj = np.argmin(ts, axis=1)
    rows = np.arange(len(obj))
    t = ts[rows, obj]
    normals = np.stack([r[1] for r in results], axis=1)[rows, obj]
    obj = np.where(np.isfinite(t), obj, -1)
    return RayHits(t, normals, obj.astype(np.int64), tuple(names), tuple(material))


# --------------------------------------------------------------------------------------------------
# Echoes


#: Per-ping truth (one row per ping). Angles in degrees, positions in ``map`` (m), times host s.
PING_DTYPE: Final = np.dtype([
    ("t_ping", "f8"),        # the head fired (command received), s
    ("t_read", "f8"),        # host time of the read that completed the reply, s (NaN: corrupted)
    ("head_angle_deg", "f8"),
    ("sonar_x", "f8"), ("sonar_y", "f8"), ("sonar_z", "f8"),   # sonar origin, map
    ("dir_x", "f8"), ("dir_y", "f8"), ("dir_z", "f8"),         # beam axis, map
    ("roll", "f8"), ("pitch", "f8"), ("yaw", "f8"),            # vehicle attitude, rad
    ("hit_x", "f8"), ("hit_y", "f8"), ("hit_z", "f8"),         # first hit of the axis, map
    ("hit_range", "f8"),     # distance to it, m (NaN if none within range)
    ("hit_object", "U32"),   # "wall", "floor", "surface", a debris name, or ""
    ("peak_echo", "u1"),     # largest echo sample beyond the profile minimum range
    ("profile_range_m", "f8"),
    ("corrupted", "?"),      # the packet was deliberately corrupted on the wire
])


@dataclass(frozen=True)
class PingBatch:
    """Echoes and truth for a batch of pings.

    Attributes:
        echoes: (N, 250) uint8 echo samples.
        profile_range_m: (N,) first sample ≥ threshold beyond the minimum range, m (0 if none).
        origins: (N, 3) sonar origins, map, m.
        axis: (N, 3) beam axes, map.
        hit: (N, 3) first hit of the axis within range, map, m (NaN if none).
        hit_range: (N,) its distance, m (NaN if none).
        hit_object: (N,) object name or ``""``.
    """

    echoes: npt.NDArray[np.uint8]
    profile_range_m: FloatArray
    origins: FloatArray
    axis: FloatArray
    hit: FloatArray
    hit_range: FloatArray
    hit_object: npt.NDArray[np.str_]


def _strength(
    hits: RayHits, d: FloatArray, speckle: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Unit-less echo strength per ray and its incidence angle (rad)."""
    mats = [MATERIALS[m] for m in hits.material]
    idx = np.maximum(hits.obj, 0)
    diffuse = np.array([m.diffuse for m in mats])[idx]
    specular = np.array([m.specular for m in mats])[idx]
    lobe = np.radians(np.array([m.lobe_deg for m in mats]))[idx]
    cos_i = np.clip(-np.einsum("ij,ij->i", np.nan_to_num(hits.normal), d), 0.0, 1.0)
    inc = np.arccos(cos_i)
    s = diffuse * cos_i * speckle + specular * np.exp(-((inc / lobe) ** 2))
    return np.where(hits.obj >= 0, s, 0.0), inc


def _range_gain(r: FloatArray, sim: SonarSim) -> FloatArray:
    """Range dependence left after TVG: (r/1 m)^−0.5 and half the two-way absorption."""
    rr = np.maximum(r, 0.05)
    return rr**-_RANGE_EXPONENT * 10.0 ** (-sim.absorption_db_m * rr / 20.0)


def profile_ranges(echoes: npt.NDArray[np.uint8], sim: SonarSim) -> FloatArray:
    """The profile point of each echo profile, as the head reports it.

    The first return is the first run of samples at or above :data:`PROFILE_THRESHOLD` whose
    first sample lies at or beyond ``sim.profile_min_range_m``; the profile point is its first
    sample (``profile_point="start"``) or its strongest (``"centre"``).

    Args:
        echoes: (N, 250) echo samples.
        sim: Range, minimum range and profile-point setting.

    Returns:
        (N,) range of the profile point, m (0 where no sample reaches the threshold).
    """
    e = np.asarray(echoes)
    centres = (np.arange(N_SAMPLES) + 1.0) * sim.bin_m
    above = (e >= PROFILE_THRESHOLD) & (centres >= sim.profile_min_range_m)[None, :]
    found = above.any(axis=1)
    first = np.argmax(above, axis=1)
    if sim.profile_point == "centre":
        cols = np.arange(N_SAMPLES)
        below_idx = np.where(e < PROFILE_THRESHOLD, cols[None, :], N_SAMPLES)
        next_below = np.minimum.accumulate(below_idx[:, ::-1], axis=1)[:, ::-1]
        end = np.take_along_axis(next_below, first[:, None], axis=1)
        run = (cols[None, :] >= first[:, None]) & (cols[None, :] < end)
        in_run = np.where(run, e.astype(np.int16), -1)
        top = in_run == in_run.max(axis=1, keepdims=True)  # a saturated return is a plateau
        lo = np.argmax(top, axis=1)
        hi = N_SAMPLES - 1 - np.argmax(top[:, ::-1], axis=1)
        first = (lo + hi) // 2
    return np.where(found, centres[first], 0.0)


def cast_pings(
    scene: Scene,
    poses: Poses,
    head_deg: npt.ArrayLike,
    sim: SonarSim,
    rng: np.random.Generator,
    spurious: npt.ArrayLike | None = None,
) -> PingBatch:
    """Cast the beams of N pings and synthesise their echo profiles.

    Args:
        scene: The tank (``map`` frame).
        poses: N vehicle poses, one per ping (the pose at the ping's own time).
        head_deg: (N,) head angles θ, degrees (sonar frame: beam along (0, sin θ, −cos θ)).
        sim: Head and mount settings.
        rng: Random source for speckle and noise.
        spurious: Optional (N,) bool: add a spurious echo (bubble, fish) to these pings.

    Returns:
        The echoes and the truth for each ping.
    """
    head = np.asarray(head_deg, dtype=np.float64)
    n = head.size
    origins, R_ms = sonar_frames(poses, sim)
    dirs_s, weights = beam_rays_sonar(head, sim.beam_width_deg)
    dirs = np.einsum("nij,nkj->nki", R_ms, dirs_s)  # (N, K, 3) in map
    k = dirs.shape[1]
    o_rep = np.repeat(origins, k, axis=0)
    d_flat = dirs.reshape(-1, 3)
    hits = intersect_scene(scene, o_rep, d_flat)
    R = sim.range_m

    # Truth: the axis ray.
    t_axis = hits.t.reshape(n, k)[:, 0]
    in_range = t_axis <= R
    hit_range = np.where(in_range, t_axis, np.nan)
    hit = origins + hit_range[:, None] * dirs[:, 0, :]
    names = np.array([*hits.names, ""])
    obj_axis = hits.obj.reshape(n, k)[:, 0]
    hit_object = names[np.where(in_range, obj_axis, -1)]

    # Primary returns of every ray.
    speckle = rng.rayleigh(_RAYLEIGH_UNIT_MEAN, size=n * k)
    s, inc = _strength(hits, d_flat, speckle)
    gain = ECHO_SCALE * 10.0 ** ((sim.start_gain_db - 20) / 20.0)
    r_ray = hits.t
    amp = gain * np.repeat(weights[None, :], n, axis=0).reshape(-1) * s
    amp = amp * _range_gain(np.where(np.isfinite(r_ray), r_ray, 1.0), sim)
    r_ray = r_ray.reshape(n, k)
    amp = np.where(np.isfinite(r_ray), amp.reshape(n, k), 0.0)
    r_ray = np.where(np.isfinite(r_ray), r_ray, 10 * R)

    # Multipath: the axis mirrored off the surface or floor, scattered back by the next surface.
    axis_hits = np.arange(n) * k
    obj_names = np.array([*hits.material, ""])
    first_mat = obj_names[hits.obj[axis_hits]]
    mirror = np.array([MATERIALS[m].mirror if m else 0.0 for m in first_mat])
    mirror = np.where(np.isin(first_mat, ["surface", "floor"]), mirror, 0.0)
    d0 = dirs[:, 0, :]
    n0 = np.nan_to_num(hits.normal[axis_hits])
    d_ref = d0 - 2.0 * np.einsum("ij,ij->i", d0, n0)[:, None] * n0
    t0 = np.where(np.isfinite(t_axis), t_axis, 0.0)
    p0 = origins + t0[:, None] * d0 + 1e-7 * n0
    hits2 = intersect_scene(scene, p0, d_ref)
    s2, _ = _strength(hits2, d_ref, rng.rayleigh(_RAYLEIGH_UNIT_MEAN, size=n))
    r_ghost = t0 + np.where(np.isfinite(hits2.t), hits2.t, 10 * R)
    a_ghost = gain * _GHOST_MIRROR * mirror * s2 * _range_gain(r_ghost, sim)
    a_ghost = np.where(np.isfinite(t_axis) & np.isfinite(hits2.t), a_ghost, 0.0)
    # Double bounce (target → vehicle → target) at near-normal incidence on a big flat surface.
    flat = np.isin(first_mat, ["surface", "floor", "wall"]) & (inc[axis_hits] < _DOUBLE_MAX_INC_RAD)
    primary = amp.sum(axis=1)
    a_double = np.where(flat, _GHOST_DOUBLE * primary * 2.0**-_RANGE_EXPONENT, 0.0)
    r_double = 2.0 * t0

    extra_r = [r_ghost, r_double]
    extra_a = [a_ghost, a_double]
    if spurious is not None:
        sp = np.asarray(spurious, dtype=bool)
        extra_r.append(rng.uniform(min(0.3, 0.5 * R), R, size=n))
        extra_a.append(np.where(sp, rng.uniform(60.0, 150.0, size=n), 0.0))
    r_all = np.concatenate([r_ray, np.stack(extra_r, axis=1)], axis=1)
    a_all = np.concatenate([amp, np.stack(extra_a, axis=1)], axis=1)

    # Gaussian envelope averaged over each sample's bin [(k+½)Δ, (k+1½)Δ].
    dr = sim.bin_m
    sig = sim.pulse_sigma_m
    edges = (np.arange(N_SAMPLES + 1) + 0.5) * dr
    norm = sig * math.sqrt(2 * math.pi) / dr
    centres = (np.arange(N_SAMPLES) + 1.0) * dr
    echoes = np.empty((n, N_SAMPLES), dtype=np.uint8)
    batch = max(1, 200_000 // (r_all.shape[1] * (N_SAMPLES + 1)))
    ringdown = _RINGDOWN_AMP * np.exp(-centres / _RINGDOWN_LEN_M)
    for i0 in range(0, n, batch):
        sl = slice(i0, min(n, i0 + batch))
        cdf = ndtr((edges[None, None, :] - r_all[sl, :, None]) / sig)
        sig_bins = np.einsum("pr,prk->pk", a_all[sl], np.diff(cdf, axis=2)) * norm
        noise = rng.rayleigh(NOISE_MEAN * _RAYLEIGH_UNIT_MEAN, size=sig_bins.shape)
        total = sig_bins + ringdown[None, :] + noise
        echoes[sl] = np.clip(np.rint(total), 0, 255).astype(np.uint8)
    profile = profile_ranges(echoes, sim)
    return PingBatch(echoes, profile, origins, d0, hit, hit_range, hit_object)


# --------------------------------------------------------------------------------------------------
# The dive: ping schedule, packets, socket reads


@dataclass
class SonarDive:
    """What the host received from the sonar during a dive, and the truth behind it.

    Attributes:
        records: ``(t, bytes)`` per socket read, in order; ``t`` is the host receive time, s.
        pings: Per-ping truth, a structured array of :data:`PING_DTYPE` (``t_ping``,
            ``head_angle_deg``, ``sonar_x/y/z``, ``hit_x/y/z``, ``hit_object``, …).
        period_s: Nominal ping period (command → reply), s.
        n_corrupted: Packets deliberately corrupted on the wire (a parser counts them as bad).
        n_garbage_bursts: Bursts of random bytes inserted between replies.
        n_split: Replies delivered in more than one read.
        n_merged_reads: Reads that returned bytes of more than one reply.
    """

    records: list[tuple[float, bytes]]
    pings: npt.NDArray[np.void]
    period_s: float
    n_corrupted: int = 0
    n_garbage_bursts: int = 0
    n_split: int = 0
    n_merged_reads: int = 0


def _corrupt(packet: bytes, rng: np.random.Generator) -> bytes:
    """A copy of ``packet`` with a bad terminator or a bad range code and no false ``I?X``."""
    p = bytearray(packet)
    sync_bytes = (0x49, 0x4D, 0x50, 0x58)  # I M P X
    bad_codes = [v for v in range(128) if v not in RANGE_CODES and v not in sync_bytes]
    if rng.uniform() < 0.5:
        p[-1] = int(rng.choice([v for v in range(0xFC) if v != 0x49]))
    else:
        p[7] = int(rng.choice(bad_codes))
    return bytes(p)


def simulate_sonar(
    scene: Scene,
    trajectory: PoseSource,
    sim: SonarSim,
    t_start: float,
    t_end: float,
    seed: int,
    faults: bool,
    *,
    head_start_deg: float | None = None,
    fault_rates: SonarFaults | None = None,
) -> SonarDive:
    """Simulate the sonar stream of a dive between ``t_start`` and ``t_end`` (host time, s).

    Args:
        scene: The tank (``map`` frame).
        trajectory: The vehicle's true motion; each ping is cast from ``poses(t_ping)``.
        sim: Head and mount settings.
        t_start: Host time of the first command, s.
        t_end: No ping fires at or after this time, s.
        seed: Seed of every random draw.
        faults: Add garbage bursts, corrupted packets and spurious echoes.
        head_start_deg: Head angle of the first ping, degrees (default: seeded, on the step grid).
        fault_rates: Fault rates when ``faults`` is on (default :class:`SonarFaults`).

    Returns:
        The socket reads and the per-ping truth.
    """
    rng = np.random.default_rng([seed, 0x50A4])
    period = ping_period_s(sim.range_m, sim.sound_speed_m_s)
    span = max(0.0, t_end - t_start)
    n_max = int(span / (period + _TX_S)) + 2

    # ---- schedule: command → (period) → reply, complete at the host → next command
    mode = rng.uniform(size=n_max)
    split = mode < 0.15
    merge = (mode >= 0.15) & (mode < 0.18)
    n_chunks = np.where(split, np.where(rng.uniform(size=n_max) < 0.7, 2, 3), 1)
    n_chunks = np.where(merge, 2, n_chunks)  # a late read takes the tail of a split reply
    gaps = rng.uniform(0.001, 0.004, size=(n_max, 2))
    split_delay = np.where(split, gaps[:, 0] + np.where(n_chunks == 3, gaps[:, 1], 0.0), 0.0)
    merge_tail = np.where(merge, rng.uniform(0.0004, 0.001, size=n_max), 0.0)
    jitter = np.clip(rng.normal(0.0, 0.0001, size=n_max), -0.0003, 0.0003)
    turnaround = rng.uniform(0.0002, 0.0008, size=n_max)
    cycle = period + jitter + _TX_S + _LAN_S + split_delay + merge_tail + turnaround
    t_ping = t_start + np.concatenate([[0.0], np.cumsum(cycle[:-1])])
    t_send = t_ping + period + jitter
    t_done = t_send + _TX_S + _LAN_S + split_delay + merge_tail
    n = int(np.searchsorted(t_ping, t_end, side="left"))
    t_ping, t_send, t_done = t_ping[:n], t_send[:n], t_done[:n]
    n_chunks, split, merge = n_chunks[:n], split[:n], merge[:n]

    # ---- head angles: counts of 0.3° on the 0..1199 circle, v = 600 is 0°
    step = round(sim.step_deg / 0.3)
    if head_start_deg is None:
        c0 = int(rng.integers(0, 1200 // math.gcd(step, 1200))) * step
    else:
        c0 = round(head_start_deg * 10 / 3) + 600
    if sim.sector_deg >= 360.0:
        counts = (c0 + step * np.arange(n)) % 1200
    else:
        # Sector mode: back and forth across the sector centred on the train angle,
        # turning at its edges (protocols.md §5.1).
        m = max(1, round(sim.sector_deg * 10 / 3 / 2 / step))  # steps from centre to edge
        lo = 600 + round(sim.train_deg * 10 / 3) - m * step
        k0 = int(rng.integers(0, 4 * m))
        idx = (k0 + np.arange(n)) % (4 * m)  # out across the 2m steps, then back
        counts = (lo + step * np.where(idx <= 2 * m, idx, 4 * m - idx)) % 1200
    head_deg = (counts - 600) * 3 / 10

    # ---- faults
    spurious = np.zeros(n, dtype=bool)
    corrupted = np.zeros(n, dtype=bool)
    garbage_after: dict[int, bytes] = {}
    minutes = span / 60.0
    if faults and n > 2:
        rates = fault_rates or SonarFaults()
        spurious[rng.uniform(size=n) < rates.spurious_per_min * minutes / n] = True
        n_bad = int(rng.poisson(rates.corrupt_per_min * minutes))
        corrupted[rng.choice(np.arange(1, n - 1), size=min(n_bad, n - 2), replace=False)] = True
        n_garbage = max(1, int(rng.poisson(rates.garbage_per_min * minutes)))
        allowed = np.array([v for v in range(256) if v != 0x49], dtype=np.uint8)
        for i in rng.choice(np.arange(n - 1), size=min(n_garbage, n - 1), replace=False):
            size = int(rng.integers(16, 300))
            garbage_after[int(i)] = rng.choice(allowed, size=size).tobytes()

    poses = trajectory.poses(t_ping)
    pings = np.zeros(n, dtype=PING_DTYPE)
    batch = cast_pings(scene, poses, head_deg, sim, rng, spurious)
    code = range_code_for(sim.range_m)
    roll_deg = np.degrees(poses.roll)
    pitch_deg = np.degrees(poses.pitch)
    packets: list[bytes] = []
    for i in range(n):
        ret = SonarReturn(
            kind="IMX", head_id=0, accepted=True, range_error=False, frequency_error=False,
            internal_error=False, calibration_error=False, head_angle_deg=float(head_deg[i]),
            clockwise=True, range_code=code, range_m=sim.range_m,
            profile_range_m=float(batch.profile_range_m[i]), data_bytes=N_SAMPLES,
            roll_deg=float(roll_deg[i]), pitch_deg=float(pitch_deg[i]),
            roll_accel=float(np.clip(1000 * math.sin(poses.roll[i]) * math.cos(poses.pitch[i]),
                                     -1999, 1999)),
            pitch_accel=float(np.clip(1000 * math.sin(poses.pitch[i]), -1999, 1999)),
            echoes=batch.echoes[i].tobytes(),
        )
        pkt = encode_return(ret)
        if corrupted[i]:
            pkt = _corrupt(pkt, rng)
            while _SYNC_RE.search(pkt, 1):  # pragma: no cover - vanishingly rare
                pkt = _corrupt(encode_return(ret), rng)
        packets.append(pkt)

    # ---- segments as they arrive at the host: (t_arrive, ping index or −1, bytes, last?)
    seg_t: list[float] = []
    seg_ping: list[int] = []
    seg_data: list[bytes] = []
    seg_late: list[float] = []  # extra delay before the host reads this segment
    for i in range(n):
        pkt = packets[i]
        m = int(n_chunks[i])
        if m == 1:
            cuts = [0, IMX_LEN]
        else:
            inner = np.sort(rng.choice(np.arange(20, IMX_LEN - 20), size=m - 1, replace=False))
            cuts = [0, *inner.tolist(), IMX_LEN]
        t_first = t_send[i] + _LAN_S + _TX_S * cuts[1] / IMX_LEN
        for j in range(m):
            if j == 0:
                tj = t_first
            elif j == m - 1:
                tj = t_done[i]
            else:
                tj = t_first + gaps[i, 0]
            seg_t.append(float(tj))
            seg_ping.append(i)
            seg_data.append(pkt[cuts[j] : cuts[j + 1]])
            seg_late.append(0.0)
        if merge[i]:
            # The host reads the tail late: after 1 or 2 more replies are complete.
            k_more = 2 if rng.uniform() < 0.3 else 1
            tgt = min(i + k_more, n - 1)
            seg_late[-1] = max(0.0, float(t_done[tgt] - t_done[i])) + float(
                rng.uniform(0.00005, 0.0005))
        if i in garbage_after:
            tg = float(t_ping[i + 1] + rng.uniform(0.1, 0.8) * period)
            seg_t.append(tg)
            seg_ping.append(-1)
            seg_data.append(garbage_after[i])
            seg_late.append(0.0)

    # ---- reads: a read at time t_r returns every segment that has arrived by then
    records: list[tuple[float, bytes]] = []
    t_read = np.full(n, np.nan)
    j = 0
    n_seg = len(seg_t)
    n_merged = 0
    latency = rng.uniform(0.00002, 0.0003, size=n_seg)
    while j < n_seg:
        t_r = seg_t[j] + latency[j] + seg_late[j]
        k = j + 1
        while k < n_seg and seg_t[k] <= t_r:
            k += 1
        data = b"".join(seg_data[j:k])
        records.append((t_r, data))
        if len({p for p in seg_ping[j:k] if p >= 0}) > 1:
            n_merged += 1
        for q in range(j, k):
            p = seg_ping[q]
            if p >= 0 and (q + 1 == n_seg or seg_ping[q + 1] != p):
                t_read[p] = t_r  # this read completed reply p
        j = k

    pings["t_ping"] = t_ping
    pings["t_read"] = np.where(corrupted, np.nan, t_read)
    pings["head_angle_deg"] = head_deg
    pings["sonar_x"], pings["sonar_y"], pings["sonar_z"] = batch.origins.T
    pings["dir_x"], pings["dir_y"], pings["dir_z"] = batch.axis.T
    pings["roll"], pings["pitch"], pings["yaw"] = poses.roll, poses.pitch, poses.yaw
    pings["hit_x"], pings["hit_y"], pings["hit_z"] = batch.hit.T
    pings["hit_range"] = batch.hit_range
    pings["hit_object"] = batch.hit_object
    beyond = (np.arange(1, N_SAMPLES + 1) * sim.bin_m) >= sim.profile_min_range_m
    pings["peak_echo"] = batch.echoes[:, beyond].max(axis=1) if beyond.any() else 0
    pings["profile_range_m"] = batch.profile_range_m
    pings["corrupted"] = corrupted
    return SonarDive(
        records=records,
        pings=pings,
        period_s=period,
        n_corrupted=int(corrupted.sum()),
        n_garbage_bursts=len(garbage_after),
        n_split=int((n_chunks > 1).sum()),
        n_merged_reads=n_merged,
    )


# --------------------------------------------------------------------------------------------------
# Files


def _fmt(v: float, digits: int) -> str:
    return "" if not math.isfinite(v) else f"{v:.{digits}f}"


def write_truth(path_csv: Path, pings: npt.NDArray[np.void]) -> None:
    """Write ``truth/sonar_pings.csv``: one row per ping, in order.

    Header ``t,head_deg,sonar_x,sonar_y,sonar_z,hit_x,hit_y,hit_z,object``: ``t`` the ping's
    time (s, host clock), ``head_deg`` the head angle (degrees), the sonar origin and the first
    hit of the beam axis in ``map`` (m; empty fields and ``object`` empty when the axis meets
    nothing within range), ``object`` one of ``wall``, ``floor``, ``surface`` or a debris name.

    Args:
        path_csv: File to create.
        pings: Structured array of :data:`PING_DTYPE` (:attr:`SonarDive.pings`).
    """
    with open(path_csv, "w") as f:
        f.write("t,head_deg,sonar_x,sonar_y,sonar_z,hit_x,hit_y,hit_z,object\n")
        for p in pings:
            f.write(
                f"{p['t_ping']:.6f},{p['head_angle_deg']:.1f},"
                + ",".join(_fmt(float(p[c]), 5) for c in ("sonar_x", "sonar_y", "sonar_z",
                                                          "hit_x", "hit_y", "hit_z"))
                + f",{p['hit_object']}\n"
            )
