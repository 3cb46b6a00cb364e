"""Mapping a simulated dive with its true poses (tests, benchmarks, the mapper's own scoring).

:class:`TruthPoses` interpolates ``truth/poses.csv`` (one row per camera frame) at any time, as
the fusion's ``pose_at`` would; :func:`map_dive` drives a :class:`SonarMapper` over a dive's
``sonar.bin`` in the same pattern as the pipeline: chunks in time order, each camera frame's pose
recorded and the queued beams placed up to that frame. :func:`make_sonar_dive` writes the sonar
half of a simulated dive (no video: seconds instead of a minute), with the same scene, trajectory
and sonar as ``evls simulate`` for that seed.
"""

from __future__ import annotations

import bisect
import math
from pathlib import Path

import numpy as np
import numpy.typing as npt

from evls.config import Config, SonarConfig, config_to_toml, load_config
from evls.divefiles import read_sonar_bin, write_sonar_bin
from evls.fusion import Pose
from evls.mapping.beams import SonarMount
from evls.mapping.mapper import MapSettings, SonarMapper

__all__ = ["TruthPoses", "dive_mount", "make_sonar_dive", "map_dive"]


class TruthPoses:
    """The true poses of a simulated dive, interpolated linearly (yaw unwrapped) at any time.

    Attributes:
        t: (F,) frame times, s.
        values: (F, 6) x, y, z, yaw (unwrapped), roll, pitch (m, rad).
    """

    def __init__(self, t: npt.NDArray[np.float64], values: npt.NDArray[np.float64]) -> None:
        """Create from arrays (``values`` columns x, y, z, yaw, roll, pitch; yaw may wrap)."""
        self.t = np.asarray(t, dtype=np.float64)
        v = np.array(values, dtype=np.float64)
        v[:, 3] = np.unwrap(v[:, 3])
        self.values = v
        self._tl = self.t.tolist()
        self._vl = v.tolist()

    @classmethod
    def load(cls, dive: Path | str) -> TruthPoses:
        """Read ``DIVE/truth/poses.csv`` (header ``t,x,y,z,yaw,roll,pitch``)."""
        a = np.loadtxt(Path(dive) / "truth" / "poses.csv", delimiter=",", skiprows=1, ndmin=2)
        return cls(a[:, 0], a[:, 1:7])

    def _pose(self, t: float, row: list[float]) -> Pose:
        x, y, z, yaw, roll, pitch = row
        yaw = (yaw + math.pi) % (2 * math.pi) - math.pi
        return Pose(t, x, y, z, yaw, roll, pitch, "ok")

    def pose_at(self, t: float) -> Pose | None:
        """The pose at ``t`` (s), interpolated between frames; None outside the frames (as the
        fusion has no pose before its first fix, and only a prediction after its last)."""
        tl = self._tl
        i = bisect.bisect_right(tl, t)
        if i <= 0 or (i >= len(tl) and t > tl[-1]):
            return None
        if i >= len(tl):
            return self._pose(t, self._vl[-1])
        t0, t1 = tl[i - 1], tl[i]
        a = (t - t0) / (t1 - t0) if t1 > t0 else 0.0
        v0, v1 = self._vl[i - 1], self._vl[i]
        return self._pose(t, [p + a * (q - p) for p, q in zip(v0, v1, strict=True)])

    def frame_pose(self, k: int) -> Pose:
        """The pose of frame ``k`` exactly."""
        return self._pose(self._tl[k], self._vl[k])

    def latest_at(self, t: float) -> Pose | None:
        """The pose of the last frame at or before ``t`` (s), or None before the first."""
        i = bisect.bisect_right(self._tl, t)
        return self.frame_pose(i - 1) if i > 0 else None


def dive_mount(dive: Path | str) -> SonarMount:
    """The sonar mount from a dive's ``config.toml`` (the defaults if it has none)."""
    path = Path(dive) / "config.toml"
    cfg = load_config(path if path.exists() else None)
    return SonarMount(cfg.sonar.mount_xyz, cfg.sonar.mount_rpy_deg)


