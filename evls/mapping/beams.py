"""Sonar beams into the world: ping times, echo detection, the mount, world points.

One IMAGENEX 831L return is one *beam*: 250 echo samples along a ray from the sonar origin, sample
``k`` centred at ``(k+1)·R/250`` m. Its direction in the ``sonar`` frame (INTERFACES.md §1) is
``(0, sin θ, −cos θ)`` for the head angle θ; the ``sonar`` frame sits at ``mount_xyz`` in
``base_link``, rotated by ``R_base_sonar = rpy_to_matrix(mount_rpy_deg)``; ``base_link`` sits at
the vehicle's pose in ``map``. So a sample at range ``r`` lands at::

    p_map = p_base + R_map_base · (mount_xyz + r · R_base_sonar · (0, sin θ, −cos θ))

with the vehicle pose **at the beam's own time**.

**Beam time.** The parser stamps a return with the host time of the read that completed it: at
least one ping period (``max(1/190 s, 2R/c + 3 ms)``) after the head fired, plus the reply's
transfer (~0.5 ms). When one read completes several returns (the host was late), they share that
stamp although the head fired them one ping cycle apart, so they are spaced back by a cycle each
(:func:`ping_times`). A reply split across reads is timed by the read that brought its first
bytes (:class:`~evls.mapping.mapper.SonarMapper` tracks it), not the one that completed it.

**Detection** (:func:`detect`, vectorised over a batch of beams and their samples). A sample
counts when it is at or above ``max(threshold, threshold_rel · beam maximum)`` and its range is
within ``[min_range_m, max_range_m]``. ``returns="first"`` keeps one point per beam: the
amplitude-weighted centroid (weights ``e − threshold/2``) of the first run of counting samples —
sub-sample accurate, and the middle of a saturated plateau falls out of it — with the run's peak
as intensity; a run cut off by the end of the range window is dropped (its centroid would be
short). ``returns="all"`` keeps every counting sample at its centre range.

Units: metres, seconds, radians unless a name says ``_deg``; positions in ``map``.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Final, Literal

import numpy as np
import numpy.typing as npt

from evls.fusion import Pose
from evls.geometry import rpy_matrices, rpy_to_matrix
from evls.wire.imagenex import ping_period_s

__all__ = [
    "FIRST_BYTES_LATENCY_S",
    "REPLY_LATENCY_S",
    "TURNAROUND_S",
    "BeamSettings",
    "Detections",
    "FramePoses",
    "SonarMount",
    "beam_directions_sonar",
    "detect",
    "ping_period_s",
    "ping_times",
    "place",
    "pose_arrays",
]

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
ReturnsMode = Literal["first", "all"]

#: Time from the end of the ping period to the host's read of a whole reply, s: the 283-byte reply
#: on 10 Mbit/s (0.23 ms), the LAN (0.1 ms) and the reader's wake-up (~0.2 ms).
REPLY_LATENCY_S: Final = 0.0005
#: Time from the end of the ping period to the host's read of a reply's first bytes, s: the LAN
#: and the first segment's transfer (a reply split across reads is timed by its first read).
FIRST_BYTES_LATENCY_S: Final = 0.0003
#: Extra time per ping cycle beyond the ping period, s: the reply's transfer, LAN and the host's
#: turnaround before it sends the next command (protocols.md §1.7; ~0.8 ms).
TURNAROUND_S: Final = 0.0008


def ping_times(
    t_stamp: float, ranges_m: Sequence[float], sound_speed_m_s: float = 1480.0
) -> list[float]:
    """Ping times of the returns that one read completed, s (host clock).

    The last return fired one ping period (plus :data:`REPLY_LATENCY_S`) before the stamp; each
    earlier one in the same read one ping cycle (period + :data:`TURNAROUND_S`) before the next.

    Args:
        t_stamp: Host time of the read, s.
        ranges_m: Full-scale range of each return in the read, in order, m.
        sound_speed_m_s: Speed of sound, m/s.

    Returns:
        One ping time per return, in order, s.
    """
    n = len(ranges_m)
    out = [0.0] * n
    t = t_stamp - REPLY_LATENCY_S
    for i in range(n - 1, -1, -1):
        period = ping_period_s(ranges_m[i], sound_speed_m_s)
        t -= period
        out[i] = t
        t -= TURNAROUND_S
    return out


@dataclass(frozen=True)
class BeamSettings:
    """Which echo samples become map points.

    Attributes:
        threshold: Absolute echo level a sample must reach, 0–255 display units (noise < 20,
            solid surfaces peak at ~145).
        threshold_rel: A sample must also reach this fraction of its beam's maximum (0 = off).
        min_range_m: Samples nearer than this are ignored, m (transducer ring-down, the vehicle).
        max_range_m: Samples beyond this are ignored, m (0 = the beam's full range).
        returns: ``"first"``: one point per beam, the first return; ``"all"``: every sample
            that counts.
        surface_mask_m: Points higher than ``−surface_mask_m`` (map z, m) are dropped: the
            water surface seen from below is a mirror, not a structure to map. Negative = off.
    """

    threshold: float = 60.0
    threshold_rel: float = 0.0
    min_range_m: float = 0.15
    max_range_m: float = 0.0
    returns: ReturnsMode = "first"
    surface_mask_m: float = 0.05

    def __post_init__(self) -> None:
        if not 0.0 <= self.threshold <= 255.0:
            raise ValueError(f"threshold {self.threshold} not in 0..255")
        if not 0.0 <= self.threshold_rel <= 1.0:
            raise ValueError(f"threshold_rel {self.threshold_rel} not in 0..1")
        if self.min_range_m < 0 or self.max_range_m < 0:
            raise ValueError("min_range_m and max_range_m must be ≥ 0")
        if self.returns not in ("first", "all"):
            raise ValueError(f"returns {self.returns!r} is not 'first' or 'all'")


@dataclass(frozen=True)
class Detections:
    """The samples of a batch of beams that count, one row per point.

    Attributes:
        beam: (P,) index of the beam in the batch.
        range_m: (P,) range along the beam, m.
        intensity: (P,) echo strength, 0–1 (sample value / 255).
    """

    beam: IntArray
    range_m: FloatArray
    intensity: FloatArray


def detect(
    echoes: npt.NDArray[np.uint8], range_m: npt.ArrayLike, settings: BeamSettings
) -> Detections:
    """Find the echo samples that count, for a batch of beams (no Python loop over samples).

    Args:
        echoes: (B, N) echo samples (N = 250 for the 831L), sample k centred at (k+1)·R/N.
        range_m: (B,) full-scale range of each beam, m (or a scalar for all).
        settings: Thresholds, range limits, first/all.

    Returns:
        The detections (at most one per beam with ``returns="first"``).
    """
    e = np.asarray(echoes)
    if e.ndim != 2:
        raise ValueError(f"echoes must be (B, N), got shape {e.shape}")
    b, n = e.shape
    if b == 0 or n == 0:
        return Detections(np.zeros(0, np.int64), np.zeros(0), np.zeros(0))
    full = np.broadcast_to(np.asarray(range_m, dtype=np.float64), (b,))
    r = np.arange(1, n + 1, dtype=np.float64)[None, :] * (full / n)[:, None]  # (B, N), m
    valid = r >= settings.min_range_m
    if settings.max_range_m > 0:
        valid &= r <= settings.max_range_m
    ef = e.astype(np.float32)
    peak = np.where(valid, ef, 0.0).max(axis=1)
    thr = np.maximum(np.float32(settings.threshold), np.float32(settings.threshold_rel) * peak)
    # A threshold of 0 would make every sample count, noise included: at least one unit.
    thr = np.maximum(thr, np.float32(1.0))
    above = valid & (ef >= thr[:, None])
    if settings.returns == "all":
        bi, ki = np.nonzero(above)
        return Detections(bi.astype(np.int64), r[bi, ki], ef[bi, ki].astype(np.float64) / 255.0)

    has = above.any(axis=1)
    first = np.argmax(above, axis=1)
    cols = np.arange(n)[None, :]
    # End of the first run: the first sample after its start that does not count.
    gap = ~above & (cols > first[:, None])
    end = np.where(gap.any(axis=1), np.argmax(gap, axis=1), n)
    run = (cols >= first[:, None]) & (cols < end[:, None])
    # Weights with half the threshold taken off: the centroid then sits on the pulse's peak
    # rather than being pulled by its flanks, and a saturated plateau gives its middle.
    w = np.where(run, ef - 0.5 * thr[:, None], 0.0).astype(np.float64)
    wsum = w.sum(axis=1)
    # A run that reaches the last sample in range is cut off by the range window: its centroid
    # would fall short of the surface (by ~5 cm on a floor seen obliquely at the full range).
    last_valid = n - 1 - np.argmax(valid[:, ::-1], axis=1)
    keep = has & (wsum > 0) & (end - 1 < last_valid)
    rr = (w * r).sum(axis=1)[keep] / wsum[keep]
    inten = np.where(run, ef, 0.0).max(axis=1)[keep].astype(np.float64) / 255.0
    return Detections(np.flatnonzero(keep).astype(np.int64), rr, inten)


def beam_directions_sonar(head_deg: npt.ArrayLike) -> FloatArray:
    """Beam axes in the ``sonar`` frame: ``(0, sin θ, −cos θ)``.

    Args:
        head_deg: (B,) head angles θ, degrees (0 = straight down the sonar's −z, +90 = +y).

    Returns:
        (B, 3) unit vectors.
    """
    th = np.radians(np.atleast_1d(np.asarray(head_deg, dtype=np.float64)))
    return np.stack([np.zeros_like(th), np.sin(th), -np.cos(th)], axis=1)


@dataclass(frozen=True)
class SonarMount:
    """Where the ``sonar`` frame sits in ``base_link``.

    Attributes:
        xyz: Sonar origin in ``base_link``, m.
        rpy_deg: ``R_base_sonar = rpy_to_matrix(radians(roll, pitch, yaw))``, degrees.
    """

    xyz: tuple[float, float, float] = (0.15, 0.0, 0.0)
    rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def R_base_sonar(self) -> FloatArray:
        """Rotation ``sonar`` → ``base_link`` (3×3)."""
        return self._R.copy()

    @cached_property
    def _R(self) -> FloatArray:
        r, p, y = (math.radians(a) for a in self.rpy_deg)
        return rpy_to_matrix(r, p, y)

    @cached_property
    def _t(self) -> FloatArray:
        return np.asarray(self.xyz, dtype=np.float64)


def pose_arrays(poses: Sequence[Pose]) -> tuple[FloatArray, FloatArray]:
    """Positions and rotations of a list of poses.

    Args:
        poses: B poses of ``base_link`` in ``map``.

    Returns:
        ``(p_map_base, R_map_base)``: (B, 3) m and (B, 3, 3).
    """
    a = np.array([(p.x, p.y, p.z, p.roll, p.pitch, p.yaw) for p in poses],
                 dtype=np.float64).reshape(-1, 6)
    return a[:, :3], rpy_matrices(a[:, 3], a[:, 4], a[:, 5])


def place(
    p_map_base: FloatArray,
    R_map_base: FloatArray,
    mount: SonarMount,
    head_deg: npt.ArrayLike,
    det: Detections,
) -> FloatArray:
    """World points of detections.

    Args:
        p_map_base: (B, 3) vehicle position per beam (at the beam's time), ``map``, m.
        R_map_base: (B, 3, 3) vehicle attitude per beam.
        mount: The sonar's mount on the vehicle.
        head_deg: (B,) head angle per beam, degrees.
        det: Detections indexing those beams.

    Returns:
        (P, 3) points in ``map``, m.
    """
    R_ms = R_map_base @ mount._R  # (B, 3, 3) sonar → map
    origin = p_map_base + R_map_base @ mount._t
    d = np.einsum("bij,bj->bi", R_ms, beam_directions_sonar(head_deg))
    bi = det.beam
    return origin[bi] + det.range_m[:, None] * d[bi]


class FramePoses:
    """The poses of the camera frames, for *latest pose* placement (beam-time placement off).

    A beam placed this way gets the pose of the last frame at or before its time, as a system
    would that holds the newest pose rather than asking for the pose at the beam's instant. Kept
    for ``keep_s`` seconds.
    """

    def __init__(self, keep_s: float = 30.0) -> None:
        """Create an empty store.

        Args:
            keep_s: How far back poses are kept, s.
        """
        self.keep_s = keep_s
        self._t: deque[float] = deque()
        self._p: deque[Pose] = deque()

    def add(self, pose: Pose) -> None:
        """Record the pose of a frame (frames arrive in time order; an older one is ignored)."""
        if self._t and pose.t < self._t[-1]:
            return
        self._t.append(pose.t)
        self._p.append(pose)
        while self._t[0] < pose.t - self.keep_s:
            self._t.popleft()
            self._p.popleft()

    def at(self, t: float) -> Pose | None:
        """The last frame's pose at or before ``t`` (s), or None if there is none."""
        i = bisect.bisect_right(self._t, t)
        return self._p[i - 1] if i > 0 else None

    def __len__(self) -> int:
        return len(self._t)
