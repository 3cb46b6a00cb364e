"""``evls demo``: the whole live system on a simulated tank, with no hardware and no arguments.

1. Simulates the demo dive on first use (Naraha scenario, 60 s at 1920×1080) into the cache
   (``$EVLS_CACHE`` or ``~/.cache/evls``) and reuses it afterwards.
2. Stands its devices up with the emulator: a pty for the serial line and an 831L TCP head on
   127.0.0.1 (the camera is the dive's video, played at its recorded pace).
3. Runs the daemon against them exactly as against hardware (``evls run``), recording into
   ``<cache>/recordings/``, and prints where to look. The dive loops (the emulator and the
   video start again together every :func:`~evls.divefiles.loop_period_s`), so the demo runs
   until Ctrl-C or ``duration_s``.
"""

from __future__ import annotations

import asyncio
import logging
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from evls.app import Daemon, RunState
from evls.config import Config, load_config
from evls.sim.emulate import DiveEmulator, Endpoints

logger = logging.getLogger(__name__)

DEMO_SCENARIO = "naraha"
DEMO_SEED = 1
DEMO_DURATION_S = 60.0


def cache_dir() -> Path:
    """Where the demo keeps its simulated dive and its recordings."""
    return Path(os.environ.get("EVLS_CACHE", Path.home() / ".cache" / "evls"))


def demo_dive(simulate: Callable[[Path], Any]) -> tuple[Path, bool]:
    """The demo dive folder, simulated with ``simulate(folder)`` if it is not cached yet.
    Returns ``(folder, was_cached)``."""
    folder = cache_dir() / f"demo-{DEMO_SCENARIO}-{DEMO_SEED}"
    if (folder / "dive.toml").exists() and (folder / "sonar.bin").exists():
        return folder, True
    tmp = folder.with_name(folder.name + ".partial")
    if tmp.exists():
        import shutil

        shutil.rmtree(tmp)
    simulate(tmp)
    tmp.rename(folder)  # only a complete dive is ever cached
    return folder, False


def demo_config(dive: Path, endpoints: Endpoints, viewer_port: int = 8080) -> Config:
    """The daemon's config for the emulated devices of ``dive`` (viewer on ``viewer_port``;
    0 = any free one)."""
    base = load_config(dive / "config.toml")
    data = base.model_dump()
    data["camera"] = {"source": "file", "file": str(dive / "camera.avi"), "loop": True}
    data["serial"] = {"source": "live", "device": endpoints.serial}
    data["sonar"].update({"source": "live", "device": endpoints.sonar})
    data["calibration"] = {"dir": str(dive / "calib")}
    data["record"] = {"enabled": True, "dir": str(cache_dir() / "recordings")}
    data["viewer"] = {"host": "127.0.0.1", "port": viewer_port}
    return Config.model_validate(data)


async def run_demo(dive: Path, duration_s: float | None,
                   ready: Callable[[RunState, Endpoints], None] | None = None,
                   viewer_port: int = 8080) -> dict[str, Any]:
    """Emulate the dive's devices and run the daemon against them, until ``duration_s`` (s)
    or Ctrl-C / SIGTERM (the dive loops)."""
    emulator = DiveEmulator(dive, sonar_port=0, loop=True)
    got: asyncio.Future[Endpoints] = asyncio.get_running_loop().create_future()
    stop_emulator = asyncio.Event()
    start = asyncio.Event()
    emu_task = asyncio.create_task(emulator.run(got.set_result, stop_emulator, start))
    try:
        endpoints = await asyncio.wait_for(got, 10)
        cfg = demo_config(dive, endpoints, viewer_port)
        daemon = Daemon(cfg)

        def on_ready(state: RunState) -> None:
            start.set()  # the daemon's ports are open: let the dive's clock run
            if ready is not None:
                ready(state, endpoints)

        summary = await daemon.run(duration_s=duration_s, ready=on_ready)
    finally:
        stop_emulator.set()
        await emu_task
    summary["emulator"] = vars(emulator.stats)
    return summary
