"""``evls simulate``: write a complete synthetic dive folder with its truth.

The folder follows INTERFACES.md §4 exactly, so everything downstream reads it as it would a
recorded dive::

    DIVE/
      dive.toml        what made it (scenario, seed, sizes) — no wall-clock time, so the whole
                       folder is a pure function of its arguments
      camera.avi       MJPEG video, as a cheap USB camera delivers it
      camera.csv       frame,t
      serial.log       <t> <line as received>
      sonar.bin        socket reads: t f64, n u32, n bytes
      config.toml      [vehicle], [sonar], [water] for this dive
      calib/           lens.toml (the true intrinsics) and markers.toml (operator clicks: each
                       within 3 px of the true centre, as a person clicks)
      truth/           poses.csv (every frame), scene.json, leds.csv, markers.toml (exact
                       centres), camera.json, serial.json, sonar_pings.csv
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from evls import __version__
from evls.config import Config, SonarConfig, VehicleConfig, WaterConfig, config_to_toml
from evls.divefiles import write_camera_csv, write_serial_log, write_sonar_bin
from evls.optics.camera import RefractiveCamera, look_down_rotation
from evls.optics.lens import Lens
from evls.optics.markers import MarkerSpec, save_markers
from evls.sim.render import Renderer, VehicleLook
from evls.sim.scene import SCENARIOS, Scenario, make_scene
from evls.sim.serial_gen import simulate_serial
from evls.sim.sonar_gen import SonarSim, simulate_sonar, write_truth
from evls.sim.trajectory import SurveyTrajectory, Trajectory

logger = logging.getLogger(__name__)

_NOT_DIVE_SETTINGS = frozenset({"source", "device", "file", "timeout_s", "reconnect_max_s"})
"""Config keys that say where a device is, not what it did: left out of a dive's config.toml."""

T0 = 0.5
PATHS = ("tour", "survey")
"""The vehicle's paths :func:`simulate` can fly."""
SURVEY_SECTOR_DEG = 90.0
"""The sonar's sector on a debris survey, degrees, centred straight down: swept in ~1.1 s."""
"""Host time of the first frame, s: a recorded dive's clock starts near 0."""


@dataclass(frozen=True)
class SimulateResult:
    """What :func:`simulate` made, for the command line to report."""

    out: Path
    frames: int
    serial_lines: int
    sonar_records: int
    sonar_pings: int
    render_s: float
    total_s: float


def sim_lens(width: int = 1920, height: int = 1080) -> Lens:
    """The simulated camera's lens: a ~170° Kannala-Brandt fisheye (647 px/rad at 1920 px)."""
    s = width / 1920.0
    K = [[647.0 * s, 0.0, width / 2 + 1.3 * s], [0.0, 647.0 * s, height / 2 - 1.8 * s],
         [0.0, 0.0, 1.0]]
    return Lens("fisheye", (width, height), np.array(K), np.array([0.021, -0.006, 0.0015,
                                                                    -0.0003]))


def sim_camera(scenario: Scenario, width: int = 1920, height: int = 1080) -> RefractiveCamera:
    """The scenario's camera: :func:`sim_lens` hung where its rig says."""
    rig = scenario.camera
    R = look_down_rotation(math.radians(rig.tilt_deg), math.radians(rig.tilt_azimuth_deg),
                           math.radians(rig.yaw_deg))
    return RefractiveCamera(sim_lens(width, height), R, np.array(rig.position, dtype=float))


