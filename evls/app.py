"""``evls run``: the live daemon — one process, one asyncio loop, one TaskGroup.

Sources (camera, serial, sonar; live devices or dive files) → a **reorder buffer** → the
:class:`~evls.pipeline.Pipeline` (the very pipeline ``evls replay`` runs) → sinks: the recorder
(every raw sample, as it arrives), ``poses.csv``, the viewer. Stamps are re-based so the
recording's clock starts at 0 and rounded to the microsecond the files keep, and samples are fed
to the pipeline in time order (stream order breaking ties, exactly as the replay merges them):
so the recording replays to the same poses, bit for bit.

The calibration page (:mod:`evls.webapp`) is served from the same loop; the daemon is its
:class:`~evls.webapp.CalibrationHost`: it hands the page every frame, and a saved calibration
goes to the pipeline thread as a command, carried out between two samples
(:meth:`Pipeline.set_markers`), so the next frame is localised with it. The daemon starts with
an uncalibrated ``markers.toml`` too (a new tank): frames are then ``lost`` and the panel says
so until the markers are clicked.

Shutdown (Ctrl-C, SIGTERM, ``duration_s``, or the ``stop`` event): the sources are closed, the
buffer drained, the last frames fused, and ``summary.json`` written; no thread is left behind.
"""

from __future__ import annotations

import asyncio
import contextlib
import heapq
import logging
import queue
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from evls import __version__
from evls.calibration import Calibration, load_calibration
from evls.config import Config
from evls.fusion import Pose
from evls.optics.camera_fit import CameraFitError
from evls.optics.markers import MarkerSpec
from evls.outputs import PosesWriter, write_json_atomic
from evls.pipeline import Pipeline
from evls.record import Recorder, new_dive_folder
from evls.samples import Chunk, Frame, Line, Sample
from evls.sources.base import Source
from evls.sources.factory import open_sources
from evls.video import decode_jpeg, encode_jpeg
from evls.vision.draw import draw_detections
from evls.webapp import CalibrationPage, WebServer, make_app

logger = logging.getLogger(__name__)

QUIET_S = 1.0
"""A stream that has delivered nothing for this long (s) no longer holds the others back. Bit-for-
bit replay holds unless a stream's delivery stalls longer than this (a starved reader thread):
then the samples of that second may be fused in another order than their stamps give."""
FLUSH_S = 0.5
"""The recorder flushes this often (s): a crash loses at most this much."""

_KIND = {Frame: 0, Line: 1, Chunk: 2}  # the replay's tie-break order


@dataclass
class RunState:
    """What the panel and the tests see of a running daemon."""

    folder: Path | None = None
    started: float = 0.0
    poses: int = 0
    last_pose: Pose | None = None
    sources: dict[str, Source[Any]] = field(default_factory=dict)
    pipeline: Pipeline | None = None
    latency_ms: list[float] = field(default_factory=list)
    viewer_url: str | None = None
    page_url: str | None = None


