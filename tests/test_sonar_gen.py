"""Tests of the simulated IMAGENEX 831L (evls.sim.sonar_gen): geometry, echoes, files, stream."""

from __future__ import annotations

import math
import struct
import time
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

from evls.divefiles import read_sonar_bin, write_sonar_bin
from evls.geometry import rpy_to_matrix
from evls.sim.scene import SCENARIOS, Box, Dome, Pipe, Scene, Tank, make_scene
from evls.sim.sonar_gen import (
    PROFILE_THRESHOLD,
    SonarFaults,
    SonarSim,
    beam_rays_sonar,
    cast_pings,
    intersect_scene,
    ping_period_s,
    profile_ranges,
    ray_box,
    ray_dome,
    ray_pipe,
    simulate_sonar,
    write_truth,
)
from evls.sim.trajectory import Poses, Trajectory
from evls.wire.imagenex import N_SAMPLES, ReturnStreamParser

Z_FLOOR = -5.0


class FixedPose:
    """A stand-in trajectory: the vehicle holds one pose forever."""

    def __init__(self, x: float, y: float, z: float, yaw: float = 0.0, roll: float = 0.0,
                 pitch: float = 0.0) -> None:
        self.p = (x, y, z, yaw, roll, pitch)

    def poses(self, t: npt.ArrayLike) -> Poses:
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        x, y, z, yaw, roll, pitch = (np.full(t.shape, v) for v in self.p)
        return Poses(t, x, y, z, yaw, roll, pitch)


def empty_scene(debris: list[Box | Pipe | Dome] | None = None) -> Scene:
    return Scene("test", 0, Tank(), [], list(debris or []), SCENARIOS["clean"].camera)


def one_ping(scene: Scene, pose: FixedPose, head_deg: float, sim: SonarSim | None = None,
             seed: int = 0):
    return cast_pings(scene, pose.poses([0.0]), [head_deg], sim or SonarSim(),
                      np.random.default_rng(seed))


def peak_ranges(echoes: np.ndarray, bin_m: float, min_range_m: float = 0.1) -> np.ndarray:
    """Range of each profile's strongest sample beyond ``min_range_m`` (the middle of the
    plateau where the return saturates), m."""
    centres = (np.arange(echoes.shape[1]) + 1) * bin_m
    out = []
    for row in echoes:
        e = np.where(centres >= min_range_m, row.astype(int), -1)
        lo = hi = int(np.argmax(e))
        while hi + 1 < e.size and e[hi + 1] == e[lo]:
            hi += 1
        out.append(centres[(lo + hi) // 2])
    return np.array(out)


def wall_distance(o: np.ndarray, d: np.ndarray, radius: float = 2.5) -> float:
    a = d[0] ** 2 + d[1] ** 2
    b = 2 * (o[0] * d[0] + o[1] * d[1])
    c = o[0] ** 2 + o[1] ** 2 - radius**2
    return (-b + math.sqrt(b * b - 4 * a * c)) / (2 * a)


# ------------------------------------------------------------------------------------ frames


def test_beam_rays_inside_the_cone() -> None:
    dirs, w = beam_rays_sonar(np.array([0.0, 37.5, -120.0]), 1.4)
    assert dirs.shape == (3, 19, 3)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=2), 1.0, atol=1e-12)
    assert w.sum() == pytest.approx(1.0) and (w > 0).all()
    axis = dirs[:, 0, :]
    np.testing.assert_allclose(axis[1], [0.0, math.sin(math.radians(37.5)),
                                         -math.cos(math.radians(37.5))], atol=1e-12)
    off = np.degrees(np.arccos(np.clip(np.einsum("nkj,nj->nk", dirs, axis), -1, 1)))
    assert off.max() <= 0.7 + 1e-9


def test_ping_period() -> None:
    assert ping_period_s(5.0, 1480.0) == pytest.approx(2 * 5 / 1480 + 0.003)
    assert ping_period_s(0.5, 1480.0) == pytest.approx(1 / 190)


