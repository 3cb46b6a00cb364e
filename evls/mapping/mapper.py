"""The sonar mapper: socket bytes → returns → beams placed at their own time → the voxel map.

What the pipeline drives (all times host seconds, one clock)::

    mapper = SonarMapper(MapSettings(...), SonarMount(cfg.sonar.mount_xyz, cfg.sonar.mount_rpy_deg))
    mapper.feed(chunk.t, chunk.data)        # every sonar Chunk: parse, time and queue the beams
    mapper.add_frame_pose(pose)             # every fused frame pose (used by "latest" placement)
    mapper.place(fusion.pose_at, until=t)   # after a frame is fused at t: place beams up to t
    ...
    mapper.place(fusion.pose_at)            # at the end: place whatever is left
    mapper.write_ply(out / "cloud.ply")     # the exported map
    mapper.summary()                        # counters for summary.json

Beams wait in a queue until the pose source covers their time, because a beam's pose is
*interpolated* at the beam's own instant (``placement = "beam_time"``); ``"latest"`` instead takes
the pose of the last camera frame at or before it — the naive alternative, kept switchable for
comparison. A beam whose pose is ``lost`` (or ``predicted``, unless allowed) is not placed: it is
counted and kept, most recent first out of a bounded list, so that :meth:`SonarMapper.place_lost`
can place it later against a better pose source (e.g. a smoothed trajectory after the dive).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from evls.fusion import Pose
from evls.geometry import rpy_matrices
from evls.mapping.beams import (
    FIRST_BYTES_LATENCY_S,
    BeamSettings,
    FramePoses,
    ReturnsMode,
    SonarMount,
    detect,
    ping_period_s,
    ping_times,
    place,
)
from evls.mapping.debris import DebrisSettings, find_debris, write_debris_report
from evls.mapping.ply import write_ply
from evls.mapping.voxels import NewVoxels, SpeckleSettings, TankBounds, VoxelCloud, VoxelMap
from evls.wire.imagenex import (
    DEFAULT_OPTIONS,
    N_SAMPLES,
    ProtocolOptions,
    ReturnStreamParser,
    SonarReturn,
)

__all__ = ["MapCounters", "MapSettings", "PoseAt", "SonarMapper"]

#: A pose source: the vehicle's pose at a time (s), or None when it has none.
PoseAt = Callable[[float], Pose | None]
Placement = Literal["beam_time", "latest"]


@dataclass(frozen=True)
class MapSettings:
    """The ``[map]`` settings (every field a config key with this default).

    Attributes:
        voxel_m: Voxel edge, m.
        placement: ``"beam_time"``: each beam gets the pose at its own ping time;
            ``"latest"``: the pose of the last camera frame at or before it (for comparison).
        threshold: Absolute echo threshold, 0–255.
        threshold_rel: Relative threshold, fraction of the beam's maximum (0 = off).
        min_range_m: Ignore samples nearer than this, m.
        max_range_m: Ignore samples beyond this, m (0 = full range).
        returns: ``"first"`` (one point per beam) or ``"all"`` (every sample above threshold).
        surface_mask_m: Drop points above ``z = −surface_mask_m`` (the surface from below);
            negative = keep them.
        place_predicted: Place beams whose pose is ``predicted`` (propagated past the last fix).
        tank_radius_m: Tank radius, m (the map's bound).
        tank_depth_m: Floor depth, m (the map's bound).
        tank_center_xy: Tank axis in ``map``, m.
        bounds_margin_m: Tolerance outside wall, floor and surface, m.
        max_voxels: Hard cap on stored voxels.
        speckle_keep_hits: Voxels with at least this many hits are always exported.
        speckle_min_neighbours: Others need this many occupied voxels within
            ``speckle_radius_m`` (0 = no speckle filter).
        speckle_radius_m: Speckle neighbourhood radius, m.
        lost_keep: Beams without a usable pose kept for later placement (the newest).
        queue_max: Beams waiting for their pose at most; older ones are set aside as lost.
        batch_beams: Placed beams are turned into points in batches of this many (numpy's
            per-call overhead would dominate one frame's ~6 beams); exports flush first.
        sound_speed_m_s: Speed of sound, m/s (ping period, hence beam time).
    """

    voxel_m: float = 0.02
    placement: Placement = "beam_time"
    threshold: float = 60.0
    threshold_rel: float = 0.0
    min_range_m: float = 0.15
    max_range_m: float = 0.0
    returns: ReturnsMode = "first"
    surface_mask_m: float = 0.05
    place_predicted: bool = True
    tank_radius_m: float = 2.5
    tank_depth_m: float = 5.0
    tank_center_xy: tuple[float, float] = (0.0, 0.0)
    bounds_margin_m: float = 0.05
    max_voxels: int = 4_000_000
    speckle_keep_hits: int = 3
    speckle_min_neighbours: int = 1
    speckle_radius_m: float = 0.1
    lost_keep: int = 20_000
    queue_max: int = 4096
    batch_beams: int = 64
    sound_speed_m_s: float = 1480.0

    def __post_init__(self) -> None:
        if self.placement not in ("beam_time", "latest"):
            raise ValueError(f"placement {self.placement!r} is not 'beam_time' or 'latest'")
        if not (self.voxel_m > 0 and self.tank_radius_m > 0 and self.tank_depth_m > 0):
            raise ValueError("voxel_m, tank_radius_m and tank_depth_m must be positive")
        self.beam_settings()  # validates the detection fields

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> MapSettings:
        """Build from a dict (e.g. a config section's ``model_dump()``); unknown keys are an
        error.

        Args:
            data: Any subset of the fields.

        Returns:
            The settings.

        Raises:
            ValueError: Naming an unknown key or a bad value.
        """
        known = {f.name for f in fields(cls)}
        extra = sorted(set(data) - known)
        if extra:
            raise ValueError(f"[map]: unknown key {extra[0]!r}")
        d = dict(data)
        if "tank_center_xy" in d:
            d["tank_center_xy"] = tuple(d["tank_center_xy"])
        return cls(**d)

    def beam_settings(self) -> BeamSettings:
        """The detection part."""
        return BeamSettings(threshold=self.threshold, threshold_rel=self.threshold_rel,
                            min_range_m=self.min_range_m, max_range_m=self.max_range_m,
                            returns=self.returns, surface_mask_m=self.surface_mask_m)

    def speckle(self) -> SpeckleSettings:
        """The speckle filter."""
        return SpeckleSettings(self.speckle_keep_hits, self.speckle_min_neighbours,
                               self.speckle_radius_m)

    def bounds(self) -> TankBounds:
        """The map's bounds."""
        return TankBounds(self.tank_radius_m, self.tank_depth_m, self.tank_center_xy,
                          self.bounds_margin_m)


@dataclass
class MapCounters:
    """What the mapper counted (for ``summary.json``).

    Attributes:
        beams: Returns with echoes received (IMX).
        profile_only: IPX returns (no echoes: nothing to map).
        beams_placed: Beams placed with a pose.
        beams_lost: Beams set aside without a usable pose (lost, predicted when not allowed,
            or queue overflow), cumulative.
        beams_relocated: Of those, placed later by :meth:`SonarMapper.place_lost`.
        beams_empty: Placed beams with no sample above threshold.
        points_detected: Points from the placed beams.
        points_masked: Of those, dropped by the surface mask.
        points_mapped: Inserted into the voxel map (inside its bounds).
    """

    beams: int = 0
    profile_only: int = 0
    beams_placed: int = 0
    beams_lost: int = 0
    beams_relocated: int = 0
    beams_empty: int = 0
    points_detected: int = 0
    points_masked: int = 0
    points_mapped: int = 0


# A queued beam: (ping time, receive stamp, head angle deg, full range m, 250 echo bytes).
_Beam = tuple[float, float, float, float, bytes]


class SonarMapper:
    """Parser, beam queue, placement and the voxel map behind a few calls.

    Attributes:
        settings: The ``[map]`` settings.
        mount: The sonar's mount on the vehicle.
        parser: The IMAGENEX stream parser (its counters go into :meth:`summary`).
        map: The voxel map.
        counters: Beam and point counts.
        frame_poses: The frame poses seen (for ``placement = "latest"``).
    """

    def __init__(self, settings: MapSettings | None = None, mount: SonarMount | None = None,
                 protocol: ProtocolOptions = DEFAULT_OPTIONS) -> None:
        """Create a mapper with an empty map.

        Args:
            settings: The ``[map]`` settings (default :class:`MapSettings`).
            mount: The sonar's mount (``[sonar] mount_xyz``, ``mount_rpy_deg``).
            protocol: Options of the 831L return format (``[sonar] status_layout``, …).
        """
        self.settings = settings or MapSettings()
        self.mount = mount or SonarMount()
        self.parser = ReturnStreamParser(protocol)
        self.map = VoxelMap(self.settings.voxel_m, self.settings.bounds(),
                            self.settings.max_voxels)
        self.counters = MapCounters()
        self.frame_poses = FramePoses()
        self._beam_settings = self.settings.beam_settings()
        self._queue: deque[_Beam] = deque()
        self._t_partial = -math.inf  # time of the read that began the parser's partial packet
        self._lost: deque[_Beam] = deque(maxlen=max(0, self.settings.lost_keep))
        # Placed beams (pose resolved) waiting for the vectorised detection and insertion.
        self._pending: list[_Beam] = []
        self._pending_pose: list[tuple[float, float, float, float, float, float]] = []
        #: Called with the points that opened a new voxel of the map, each voxel once, at its
        #: first hit ((N, 3) map m float32, (N,) 0–1 float32): the viewer's feed, so what it
        #: shows is bounded by the voxel map, not by the beams received. Runs on the caller's
        #: thread.
        self.on_points: Callable[[npt.NDArray[np.float32], npt.NDArray[np.float32]], None] | \
            None = None
        #: While True, beams are parsed and counted but nothing is added to the map.
        self.paused = False
        self._new = NewVoxels(self.settings.voxel_m, self.settings.bounds())

    @property
    def voxels_seen(self) -> int:
        """Voxels hit since the start (or the last :meth:`clear`): the points the viewer was
        given. A plain int, safe to read from another thread (``map.n_voxels`` is not: it
        merges the map's staged points)."""
        return self._new.count

    def clear(self) -> None:
        """Empty the map (the counters and the stream parser carry on)."""
        self.flush()
        self.map = VoxelMap(self.settings.voxel_m, self.settings.bounds(),
                            self.settings.max_voxels)
        self._new = NewVoxels(self.settings.voxel_m, self.settings.bounds())

    def set_paused(self, paused: bool) -> None:
        """Pause or resume adding to the map; beams placed before take effect first."""
        self.flush()
        self.paused = bool(paused)

    def set_threshold(self, threshold: float) -> None:
        """Change the absolute echo threshold (0–255) for the beams from now on; beams placed
        before are detected with the old one. The map keeps what it holds (clear it to rebuild
        with the new threshold only).

        Raises:
            ValueError: Out of range.
        """
        self.flush()
        self.settings = replace(self.settings, threshold=float(threshold))
        self._beam_settings = self.settings.beam_settings()

    # ------------------------------------------------------------------ input
    def feed(self, t: float, data: bytes | bytearray | memoryview) -> int:
        """One socket read: parse it, time its returns and queue their beams.

        Args:
            t: Host receive time of the read, s.
            data: The bytes read.

        Returns:
            Beams queued.
        """
        before = self.parser.pending
        got = self.parser.feed(t, data)
        # The first return of this read began in an earlier one (a reply split across reads):
        # its first bytes' arrival times its ping better than this read, up to 4 ms later.
        started = self._t_partial if before > 0 else None
        if self.parser.pending > 0 and (got or before == 0):
            self._t_partial = t  # a new partial packet began in this read
        if not got:
            return 0
        return self.add_returns(t, [r for _, r in got], started)

    def add_returns(self, t_stamp: float, returns: list[SonarReturn],
                    t_first_bytes: float | None = None) -> int:
        """Queue the returns that one read completed (if the caller parses the stream itself).

        Args:
            t_stamp: Host time of the read that completed them, s (their common stamp).
            returns: The returns, in stream order.
            t_first_bytes: Host time of the read that brought the first bytes of the first
                return, if that was an earlier read, s.

        Returns:
            Beams queued (IPX returns carry no echoes and are only counted).
        """
        times = ping_times(t_stamp, [r.range_m for r in returns], self.settings.sound_speed_m_s)
        if t_first_bytes is not None and returns:
            t0 = t_first_bytes - FIRST_BYTES_LATENCY_S - ping_period_s(
                returns[0].range_m, self.settings.sound_speed_m_s)
            times[0] = min(times[0], t0)
        n = 0
        for tp, r in zip(times, returns, strict=True):
            if r.kind != "IMX" or len(r.echoes) != N_SAMPLES:
                self.counters.profile_only += 1
                continue
            self._queue.append((tp, t_stamp, r.head_angle_deg, r.range_m, bytes(r.echoes)))
            n += 1
        self.counters.beams += n
        while len(self._queue) > self.settings.queue_max:
            self._set_aside(self._queue.popleft())
        return n

    def add_frame_pose(self, pose: Pose) -> None:
        """Record a fused frame pose (what ``placement = "latest"`` places beams with)."""
        if pose.status != "lost" and math.isfinite(pose.x):
            self.frame_poses.add(pose)

    @property
    def queued(self) -> int:
        """Beams waiting for their pose."""
        return len(self._queue)

    @property
    def lost_beams(self) -> int:
        """Beams currently set aside (bounded by ``lost_keep``)."""
        return len(self._lost)

    # ------------------------------------------------------------------ placement
    def place(self, pose_at: PoseAt, until: float = math.inf) -> int:
        """Place the queued beams whose ping time is at or before ``until``.

        Args:
            pose_at: The pose source: ``pose_at(t)`` → the vehicle's pose at t (s), or None.
                Ignored with ``placement = "latest"`` (the recorded frame poses are used).
            until: Place beams up to this time, s: the newest time the pose source covers
                (e.g. the last fused frame), so no beam is placed on an extrapolated pose.

        Returns:
            Beams placed (their points reach the map in batches of ``batch_beams``, and at any
            export).
        """
        batch: list[_Beam] = []
        while self._queue and self._queue[0][0] <= until:
            batch.append(self._queue.popleft())
        if not batch:
            return 0
        return self._place_batch(batch, pose_at, relocate=False)

    def place_lost(self, pose_at: PoseAt) -> int:
        """Try the set-aside beams again with another pose source (e.g. after the dive).

        Args:
            pose_at: The pose source (beam-time placement is used whatever the setting).

        Returns:
            Beams placed; beams still without a pose stay set aside.
        """
        batch = list(self._lost)
        self._lost.clear()
        n = self._place_batch(batch, pose_at, relocate=True)
        self.flush()
        return n

    def _set_aside(self, beam: _Beam) -> None:
        self.counters.beams_lost += 1
        self._lost.append(beam)

    def _pose_for(self, beam: _Beam, pose_at: PoseAt, relocate: bool) -> Pose | None:
        if self.settings.placement == "latest" and not relocate:
            pose = self.frame_poses.at(beam[0])
        else:
            pose = pose_at(beam[0])
        if pose is None or pose.status == "lost" or not math.isfinite(pose.x):
            return None
        if pose.status == "predicted" and not self.settings.place_predicted:
            return None
        return pose

    def _place_batch(self, batch: list[_Beam], pose_at: PoseAt, relocate: bool) -> int:
        """Resolve each beam's pose now; the vectorised part runs on batches of beams."""
        n = 0
        for b in batch:
            pose = self._pose_for(b, pose_at, relocate)
            if pose is None:
                if relocate:
                    self._lost.append(b)  # still no pose: keep it, not counted twice
                else:
                    self._set_aside(b)
                continue
            self._pending.append(b)
            self._pending_pose.append((pose.x, pose.y, pose.z, pose.roll, pose.pitch, pose.yaw))
            n += 1
        self.counters.beams_placed += n
        if relocate:
            self.counters.beams_relocated += n
        if len(self._pending) >= self.settings.batch_beams:
            self.flush()
        return n

    def flush(self) -> int:
        """Turn the placed beams still pending into map points (done by itself every
        ``batch_beams`` beams, and before any export).

        Returns:
            Points inserted into the map.
        """
        beams, poses = self._pending, self._pending_pose
        if not beams:
            return 0
        self._pending, self._pending_pose = [], []
        c = self.counters
        echoes = np.frombuffer(b"".join(b[4] for b in beams), np.uint8).reshape(-1, N_SAMPLES)
        head = np.fromiter((b[2] for b in beams), np.float64, len(beams))
        full = np.fromiter((b[3] for b in beams), np.float64, len(beams))
        det = detect(echoes, full, self._beam_settings)
        c.beams_empty += len(beams) - int(np.unique(det.beam).size)
        c.points_detected += len(det.beam)
        if len(det.beam) == 0:
            return 0
        a = np.array(poses, dtype=np.float64)
        R_base = rpy_matrices(a[:, 3], a[:, 4], a[:, 5])
        xyz = place(a[:, :3], R_base, self.mount, head, det)
        inten = det.intensity
        if self._beam_settings.surface_mask_m >= 0:
            keep = xyz[:, 2] <= -self._beam_settings.surface_mask_m
            c.points_masked += int(len(keep) - keep.sum())
            xyz, inten = xyz[keep], inten[keep]
        if self.paused:
            return 0
        n = self.map.insert(xyz, inten)
        c.points_mapped += n
        first = self._new.first_hits(xyz)
        if self.on_points is not None and len(first):
            self.on_points(xyz[first].astype(np.float32), inten[first].astype(np.float32))
        return n

    # ------------------------------------------------------------------ output
    def cloud(self) -> VoxelCloud:
        """The map as points (speckle removed, mean of hits per voxel)."""
        self.flush()
        return self.map.export(self.settings.speckle())

    def write_ply(self, path: Path | str) -> int:
        """Write ``cloud.ply`` (x, y, z, intensity, hits).

        Args:
            path: The file.

        Returns:
            Points written.
        """
        c = self.cloud()
        return write_ply(path, c.xyz, c.intensity, c.hits,
                         comments=("EVLS sonar map, frame map (m), intensity 0-1",
                                   f"voxel_m {self.settings.voxel_m:g}"))

    def write_outputs(self, out_dir: Path | str,
                      debris: DebrisSettings | None = None) -> dict[str, Any]:
        """Write the end-of-run products: ``cloud.ply``, ``debris.json`` and ``debris.png``.

        Args:
            out_dir: The run's output folder (must exist).
            debris: The ``[debris]`` settings (default :class:`DebrisSettings`).

        Returns:
            A few figures for ``summary.json``: points, objects, floor level.
        """
        out = Path(out_dir)
        c = self.cloud()
        write_ply(out / "cloud.ply", c.xyz, c.intensity, c.hits,
                  comments=("EVLS sonar map, frame map (m), intensity 0-1",
                            f"voxel_m {self.settings.voxel_m:g}"))
        report = find_debris(c.xyz, self.settings.bounds(), debris, intensity=c.intensity)
        write_debris_report(report, out, debris)
        return {"cloud_points": len(c), "debris_objects": len(report.objects),
                "floor_z_m": round(report.floor_z, 4)}

    def summary(self) -> dict[str, Any]:
        """Counters and settings for ``summary.json``."""
        self.flush()
        p = self.parser
        return {
            "sonar_packets_ok": p.packets_ok,
            "sonar_packets_bad": p.bad_packets,
            "sonar_bytes_skipped": p.bytes_skipped,
            "sonar_resyncs": p.resyncs,
            **asdict(self.counters),
            "beams_queued": len(self._queue),
            "beams_set_aside_now": len(self._lost),
            "map": self.map.stats(),
            "map_settings": {k: (list(v) if isinstance(v, tuple) else v)
                             for k, v in asdict(self.settings).items()},
        }
