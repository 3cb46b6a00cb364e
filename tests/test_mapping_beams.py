"""Beams into the world (evls.mapping.beams) and the mapper's beam handling (evls.mapping.mapper).

Hand-computed geometry first (straight down, sideways, each attitude angle alone, a rotated
mount), then the simulator's own echo of a ping cast at a known pose, detection thresholds,
ping times, and the mapper's handling of lost poses and latest-pose placement.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from evls.fusion import Pose
from evls.geometry import rpy_matrices, rpy_to_matrix
from evls.mapping.beams import (
    FIRST_BYTES_LATENCY_S,
    REPLY_LATENCY_S,
    TURNAROUND_S,
    BeamSettings,
    Detections,
    FramePoses,
    SonarMount,
    detect,
    ping_period_s,
    ping_times,
    place,
)
from evls.mapping.mapper import MapSettings, SonarMapper
from evls.sim.scene import SCENARIOS, Scene, Tank
from evls.sim.sonar_gen import SonarSim, cast_pings, sonar_frames
from evls.sim.sonar_gen import ping_period_s as sim_period
from evls.sim.trajectory import Poses
from evls.wire.imagenex import N_SAMPLES, SonarReturn, encode_return

R5 = 5.0
BIN = R5 / N_SAMPLES
CENTRES = np.arange(1, N_SAMPLES + 1) * BIN


def echo(peaks: list[tuple[float, float]], sigma_m: float = 0.0314, noise: float = 0.0,
         seed: int = 0) -> np.ndarray:
    """250 echo samples with Gaussian peaks (range m, amplitude) on a 5 m range."""
    e = np.zeros(N_SAMPLES)
    for r, a in peaks:
        e += a * np.exp(-0.5 * ((CENTRES - r) / sigma_m) ** 2)
    if noise:
        e += np.random.default_rng(seed).rayleigh(noise, N_SAMPLES)
    return np.clip(np.rint(e), 0, 255).astype(np.uint8)


DEFAULT_MOUNT = SonarMount()


def world_point(pose: tuple[float, ...], head_deg: float, r: float,
                mount: SonarMount = DEFAULT_MOUNT) -> np.ndarray:
    """One detection at range r placed by the module under test."""
    x, y, z, roll, pitch, yaw = pose
    det = Detections(np.array([0]), np.array([r]), np.array([0.5]))
    R = rpy_matrices(np.array([roll]), np.array([pitch]), np.array([yaw]))
    return place(np.array([[x, y, z]]), R, mount, [head_deg], det)[0]


# --------------------------------------------------------------------------- geometry


def test_straight_down_from_the_default_mount() -> None:
    p = world_point((1.0, -0.5, -2.0, 0.0, 0.0, 0.0), 0.0, 1.7)
    # Sonar at mount (0.15, 0, 0) in base_link; θ = 0 is the sonar's −z.
    np.testing.assert_allclose(p, [1.15, -0.5, -3.7], atol=1e-12)


def test_sideways_is_plus_y() -> None:
    p = world_point((0.0, 0.0, -2.0, 0.0, 0.0, 0.0), 90.0, 1.0)
    np.testing.assert_allclose(p, [0.15, 1.0, -2.0], atol=1e-12)
    p = world_point((0.0, 0.0, -2.0, 0.0, 0.0, 0.0), -90.0, 1.0)
    np.testing.assert_allclose(p, [0.15, -1.0, -2.0], atol=1e-12)


def test_yaw_roll_pitch_each_alone() -> None:
    half_pi = math.pi / 2
    # Yaw 90°: body +x is map +y, so the mount's 0.15 m forward becomes +y.
    np.testing.assert_allclose(world_point((0, 0, -2, 0, 0, half_pi), 0.0, 1.0),
                               [0.0, 0.15, -3.0], atol=1e-12)
    # Roll 90° (Rx): body −z → map +y, so the down beam points to +y.
    np.testing.assert_allclose(world_point((0, 0, -2, half_pi, 0, 0), 0.0, 1.0),
                               [0.15, 1.0, -2.0], atol=1e-12)
    # Pitch 90° (Ry): body x → map −z, body −z → map −x.
    np.testing.assert_allclose(world_point((0, 0, -2, 0, half_pi, 0), 0.0, 1.0),
                               [-1.0, 0.0, -2.15], atol=1e-12)


def test_rotated_mount() -> None:
    # Sonar axis along body +y (mount yaw 90°), 10 cm up: θ = 90° (sonar +y) is body −x.
    mount = SonarMount((0.0, 0.0, 0.1), (0.0, 0.0, 90.0))
    np.testing.assert_allclose(world_point((0, 0, -1, 0, 0, 0), 90.0, 2.0, mount),
                               [-2.0, 0.0, -0.9], atol=1e-12)


def test_general_pose_matches_the_simulators_frames() -> None:
    # An independent implementation (the simulator's) of the same frames, non-trivial everything.
    rng = np.random.default_rng(3)
    mount = SonarMount((0.12, -0.03, 0.05), (4.0, -7.0, 12.0))
    sim = SonarSim(mount_xyz=mount.xyz, mount_rpy_deg=mount.rpy_deg)
    for _ in range(20):
        x, y, z = rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-4, -1)
        roll, pitch, yaw = rng.uniform(-0.4, 0.4), rng.uniform(-0.4, 0.4), rng.uniform(-3, 3)
        head = float(rng.uniform(-180, 180))
        r = float(rng.uniform(0.5, 4.5))
        poses = Poses(*(np.array([v]) for v in (0.0, x, y, z, yaw, roll, pitch)))
        origin, R_ms = sonar_frames(poses, sim)
        th = math.radians(head)
        expect = origin[0] + r * (R_ms[0] @ [0.0, math.sin(th), -math.cos(th)])
        got = world_point((x, y, z, roll, pitch, yaw), head, r, mount)
        np.testing.assert_allclose(got, expect, atol=1e-12)


def test_rpy_matrices_match_geometry() -> None:
    a = np.array([[0.1, -0.2, 2.5], [-0.3, 0.25, -1.0]])
    R = rpy_matrices(a[:, 0], a[:, 1], a[:, 2])
    for k in range(2):
        np.testing.assert_allclose(R[k], rpy_to_matrix(*a[k]), atol=1e-14)


def test_simulated_ping_lands_on_its_truth_hit() -> None:
    """The simulator's own echo (19 rays, speckle, noise) of a ping at a known rolled, pitched and
    yawed pose: the detected point is within a few mm of the axis ray's true hit."""
    scene = Scene("t", 0, Tank(), [], [], SCENARIOS["clean"].camera)
    sim = SonarSim()
    mount = SonarMount(sim.mount_xyz, sim.mount_rpy_deg)
    rng = np.random.default_rng(7)
    heads = np.array([-150.0, -60.0, -20.0, 0.0, 15.0, 45.0, 80.0, 120.0])
    n = len(heads)
    pose = (0.4, -0.3, -2.2, 0.05, -0.04, 0.8)  # x y z roll pitch yaw
    poses = Poses(np.zeros(n), *(np.full(n, v) for v in (pose[0], pose[1], pose[2], pose[5],
                                                        pose[3], pose[4])))
    batch = cast_pings(scene, poses, heads, sim, rng)
    det = detect(batch.echoes, R5, BeamSettings(surface_mask_m=-1))
    R = rpy_matrices(np.full(n, pose[3]), np.full(n, pose[4]), np.full(n, pose[5]))
    pts = place(np.tile(pose[:3], (n, 1)), R, mount, heads, det)
    for k, b in enumerate(det.beam):
        if batch.hit_object[b] in ("wall", "floor"):
            assert np.linalg.norm(pts[k] - batch.hit[b]) < 0.01, (heads[b], batch.hit_object[b])
    assert (np.isin(batch.hit_object[det.beam], ["wall", "floor"])).sum() >= 5


