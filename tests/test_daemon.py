"""`evls run` over the real emulators (pty, TCP head, video file): poses grow, counters match
what the emulators sent, shutdown is clean, and the recording replays to the same poses."""

from __future__ import annotations

import subprocess
import sys
import threading
from pathlib import Path

import pytest

from evls.app import Daemon
from evls.config import Config
from evls.demo import demo_config
from evls.replay import replay
from evls.sim.emulate import DiveEmulator, Endpoints

pytestmark = pytest.mark.timeout(180)


@pytest.fixture(scope="module")
def dive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("dive") / "d"
    r = subprocess.run([sys.executable, "-m", "evls", "simulate", "--out", str(out),
                        "--scenario", "clean", "--seed", "8", "--duration", "8", "--size",
                        "960x540"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return out


def _config(dive: Path, ep: Endpoints, rec: Path) -> Config:
    data = demo_config(dive, ep).model_dump()
    data["record"]["dir"] = str(rec)
    data["calibration"].update({"refine_frames": 6, "refine_every": 2})
    data["viewer"]["port"] = 0
    data["web"]["port"] = 0
    return Config.model_validate(data)


async def test_daemon_against_emulators(dive: Path, tmp_path: Path) -> None:
    import asyncio

    threads_before = {t.ident for t in threading.enumerate()}
    emulator = DiveEmulator(dive, sonar_port=0)
    got: asyncio.Future[Endpoints] = asyncio.get_running_loop().create_future()
    stop, start = asyncio.Event(), asyncio.Event()
    emu = asyncio.create_task(emulator.run(got.set_result, stop, start))
    ep = await asyncio.wait_for(got, 10)
    cfg = _config(dive, ep, tmp_path / "rec")
    daemon = Daemon(cfg)
    poses_seen: list[int] = []
    summary = await daemon.run(duration_s=6.0, ready=lambda st: start.set())
    poses_seen.append(daemon.state.poses)
    stop.set()
    stats = await emu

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

    # Clean shutdown: no thread of ours is left.
    await asyncio.sleep(0.2)
    left = [t for t in threading.enumerate() if t.ident not in threads_before and t.is_alive()]
    assert not left, left

    # The recording replays to the same poses, bit for bit.
    out = tmp_path / "replayed"
    replay(rec, dive / "calib", cfg, out)
    assert (out / "poses.csv").read_bytes() == (rec / "poses.csv").read_bytes()