def test_bad_settings_rejected() -> None:
    with pytest.raises(ValueError):
        SonarSim(range_m=4.5)
    with pytest.raises(ValueError):
        SonarSim(step_deg=1.0)
    with pytest.raises(ValueError):
        SonarSim(profile_point="middle")  # type: ignore[arg-type]


# ------------------------------------------------------------------------------- geometry


def test_beam_down_hits_floor_up_hits_surface_side_hits_wall() -> None:
    yaw = 0.4
    pose = FixedPose(0.3, -0.2, -2.0, yaw=yaw)
    scene = empty_scene()
    o = np.array([0.3 + 0.15 * math.cos(yaw), -0.2 + 0.15 * math.sin(yaw), -2.0])

    down = one_ping(scene, pose, 0.0)
    assert down.hit_object[0] == "floor"
    assert down.hit_range[0] == pytest.approx(3.0, abs=1e-9)
    np.testing.assert_allclose(down.origins[0], o, atol=1e-12)
    np.testing.assert_allclose(down.hit[0], [o[0], o[1], Z_FLOOR], atol=1e-9)

    up = one_ping(scene, pose, 180.0)
    assert up.hit_object[0] == "surface"
    assert up.hit_range[0] == pytest.approx(2.0, abs=1e-9)

    # θ = +90° points along sonar +y = body +y (left) with the default mount.
    side = one_ping(scene, pose, 90.0)
    d = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    np.testing.assert_allclose(side.axis[0], d, atol=1e-12)
    assert side.hit_object[0] == "wall"
    assert side.hit_range[0] == pytest.approx(wall_distance(o, d), abs=1e-9)
    assert math.hypot(side.hit[0, 0], side.hit[0, 1]) == pytest.approx(2.5, abs=1e-9)


def test_out_of_range_is_no_hit() -> None:
    pose = FixedPose(0.0, 0.0, -0.5)
    batch = one_ping(empty_scene(), pose, 0.0, SonarSim(range_m=2.0))
    assert batch.hit_object[0] == ""
    assert np.isnan(batch.hit_range[0]) and np.isnan(batch.hit).all()


def test_beam_on_box_top_hits_at_box_height() -> None:
    box = Box("box", "crate", (0.15, 0.0), (0.5, 0.3, 0.27), 0.7)
    batch = one_ping(empty_scene([box]), FixedPose(0.0, 0.0, -3.0), 0.0)
    assert batch.hit_object[0] == "crate"
    assert batch.hit[0, 2] == pytest.approx(Z_FLOOR + 0.27, abs=1e-9)
    assert batch.hit_range[0] == pytest.approx(2.0 - 0.27, abs=1e-9)


def test_mount_and_attitude_rotate_the_beam() -> None:
    # Sonar yawed 90° on the body: its x (rotation axis) is body +y, and θ = 90° (sonar +y)
    # points along body −x. Vehicle rolled by 10°: body −x is unaffected by roll.
    sim = SonarSim(mount_xyz=(0.0, 0.0, -0.1), mount_rpy_deg=(0.0, 0.0, 90.0))
    pose = FixedPose(0.0, 0.0, -2.0, yaw=0.0, roll=math.radians(10.0))
    b = one_ping(empty_scene(), pose, 90.0, sim)
    np.testing.assert_allclose(b.axis[0], [-1.0, 0.0, 0.0], atol=1e-12)
    R = rpy_to_matrix(math.radians(10.0), 0.0, 0.0)
    np.testing.assert_allclose(b.origins[0], [0, 0, -2.0] + R @ [0, 0, -0.1], atol=1e-12)
    assert b.hit_range[0] == pytest.approx(wall_distance(b.origins[0], b.axis[0]), abs=1e-9)
    # θ = 0 is body down, so with 10° of roll it points along Rx(10°)·(0, 0, −1).
    down = one_ping(empty_scene(), pose, 0.0, sim)
    np.testing.assert_allclose(down.axis[0], R @ [0.0, 0.0, -1.0], atol=1e-12)


