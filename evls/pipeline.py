"""The one pipeline that the live daemon and the headless replay share.

Samples go in (:meth:`Pipeline.feed`), in the order they were received; pose rows come out, one per
camera frame. Nothing here reads a clock or does I/O, which is what makes a replay reproduce a live
run bit for bit.

A frame's LEDs are detected at once, but its pose is fused only when the serial stream has caught
up with the frame's time (a depth and an attitude sample stamped after it) or, failing that, once
:attr:`Pipeline.max_wait_s` of newer data has gone by. So every frame is fused with depth and
attitude *interpolated* at its own time rather than held from up to 50 ms before — at 0.25 m/s
of descent that is the difference between 1 mm and 12 mm.

Calibration: with every marker clicked, the marker centres are refined over the first frames and
the camera fitted (:meth:`Pipeline._calibrate`); until then frames wait. Without (a new tank,
``markers.toml`` not clicked yet) the pipeline is *uncalibrated*: frames get status ``lost`` as
they come due and the serial line is kept only for the last seconds. :meth:`Pipeline.set_markers`
(the calibration page's save, carried out between two samples) swaps a new calibration in at any
time: the next frame is localised with it.
"""

from __future__ import annotations

import logging
import math
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from evls.calibration import Calibration
from evls.config import Config
from evls.fusion import Fusion, FusionSettings, Pose
from evls.geometry import rpy_to_matrix
from evls.mapping.beams import SonarMount
from evls.mapping.debris import DebrisSettings
from evls.mapping.mapper import MapSettings, SonarMapper
from evls.optics.camera import RefractiveCamera
from evls.optics.camera_fit import CameraFit, fit_camera
from evls.optics.cube import CubeLocalizer
from evls.optics.disc import MarkerAverager
from evls.optics.led_pose import solve_pose, solve_position_one_led
from evls.optics.markers import MarkerSpec
from evls.samples import Chunk, Frame, Line, Sample
from evls.vision.background import StaticBackground
from evls.vision.leds import Detections, ExpectedLeds, LedTracker
from evls.wire.imagenex import ProtocolOptions
from evls.wire.nmea import AttitudeSentence, DepthSentence, NmeaError, parse_line

logger = logging.getLogger(__name__)

BACKGROUND_EVERY_S = 1.0
"""Spacing of the frames the static background is built from, s (10 of them)."""


class RefractiveLocalizer:
    """The default pose method: exact Snell ray-cast from the fitted camera."""

    def __init__(self, camera: RefractiveCamera, cfg: Config) -> None:
        self.camera = camera
        self.v = cfg.vehicle

    def both(self, red_px: tuple[float, float], green_px: tuple[float, float], depth_m: float,
             roll: float, pitch: float) -> tuple[float, float, float, float]:
        p = solve_pose(self.camera, red_px, green_px, depth_m, roll, pitch,
                       self.v.led_red, self.v.led_green, self.v.depth_sensor)
        return p.x, p.y, p.z, p.yaw

    def one(self, px: tuple[float, float], which: Literal["red", "green"], depth_m: float,
            roll: float, pitch: float, yaw: float) -> tuple[float, float, float]:
        p = solve_position_one_led(self.camera, px, which, depth_m, roll, pitch, yaw,
                                   self.v.led_red, self.v.led_green, self.v.depth_sensor)
        return p.x, p.y, p.z


class CubeAdapter:
    """The paper's perspective-cube method behind the same interface (the baseline)."""

    def __init__(self, cube: CubeLocalizer, cfg: Config) -> None:
        self.cube = cube
        self.v = cfg.vehicle

    def both(self, red_px: tuple[float, float], green_px: tuple[float, float], depth_m: float,
             roll: float, pitch: float) -> tuple[float, float, float, float]:
        p = self.cube.solve_pose(red_px, green_px, depth_m, roll, pitch, self.v.led_red,
                                 self.v.led_green, self.v.depth_sensor)
        return p.x, p.y, p.z, p.yaw

    def one(self, px: tuple[float, float], which: Literal["red", "green"], depth_m: float,
            roll: float, pitch: float, yaw: float) -> tuple[float, float, float]:
        R = rpy_to_matrix(roll, pitch, yaw)
        led = np.asarray(self.v.led_red if which == "red" else self.v.led_green)
        sensor = np.asarray(self.v.depth_sensor)
        z_base = -depth_m - float((R @ sensor)[2])
        off = R @ led
        xy = self.cube.locate(np.asarray(px, dtype=float).reshape(1, 2),
                              np.array([-(z_base + off[2])]))[0]
        return float(xy[0] - off[0]), float(xy[1] - off[1]), z_base


