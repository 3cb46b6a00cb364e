"""The one pipeline that the live daemon and the headless replay share.

Samples go in (:meth:`Pipeline.feed`), in the order they were received; pose rows come out, one per
camera frame. Nothing here reads a clock or does I/O, which is what makes a replay reproduce a live
run bit for bit.

A frame's LEDs are detected at once, but its pose is fused only when the serial stream has caught
up with the frame's time (a depth and an attitude sample stamped after it) or, failing that, once
:attr:`Pipeline.max_wait_s` of newer data has gone by. So every frame is fused with depth and
attitude *interpolated* at its own time rather than held from up to 50 ms before — at 0.25 m/s
of descent that is the difference between 1 mm and 12 mm.
"""

from __future__ import annotations

import logging
import math
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any, Literal

from evls.calibration import Calibration
from evls.config import Config
from evls.fusion import Fusion, FusionSettings, Pose
from evls.optics.camera import RefractiveCamera
from evls.optics.camera_fit import CameraFit
from evls.optics.cube import CubeLocalizer
from evls.optics.disc import refine_markers
from evls.optics.led_pose import solve_pose, solve_position_one_led
from evls.samples import Chunk, Frame, Line, Sample
from evls.vision.leds import LedTracker
from evls.wire.nmea import AttitudeSentence, DepthSentence, NmeaError, parse_line

logger = logging.getLogger(__name__)


class RefractiveLocalizer:
    """The default pose method: exact Snell ray-cast from the fitted camera."""

    def __init__(self, camera: RefractiveCamera, cfg: Config) -> None:
        self.camera = camera
        self.v = cfg.vehicle

    def both(self, red_px: tuple[float, float], green_px: tuple[float, float], depth_m: float,
             roll: float, pitch: float) -> tuple[float, float, float, float]:
        return solve_pose(self.camera, red_px, green_px, depth_m, roll, pitch,
                          self.v.led_red, self.v.led_green, self.v.depth_sensor)

    def one(self, px: tuple[float, float], which: Literal["red", "green"], depth_m: float,
            roll: float, pitch: float, yaw: float) -> tuple[float, float, float]:
        return solve_position_one_led(self.camera, px, which, depth_m, roll, pitch, yaw,
                                      self.v.led_red, self.v.led_green, self.v.depth_sensor)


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
    """Tracker + fusion (+ the sonar mapper, once it exists) behind one ``feed``."""

    max_wait_s = 0.15

    def __init__(self, cfg: Config, calib: Calibration) -> None:
        self.cfg = cfg
        self.calib = calib
        self.counters = PipelineCounters()
        self.tracker = LedTracker()
        self.fit: CameraFit | None = None
        self.fusion: Fusion | None = None
        self._pending: deque[_Pending] = deque()
        self._last_depth_t = -math.inf
        self._last_att_t = -math.inf
        self._latest_t = -math.inf
        self._pre_fusion: list[Line] = []

    # ---------------------------------------------------------------- set-up
    def _start(self, frame: Frame) -> None:
        """Refine the clicked markers on the first frame and fit the camera."""
        cfg = self.cfg
        n = cfg.water.refractive_index
        refined, fit = refine_markers(frame.image, self.calib.markers, self.calib.lens, n)
        self.fit = fit
        self.refined_markers = refined
        if cfg.pose.method == "cube":
            loc: Any = CubeLocalizer(self.calib.lens, refined, self.calib.marker_depth_m, cfg)
        else:
            loc = RefractiveLocalizer(fit.camera, cfg)
        self.fusion = Fusion(loc, FusionSettings(
            density_kg_m3=cfg.water.density_kg_m3,
            surface_mbar=cfg.water.surface_mbar,
            depth_sensor=cfg.vehicle.depth_sensor,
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
            else:
                self._on_line(sample)
        elif isinstance(sample, Chunk):
            self.counters.sonar_chunks += 1
        return self._drain(final=False)

    def finish(self) -> list[Pose]:
        """End of input: fuse whatever frames are still waiting."""
        return self._drain(final=True)

    def _on_frame(self, frame: Frame) -> None:
        self.counters.frames += 1
        if self.fusion is None:
            self._start(frame)
        det = self.tracker.detect(frame.t, frame.image)
        self._pending.append(_Pending(
            frame.t,
            None if det.red is None else det.red.px,
            None if det.green is None else det.green.px,
        ))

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
        if isinstance(s, DepthSentence):
            self.fusion.add_pressure(line.t, s.p_mbar)
            self._last_depth_t = line.t
            self.counters.depth_lines += 1
        elif isinstance(s, AttitudeSentence):
            self.fusion.add_attitude(line.t, s.roll_deg, s.pitch_deg, s.yaw_deg)
            self._last_att_t = line.t
            self.counters.attitude_lines += 1

    def _drain(self, final: bool) -> list[Pose]:
        out: list[Pose] = []
        fusion = self.fusion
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
        return out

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
        if self.fusion is not None:
            f = self.fusion.counters
            out["fusion"] = {
                "fixes_both_leds": f.fixes_both,
                "fixes_one_led": f.fixes_one,
                "fixes_rejected": f.fixes_rejected,
                "yaw_offset_deg": None if self.fusion.yaw_offset_at(self._latest_t) is None
                else math.degrees(self.fusion.yaw_offset_at(self._latest_t) or 0.0),
            }
        if self.fit is not None:
            out["calibration"] = self.fit.report()
        return out