# --------------------------------------------------------------------------- detection


def test_one_peak_at_a_known_range_sub_sample() -> None:
    for r0 in (0.8123, 2.345, 4.01):
        d = detect(echo([(r0, 150.0)], noise=3.0)[None, :], R5, BeamSettings())
        assert d.beam.tolist() == [0]
        assert abs(d.range_m[0] - r0) < 0.003
        assert d.intensity[0] == pytest.approx(150 / 255, abs=0.03)


def test_saturated_plateau_gives_its_middle() -> None:
    e = np.zeros(N_SAMPLES, np.uint8)
    e[96:100] = [80, 150, 230, 255]
    e[100:107] = 255
    e[107:111] = [255, 230, 150, 80]  # samples 99..107 saturated: a plateau around 103
    d = detect(e[None, :], R5, BeamSettings())
    # Symmetric around sample index 103 → its centre range (103 + 1)·Δ, not the first 255.
    assert d.range_m[0] == pytest.approx(104 * BIN, abs=0.002)


def test_thresholds_min_range_first_and_all() -> None:
    e = echo([(1.0, 80.0), (2.5, 200.0)])[None, :]
    first = BeamSettings(threshold=60)
    assert detect(e, R5, first).range_m[0] == pytest.approx(1.0, abs=0.003)
    assert detect(e, R5, BeamSettings(threshold=100)).range_m[0] == pytest.approx(2.5, abs=0.003)
    rel = BeamSettings(threshold=20, threshold_rel=0.5)  # 0.5 · 200 = 100 > the weak echo
    assert detect(e, R5, rel).range_m[0] == pytest.approx(2.5, abs=0.003)
    assert detect(e, R5, BeamSettings(min_range_m=1.5)).range_m[0] == pytest.approx(2.5,
                                                                                   abs=0.003)
    assert len(detect(e, R5, BeamSettings(max_range_m=0.5)).beam) == 0
    allpts = detect(e, R5, BeamSettings(threshold=60, returns="all"))
    assert len(allpts.beam) == int((e[0] >= 60).sum()) > 4
    assert set(np.round(allpts.range_m / BIN).astype(int) - 1) == set(np.flatnonzero(e[0] >= 60))
    assert np.all(allpts.intensity >= 60 / 255)
    # Nothing above threshold: no detection (noise alone never counts).
    assert len(detect(echo([], noise=4.0)[None, :], R5, BeamSettings()).beam) == 0