def map_dive(dive: Path | str, settings: MapSettings | None = None,
             poses: TruthPoses | None = None, mount: SonarMount | None = None) -> SonarMapper:
    """Map a dive's ``sonar.bin`` with its true poses, as the pipeline would drive the mapper.

    Args:
        dive: The dive folder (needs ``sonar.bin`` and ``truth/poses.csv``).
        settings: Map settings (``placement`` chooses beam-time or latest-frame poses).
        poses: The true poses (read from the dive if not given).
        mount: The sonar mount (from the dive's ``config.toml`` if not given).

    Returns:
        The mapper, every beam placed.
    """
    dive = Path(dive)
    poses = poses or TruthPoses.load(dive)
    mapper = SonarMapper(settings, mount or dive_mount(dive))
    records = read_sonar_bin(dive / "sonar.bin").rows
    frame_t = poses.t
    k = 0
    for t, data in records:
        # Frames up to this read are fused: record their poses and place the beams they cover.
        while k < len(frame_t) and frame_t[k] <= t:
            mapper.add_frame_pose(poses.frame_pose(k))
            mapper.place(poses.pose_at, until=float(frame_t[k]))
            k += 1
        mapper.feed(t, data)
    while k < len(frame_t):
        mapper.add_frame_pose(poses.frame_pose(k))
        k += 1
    mapper.place(poses.pose_at)
    return mapper


def make_sonar_dive(out: Path | str, seed: int, duration_s: float = 60.0,
                    scenario: str = "naraha", fps: float = 15.0) -> Path:
    """Write a sonar-only simulated dive: ``sonar.bin``, ``config.toml`` and ``truth/``
    (``poses.csv`` at the frame times, ``scene.json``, ``sonar_pings.csv``).

    The scene, the trajectory and the sonar stream are those ``evls simulate`` makes for the same
    scenario, seed and duration; only the camera (and the serial line) are left out.

    Args:
        out: Folder to create.
        seed: The dive's seed.
        duration_s: Length, s.
        scenario: Scenario name (``naraha``, ``clean``, …).
        fps: Frame rate of the truth poses (the camera's), Hz.

    Returns:
        The folder.
    """
    # Imported here: the simulator is only needed to make test data, not to map.
    import json

    from evls.sim.scene import SCENARIOS, make_scene
    from evls.sim.simulate import T0
    from evls.sim.sonar_gen import SonarSim, simulate_sonar, write_truth
    from evls.sim.trajectory import Trajectory

    out = Path(out)
    (out / "truth").mkdir(parents=True, exist_ok=True)
    sc = SCENARIOS[scenario]
    scene = make_scene(sc, seed)
    traj = Trajectory(seed, duration_s)
    n = max(1, round(duration_s * fps))
    times = T0 + np.arange(n) / fps
    p = traj.poses(times)
    rows = np.column_stack([times, p.x, p.y, p.z, p.yaw, p.roll, p.pitch])
    np.savetxt(out / "truth" / "poses.csv", rows, delimiter=",", fmt="%.9f",
               header="t,x,y,z,yaw,roll,pitch", comments="")
    cfg = SonarConfig()
    sim = SonarSim(range_m=cfg.range_m, step_deg=cfg.step_deg, start_gain_db=cfg.start_gain_db,
                   mount_xyz=cfg.mount_xyz, mount_rpy_deg=cfg.mount_rpy_deg)
    dive = simulate_sonar(scene, traj, sim, 0.05, float(times[-1]) + 0.5 / fps, seed,
                          sc.sonar_faults)
    write_sonar_bin(out / "sonar.bin", dive.records)
    write_truth(out / "truth" / "sonar_pings.csv", dive.pings)
    (out / "truth" / "scene.json").write_text(json.dumps(scene.to_json(), indent=2))
    (out / "config.toml").write_text(config_to_toml(Config(sonar=cfg), ("sonar",),
                                                    skip=frozenset({"source", "device", "file"})))
    return out
