"""``evls run``: the live daemon — one process, one asyncio loop, one TaskGroup.

Sources (camera, serial, sonar; live devices or dive files) → a short **reorder buffer** → the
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
import queue
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from evls import __version__
from evls.calibration import load_calibration
from evls.config import Config
from evls.fusion import Pose
from evls.outputs import PosesWriter, write_json_atomic
from evls.pipeline import Pipeline
from evls.record import Recorder, new_dive_folder
from evls.samples import Chunk, Frame, Line, Sample
from evls.sources.base import Source
from evls.sources.factory import open_sources
from evls.video import decode_jpeg, encode_jpeg

logger = logging.getLogger(__name__)

REORDER_S = 0.03
"""How long a sample waits for earlier-stamped samples of other streams (s)."""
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
        self._frame_arrival: dict[float, float] = {}
        self._work: queue.SimpleQueue[tuple[Sample, float] | None] = queue.SimpleQueue()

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
        heapq.heappush(self._heap, (t, _KIND[type(s)], self._seq, s, t_arrival))
        self._seq += 1
        self._wake.set()

    async def _pump(self, src: Source[Any]) -> None:
        async for sample in src:
            self._intake(sample, time.monotonic())

    # ---------------------------------------------------------------- processing
    def _release(self, final: bool) -> None:
        """Hand the pipeline worker every queued sample old enough that nothing stamped earlier
        can still arrive (or everything, at the end)."""
        horizon = (time.monotonic() - (self._t0 or 0.0)) - REORDER_S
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
            s, t_arrival = item
            if isinstance(s, Frame):
                self._frame_arrival[s.t] = t_arrival
            for pose in self.pipeline.feed(s):
                self._emit(pose)
        for pose in self.pipeline.finish():
            self._emit(pose)

    def _emit(self, pose: Pose) -> None:
        self.poses.write(pose)
        self.state.poses += 1
        self.state.last_pose = pose
        t_arrival = self._frame_arrival.pop(pose.t, None)
        if t_arrival is not None:
            lat = self.state.latency_ms
            lat.append(1e3 * (time.monotonic() - t_arrival))
            del lat[:-2000]
        if self.on_pose is not None:
            self.on_pose(pose)

    async def _consume(self) -> None:
        period = REORDER_S / 2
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
        worker = threading.Thread(target=self._worker, name="evls-pipeline", daemon=True)
        worker.start()
        try:
            async with camera, serial, sonar, asyncio.TaskGroup() as tg:
                workers = [tg.create_task(self._pump(s)) for s in (camera, serial, sonar)]
                workers += [tg.create_task(self._consume()), tg.create_task(self._flusher())]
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
        summary = self.pipeline.summary()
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
