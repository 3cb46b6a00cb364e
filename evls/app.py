"""``evls run``: the live daemon — one process, one asyncio loop, one TaskGroup.

Sources (camera, serial, sonar; live devices or dive files) → a **reorder buffer** → the
:class:`~evls.pipeline.Pipeline` (the very pipeline ``evls replay`` runs) → sinks: the recorder
(every raw sample, as it arrives), ``poses.csv``, the viewer. Stamps are re-based so the
recording's clock starts at 0 and rounded to the microsecond the files keep, and samples are fed
to the pipeline in time order (stream order breaking ties, exactly as the replay merges them):
so the recording replays to the same poses, bit for bit.

**The reorder buffer** releases a sample once no other stream can still deliver one stamped
before it: each stream's *watermark* is its newest stamp, or, with nothing of it queued, its
source's :attr:`~evls.sources.base.Source.horizon` (a quiet serial line says every 5 ms that
nothing came; the sonar client stamps on this loop, so its horizon is now). A frame therefore
waits for at most one serial heartbeat, not for the serial line to speak again — which it does
not do for seconds when the vehicle's sensor drops out. Only a stream that reports no horizon
and has been silent for :data:`QUIET_S` is skipped by time (see its caveat).

**Shedding.** A frame that arrives while the pipeline still has :data:`MAX_FRAMES_IN_FLIGHT`
frames in hand is dropped at intake, before it is recorded (latest frame wins, end to end): on a
machine too slow for the camera's rate the latency stays bounded instead of a queue growing,
and the recording still replays to the same poses. ``frames_shed`` counts them.

**Latency** (``frame_to_pose_ms`` in ``summary.json``, the panel) runs from a frame's stamp
(taken by the camera reader right after the read) to its quick pose being handed to the viewer's
server on this loop (or, headless, leaving the pipeline). Frames read while the markers were
still being refined at start-up are left out: they measure the start-up, not the latency.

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
import math
import queue
import signal
import sys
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
from evls.outputs import PosesWriter, safe_output_path, write_json_atomic
from evls.pipeline import Pipeline
from evls.record import Recorder, RecorderThread, new_dive_folder
from evls.samples import Chunk, Frame, Line, Sample
from evls.sources.base import Source
from evls.sources.factory import open_sources
from evls.video import decode_jpeg, encode_jpeg
from evls.vision.draw import draw_detections
from evls.webapp import CalibrationPage, WebServer, make_app

logger = logging.getLogger(__name__)

QUIET_S = 1.0
"""A stream that has delivered nothing and reported no horizon for this long (s) no longer holds
the others back (a live camera stuck in a read). Bit-for-bit replay holds unless such a stream
then delivers a sample stamped before the others' released ones (a reader starved that long)."""
GIL_SWITCH_S = 0.001
"""The interpreter's thread switch interval while the daemon runs, s (Python's default is 5 ms):
the pipeline thread runs long stretches of Python, and every hand-over on the way from the
camera to the viewer (reader thread → loop → pipeline → loop) may wait that long for the GIL."""
MAX_FRAMES_IN_FLIGHT = 3
"""Frames taken in but not yet through the pipeline beyond which a new frame is dropped at
intake (not recorded, counted in ``frames_shed``): a machine too slow for the camera's rate, or
a stall, sheds frames instead of growing a queue and the latency with it."""
QUIET_CHECK_S = 0.05
"""How often the quiet rule is looked at (s); everything else releases on arrival."""
FLUSH_S = 0.5
"""The recorder flushes this often (s): a crash loses at most this much."""
CHECKPOINT_NAME = "map.npz"
"""The map checkpoint in the recording folder (``[record] checkpoint_s``)."""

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
    frames_shed: int = 0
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
        self._calibrated_at: float | None = None
        self._streams: list[Source[Any]] = []  # camera, serial, sonar: the kinds' order
        self._last_t = [-float("inf")] * 3  # newest re-based stamp per stream
        self._last_wall = [-float("inf")] * 3  # when it arrived (monotonic)
        self._work: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self.viewer: Any = None
        self._thumb: Any = None
        self._t_read = 0.0  # stamp of the sample the worker is feeding
        self._frames_in = 0  # frames queued for the pipeline (written by the loop only)
        self._frames_done = 0  # frames through it (written by the worker only)
        self._fed = 0  # samples fed to the pipeline (where a control applies, for the replay)
        self._last_t_fed = 0.0
        self._exported: str = ""

    # ---------------------------------------------------------------- intake
    def _intake(self, s: Sample, t_arrival: float) -> None:
        """Re-base the stamp, make a frame's image match its recorded bytes, record, queue, and
        release what is now in order."""
        if self._t0 is None:
            self._t0 = s.t
        t_read = s.t  # the source's own stamp, for the latency
        t = round(s.t - self._t0, 6)
        if isinstance(s, Frame) and self._behind():
            # Latest frame wins, end to end: a pose from a frame that waits behind others is
            # worse than none. It is dropped before it is recorded, so the replay sees the
            # same frames the pipeline did.
            self.state.frames_shed += 1
            self._last_t[0], self._last_wall[0] = t, t_arrival
            self._release(final=False)
            return
        if isinstance(s, Frame):
            self._frames_in += 1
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
        heapq.heappush(self._heap, (t, kind, self._seq, s, t_read))
        self._seq += 1
        self._release(final=False)

    def _behind(self) -> bool:
        """Whether the pipeline has :data:`MAX_FRAMES_IN_FLIGHT` frames not yet through it
        (never while the markers are still being refined: that start-up backlog is expected,
        and the frames it holds are the ones the refinement wants)."""
        in_flight = self._frames_in - self._frames_done
        return in_flight >= MAX_FRAMES_IN_FLIGHT and self.pipeline.fusion is not None

    async def _pump(self, src: Source[Any]) -> None:
        async for sample in src:
            self._intake(sample, time.monotonic())

    # ---------------------------------------------------------------- processing
    def _watermark(self, k: int, now: float) -> float:
        """Stream k's watermark (re-based s): every sample of it not yet taken in is stamped at
        or after this."""
        t0 = self._t0 or 0.0
        w = self._last_t[k]  # each stream delivers in stamp order
        src = self._streams[k] if k < len(self._streams) else None
        if src is not None and src.pending == 0:
            w = max(w, round(src.horizon - t0, 6))  # rounding is monotonic: still a bound
        if now - self._last_wall[k] >= QUIET_S:
            w = max(w, round(now - QUIET_S - t0, 6))
        return w

    def _release(self, final: bool = False) -> None:
        """Hand the pipeline worker every queued sample that nothing still to come can precede
        (or everything, at the end)."""
        heap = self._heap
        if heap and not final:
            now = time.monotonic()
            marks = [self._watermark(k, now) for k in range(3)]
            while heap:
                t, kind = heap[0][0], heap[0][1]
                # The replay's order is (stamp, kind): a sample may go once every other
                # stream's next sample is sure to come after it in that order.
                if any(k != kind and (t, kind) >= (marks[k], k) for k in range(3)):
                    break
                _, _, _, s, t_read = heapq.heappop(heap)
                self._work.put((s, t_read))
        elif final:
            while heap:
                _, _, _, s, t_read = heapq.heappop(heap)
                self._work.put((s, t_read))
            self._work.put(None)

    def _worker(self) -> None:
        """The pipeline, in time order, on its own thread: the marker refinement at start takes
        seconds and must not stall the loop (or the sources' hand-over would fall behind)."""
        self.pipeline.on_frame = self._on_frame
        while True:
            item = self._work.get()
            if item is None:
                break
            if item[0] == "command":
                try:
                    self._run_command(item[1], item[2])
                except Exception:  # a control must never stop the pipeline
                    logger.exception("command %r failed", item[1])
                continue
            s, t_read = item
            self._t_read = t_read
            self._fed += 1
            self._last_t_fed = s.t
            for pose in self.pipeline.feed(s):
                self._emit(pose)
            if isinstance(s, Frame):
                self._frames_done += 1
        for pose in self.pipeline.finish():
            self._emit(pose)
        if self.cfg.record.checkpoint_s > 0:
            self._checkpoint()

    def _on_frame(self, frame: Frame) -> None:
        """The pipeline has found a frame's LEDs (worker thread): show its quick pose at once,
        before the fusion and mapping work the frame triggers."""
        p = self.pipeline
        quick = p.quick_pose
        if quick is not None:
            if self._calibrated_at is None:
                self._calibrated_at = time.monotonic()
            # Frames read while the markers were being refined measure the start-up, not the
            # latency: count from those read after it.
            steady = self._t_read >= self._calibrated_at
            self._show(quick, self._t_read if steady else None)
        if self.viewer is not None and frame.index % 5 == 0:
            self._thumb = draw_detections(frame.image, p.last_detections)

    def _emit(self, pose: Pose) -> None:
        """An exact pose (fused with the serial samples around its time): into poses.csv."""
        self.poses.write(pose)
        self.state.poses += 1
        if pose.status != "ok" or self.state.last_pose is None:
            self._show(pose, None)  # the display learns of gaps from the exact path

    def _show(self, pose: Pose, t_read: float | None) -> None:
        """A pose for the operator (worker thread): on to the viewer, on our loop."""
        self.state.last_pose = pose
        if self.viewer is not None:
            self.loop.call_soon_threadsafe(self._shown, pose, t_read)
        else:
            self._shown(pose, t_read)

    def _shown(self, pose: Pose, t_read: float | None) -> None:
        """The pose reaches the viewer's server (or, headless, the operator's callback); the
        latency of a steady frame ends here."""
        if self.viewer is not None:
            self.viewer.update_pose(pose)
        if self.on_pose is not None:
            self.on_pose(pose)
        if t_read is not None:
            lat = self.state.latency_ms
            lat.append(1e3 * (time.monotonic() - t_read))
            del lat[:-100_000]

    async def _quiet_check(self) -> None:
        """Apply the quiet rule now and then (arrivals and horizons release everything else)."""
        last = time.monotonic()
        while True:
            await asyncio.sleep(QUIET_CHECK_S)
            now = time.monotonic()
            lagged = now - last > 2 * QUIET_CHECK_S
            last = now
            if lagged:
                # The loop was held up: samples the readers handed over meanwhile may still be
                # queued behind us. Let them in before the quiet rule judges the silence.
                await asyncio.sleep(0)
                continue
            self._release()

    # ---------------------------------------------------------------- viewer
    def _start_viewer(self, loop: asyncio.AbstractEventLoop) -> None:
        from evls.viewer import Viewer

        cfg = self.cfg
        links = {"Calibration page": self.state.page_url} if self.state.page_url else None
        self.viewer = Viewer(cfg.viewer, tank_radius_m=cfg.tank.radius_m,
                             tank_depth_m=cfg.tank.depth_m, loop=loop,
                             threshold=cfg.map.threshold, token=cfg.web.token,
                             links=links)
        self.state.viewer_url = self.viewer.url
        viewer = self.viewer
        self.pipeline.mapper.on_points = lambda xyz, i: loop.call_soon_threadsafe(
            viewer.add_points, xyz, i)
        viewer.on_control("pause_map", lambda on: self._command("pause_map", on))
        viewer.on_control("clear_map", lambda: self._command("clear_map", None))
        viewer.on_control("threshold", lambda v: self._command("threshold", v))
        viewer.on_control("export_ply", lambda: self._command("export", None))

    def _command(self, what: str, arg: Any) -> None:
        """A viewer control (on our loop): carried out by the pipeline thread between two
        samples (the map is only ever touched from there)."""
        self._work.put(("command", what, arg))

    def _run_command(self, what: str, arg: Any) -> None:
        """A map control, on the worker thread: applied, and recorded where it was applied so
        the replay applies it there too (see :mod:`evls.record`)."""
        p = self.pipeline
        if what == "markers":
            try:
                fit = p.set_markers(arg)
            except CameraFitError as exc:  # the page fitted them already: should not happen
                logger.error("new calibration not used: %s", exc)
                return
            logger.info("new calibration in use (version %d, RMS %.3f px)",
                        p.calibration_version, fit.rms_px)
            self.loop.call_soon_threadsafe(self.recorder.markers, self._fed, self._last_t_fed,
                                           list(arg))
            return
        if what == "checkpoint":
            self._checkpoint()
            return
        if what == "export":
            what, arg = "flush_map", None  # what an export does to the map
        value = 0.0 if arg is None else float(arg)
        try:
            p.control(what, value)
        except ValueError as exc:
            logger.warning("viewer control ignored: %s", exc)
            return
        self.loop.call_soon_threadsafe(self.recorder.control, self._fed, self._last_t_fed, what,
                                       value)
        if what == "clear_map" and self.viewer is not None:
            self.loop.call_soon_threadsafe(self.viewer.clear_points)
        if what == "flush_map":
            assert self.state.folder is not None
            # The name is ours, never a client's, and stays inside the recording folder.
            path = safe_output_path(self.state.folder, f"cloud-at-{self._last_t_fed:.0f}s.ply",
                                    (".ply",))
            n = p.mapper.write_ply(path)
            self._exported = f"{n} points → {path.name}"
            logger.info("exported %d points to %s", n, path)

    def _checkpoint(self) -> None:
        """Save the map (atomically) beside the recording: after a crash it reloads with
        :meth:`evls.mapping.voxels.VoxelMap.load`. On the pipeline thread, like every map
        access."""
        assert self.state.folder is not None
        try:
            self.pipeline.mapper.map.save(self.state.folder / CHECKPOINT_NAME)
        except OSError as exc:  # a full disk must not stop the run; the recording goes on
            logger.warning("map checkpoint failed: %s", exc)

    def camera_fault(self) -> str | None:
        """The camera's status when it is not delivering frames (stalled, reconnecting, ended),
        else None: no frame means no fix, whatever the last pose said."""
        cam = self.state.sources.get("camera")
        if cam is None:
            return None
        status = cam.status
        return None if status in ("connected", "playing", "starting") else status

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
        fault = self.camera_fault()
        out = {
            "fix": f"lost (camera {fault})" if fault and p.fusion is not None
            else self._fix_status(),
            "frames (shed)": f"{c.frames} ({st.frames_shed})",
            "latency (ms)": f"{lat[len(lat) // 2]:.0f} / p99 {lat[int(len(lat) * .99)]:.0f}"
            if lat else "–",
            "serial ok / bad": f"{c.serial_ok} / {c.serial_bad}",
            "sonar ok / bad / reconnects": f"{p.mapper.parser.packets_ok} / "
            f"{p.mapper.parser.bad_packets} / {src['sonar'].counters.get('reconnects', 0)}",
            "map voxels": str(p.mapper.voxels_seen),
        }
        if self._exported:
            out["export"] = self._exported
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
            pose = self.state.last_pose
            if self.camera_fault() and pose is not None and pose.status != "lost":
                # Show the vehicle as lost while no frames come (poses.csv has no rows then).
                self._show(Pose(pose.t, *(math.nan,) * 6, "lost"), None)  # type: ignore[arg-type]
            self.viewer.set_status(self._panel())
            thumb = self._thumb
            if thumb is not None:
                self._thumb = None
                self.viewer.set_thumbnail(thumb)
            self.viewer.tick()

    async def _flusher(self) -> None:
        every = self.cfg.record.checkpoint_s
        next_checkpoint = time.monotonic() + every
        while True:
            await asyncio.sleep(FLUSH_S)
            self.recorder.flush()
            if every > 0 and time.monotonic() >= next_checkpoint:
                next_checkpoint += every
                # Queued behind the samples released so far, all of them recorded and flushed
                # just now: the checkpoint never holds a beam the recording lacks.
                self._command("checkpoint", None)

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
        self.recorder = RecorderThread(Recorder(folder, cfg, cfg.camera.fps, self.calib))
        self.poses = PosesWriter(folder / "poses.csv")
        self.pipeline = Pipeline(cfg, self.calib)
        self.state.pipeline = self.pipeline
        camera, serial, sonar = open_sources(cfg)
        self.state.sources = {"camera": camera, "serial": serial, "sonar": sonar}
        self._streams = [camera, serial, sonar]
        for src in self._streams:
            src.on_advance = self._release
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
        switch = sys.getswitchinterval()
        sys.setswitchinterval(GIL_SWITCH_S)
        worker.start()
        try:
            async with camera, serial, sonar, asyncio.TaskGroup() as tg:
                workers = [tg.create_task(self._pump(s)) for s in (camera, serial, sonar)]
                workers += [tg.create_task(self._quiet_check()),
                            tg.create_task(self._flusher())]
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
            await asyncio.sleep(0)  # what the worker handed to the loop (controls) runs first
            sys.setswitchinterval(switch)
            self.poses.close()
            self.recorder.begin_close()
            while self.recorder.alive:  # polled, so the loop (and the viewer) keep running
                await asyncio.sleep(0.01)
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
        summary["frames_shed"] = self.state.frames_shed
        summary["timings"] = {
            "wall_s": round(time.monotonic() - self.state.started, 3),
            "frame_to_pose_ms_p50": round(lat[len(lat) // 2], 2) if lat else None,
            "frame_to_pose_ms_p99": round(lat[int(len(lat) * 0.99)], 2) if lat else None,
        }
        summary["versions"] = {"evls": __version__}
        summary["settings"] = cfg.model_dump(mode="json")
        write_json_atomic(folder / "summary.json", summary)
        return summary