def test_ring_down_below_min_range_is_ignored() -> None:
    e = echo([(3.0, 120.0)])
    e[:3] = 200  # transducer ring-down in the first samples
    d = detect(e[None, :], R5, BeamSettings(min_range_m=0.15))
    assert d.range_m[0] == pytest.approx(3.0, abs=0.003)


def test_batch_equals_one_by_one() -> None:
    rng = np.random.default_rng(1)
    es = np.stack([echo([(float(rng.uniform(0.3, 4.8)), float(rng.uniform(40, 255)))],
                        noise=4.0, seed=k) for k in range(40)])
    ranges = np.where(np.arange(40) % 2 == 0, 5.0, 4.0)
    batch = detect(es, ranges, BeamSettings())
    for k in range(40):
        one = detect(es[k : k + 1], ranges[k], BeamSettings())
        sel = batch.beam == k
        np.testing.assert_allclose(batch.range_m[sel], one.range_m)


# --------------------------------------------------------------------------- time


def test_ping_times_single_and_merged_reads() -> None:
    period = ping_period_s(5.0)
    assert period == pytest.approx(sim_period(5.0)) == pytest.approx(0.009757, abs=1e-6)
    (t,) = ping_times(10.0, [5.0])
    assert t == pytest.approx(10.0 - period - REPLY_LATENCY_S)
    ts = ping_times(10.0, [5.0, 5.0, 5.0])
    assert ts[-1] == pytest.approx(t)
    np.testing.assert_allclose(np.diff(ts), period + TURNAROUND_S)


# --------------------------------------------------------------------------- the mapper


def imx(head_deg: float, e: np.ndarray) -> bytes:
    ret = SonarReturn(kind="IMX", head_id=0, accepted=True, range_error=False,
                      frequency_error=False, internal_error=False, calibration_error=False,
                      head_angle_deg=head_deg, clockwise=True, range_code=50, range_m=5.0,
                      profile_range_m=0.0, data_bytes=N_SAMPLES, roll_deg=0.0, pitch_deg=0.0,
                      roll_accel=0.0, pitch_accel=0.0, echoes=e.tobytes())
    return encode_return(ret)


def pose(t: float, status: str = "ok", x: float = 0.0) -> Pose:
    return Pose(t, x, 0.0, -2.0, 0.0, 0.0, 0.0, status)  # type: ignore[arg-type]


def test_mapper_places_a_beam_at_its_own_time() -> None:
    m = SonarMapper(MapSettings(speckle_min_neighbours=0))
    m.feed(1.0, imx(0.0, echo([(2.0, 150.0)])))
    seen: list[float] = []

    def pose_at(t: float) -> Pose:
        seen.append(t)
        return pose(t, x=t)  # moving along x at 1 m/s: the x says which time was asked

    assert m.place(pose_at, until=0.5) == 0  # not yet covered by the pose source
    assert m.queued == 1
    assert m.place(pose_at, until=1.0) == 1
    t_ping = 1.0 - ping_period_s(5.0) - REPLY_LATENCY_S
    assert seen == [pytest.approx(t_ping)]
    c = m.cloud()
    np.testing.assert_allclose(c.xyz[0], [t_ping + 0.15, 0.0, -4.0], atol=0.003)