class Daemon:
    """One live run. Use :meth:`run` inside ``asyncio.run``."""

    def __init__(self, cfg: Config, *, on_pose: Callable[[Pose], None] | None = None) -> None:
        self.cfg = cfg
        self.calib = load_calibration(Path(cfg.calibration.dir), require_pixels=False)
        if not self.calib.complete:
            logger.warning("%s: markers not clicked yet: open the calibration page to calibrate",
                           self.calib.markers_path)
        self.page = CalibrationPage(self, cfg.web, cfg.tank, cfg.water.refractive_index)
        self.web: WebServer | None = None
        self.state = RunState()
        self.on_pose = on_pose
        self._heap: list[tuple[float, int, int, Sample, float]] = []
        self._seq = 0
        self._t0: float | None = None
        self._wake = asyncio.Event()
        self._calibrated_at: float | None = None
        self._last_t = [-float("inf")] * 3  # newest stamp per stream (camera, serial, sonar)
        self._last_wall = [-float("inf")] * 3  # when it arrived (monotonic)
        self._work: queue.SimpleQueue[tuple[Sample, float] | None] = queue.SimpleQueue()
        self.viewer: Any = None
        self._thumb: Any = None

    # ---------------------------------------------------------------- intake
    def _intake(self, s: Sample, t_arrival: float) -> None:
        """Re-base the stamp, make a frame's image match its recorded bytes, record, queue."""
        if self._t0 is None:
            self._t0 = s.t
        t = round(s.t - self._t0, 6)
        if isinstance(s, Frame):
            jpeg = s.jpeg if s.jpeg is not None else encode_jpeg(s.image)
            image = s.image if s.jpeg is not None else decode_jpeg(jpeg)
            assert image is not None
            s = Frame(t, s.index, image, jpeg)
            self.recorder.frame(s)
            self.page.add_frame(s)
        elif isinstance(s, Line):
            s = Line(t, s.raw)
            self.recorder.line(s)
        else:
            s = Chunk(t, s.data)
            self.recorder.chunk(s)
        kind = _KIND[type(s)]
        self._last_t[kind] = t
        self._last_wall[kind] = t_arrival
        heapq.heappush(self._heap, (t, kind, self._seq, s, t_arrival))
        self._seq += 1
        self._wake.set()

    async def _pump(self, src: Source[Any]) -> None:
        async for sample in src:
            self._intake(sample, time.monotonic())

    # ---------------------------------------------------------------- processing
    def _release(self, final: bool) -> None:
        """Hand the pipeline worker every queued sample old enough that nothing stamped earlier
        can still arrive (or everything, at the end)."""
        # Each stream's samples arrive in stamp order, so once a stream has delivered a sample
        # stamped t it will deliver nothing earlier: the smallest such t over the streams is the
        # watermark. A quiet stream (unplugged, silent) is skipped after QUIET_S.
        now = time.monotonic()
        quiet = now - QUIET_S - (self._t0 or 0.0)
        horizon = min(self._last_t[k] if now - self._last_wall[k] < QUIET_S else quiet
                      for k in range(3))
        while self._heap and (final or self._heap[0][0] <= horizon):
            _, _, _, s, t_arrival = heapq.heappop(self._heap)
            self._work.put((s, t_arrival))
        if final:
            self._work.put(None)

    def _worker(self) -> None:
        """The pipeline, in time order, on its own thread: the marker refinement at start takes
        seconds and must not stall the loop (or the sources' hand-over would fall behind the
        reorder horizon)."""
        while True:
            item = self._work.get()
            if item is None:
                break
            if item[0] == "command":
                try:
                    self._run_command(item[1], item[2])  # type: ignore[misc]
                except Exception:  # a control must never stop the pipeline
                    logger.exception("command %r failed", item[1])
                continue
            s, t_arrival = item
            for pose in self.pipeline.feed(s):
                self._emit(pose)
            if isinstance(s, Frame):
                quick = self.pipeline.quick_pose
                if quick is not None:
                    if self._calibrated_at is None:
                        self._calibrated_at = time.monotonic()
                    # Frames that queued up while the markers were being refined measure the
                    # start-up, not the latency: count from those that arrived after it.
                    steady = t_arrival >= self._calibrated_at
                    self._show(quick, t_arrival if steady else None)
            if isinstance(s, Frame) and self.viewer is not None and s.index % 5 == 0:
                self._thumb = draw_detections(s.image, self.pipeline.last_detections)
        for pose in self.pipeline.finish():
            self._emit(pose)

    def _emit(self, pose: Pose) -> None:
        """An exact pose (fused with the serial samples around its time): into poses.csv."""
        self.poses.write(pose)
        self.state.poses += 1
        if pose.status != "ok" or self.state.last_pose is None:
            self._show(pose, None)  # the display learns of gaps from the exact path

    def _show(self, pose: Pose, t_arrival: float | None) -> None:
        """A pose for the operator: the frame's quick pose as soon as its LEDs are found."""
        self.state.last_pose = pose
        if t_arrival is not None:
            lat = self.state.latency_ms
            lat.append(1e3 * (time.monotonic() - t_arrival))
            del lat[:-2000]
        if self.on_pose is not None:
            self.on_pose(pose)

    async def _consume(self) -> None:
        period = 0.02
        last = time.monotonic()
        while True:
            # asyncio.timeout, not wait_for: on Python 3.11 wait_for can swallow a cancellation
            # that lands as its timeout fires, and this loop would then outlive the shutdown.
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(period):
                    await self._wake.wait()
            self._wake.clear()
            now = time.monotonic()
            lagged = now - last > 2 * period
            last = now
            if lagged:
                # The loop was held up: samples the readers handed over meanwhile may still be
                # queued behind us. Let them in before deciding what is old enough.
                await asyncio.sleep(0)
                continue
            self._release(final=False)

    # ---------------------------------------------------------------- viewer
    def _start_viewer(self, loop: asyncio.AbstractEventLoop) -> None:
        from evls.viewer import Viewer

        cfg = self.cfg
        links = {"Calibration page": self.state.page_url} if self.state.page_url else None
        self.viewer = Viewer(cfg.viewer, tank_radius_m=cfg.tank.radius_m,
                             tank_depth_m=cfg.tank.depth_m, loop=loop,
                             threshold=cfg.map.threshold, links=links)
        self.state.viewer_url = self.viewer.url
        viewer = self.viewer
        self.pipeline.mapper.on_points = lambda xyz, i: loop.call_soon_threadsafe(
            viewer.add_points, xyz, i)
        self.on_pose = lambda pose: loop.call_soon_threadsafe(viewer.update_pose, pose)
        viewer.on_control("pause_map", lambda on: self._command("pause", on))
        viewer.on_control("clear_map", lambda: self._command("clear", None))
        viewer.on_control("export_ply", lambda: self._command("export", None))

    def _command(self, what: str, arg: Any) -> None:
        """A viewer control: carried out by the pipeline thread between two samples (the map is
        only ever touched from there)."""
        self._work.put(("command", what, arg))  # type: ignore[arg-type]

    def _run_command(self, what: str, arg: Any) -> None:
        mapper = self.pipeline.mapper
        if what == "markers":
            try:
                fit = self.pipeline.set_markers(arg)
            except CameraFitError as exc:  # the page fitted them already: should not happen
                logger.error("new calibration not used: %s", exc)
                return
            logger.info("new calibration in use (version %d, RMS %.3f px)",
                        self.pipeline.calibration_version, fit.rms_px)
        elif what == "pause":
            mapper.paused = bool(arg)
        elif what == "clear":
            mapper.clear()
            if self.viewer is not None:
                self.loop.call_soon_threadsafe(self.viewer.clear_points)
        elif what == "export":
            assert self.state.folder is not None
            n = mapper.write_ply(self.state.folder / "cloud.ply")
            logger.info("exported %d points to %s", n, self.state.folder / "cloud.ply")

    # ---------------------------------------------------------------- calibration page host
    def current_calibration(self) -> Calibration:
        """The calibration in use (or, after a save, about to be)."""
        return self.calib

    def apply_markers(self, markers: list[MarkerSpec]) -> None:
        """The page saved new markers: the pipeline takes them between two samples."""
        self.calib = Calibration(self.calib.lens, list(markers), self.calib.source)
        self._command("markers", list(markers))

    def page_status(self) -> dict[str, Any]:
        """What the page shows of the run."""
        p = self.state.pipeline
        return {"fix": self._fix_status(),
                "calibration_version": 0 if p is None else p.calibration_version,
                "viewer_url": self.state.viewer_url}

    def _fix_status(self) -> str:
        p, pose = self.state.pipeline, self.state.last_pose
        if p is None:
            return "starting"
        if p.fusion is None:
            return "calibrating" if self.calib.complete else "not calibrated"
        return pose.status if pose else "–"

    def _panel(self) -> dict[str, str]:
        p, st = self.pipeline, self.state
        pose = st.last_pose
        c = p.counters
        lat = sorted(st.latency_ms[-300:])
        src = st.sources
        out = {
            "fix": self._fix_status(),
            "frames": str(c.frames),
            "latency (ms)": f"{lat[len(lat) // 2]:.0f} / p99 {lat[int(len(lat) * .99)]:.0f}"
            if lat else "–",
            "serial ok / bad": f"{c.serial_ok} / {c.serial_bad}",
            "sonar ok / bad / reconnects": f"{p.mapper.parser.packets_ok} / "
            f"{p.mapper.parser.bad_packets} / {src['sonar'].counters.get('reconnects', 0)}",
            "map points": str(p.mapper.map.n_voxels),
        }
        if pose is not None and pose.status != "lost":
            out["depth (m)"] = f"{-pose.z:.3f}"
            out["yaw (deg)"] = f"{np.degrees(pose.yaw):.1f}"
        for name, s in src.items():
            out[f"{name}"] = s.status
        return out

    async def _viewer_ticker(self) -> None:
        assert self.viewer is not None
        shown_version = 0
        while True:
            await asyncio.sleep(0.1)
            p = self.pipeline
            # The markers and camera of each calibration, once (the page may save a new one).
            version, fit = p.calibration_version, p.fit
            if version != shown_version and fit is not None:
                self.viewer.set_markers([m for m in p.refined_markers if m.pixel is not None])
                self.viewer.set_camera(fit.camera)
                shown_version = version
            self.viewer.set_status(self._panel())
            thumb = self._thumb
            if thumb is not None:
                self._thumb = None
                self.viewer.set_thumbnail(thumb)
            self.viewer.tick()

    async def _flusher(self) -> None:
        while True:
            await asyncio.sleep(FLUSH_S)
            self.recorder.flush()

    # ---------------------------------------------------------------- run
    async def run(self, duration_s: float | None = None, stop: asyncio.Event | None = None,
                  ready: Callable[[RunState], None] | None = None) -> dict[str, Any]:
        """Run until ``duration_s`` passes, ``stop`` is set, or SIGINT/SIGTERM."""
        cfg = self.cfg
        stop = stop or asyncio.Event()
        loop = asyncio.get_running_loop()
        with contextlib.suppress(NotImplementedError, RuntimeError):
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(sig, stop.set)
        folder = new_dive_folder(Path(cfg.record.dir))
        self.state.folder = folder
        self.state.started = time.monotonic()
        self.recorder = Recorder(folder, cfg, cfg.camera.fps)
        self.poses = PosesWriter(folder / "poses.csv")
        self.pipeline = Pipeline(cfg, self.calib)
        self.state.pipeline = self.pipeline
        camera, serial, sonar = open_sources(cfg)
        self.state.sources = {"camera": camera, "serial": serial, "sonar": sonar}
        self.loop = loop
        self.web = await WebServer.start(make_app(self.page), cfg.web.host, cfg.web.port)
        self.state.page_url = self.web.url
        logger.info("calibration page at %s (bound to %s)", self.web.url, cfg.web.host)
        try:
            if cfg.viewer.enabled:
                self._start_viewer(loop)
        except BaseException:
            await self.web.stop()
            raise
        worker = threading.Thread(target=self._worker, name="evls-pipeline", daemon=True)
        worker.start()
        try:
            async with camera, serial, sonar, asyncio.TaskGroup() as tg:
                workers = [tg.create_task(self._pump(s)) for s in (camera, serial, sonar)]
                workers += [tg.create_task(self._consume()), tg.create_task(self._flusher())]
                if self.viewer is not None:
                    workers.append(tg.create_task(self._viewer_ticker()))
                if ready is not None:
                    ready(self.state)
                waiter = asyncio.ensure_future(stop.wait())
                await asyncio.wait({waiter}, timeout=duration_s)
                waiter.cancel()
                for w in workers:
                    w.cancel()
        finally:
            with contextlib.suppress(NotImplementedError, RuntimeError):
                for sig in (signal.SIGINT, signal.SIGTERM):
                    loop.remove_signal_handler(sig)
            self._release(final=True)
            while worker.is_alive():  # polled: to_thread would leave an executor thread
                await asyncio.sleep(0.01)
            self.poses.close()
            self.recorder.close()
            await self.web.stop()
            if self.viewer is not None:
                await self.viewer.aclose()
        products = self.pipeline.write_outputs(folder)
        summary = self.pipeline.summary()
        summary["outputs"] = products
        summary["recording"] = str(folder)
        summary["sources"] = {k: {"status": s.status, **s.counters}
                              for k, s in self.state.sources.items()}
        lat = sorted(self.state.latency_ms)
        summary["timings"] = {
            "wall_s": round(time.monotonic() - self.state.started, 3),
            "frame_to_pose_ms_p50": round(lat[len(lat) // 2], 2) if lat else None,
            "frame_to_pose_ms_p99": round(lat[int(len(lat) * 0.99)], 2) if lat else None,
        }
        summary["versions"] = {"evls": __version__}
        summary["settings"] = cfg.model_dump(mode="json")
        write_json_atomic(folder / "summary.json", summary)
        return summary
