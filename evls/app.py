"""``evls run``: the live daemon — one process, one asyncio loop, one TaskGroup.

Sources (camera, serial, sonar; live devices or dive files) → a **reorder buffer** → the
:class:`~evls.pipeline.Pipeline` (the very pipeline ``evls replay`` runs) → sinks: the recorder
(every raw sample, as it arrives), ``poses.csv``, the viewer. Stamps are re-based so the
recording's clock starts at 0 and rounded to the microsecond the files keep, and samples are fed
to the pipeline in time order (stream order breaking ties, exactly as the replay merges them):
so the recording replays to the same poses, bit for bit.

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
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from evls import __version__
from evls.calibration import load_calibration
from evls.config import Config
from evls.fusion import Pose
from evls.outputs import PosesWriter, UnsafePathError, safe_output_path, write_json_atomic
from evls.pipeline import Pipeline
from evls.record import Recorder, new_dive_folder
from evls.samples import Chunk, Frame, Line, Sample
from evls.sources.base import Source
from evls.sources.factory import open_sources
from evls.video import decode_jpeg, encode_jpeg
from evls.vision.draw import draw_detections

logger = logging.getLogger(__name__)

QUIET_S = 1.0
"""A stream that has delivered nothing for this long (s) no longer holds the others back. Bit-for-
bit replay holds unless a stream's delivery stalls longer than this (a starved reader thread):
then the samples of that second may be fused in another order than their stamps give."""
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


class Daemon:
    """One live run. Use :meth:`run` inside ``asyncio.run``."""

    def __init__(self, cfg: Config, *, on_pose: Callable[[Pose], None] | None = None) -> None:
        self.cfg = cfg
        self.calib = load_calibration(Path(cfg.calibration.dir))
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
                self._run_command(item[1], item[2])  # type: ignore[misc]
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
        if self.cfg.record.checkpoint_s > 0:
            self._checkpoint()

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
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._wake.wait(), period)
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
        self.viewer = Viewer(cfg.viewer, tank_radius_m=cfg.tank.radius_m,
                             tank_depth_m=cfg.tank.depth_m, loop=loop,
                             threshold=cfg.map.threshold, token=cfg.web.token)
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
        if what == "pause":
            mapper.paused = bool(arg)
        elif what == "clear":
            mapper.clear()
            if self.viewer is not None:
                self.loop.call_soon_threadsafe(self.viewer.clear_points)
        elif what == "checkpoint":
            self._checkpoint()
        elif what == "export":
            assert self.state.folder is not None
            try:  # a name from a client stays inside the recording folder
                path = safe_output_path(self.state.folder, arg or "cloud.ply", (".ply",))
            except UnsafePathError as exc:
                logger.warning("export refused: %s", exc)
                return
            path.parent.mkdir(parents=True, exist_ok=True)
            n = mapper.write_ply(path)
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

    def _panel(self) -> dict[str, str]:
        p, st = self.pipeline, self.state
        pose = st.last_pose
        c = p.counters
        lat = sorted(st.latency_ms[-300:])
        src = st.sources
        fault = self.camera_fault()
        out = {
            "fix": "calibrating" if p.fusion is None else f"lost (camera {fault})" if fault
            else (pose.status if pose else "–"),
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
        shown_markers = False
        while True:
            await asyncio.sleep(0.1)
            p = self.pipeline
            if not shown_markers and p.fit is not None:
                self.viewer.set_markers([m for m in p.refined_markers if m.pixel is not None])
                self.viewer.set_camera(p.fit.camera)
                shown_markers = True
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
        self.recorder = Recorder(folder, cfg, cfg.camera.fps)
        self.poses = PosesWriter(folder / "poses.csv")
        self.pipeline = Pipeline(cfg, self.calib)
        self.state.pipeline = self.pipeline
        camera, serial, sonar = open_sources(cfg)
        self.state.sources = {"camera": camera, "serial": serial, "sonar": sonar}
        self.loop = loop
        if cfg.viewer.enabled:
            self._start_viewer(loop)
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