def occlusion_schedule(
    scenario: Scenario, seed: int, times: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per frame: is the red LED visible, is the green LED visible (``occluded`` hides one or
    both for 1–2 s spells every 5–9 s)."""
    red = np.ones(times.size, dtype=bool)
    green = np.ones(times.size, dtype=bool)
    if not scenario.occlusions or times.size == 0:
        return red, green
    rng = np.random.default_rng([seed, 0x0CC])
    t = float(times[0]) + rng.uniform(2.0, 4.0)
    while t < times[-1]:
        length = rng.uniform(1.0, 2.0)
        which = rng.choice(["red", "green", "both"])
        span = (times >= t) & (times < t + length)
        if which in ("red", "both"):
            red[span] = False
        if which in ("green", "both"):
            green[span] = False
        t += length + rng.uniform(5.0, 9.0)
    return red, green


def simulate(
    out: Path,
    scenario_name: str = "naraha",
    seed: int = 0,
    duration_s: float | None = 60.0,
    fps: float = 15.0,
    size: tuple[int, int] = (1920, 1080),
    progress: Callable[[int, int], None] | None = None,
    path: str = "tour",
) -> SimulateResult:
    """Write the dive folder ``out`` (created; must not hold a dive already).

    ``path``: ``"tour"`` (:class:`Trajectory`: the whole tank, every depth band, the sonar
    scanning 360°) or ``"survey"`` (:class:`SurveyTrajectory`: a slow pass 1 m above each
    debris object, the sonar sweeping a 90° sector straight down); ``duration_s`` None is
    60 s for a tour and the survey's own length for a survey.
    """
    if path not in PATHS:
        raise ValueError(f"unknown path {path!r} (choose from {', '.join(PATHS)})")
    t_begin = time.perf_counter()
    scenario = SCENARIOS[scenario_name]
    out = Path(out)
    for sub in ("calib", "truth"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    scene = make_scene(scenario, seed)
    traj: Trajectory | SurveyTrajectory
    if path == "survey":
        traj = SurveyTrajectory.over(scene, seed)
        duration_s = traj.duration_s if duration_s is None else duration_s
        sonar_cfg = SonarConfig(sector_deg=SURVEY_SECTOR_DEG)
    else:
        duration_s = 60.0 if duration_s is None else duration_s
        traj = Trajectory(seed, duration_s)
        sonar_cfg = SonarConfig()
    camera = sim_camera(scenario, *size)
    vehicle = VehicleConfig()
    rng = np.random.default_rng([seed, 0xF7A])

    # ---- camera frames
    n = max(1, round(duration_s * fps))
    times = T0 + np.arange(n) / fps + rng.normal(0.0, 0.0005, n)
    times = np.maximum.accumulate(times)  # host stamps never go backwards
    red_on, green_on = occlusion_schedule(scenario, seed, times)
    poses = traj.poses(times)
    look = VehicleLook(led_red=vehicle.led_red, led_green=vehicle.led_green)
    renderer = Renderer(scene, scenario, camera, look, seed)
    writer = cv2.VideoWriter(str(out / "camera.avi"), cv2.CAP_FFMPEG,
                             cv2.VideoWriter.fourcc(*"MJPG"), fps, size)
    if not writer.isOpened():
        raise RuntimeError("OpenCV cannot write MJPEG video (no FFmpeg backend?)")
    t_render = 0.0
    led_rows = []
    try:
        for k in range(n):
            pose = (poses.x[k], poses.y[k], poses.z[k], poses.yaw[k], poses.roll[k],
                    poses.pitch[k])
            t1 = time.perf_counter()
            img = renderer.render(float(times[k]), pose, bool(red_on[k]), bool(green_on[k]))
            t_render += time.perf_counter() - t1
            writer.write(img)
            r_px, g_px = renderer.led_centres_px(pose)
            # Visible: not switched off by the occlusion schedule, and no part of the strip
            # under something floating on the water or washed out by glare.
            r_cov, g_cov = renderer.led_cover(pose)
            led_rows.append((k, times[k], *r_px, *g_px, int(red_on[k] and r_cov == 0.0),
                             int(green_on[k] and g_cov == 0.0)))
            if progress is not None:
                progress(k + 1, n)
    finally:
        writer.release()
    write_camera_csv(out / "camera.csv", [float(t) for t in times])
    with open(out / "truth" / "poses.csv", "w") as f:
        f.write("t,x,y,z,yaw,roll,pitch\n")
        for k in range(n):
            f.write(",".join(f"{v:.9f}" for v in (times[k], poses.x[k], poses.y[k], poses.z[k],
                                                   poses.yaw[k], poses.roll[k], poses.pitch[k])))
            f.write("\n")
    with open(out / "truth" / "leds.csv", "w") as f:
        f.write("frame,t,red_u,red_v,green_u,green_v,red_visible,green_visible\n")
        for row in led_rows:
            f.write(f"{row[0]},{row[1]:.6f}," + ",".join(f"{v:.4f}" for v in row[2:6])
                    + f",{row[6]},{row[7]}\n")

    # ---- serial line
    t_end = float(times[-1]) + 0.5 / fps
    lines, serial_truth = simulate_serial(traj, vehicle.depth_sensor, 0.0, t_end, seed,
                                          scenario.serial_faults)
    write_serial_log(out / "serial.log", lines)
    (out / "truth" / "serial.json").write_text(json.dumps(asdict(serial_truth), indent=2))

    # ---- sonar
    sonar = SonarSim(range_m=sonar_cfg.range_m, step_deg=sonar_cfg.step_deg,
                     sector_deg=sonar_cfg.sector_deg, train_deg=sonar_cfg.train_angle_deg,
                     start_gain_db=sonar_cfg.start_gain_db, mount_xyz=sonar_cfg.mount_xyz,
                     mount_rpy_deg=sonar_cfg.mount_rpy_deg)
    dive = simulate_sonar(scene, traj, sonar, 0.05, t_end, seed, scenario.sonar_faults)
    write_sonar_bin(out / "sonar.bin", dive.records)
    write_truth(out / "truth" / "sonar_pings.csv", dive.pings)

    # ---- calibration, config, truth about the scene
    camera.lens.save(out / "calib" / "lens.toml")
    true_px = renderer.marker_centres_px()
    click_rng = np.random.default_rng([seed, 0xC11C])
    clicked, exact = [], []
    for m in scene.markers:
        px = np.asarray(true_px[m.name], dtype=float)
        r, a = 3.0 * math.sqrt(click_rng.uniform()), click_rng.uniform(0, 2 * math.pi)
        click = px + r * np.array([math.cos(a), math.sin(a)])
        clicked.append(MarkerSpec(m.name, m.world, (float(click[0]), float(click[1]))))
        exact.append(MarkerSpec(m.name, m.world, (float(px[0]), float(px[1]))))
    save_markers(out / "calib" / "markers.toml", clicked,
                 "Operator clicks (within 3 px of the true centres), simulated by evls simulate.")
    save_markers(out / "truth" / "markers.toml", exact, "Exact projected marker centres.")
    # The operator zeroed the sensor at the surface before the dive: the mean of ~5 s of
    # readings (100 × σ 0.2 mbar → σ 0.02 mbar, 0.2 mm of water).
    surface = round(serial_truth.surface_mbar + float(rng.normal(0.0, 0.02)), 2)
    cfg = Config(vehicle=vehicle, sonar=sonar_cfg,
                 water=WaterConfig(density_kg_m3=serial_truth.density_kg_m3,
                                   surface_mbar=surface))
    (out / "config.toml").write_text(
        "# Settings of this simulated dive (evls simulate).\n"
        + config_to_toml(cfg, ("vehicle", "sonar", "water"), skip=_NOT_DIVE_SETTINGS))
    (out / "truth" / "scene.json").write_text(json.dumps(scene.to_json(), indent=2))
    (out / "truth" / "camera.json").write_text(json.dumps({
        "center": camera.center.tolist(),
        "R_map_cam": camera.R_map_cam.tolist(),
        "n": camera.n,
        "lens": {"model": camera.lens.model, "image_size": list(camera.lens.image_size),
                 "K": camera.lens.K.tolist(), "D": camera.lens.D.tolist()},
    }, indent=2))
    (out / "dive.toml").write_text(
        "# A simulated dive (evls simulate). Every file here is a function of these settings.\n"
        f'producer = "evls simulate {__version__}"\n'
        f'scenario = "{scenario.name}"\npath = "{path}"\nseed = {seed}\n'
        f"duration_s = {duration_s!r}\n"
        f"fps = {fps!r}\nimage_size = [{size[0]}, {size[1]}]\n"
        f'description = "{scenario.description}"\n'
    )
    return SimulateResult(out, n, len(lines), len(dive.records), len(dive.pings["t"])
                          if isinstance(dive.pings, dict) else len(dive.pings),
                          t_render, time.perf_counter() - t_begin)
