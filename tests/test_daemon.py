"""`evls run` over the real emulators (pty, TCP head, video file): poses grow, counters match
what the emulators sent, the viewer's websocket receives the cloud and the vehicle, an operator's
threshold change is applied and recorded, shutdown is clean, and the recording replays to the
same poses and the same cloud. Also: the demo loops its dive; the reorder buffer's watermarks."""

from __future__ import annotations

import asyncio
import csv
import math
import threading
from pathlib import Path

import numpy as np
import pytest
from test_viewer import WireClient, cloud_state, gui_uuid
from viser import _messages as vm

from evls.app import QUIET_S, Daemon, RunState
from evls.config import Config, load_config
from evls.demo import demo_config, run_demo
from evls.replay import replay
from evls.sim.emulate import DiveEmulator, Endpoints

pytestmark = pytest.mark.timeout(180)


@pytest.fixture
def dive(small_dive: Path) -> Path:
    """The session's 8 s clean 960×540 dive (read only here)."""
    return small_dive


def _config(dive: Path, ep: Endpoints, rec: Path) -> Config:
    data = demo_config(dive, ep).model_dump()
    data["record"]["dir"] = str(rec)
    data["calibration"].update({"refine_frames": 6, "refine_every": 2})
    data["viewer"]["port"] = 0
    data["web"]["port"] = 0
    # The counters are compared with what the emulators sent: a reply timed out on a loaded
    # machine (1 s by default) would be one the head sent and nobody counted.
    data["sonar"]["timeout_s"] = 5.0
    return Config.model_validate(data)


async def test_daemon_against_emulators(dive: Path, tmp_path: Path) -> None:
    threads_before = {t.ident for t in threading.enumerate()}
    emulator = DiveEmulator(dive, sonar_port=0)
    got: asyncio.Future[Endpoints] = asyncio.get_running_loop().create_future()
    stop, start = asyncio.Event(), asyncio.Event()
    emu = asyncio.create_task(emulator.run(got.set_result, stop, start))
    ep = await asyncio.wait_for(got, 10)
    cfg = _config(dive, ep, tmp_path / "rec")
    daemon = Daemon(cfg)
    clients: list[WireClient] = []
    threshold = 75.0

    async def operator(state: RunState) -> None:
        """A viewer tab: watches, and once the map has points raises the threshold."""
        assert state.viewer_url is not None
        client = await WireClient.connect(state.viewer_url)
        clients.append(client)
        await client.wait_for(lambda ms: sum(len(p) for p in cloud_state(ms).values()) > 0,
                              timeout=30)
        uuid = gui_uuid(client.messages, "GuiNumberMessage", "Threshold")
        await client.send(vm.GuiUpdateMessage(uuid, {"value": threshold}))

    tasks: list[asyncio.Task[None]] = []

    def ready(state: RunState) -> None:
        start.set()
        tasks.append(asyncio.ensure_future(operator(state)))

    summary = await daemon.run(duration_s=6.0, ready=ready)
    stop.set()
    stats = await emu
    await asyncio.wait_for(tasks[0], 10)

    # Poses and map inputs grew; the counters agree with what the emulators sent.
    assert summary["frames"] >= 60
    assert summary["fixes"] >= 0.8 * summary["frames"] - 10
    assert summary["serial_lines_ok"] + summary["serial_lines_bad"] <= stats.serial_lines
    assert summary["serial_lines_ok"] >= 0.95 * stats.serial_lines - 5
    # One reply may be on the wire when the daemon closes its socket.
    sonar = summary["sources"]["sonar"]
    assert stats.sonar_replies - 1 <= sonar["returns"] <= stats.sonar_replies
    assert sonar["commands"] == stats.sonar_commands
    assert sonar["timeouts"] == 0 and sonar["bad_packets"] == 0
    rec = Path(summary["recording"])
    assert (rec / "summary.json").exists() and (rec / "poses.csv").exists()
    assert summary["points"] > 0

    # The viewer's websocket received the vehicle and the cloud: the map's voxels, each once.
    client = clients[0]
    assert any(m["type"] == "SetPositionMessage" and m["name"] == "/vehicle"
               for m in client.messages)
    shown = np.concatenate(list(cloud_state(client.messages).values()))
    # (the last beams, mapped while shutting down, may not have been sent before the close)
    assert 0 < len(shown) <= daemon.pipeline.mapper.voxels_seen
    b = daemon.pipeline.mapper.settings.bounds()
    half = b.radius_m + b.margin_m
    lo = np.array([b.center_xy[0] - half, b.center_xy[1] - half, -b.depth_m - b.margin_m])
    keys = {tuple(k) for k in np.floor((shown - lo) / cfg.map.voxel_m).astype(int)}
    assert len(keys) == len(shown)  # no two shown points share a voxel
    await client.close()

    # The threshold the operator set reached the mapper, and the recording says where.
    assert daemon.pipeline.mapper.settings.threshold == threshold
    controls = (rec / "controls.log").read_text().split()
    assert controls[2:] == ["threshold", repr(threshold)]

    # Clean shutdown: no thread of ours is left.
    await asyncio.sleep(0.2)
    left = [t for t in threading.enumerate() if t.ident not in threads_before and t.is_alive()]
    assert not left, left

    # The recording replays to the same poses and the same cloud, bit for bit, with the
    # settings it recorded (its config.toml, what `evls replay` of it uses by default).
    assert load_config(str(rec / "config.toml")) == cfg
    out = tmp_path / "replayed"
    replay(rec, dive / "calib", load_config(str(rec / "config.toml")), out)
    assert (out / "poses.csv").read_bytes() == (rec / "poses.csv").read_bytes()
    assert (out / "cloud.ply").read_bytes() == (rec / "cloud.ply").read_bytes()