def _march(o: np.ndarray, d: np.ndarray, inside, t_max: float, step: float) -> np.ndarray:
    """First t (to ``step``) at which each ray is inside the solid, inf if never."""
    ts = np.arange(0.0, t_max, step)
    first = np.full(len(o), np.inf)
    for i0 in range(0, len(ts), 500):
        tt = ts[i0 : i0 + 500]
        p = o[:, None, :] + tt[None, :, None] * d[:, None, :]
        ins = inside(p.reshape(-1, 3)).reshape(len(o), len(tt))
        hit = ins.any(axis=1) & ~np.isfinite(first)
        first[hit] = tt[np.argmax(ins[hit], axis=1)]
    return first


def _rays_towards(target: np.ndarray, n: int, spread: float, seed: int) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    o = np.column_stack([rng.uniform(-1.5, 1.5, n), rng.uniform(-1.5, 1.5, n),
                         rng.uniform(-4.8, -3.0, n)])
    aim = target + rng.uniform(-spread, spread, size=(n, 3))
    aim[:, 2] = np.maximum(aim[:, 2], Z_FLOOR + 0.01)
    d = aim - o
    return o, d / np.linalg.norm(d, axis=1, keepdims=True)


def _check_against_march(t: np.ndarray, nrm: np.ndarray, t_m: np.ndarray, d: np.ndarray,
                         step: float) -> None:
    hit = np.isfinite(t)
    assert hit.sum() > 50 and (~hit).sum() > 10  # both kinds sampled
    # Analytic and marched agree on which rays hit (bar the ones that graze within a step).
    disagree = hit != np.isfinite(t_m)
    assert disagree.sum() <= 3
    both = hit & np.isfinite(t_m)
    assert np.all(t_m[both] >= t[both] - 1e-9)
    assert np.all(t_m[both] - t[both] <= step + 1e-9)
    np.testing.assert_allclose(np.linalg.norm(nrm[hit], axis=1), 1.0, atol=1e-9)
    assert np.all(np.einsum("ij,ij->i", nrm[hit], d[hit]) <= 1e-9)  # facing the ray


def test_ray_dome_against_brute_force() -> None:
    dome = Dome("dome", "pile", (0.4, -0.3), 0.45, 0.3)
    C = np.array([0.4, -0.3, Z_FLOOR + 0.3 - dome.sphere_radius_m])

    def inside(p: np.ndarray) -> np.ndarray:
        return (np.linalg.norm(p - C, axis=1) <= dome.sphere_radius_m) & (p[:, 2] >= Z_FLOOR)

    o, d = _rays_towards(np.array([0.4, -0.3, Z_FLOOR + 0.15]), 300, 0.6, 2)
    t, nrm = ray_dome(o, d, dome, Z_FLOOR)
    step = 5e-4
    _check_against_march(t, nrm, _march(o, d, inside, 3.5, step), d, step)


def test_ray_pipe_against_brute_force() -> None:
    pipe = Pipe("pipe", "pipe", (-0.6, 0.2), (0.2, 0.6), 0.11)
    A = np.array([-0.6, 0.2, Z_FLOOR + 0.11])
    B = np.array([0.2, 0.6, Z_FLOOR + 0.11])
    u = (B - A) / np.linalg.norm(B - A)
    L = np.linalg.norm(B - A)

    def inside(p: np.ndarray) -> np.ndarray:
        s = (p - A) @ u
        radial = np.linalg.norm((p - A) - s[:, None] * u, axis=1)
        return (s >= 0) & (s <= L) & (radial <= 0.11)

    o, d = _rays_towards((A + B) / 2, 250, 0.6, 3)
    # Rays straight at the end caps, along the axis, from beyond each end.
    rng = np.random.default_rng(4)
    jitter = rng.uniform(-0.06, 0.06, size=(40, 3))
    o_caps = np.vstack([A - 0.8 * u + jitter[:20], B + 0.8 * u + jitter[20:]])
    d_caps = np.vstack([np.tile(u, (20, 1)), np.tile(-u, (20, 1))])
    o, d = np.vstack([o, o_caps]), np.vstack([d, d_caps])
    t, nrm = ray_pipe(o, d, pipe, Z_FLOOR)
    step = 5e-4
    _check_against_march(t, nrm, _march(o, d, inside, 3.5, step), d, step)
    caps = np.arange(len(o)) >= 250
    assert np.isfinite(t[caps]).sum() >= 30
    cap_n = nrm[caps & np.isfinite(t)]
    np.testing.assert_allclose(np.abs(cap_n @ u), 1.0, atol=1e-9)  # caps face along the axis


