"""Camera faults (issue 7, item 3) over a real network camera stream (HTTP MJPEG on 127.0.0.1,
read by OpenCV): a stall, black frames, a camera that disappears and comes back — status shown,
fixes marked ``lost``, recovery when frames return."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import simulate_dive
from waiting import until

from evls.app import Daemon
from evls.config import Config
from evls.demo import demo_config
from evls.outputs import read_poses_csv
from evls.samples import Frame
from evls.sim.emulate import DiveEmulator, Endpoints
from evls.sim.mjpeg_camera import MjpegCamera
from evls.sources.camera import LiveCamera
from evls.video import encode_jpeg

pytestmark = pytest.mark.timeout(120)


def _grey_frames(n: int) -> tuple[list[bytes], list[float]]:
    frames = [encode_jpeg(np.full((48, 64, 3), 40 + (k * 5) % 200, np.uint8)) for k in range(n)]
    return frames, [k / 30 for k in range(n)]


async def test_live_camera_through_a_stall_black_frames_and_a_disappearance() -> None:
    server = MjpegCamera(*_grey_frames(60), loop=True)
    await server.start()
    cam = LiveCamera(server.url, stall_s=0.4, reconnect_max_s=0.5)
    seen: list[Frame] = []
    statuses: set[str] = set()

    async def consume() -> None:
        async for frame in cam:
            seen.append(frame)

    try:
        async with cam:
            task = asyncio.create_task(consume())
            await until(lambda: len(seen) >= 10)
            assert cam.status == "connected"

            # A stall: the status says so while it lasts, and it is counted when it ends.
            server.paused = True
            await until(lambda: cam.status.startswith("stalled"))
            statuses.add(cam.status.split(":")[0])
            n = len(seen)
            server.paused = False
            await until(lambda: len(seen) >= n + 5)
            assert cam.status == "connected" and cam.counters["stalls"] == 1

            # Black frames still arrive (they are frames); they are black.
            server.black = True
            await until(lambda: float(seen[-1].image.mean()) < 1.0)
            server.black = False
            await until(lambda: float(seen[-1].image.mean()) > 30.0)

            # The camera disappears: reconnecting, with backoff, until it is back.
            await server.unplug()
            await until(lambda: cam.status.startswith("reconnecting"))
            statuses.add("reconnecting")
            await until(lambda: cam.counters["open_failures"] >= 2)
            n = len(seen)
            await server.replug()
            back = time.monotonic()
            await until(lambda: len(seen) >= n + 5)
            recovered_s = time.monotonic() - back
            counters = dict(cam.counters)
            task.cancel()
    finally:
        await server.stop()
    assert statuses == {"stalled", "reconnecting"}
    assert counters["read_failures"] >= 1 and counters["reconnects"] >= 1
    assert [f.index for f in seen] == sorted(f.index for f in seen)  # in order across reopens
    print(f"\ncamera: frames again {recovered_s * 1000:.0f} ms after the stream returned")


# ------------------------------------------------------------------ through the whole daemon


@pytest.fixture(scope="module")
def dive16(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return simulate_dive(tmp_path_factory.mktemp("dive16") / "d", "clean", 9, 16, "640x360")


def _config(dive: Path, ep: Endpoints, camera_url: str, rec: Path) -> Config:
    data = demo_config(dive, ep).model_dump()
    data["camera"] = {"source": "live", "device": camera_url, "fps": 15.0}
    data["record"]["dir"] = str(rec)
    data["calibration"].update({"refine_frames": 6, "refine_every": 2})
    # The black spell must show "predicted" before "lost": bridge long enough that a frame
    # arrives within it even when a busy test machine stalls the stream for most of a second.
    data["pose"]["predict_s"] = 2.0
    data["viewer"]["enabled"] = False
    return Config.model_validate(data)


async def test_the_daemon_marks_fixes_lost_while_the_camera_fails_and_recovers(
        dive16: Path, tmp_path: Path) -> None:
    emulator = DiveEmulator(dive16, sonar_port=0, loop=True)
    got: asyncio.Future[Endpoints] = asyncio.get_running_loop().create_future()
    stop_emu, start = asyncio.Event(), asyncio.Event()
    emu = asyncio.create_task(emulator.run(got.set_result, stop_emu, start))
    ep = await asyncio.wait_for(got, 10)
    camera = MjpegCamera.from_dive(dive16, loop=True)
    await camera.listen()
    daemon = Daemon(_config(dive16, ep, camera.url, tmp_path / "rec"))
    stop = asyncio.Event()
    panel: dict[str, str] = {}

    def ok_lately() -> bool:
        p = daemon.state.last_pose
        return p is not None and p.status == "ok" and daemon.camera_fault() is None

    async def script() -> None:
        await until(lambda: daemon.state.sources.get("camera") is not None)
        await camera.start()  # the camera's clock starts with the dive's
        start.set()
        await until(ok_lately, 30)
        camera.black = True  # 3 s of black frames: predicted, then lost
        await asyncio.sleep(3.0)
        camera.black = False
        await until(ok_lately)
        camera.paused = True  # a stall: no frames, no rows; the panel says lost
        await until(lambda: (daemon.camera_fault() or "").startswith("stalled"))
        panel.update(daemon._panel())
        camera.paused = False
        await until(ok_lately)
        await camera.unplug()  # the camera disappears for a while
        await until(lambda: (daemon.camera_fault() or "").startswith("reconnecting"))
        panel["unplugged"] = daemon._panel()["fix"]
        await asyncio.sleep(1.0)
        await camera.replug()
        await until(ok_lately)
        stop.set()

    task = asyncio.create_task(script())
    try:
        summary = await daemon.run(stop=stop)
        await task
    finally:
        task.cancel()
        await camera.stop()
        stop_emu.set()
        await emu
    assert panel["fix"].startswith("lost (camera stalled")
    assert panel["unplugged"].startswith("lost (camera reconnecting")
    cam = summary["sources"]["camera"]
    assert cam["stalls"] >= 1 and cam["reconnects"] >= 1
    statuses = [p.status for p in read_poses_csv(Path(summary["recording"]) / "poses.csv")]
    # ok, then through the black spell predicted and lost, then ok again; and ok again after
    # the last loss. (The very last rows depend on where in the looping dive the stop falls —
    # the serial silence, the deep stretch where this 640×360 dive loses the red strip — so
    # they are "predicted" as often as not, and not asserted.)
    first_ok = statuses.index("ok")
    lost = statuses.index("lost", first_ok)
    assert statuses[lost - 1] == "predicted"
    assert "ok" in statuses[lost:]
    last_lost = len(statuses) - 1 - statuses[::-1].index("lost")
    assert "ok" in statuses[last_lost:]