def test_lost_beams_are_set_aside_bounded_and_placed_later() -> None:
    m = SonarMapper(MapSettings(lost_keep=5, speckle_min_neighbours=0))
    for k in range(10):
        m.feed(1.0 + 0.011 * k, imx(0.9 * k, echo([(2.0, 150.0)])))
    assert m.place(lambda t: pose(t, "lost")) == 0
    assert m.counters.beams_lost == 10
    assert m.lost_beams == 5  # bounded: the newest five kept
    assert len(m.cloud()) == 0
    assert m.place_lost(lambda t: pose(t)) == 5
    assert m.counters.beams_relocated == 5 and m.lost_beams == 0
    assert len(m.cloud()) == 5


def test_predicted_poses_can_be_refused() -> None:
    m = SonarMapper(MapSettings(place_predicted=False))
    m.feed(1.0, imx(0.0, echo([(2.0, 150.0)])))
    m.place(lambda t: pose(t, "predicted"))
    assert m.counters.beams_lost == 1 and m.counters.beams_placed == 0


def test_latest_placement_uses_the_previous_frame() -> None:
    m = SonarMapper(MapSettings(placement="latest", speckle_min_neighbours=0))
    frames = FramePoses()
    for t in (0.9, 0.95, 1.0):
        m.add_frame_pose(pose(t, x=t))
        frames.add(pose(t, x=t))
    m.feed(1.01, imx(0.0, echo([(2.0, 150.0)])))  # fired at ~0.9997: after the 0.95 frame
    m.place(lambda t: pose(t, x=100.0))  # ignored in latest mode
    assert frames.at(0.9997).t == 0.95  # type: ignore[union-attr]
    np.testing.assert_allclose(m.cloud().xyz[0], [0.95 + 0.15, 0.0, -4.0], atol=0.003)


def test_surface_mask() -> None:
    up = echo([(1.5, 150.0)])  # θ = 180° from z = −1.5: the echo is the surface at z = 0
    on = SonarMapper(MapSettings(speckle_min_neighbours=0))
    off = SonarMapper(MapSettings(speckle_min_neighbours=0, surface_mask_m=-1.0,
                                  bounds_margin_m=0.05))
    for m in (on, off):
        m.feed(1.0, imx(180.0, up))
        m.place(lambda t: Pose(t, 0.0, 0.0, -1.5, 0.0, 0.0, 0.0, "ok"))
    assert len(on.cloud()) == 0 and on.counters.points_masked == 1
    assert len(off.cloud()) == 1 and abs(off.cloud().xyz[0, 2]) < 0.005


def test_settings_from_mapping() -> None:
    s = MapSettings.from_mapping({"voxel_m": 0.05, "tank_center_xy": [0.1, 0.2]})
    assert s.voxel_m == 0.05 and s.tank_center_xy == (0.1, 0.2)
    with pytest.raises(ValueError, match="unknown key"):
        MapSettings.from_mapping({"voxel": 0.05})
    with pytest.raises(ValueError):
        MapSettings(placement="now")  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        MapSettings(returns="some")  # type: ignore[arg-type]


def test_a_return_cut_off_by_the_range_window_is_dropped() -> None:
    cut = echo([(4.99, 150.0)])  # half the pulse lies beyond the 5 m window
    assert len(detect(cut[None, :], R5, BeamSettings()).beam) == 0
    assert len(detect(cut[None, :], R5, BeamSettings(returns="all")).beam) > 0
    inside = echo([(4.85, 150.0)])
    assert detect(inside[None, :], R5, BeamSettings()).range_m[0] == pytest.approx(4.85,
                                                                                   abs=0.003)
    # The same with a max range: a run reaching it is cut too.
    assert len(detect(inside[None, :], R5, BeamSettings(max_range_m=4.86)).beam) == 0


def test_split_and_merged_replies_are_timed_from_the_right_read() -> None:
    period = ping_period_s(5.0)
    m = SonarMapper(MapSettings(speckle_min_neighbours=0))
    a, b, c = (imx(h, echo([(2.0, 150.0)])) for h in (0.0, 0.9, 1.8))
    m.feed(1.000, a[:100])  # the reply's first bytes...
    m.feed(1.004, a[100:])  # ...and the rest, 4 ms later: it was fired before the first read
    m.feed(1.030, b + c)  # a late reader: two replies completed by one read
    t = [q[0] for q in m._queue]
    assert t[0] == pytest.approx(1.000 - FIRST_BYTES_LATENCY_S - period)
    assert t[2] == pytest.approx(1.030 - REPLY_LATENCY_S - period)
    assert t[2] - t[1] == pytest.approx(period + TURNAROUND_S)