@dataclass
class PipelineCounters:
    """Everything counted, for the panel and ``summary.json``."""

    frames: int = 0
    serial_ok: int = 0
    serial_bad: int = 0
    serial_bad_reasons: Counter[str] = field(default_factory=Counter)
    depth_lines: int = 0
    attitude_lines: int = 0
    status: Counter[str] = field(default_factory=Counter)
    sonar_chunks: int = 0
    last_serial_error: str | None = None


@dataclass
class _Pending:
    t: float
    red: tuple[float, float] | None
    green: tuple[float, float] | None


class Pipeline:
    """Tracker + fusion + sonar mapper behind one ``feed``."""

    max_wait_s = 0.15
    uncalibrated_keep_s = 2.0
    """While uncalibrated, serial lines this much older than the newest sample are dropped (the
    fusion that starts with a calibration only needs the recent past)."""

    def __init__(self, cfg: Config, calib: Calibration) -> None:
        self.cfg = cfg
        self.calib = calib
        self.counters = PipelineCounters()
        self.tracker = LedTracker(expect=self._expect)
        self.last_detections: Detections | None = None
        self.quick_pose: Pose | None = None
        #: Called with each frame as soon as its LEDs are found and :attr:`quick_pose` is set,
        #: before the fusion and mapping work the frame triggers (the live display's hook).
        self.on_frame: Callable[[Frame], None] | None = None
        self.refined_markers: list[MarkerSpec] = []
        self.fit: CameraFit | None = None
        self.fusion: Fusion | None = None
        self._pending: deque[_Pending] = deque()
        self._last_depth_t = -math.inf
        self._last_att_t = -math.inf
        self._latest_t = -math.inf
        self._pre_fusion: deque[Line] = deque()
        #: How many calibrations have been taken into use (start-up refinement or set_markers):
        #: the viewer re-draws the markers when it changes.
        self.calibration_version = 0
        # The start-up refinement; None without clicked markers or once a calibration was set.
        self._averager: MarkerAverager | None = (
            MarkerAverager(calib.markers, calib.lens, cfg.water.refractive_index)
            if calib.complete else None)
        # The static scene behind the vehicle, collected over the first frames (the tracker
        # measures LEDs against it from then on: see evls.vision.background).
        self._background: StaticBackground | None = StaticBackground()
        self._bg_next_t = -math.inf
        self.mapper = SonarMapper(
            MapSettings.from_mapping({**cfg.map.model_dump(),
                                      "tank_radius_m": cfg.tank.radius_m,
                                      "tank_depth_m": cfg.tank.depth_m,
                                      "tank_center_xy": cfg.tank.center_xy}),
            SonarMount(cfg.sonar.mount_xyz, cfg.sonar.mount_rpy_deg),
            ProtocolOptions(cfg.sonar.status_layout, cfg.sonar.profile_unit_m),
        )

    # ---------------------------------------------------------------- set-up
    def _calibrate(self, frame: Frame | None) -> None:
        """Refine the markers over the first frames, then fit the camera and start fusing.

        Every ``refine_every``-th of the first frames refines the marker discs
        (:class:`MarkerAverager`: medians, glare-touched frames dropped); after
        ``refine_frames`` of them (or at the end of the input) the camera is fitted to the
        medians. Until then LEDs are still detected and the frames wait to be fused.
        """
        c = self.cfg.calibration
        averager = self._averager
        assert averager is not None
        if frame is not None and frame.index % c.refine_every == 0:
            averager.add(frame.image)
        if averager.frames == 0 or (frame is not None and averager.frames < c.refine_frames):
            return
        refined, fit = averager.result()
        # The paper's method needs all eight: a marker left out of the refractive fit keeps
        # its best single centre there.
        self._use(refined, fit, averager.best())

    @property
    def starting_up(self) -> bool:
        """Whether the start-up work is still to come: the camera's calibration from the
        first frames, or the static background (collected over the first ~10 s)."""
        return self.fusion is None or self._background is not None

    def _finish_background(self) -> None:
        """Give the tracker the static scene collected."""
        if self._background is None:
            return
        result = self._background.result()
        self._background = None
        if result is not None:
            self.tracker.set_background(*result)

    def set_markers(self, markers: list[MarkerSpec]) -> CameraFit:
        """Localise with these marker pixels from the next frame on.

        The pixels are taken as they are (the calibration page has refined them on the discs
        already): the camera is fitted to them and the localiser swapped. The fusion keeps its
        depth and attitude history; a start-up refinement still under way is abandoned.

        Args:
            markers: the markers with world positions (``map``, m) and raw pixels (px).

        Returns:
            The new camera fit.

        Raises:
            CameraFitError: the markers do not determine a camera (nothing is changed then).
        """
        fit = fit_camera(self.calib.lens, markers, self.cfg.water.refractive_index)
        self.calib = Calibration(self.calib.lens, list(markers), self.calib.source)
        self._averager = None
        self._use(list(markers), fit, list(markers))
        return fit

    def _use(self, refined: list[MarkerSpec], fit: CameraFit,
             cube_markers: list[MarkerSpec]) -> None:
        """Take a calibration into use: the localiser, and the fusion if it is the first."""
        cfg = self.cfg
        self.fit = fit
        self.refined_markers = refined
        if cfg.pose.method == "cube":
            loc: Any = CubeAdapter(
                CubeLocalizer(self.calib.lens, cube_markers, self.calib.marker_depth_m), cfg)
        else:
            loc = RefractiveLocalizer(fit.camera, cfg)
        self.calibration_version += 1
        if self.fusion is not None:
            self.fusion.loc = loc
            return
        self.fusion = Fusion(loc, FusionSettings(
            density_kg_m3=cfg.water.density_kg_m3,
            surface_mbar=cfg.water.surface_mbar,
            depth_sensor=cfg.vehicle.depth_sensor,
            predict_s=cfg.pose.predict_s,
        ))
        for line in self._pre_fusion:
            self._on_line(line)
        self._pre_fusion.clear()

    # ---------------------------------------------------------------- input
    def feed(self, sample: Sample) -> list[Pose]:
        """One sample in; the pose rows of any frames that became ready out (in frame order)."""
        self._latest_t = max(self._latest_t, sample.t)
        if isinstance(sample, Frame):
            self._on_frame(sample)
        elif isinstance(sample, Line):
            if self.fusion is None:
                self._pre_fusion.append(sample)
                if self._averager is None:
                    while self._pre_fusion[0].t < sample.t - self.uncalibrated_keep_s:
                        self._pre_fusion.popleft()
            else:
                self._on_line(sample)
        elif isinstance(sample, Chunk):
            self.counters.sonar_chunks += 1
            self.mapper.feed(sample.t, sample.data)
        return self._drain(final=False)

    def finish(self) -> list[Pose]:
        """End of input: fuse whatever frames are still waiting."""
        if self.fusion is None and self._averager is not None:
            self._calibrate(None)
        out = self._drain(final=True)
        # Frames that arrived before any calibration frame could be used have no pose.
        out += [Pose(p.t, *(math.nan,) * 6, "lost") for p in self._pending]  # type: ignore[arg-type]
        self._pending.clear()
        return out

    def _expect(self, t: float) -> ExpectedLeds | None:
        """Where the fusion expects the strips at time t (windows and the pair gate)."""
        if self.fusion is None or self.fit is None:
            return None
        pose = self.fusion.pose_at(t)
        if pose.status == "lost":
            return None
        v = self.cfg.vehicle
        R = pose.R_map_base()
        pos = pose.position()
        half = np.array([0.0, 0.04, 0.0])  # a strip's half length along body y
        pts = np.array([v.led_red, v.led_green, np.add(v.led_red, half), np.subtract(
            v.led_red, half)])
        px = self.fit.camera.project(pos + pts @ R.T)
        if not np.all(np.isfinite(px)):
            return None
        return ExpectedLeds(
            red_px=(float(px[0, 0]), float(px[0, 1])),
            green_px=(float(px[1, 0]), float(px[1, 1])),
            separation_px=float(np.linalg.norm(px[0] - px[1])),
            separation_tol_px=max(3.0, 0.15 * float(np.linalg.norm(px[0] - px[1]))),
            strip_length_px=float(np.linalg.norm(px[2] - px[3])),
        )

    def _on_frame(self, frame: Frame) -> None:
        self.counters.frames += 1
        if self.fusion is None and self._averager is not None:
            self._calibrate(frame)
        det = self.tracker.detect(frame.t, frame.image)
        self.last_detections = det
        bg = self._background
        if bg is not None and frame.t >= self._bg_next_t:
            # A frame every BACKGROUND_EVERY_S over the first ~10 s: the static scene for the
            # tracker (spread out, so the vehicle and slow glints have moved on).
            if bg.add(frame.image, det):
                self._bg_next_t = frame.t + BACKGROUND_EVERY_S
            if bg.frames >= bg.max_frames:
                self._finish_background()
        self.quick_pose = self._quick_pose(frame.t, det)
        if self.on_frame is not None:
            self.on_frame(frame)
        self._pending.append(_Pending(
            frame.t,
            None if det.red is None else det.red.px,
            None if det.green is None else det.green.px,
        ))

    def _quick_pose(self, t: float, det: Detections) -> Pose | None:
        """The pose from this frame's LEDs at once, with depth and attitude extrapolated to its
        time: what the live display shows (no wait for the serial line to catch up). The exact
        pose, fused once the serial samples around t have arrived, is what poses.csv keeps;
        the two differ by the extrapolation, typically well under a millimetre."""
        f = self.fusion
        if f is None or det.red is None or det.green is None:
            return None
        depth = f.depth_at(t)
        if depth is None:
            return None
        roll, pitch, _ = f.attitude_at(t)
        x, y, z, yaw = f.loc.both(det.red.px, det.green.px, depth, roll, pitch)
        return Pose(t, x, y, z, yaw, roll, pitch, "ok")

    def _on_line(self, line: Line) -> None:
        assert self.fusion is not None
        try:
            s = parse_line(line.raw)
        except NmeaError as exc:
            c = self.counters
            c.serial_bad += 1
            c.serial_bad_reasons[exc.reason] += 1
            c.last_serial_error = str(exc)
            return
        self.counters.serial_ok += 1
        # The sensor sampled before the line was sent: at 8N1 a line of L characters (plus CRLF)
        # takes 10·(L + 2)/baud s on the wire (~6 ms at 115200), and it is stamped on arrival.
        t = line.t - 10.0 * (len(line.raw) + 2) / self.cfg.serial.baudrate
        if isinstance(s, DepthSentence):
            self.fusion.add_pressure(t, s.p_mbar, s.depth_m)
            self._last_depth_t = t
            self.counters.depth_lines += 1
        elif isinstance(s, AttitudeSentence):
            self.fusion.add_attitude(t, s.roll_deg, s.pitch_deg, s.yaw_deg)
            self._last_att_t = t
            self.counters.attitude_lines += 1

    def _drain(self, final: bool) -> list[Pose]:
        out: list[Pose] = []
        fusion = self.fusion
        if fusion is None and self._averager is None:
            # Uncalibrated: nothing to localise with, and no calibration on its way.
            while self._pending and (final or self._latest_t - self._pending[0].t
                                     > self.max_wait_s):
                p = self._pending.popleft()
                self.counters.status["lost"] += 1
                out.append(Pose(p.t, *(math.nan,) * 6, "lost"))  # type: ignore[arg-type]
            return out
        while self._pending and fusion is not None:
            p = self._pending[0]
            caught_up = self._last_depth_t > p.t and self._last_att_t > p.t
            if not (final or caught_up or self._latest_t - p.t > self.max_wait_s):
                break
            self._pending.popleft()
            fusion.add_vision(p.t, p.red, p.green)
            pose = fusion.pose_at(p.t)
            self.counters.status[pose.status] += 1
            out.append(pose)
            # Beams up to this frame now have fixes on both sides of them (or are past help).
            self.mapper.add_frame_pose(pose)
            self.mapper.place(fusion.pose_at, until=pose.t)
        if final and fusion is not None:
            self.mapper.place(fusion.pose_at)
        return out

    # ---------------------------------------------------------------- operator controls
    CONTROLS = ("pause_map", "clear_map", "threshold", "flush_map")

    def control(self, name: str, value: float | None = None) -> None:
        """Apply one of the viewer's map controls, between two samples.

        ``pause_map`` (value 1/0), ``clear_map``, ``threshold`` (0–255: the echo threshold for
        beams from now on), ``flush_map`` (what an export does to the map: merge what is
        staged). The daemon records each with the stamp of the sample fed just before it, and
        the replay applies it at the same place, so a run with controls still replays to the
        same cloud.

        Raises:
            ValueError: Unknown control or bad value.
        """
        m = self.mapper
        if name == "pause_map":
            m.set_paused(bool(value))
        elif name == "clear_map":
            m.clear()
        elif name == "threshold":
            if value is None:
                raise ValueError("threshold needs a value")
            m.set_threshold(value)
        elif name == "flush_map":
            m.flush()
            m.map.flush()
        else:
            raise ValueError(f"unknown control {name!r}; one of {', '.join(self.CONTROLS)}")

    def write_outputs(self, out: Path) -> dict[str, Any]:
        """The end-of-run products beside poses.csv: cloud.ply, debris.json, debris.png."""
        d = self.cfg.debris
        return self.mapper.write_outputs(out, DebrisSettings.from_mapping(d.model_dump()))

    # ---------------------------------------------------------------- reporting
    def summary(self) -> dict[str, Any]:
        """Counts and calibration quality for ``summary.json``."""
        c = self.counters
        out: dict[str, Any] = {
            "frames": c.frames,
            "fixes": c.status.get("ok", 0),
            "predicted": c.status.get("predicted", 0),
            "lost": c.status.get("lost", 0),
            "serial_lines_ok": c.serial_ok,
            "serial_lines_bad": c.serial_bad,
            "serial_bad_reasons": dict(c.serial_bad_reasons),
            "depth_lines": c.depth_lines,
            "attitude_lines": c.attitude_lines,
            "sonar_chunks": c.sonar_chunks,
        }
        m = self.mapper.summary()
        out["sonar_packets_ok"] = m["sonar_packets_ok"]
        out["sonar_packets_bad"] = m["sonar_packets_bad"]
        out["points"] = m["map"]["voxels"]
        out["sonar_map"] = m
        if self.fusion is not None:
            f = self.fusion.counters
            out["fusion"] = {
                "fixes_both_leds": f.fixes_both,
                "fixes_one_led": f.fixes_one,
                "fixes_rejected": f.fixes_rejected,
                "yaw_offset_outliers": f.offset_outliers,
                "surface_mbar": self.fusion.surface_mbar,
                "surface_from": self.fusion.surface_from,
                "yaw_offset_deg": None if self.fusion.yaw_offset_at(self._latest_t) is None
                else math.degrees(self.fusion.yaw_offset_at(self._latest_t) or 0.0),
            }
        if self.fit is not None:
            fit = self.fit
            out["calibration"] = {
                "rms_px": round(float(fit.rms_px), 4),
                "markers": {m.name: {"px": round(float(e), 4), "mm": round(float(mm), 3),
                                     "pixel": [round(float(v), 3) for v in (m.pixel or ())]}
                            for m, e, mm in zip(fit.markers, fit.error_px, fit.error_mm,
                                                strict=True)},
                "camera_center_m": [round(float(v), 5) for v in fit.camera.center],
            }
        return out

