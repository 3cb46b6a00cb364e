"""``evls replay ... --view``: the replay, with the live viewer serving what it computes.

The replay itself is unchanged (:func:`evls.replay.replay`, same outputs bit for bit) and runs on
a worker thread; this module's asyncio loop hosts the viewer (viser needs a loop for its control
callbacks) and ticks it at 10 Hz, fed through ``call_soon_threadsafe`` with each pose, the map's
new voxels and a camera thumbnail. The map controls are disabled: a replay's outputs are the
dive's, not an operator's. Once the replay is done the viewer keeps serving the final picture
until Ctrl-C / SIGTERM (``linger``), so there is something to look at.

The calibration page is served too (``[web]``), over the replay's frames: the operator can
click, check and save the dive's markers (``markers.toml`` in the calibration folder, the old
one kept). The replay's outputs keep the calibration it started with — a new one is for the
next replay or run, and the page and the log say so.

Only this module imports the viewer: ``evls replay`` without ``--view`` opens no port at all.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from evls.calibration import Calibration, load_calibration
from evls.config import Config
from evls.optics.markers import MarkerSpec
from evls.pipeline import Pipeline
from evls.replay import ReplayResult, replay
from evls.samples import Frame
from evls.viewer import Viewer
from evls.vision.draw import draw_detections
from evls.webapp import CalibrationPage, WebServer, make_app

logger = logging.getLogger(__name__)

TICK_S = 0.1


class _ReplayHost:
    """The calibration page's host during a replay: saves are for the next replay or run."""

    def __init__(self, calib_dir: Path) -> None:
        self.calib = load_calibration(calib_dir, require_pixels=False)
        self.version = 0
        self.status = "replay"
        self.viewer_url: str | None = None

    def current_calibration(self) -> Calibration:
        return self.calib

    def apply_markers(self, markers: list[MarkerSpec]) -> None:
        self.calib = Calibration(self.calib.lens, list(markers), self.calib.source)
        self.version += 1
        logger.info("new markers saved in %s; this replay keeps the calibration it started "
                    "with: replay again to use them", self.calib.source)

    def page_status(self) -> dict[str, Any]:
        return {"fix": self.status, "calibration_version": self.version,
                "viewer_url": self.viewer_url}


async def replay_view(dive: Path, calib_dir: Path, cfg: Config, out: Path,
                      realtime: bool = False, *, linger: bool = True,
                      stop: asyncio.Event | None = None,
                      ready: Callable[[str], None] | None = None,
                      progress: Any = None,
                      page_ready: Callable[[str], None] | None = None) -> ReplayResult:
    """Replay ``dive`` into ``out`` while serving the viewer (``cfg.viewer`` host and port).

    Args:
        dive, calib_dir, cfg, out, realtime, progress: As :func:`evls.replay.replay`.
        linger: After the replay, keep serving until ``stop`` is set or SIGINT/SIGTERM.
        stop: Ends the lingering (and nothing else: the replay always runs to its end).
        ready: Called with the viewer's URL once it listens.
        page_ready: Called with the calibration page's URL once it listens.

    Returns:
        The replay's result.

    Raises:
        evls.viewer.ViewerError: The viewer's port is taken.
        evls.webapp.WebError: The calibration page's port is taken.
    """
    loop = asyncio.get_running_loop()
    stop = stop or asyncio.Event()
    host = _ReplayHost(calib_dir)
    page = CalibrationPage(host, cfg.web, cfg.tank, cfg.water.refractive_index)
    web = await WebServer.start(make_app(page), cfg.web.host, cfg.web.port)
    try:
        viewer = Viewer(cfg.viewer, tank_radius_m=cfg.tank.radius_m,
                        tank_depth_m=cfg.tank.depth_m, loop=loop, threshold=cfg.map.threshold,
                        links={"Calibration page": web.url})
    except BaseException:
        await web.stop()
        raise
    host.viewer_url = viewer.url
    viewer.set_controls_enabled(False)
    pipelines: list[Pipeline] = []
    thumb: list[Any] = [None]

    def attach(p: Pipeline) -> None:  # worker thread, before the first sample
        pipelines.append(p)
        p.mapper.on_points = lambda xyz, i: loop.call_soon_threadsafe(viewer.add_points, xyz, i)

        def on_frame(frame: Frame) -> None:
            loop.call_soon_threadsafe(page.add_frame, frame)
            if frame.index % 5 == 0:
                thumb[0] = draw_detections(frame.image, p.last_detections)
        p.on_frame = on_frame

    result: list[ReplayResult] = []
    failed: list[BaseException] = []

    def work() -> None:
        try:
            result.append(replay(dive, calib_dir, cfg, out, realtime, progress, attach,
                                 lambda pose: loop.call_soon_threadsafe(viewer.update_pose,
                                                                        pose)))
        except BaseException as exc:  # handed to the caller below
            failed.append(exc)

    with contextlib.suppress(NotImplementedError, RuntimeError):
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
    worker = threading.Thread(target=work, name="evls-replay", daemon=True)
    try:
        if ready is not None:
            ready(viewer.url)
        if page_ready is not None:
            page_ready(web.url)
        worker.start()
        shown_markers = False
        while True:
            done = not worker.is_alive()
            if done:
                await asyncio.sleep(0)  # what the worker handed over last runs first
            p = pipelines[0] if pipelines else None
            host.status = "replay, done" if done else "replay"
            if p is not None:
                if not shown_markers and p.fit is not None:
                    viewer.set_markers([m for m in p.refined_markers if m.pixel is not None])
                    viewer.set_camera(p.fit.camera)
                    shown_markers = True
                viewer.set_status(_panel(p, done))
            if thumb[0] is not None:
                viewer.set_thumbnail(thumb[0])
                thumb[0] = None
            viewer.tick()
            if done and (not linger or stop.is_set() or failed):
                break
            if done:
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(stop.wait(), TICK_S)
            else:
                await asyncio.sleep(TICK_S)
    finally:
        with contextlib.suppress(NotImplementedError, RuntimeError):
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(sig)
        while worker.is_alive():  # polled: to_thread would leave an executor thread
            await asyncio.sleep(0.05)
        await viewer.aclose()
        await web.stop()
    if failed:
        raise failed[0]
    return result[0]


def _panel(p: Pipeline, done: bool) -> dict[str, str]:
    c = p.counters
    return {
        "mode": "replay, done" if done else "replay",
        "frames": str(c.frames),
        "ok / predicted / lost": f"{c.status.get('ok', 0)} / {c.status.get('predicted', 0)} / "
                                 f"{c.status.get('lost', 0)}",
        "serial ok / bad": f"{c.serial_ok} / {c.serial_bad}",
        "sonar ok / bad": f"{p.mapper.parser.packets_ok} / {p.mapper.parser.bad_packets}",
        "map voxels": str(p.mapper.voxels_seen),
    }