async def test_demo_loops_its_dive(dive: Path, tmp_path: Path,
                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """Past the dive's end the demo carries on: frames keep coming with increasing stamps, fixes
    resume after the wrap, and the looped recording still replays to the same poses."""
    monkeypatch.setenv("EVLS_CACHE", str(tmp_path))
    frames_in_dive = len((dive / "camera.csv").read_text().splitlines()) - 1
    summary = await run_demo(dive, 12.0, viewer_port=0)
    rec = Path(summary["recording"])
    rows = list(csv.DictReader((rec / "poses.csv").open()))
    t = np.array([float(r["t"]) for r in rows])
    assert len(rows) > 1.2 * frames_in_dive
    assert np.all(np.diff(t) > 0)
    late_ok = [r for r, tt in zip(rows, t, strict=True) if tt > 10.0 and r["status"] == "ok"]
    assert late_ok  # fixed again on the second pass
    assert summary["sources"]["sonar"]["timeouts"] == 0  # the head answered across the wrap
    out = tmp_path / "replayed"
    replay(rec, dive / "calib", Config.model_validate(summary["settings"]), out)
    assert (out / "poses.csv").read_bytes() == (rec / "poses.csv").read_bytes()


class _Src:
    """What the reorder buffer reads of a source."""

    def __init__(self, pending: int, horizon: float) -> None:
        self.pending, self.horizon = pending, horizon


def test_watermark_follows_the_source_horizon() -> None:
    d = Daemon.__new__(Daemon)  # only the reorder buffer's state is needed
    d._t0 = 100.0
    d._last_t = [5.0, 5.0, 5.0]
    d._last_wall = [0.0, 0.0, 0.0]
    now = 106.0  # 1 s after the last delivery: under QUIET_S of silence for none
    d._last_wall = [now - 0.2 * QUIET_S] * 3
    d._streams = [_Src(0, -math.inf), _Src(0, 105.5), _Src(3, 105.9)]  # type: ignore[list-item]
    assert d._watermark(0, now) == 5.0  # no horizon: its newest stamp
    assert d._watermark(1, now) == 5.5  # quiet, but says nothing came until 105.5
    assert d._watermark(2, now) == 5.0  # samples still queued: they come first
    d._last_wall[0] = now - 2 * QUIET_S
    assert d._watermark(0, now) == round(now - QUIET_S - 100.0, 6)  # silent: skipped by time


async def test_quiet_serial_advances_its_horizon() -> None:
    """A live serial line with nothing to say still reports, so frames need not wait for it."""
    import os
    import tty

    from evls.sources.serial import LiveSerial

    master, slave = os.openpty()
    tty.setraw(slave)
    try:
        async with LiveSerial(os.ttyname(slave)) as src:
            seen: list[float] = []
            src.on_advance = lambda: seen.append(src.horizon)
            while len(seen) < 5:
                await asyncio.sleep(0.01)
            assert seen == sorted(seen) and len(set(seen)) == len(seen)
            assert src.counters["lines"] == 0
    finally:
        os.close(master)
        os.close(slave)