def test_ray_box_against_brute_force() -> None:
    box = Box("box", "box", (-0.5, 0.8), (0.6, 0.35, 0.3), 1.1)
    c, s = math.cos(1.1), math.sin(1.1)

    def inside(p: np.ndarray) -> np.ndarray:
        dx, dy = p[:, 0] + 0.5, p[:, 1] - 0.8
        u, v = c * dx + s * dy, -s * dx + c * dy
        return (np.abs(u) <= 0.3) & (np.abs(v) <= 0.175) & (p[:, 2] >= Z_FLOOR) & (
            p[:, 2] <= Z_FLOOR + 0.3)

    o, d = _rays_towards(np.array([-0.5, 0.8, Z_FLOOR + 0.15]), 300, 0.6, 5)
    t, nrm = ray_box(o, d, box, Z_FLOOR)
    step = 5e-4
    _check_against_march(t, nrm, _march(o, d, inside, 3.5, step), d, step)


def test_scene_picks_the_nearest_surface() -> None:
    box = Box("box", "crate", (0.0, 0.0), (0.4, 0.4, 0.3), 0.0)
    scene = empty_scene([box])
    o = np.array([[0.0, 0.0, -2.0], [1.0, 0.0, -2.0], [0.0, 0.0, -2.0]])
    d = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0], [0.0, 0.0, 1.0]])
    hits = intersect_scene(scene, o, d)
    assert [hits.names[i] for i in hits.obj] == ["crate", "floor", "surface"]
    np.testing.assert_allclose(hits.t, [2.7, 3.0, 2.0], atol=1e-12)


# --------------------------------------------------------------------------------- echoes


@pytest.mark.parametrize("range_m", [2.0, 5.0, 6.0])
def test_floor_echo_peaks_at_the_true_range(range_m: float) -> None:
    sim = SonarSim(range_m=range_m)
    rng = np.random.default_rng(7)
    n = 40
    heights = rng.uniform(0.3, (min(range_m, 4.7) - 0.3) * math.cos(math.radians(20)), n)
    poses = Poses(np.zeros(n), np.zeros(n), np.zeros(n), Z_FLOOR + heights, np.zeros(n),
                  np.zeros(n), np.zeros(n))
    b = cast_pings(empty_scene(), poses, rng.uniform(-20, 20, n), sim, rng)
    assert (b.hit_object == "floor").all()
    peak = peak_ranges(b.echoes, sim.bin_m)
    assert np.all(np.abs(peak - b.hit_range) <= sim.bin_m + 1e-9)
    level = b.echoes[:, 10:].max(axis=1)
    assert np.all(level >= PROFILE_THRESHOLD) and np.median(level) >= 120


def test_echo_levels_noise_and_ringdown() -> None:
    sim = SonarSim()
    pose = FixedPose(0.0, 0.0, -1.0)
    n = 200
    b = cast_pings(empty_scene(), pose.poses(np.zeros(n)), np.zeros(n), sim,
                   np.random.default_rng(3))
    centres = (np.arange(N_SAMPLES) + 1) * sim.bin_m
    water = (centres > 0.1) & (centres < 4.0 - 0.2)  # between the transducer and the floor
    assert np.percentile(b.echoes[:, water], 99.9) < 20
    assert b.echoes[:, 0].mean() > 30  # ring-down in the first sample (20 mm)
    assert b.echoes[:, centres > 0.06][:, :1].mean() < 10  # gone by ~50 mm
    assert np.all(b.profile_range_m > 3.8) and np.all(b.profile_range_m < 4.0 + 1e-9)


def test_profile_point_start_and_centre() -> None:
    echoes = np.zeros((3, N_SAMPLES), dtype=np.uint8)
    echoes[0, 2] = 255  # inside the 0.1 m minimum range (sample 2 = 60 mm at 5 m)
    echoes[0, 100:104] = [70, 200, 250, 90]
    echoes[1, 50:53] = [59, 40, 30]  # never reaches the threshold
    echoes[2, 10:13] = [60, 61, 59]
    start = profile_ranges(echoes, SonarSim())
    centre = profile_ranges(echoes, SonarSim(profile_point="centre"))
    np.testing.assert_allclose(start, [101 * 0.02, 0.0, 11 * 0.02])
    np.testing.assert_allclose(centre, [103 * 0.02, 0.0, 12 * 0.02])


# ---------------------------------------------------------------------------------- files


def test_sonar_bin_round_trip_and_truncation(tmp_path: Path) -> None:
    records = [(0.125, b"IMX" + bytes(280)), (0.25, b""), (1e6 + 0.5, bytes(range(256)))]
    path = tmp_path / "sonar.bin"
    write_sonar_bin(path, records)
    raw = path.read_bytes()
    assert raw[:12] == struct.pack("<dI", 0.125, 283)
    assert read_sonar_bin(path).rows == records
    for cut in (1, 5, 12, 100):
        (tmp_path / "cut.bin").write_bytes(raw[:-cut])
        loaded = read_sonar_bin(tmp_path / "cut.bin")
        assert loaded.rows == records[:2] and loaded.bad == 1
    (tmp_path / "head.bin").write_bytes(raw[:7])
    assert read_sonar_bin(tmp_path / "head.bin").rows == []


def test_write_truth(tmp_path: Path) -> None:
    dive = simulate_sonar(empty_scene(), FixedPose(0.0, 0.0, -0.4), SonarSim(range_m=2.0),
                          0.0, 1.5, 1, False, head_start_deg=0.0)
    path = tmp_path / "sonar_pings.csv"
    write_truth(path, dive.pings)
    lines = path.read_text().splitlines()
    assert lines[0] == "t,head_deg,sonar_x,sonar_y,sonar_z,hit_x,hit_y,hit_z,object"
    assert len(lines) == len(dive.pings) + 1
    rows = [ln.split(",") for ln in lines[1:]]
    assert all(len(r) == 9 for r in rows)
    assert rows[0][1] == "0.0" and rows[0][8] == ""  # floor 4.6 m away: out of 2 m range
    up = [r for r in rows if abs(abs(float(r[1])) - 180.0) < 1e-6]
    assert up and up[0][8] == "surface" and float(up[0][7]) == pytest.approx(0.0, abs=1e-5)


# ------------------------------------------------------------------------- the whole stream


@pytest.fixture(scope="module")
def short_dive():
    scene = make_scene(SCENARIOS["naraha"], 11)
    traj = Trajectory(11, 60.0)
    faults = SonarFaults(garbage_per_min=40.0, corrupt_per_min=60.0, spurious_per_min=12.0)
    dive = simulate_sonar(scene, traj, SonarSim(), 20.0, 25.0, 11, True, fault_rates=faults)
    return scene, traj, dive


def test_stream_timing(short_dive) -> None:
    _, _, dive = short_dive
    p = dive.pings
    n = len(p)
    assert 400 < n < 520  # ~5 s at ~90–100 pings/s
    ts = np.array([t for t, _ in dive.records])
    assert np.all(np.diff(ts) >= 0)
    assert ts[0] >= 20.0
    gaps = np.diff(p["t_ping"])
    assert np.all(gaps > dive.period_s)
    assert np.median(gaps) == pytest.approx(dive.period_s, abs=0.0015)
    ok = ~p["corrupted"]
    assert np.all(p["t_read"][ok] - p["t_ping"][ok] >= dive.period_s)
    assert dive.n_split > 30 and dive.n_merged_reads > 3
    assert dive.n_corrupted >= 2 and dive.n_garbage_bursts >= 2
    assert sum(len(d) for _, d in dive.records) > 283 * n


def test_stream_parses_to_one_return_per_ping(short_dive) -> None:
    scene, _, dive = short_dive
    p = dive.pings
    parser = ReturnStreamParser()
    out = []
    for t, data in dive.records:
        out += parser.feed(t, data)
    ok = ~p["corrupted"]
    assert len(out) == ok.sum() == len(p) - dive.n_corrupted
    assert parser.bad_packets == dive.n_corrupted
    assert parser.pending == 0

    rets = [r for _, r in out]
    stamps = np.array([t for t, _ in out])
    np.testing.assert_allclose(stamps, p["t_read"][ok], atol=0)
    head = np.array([r.head_angle_deg for r in rets])
    np.testing.assert_allclose(head, p["head_angle_deg"][ok], atol=1e-9)
    steps = np.diff(p["head_angle_deg"]) % 360.0
    np.testing.assert_allclose(steps, 0.9, atol=1e-9)
    assert all(r.clockwise and r.accepted and r.head_id == 0 and r.range_m == 5.0 for r in rets)
    roll = np.array([r.roll_deg for r in rets])
    np.testing.assert_allclose(roll, np.degrees(p["roll"][ok]), atol=0.0125 + 1e-9)

    # Back-project each peak sample with the truth pose: it lands at the truth hit.
    sim = SonarSim()
    centres = (np.arange(N_SAMPLES) + 1) * sim.bin_m
    e = np.frombuffer(b"".join(r.echoes for r in rets), np.uint8).reshape(-1, N_SAMPLES)
    e = np.where(centres[None, :] >= 0.1, e, 0)
    peak = e.max(axis=1)
    r_peak = peak_ranges(e, sim.bin_m)
    q = p[ok]
    origin = np.column_stack([q["sonar_x"], q["sonar_y"], q["sonar_z"]])
    axis = np.column_stack([q["dir_x"], q["dir_y"], q["dir_z"]])
    hit = np.column_stack([q["hit_x"], q["hit_y"], q["hit_z"]])
    has_hit = q["hit_object"] != ""
    solid = has_hit & (q["hit_object"] != "surface")
    # Levels: most solid hits give a strong first return.
    assert (peak[solid] >= PROFILE_THRESHOLD).mean() >= 0.85
    assert np.median(peak[solid]) >= 110
    strong = has_hit & (peak >= PROFILE_THRESHOLD)
    point = origin + r_peak[:, None] * axis
    err = np.linalg.norm(point - hit, axis=1)[strong]
    spread = q["hit_range"][strong] * math.tan(math.radians(sim.beam_width_deg / 2))
    assert (err <= sim.bin_m + 2 * spread).mean() >= 0.95
    assert np.median(err) <= sim.bin_m
    # The profile range in the header is the first sample at or above the threshold.
    prof = np.array([r.profile_range_m for r in rets])
    np.testing.assert_allclose(prof, profile_ranges(e.astype(np.uint8), sim), atol=0.0005)
    assert scene.debris  # the scene has debris; a 5 s slice may or may not see it


def test_clean_dive_has_no_faults() -> None:
    scene = make_scene(SCENARIOS["clean"], 2)
    dive = simulate_sonar(scene, Trajectory(2, 60.0), SonarSim(), 0.0, 2.0, 2, False)
    parser = ReturnStreamParser()
    n = sum(len(parser.feed(t, d)) for t, d in dive.records)
    assert n == len(dive.pings) and parser.bad_packets == 0 and parser.bytes_skipped == 0
    assert dive.n_corrupted == dive.n_garbage_bursts == 0


def test_deterministic() -> None:
    scene = make_scene(SCENARIOS["naraha"], 5)
    a = simulate_sonar(scene, Trajectory(5, 60.0), SonarSim(), 0.0, 1.0, 5, True)
    b = simulate_sonar(scene, Trajectory(5, 60.0), SonarSim(), 0.0, 1.0, 5, True)
    assert a.records == b.records
    c = simulate_sonar(scene, Trajectory(5, 60.0), SonarSim(), 0.0, 1.0, 6, True)
    assert a.records != c.records


def test_sixty_seconds_is_fast() -> None:
    scene = make_scene(SCENARIOS["naraha"], 0)
    t0 = time.perf_counter()
    dive = simulate_sonar(scene, Trajectory(0, 60.0), SonarSim(), 0.05, 60.05, 0, True)
    elapsed = time.perf_counter() - t0
    assert 5000 < len(dive.pings) < 6500
    assert elapsed < 10.0
