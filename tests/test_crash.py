"""Crash safety (issue 7, item 5): ``evls run`` against the emulators, SIGKILLed mid-run. The
recording replays with at most the last second missing, and the map checkpoint (written
atomically) reloads — and holds nothing the recording lacks."""

from __future__ import annotations

import asyncio
import signal
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from evls.config import Config, config_to_toml
from evls.demo import demo_config
from evls.divefiles import read_serial_log
from evls.mapping.voxels import VoxelMap
from evls.outputs import read_poses_csv
from evls.replay import replay
from evls.sim.emulate import DiveEmulator, Endpoints

pytestmark = pytest.mark.timeout(240)


def _config(dive: Path, ep: Endpoints, rec: Path) -> Config:
    data = demo_config(dive, ep).model_dump()
    data["record"].update({"dir": str(rec), "checkpoint_s": 1.0})
    data["calibration"].update({"refine_frames": 6, "refine_every": 2})
    data["viewer"]["enabled"] = False
    return Config.model_validate(data)


def _voxels(path: Path) -> int:
    try:
        return VoxelMap.load(path).n_voxels
    except ValueError:
        return 0


async def test_sigkill_mid_run_loses_at_most_the_last_second(small_dive: Path,
                                                            tmp_path: Path, capsys) -> None:
    emulator = DiveEmulator(small_dive, sonar_port=0)
    got: asyncio.Future[Endpoints] = asyncio.get_running_loop().create_future()
    stop, start = asyncio.Event(), asyncio.Event()
    emu = asyncio.create_task(emulator.run(got.set_result, stop, start))
    ep = await asyncio.wait_for(got, 10)
    cfg = _config(small_dive, ep, tmp_path / "rec")
    cfg_file = tmp_path / "evls.toml"
    cfg_file.write_text(config_to_toml(cfg))
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "evls", "run", "--config", str(cfg_file),
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
    try:
        assert proc.stdout is not None
        line = (await asyncio.wait_for(proc.stdout.readline(), 60)).decode()
        assert line.startswith("recording into "), line
        rec = Path(line.removeprefix("recording into ").strip())
        start.set()  # the daemon's ports are open: let the dive run
        # Run until the map has been checkpointed with something in it, and a little more.
        deadline = time.monotonic() + 60
        while _voxels(rec / "map.npz") == 0:
            assert proc.returncode is None, (await proc.stderr.read()).decode()  # type: ignore[union-attr]
            assert time.monotonic() < deadline, "no map checkpoint with voxels"
            await asyncio.sleep(0.2)
        await asyncio.sleep(1.3)
        killed_at = time.monotonic()
        proc.send_signal(signal.SIGKILL)
        assert await proc.wait() == -signal.SIGKILL
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
        stop.set()
        await emu
    assert not (rec / "summary.json").exists()  # it really died mid-run

    # Every serial line the emulator wrote more than a second before the kill is recorded
    # (when it wrote it: a busy test process writes later than the recorded pace), from the
    # first line the daemon read on (lines written before its reader opened the pty are not a
    # crash's loss).
    recorded = {raw for _, raw in read_serial_log(rec / "serial.log").rows}
    first = min(tw for tw, raw in emulator.serial_writes if raw in recorded)
    written = [(tw, raw) for tw, raw in emulator.serial_writes if first <= tw < killed_at]
    missing = [w for w, raw in written if raw not in recorded]
    assert written and len(missing) < len(written)
    newest_kept = max(w for w, raw in written if raw in recorded)
    assert all(w > killed_at - 1.0 for w in missing), (
        f"lost {sum(w <= killed_at - 1.0 for w in missing)} lines older than 1 s")

    # The recording replays.
    out = tmp_path / "replayed"
    result = replay(rec, small_dive / "calib", cfg, out)
    poses = read_poses_csv(out / "poses.csv")
    assert len(poses) == result.frames > 20
    assert sum(p.status == "ok" for p in poses) > 0.5 * len(poses)

    # The checkpoint reloads, and is a part of the replayed map: the same voxels, no more hits
    # (it was written after a recorder flush, from samples that flush had written).
    ckpt = VoxelMap.load(rec / "map.npz")
    full = VoxelMap.load(out / "map.npz")
    ck, fk = ckpt.voxel_centres(), full.voxel_centres()
    assert 0 < len(ck) <= len(fk)
    assert np.isin(ckpt._keys, full._keys).all()
    idx = np.searchsorted(full._keys, ckpt._keys)
    assert (ckpt._hits <= full._hits[idx]).all()
    with capsys.disabled():
        print(f"\ncrash: SIGKILL {killed_at - newest_kept:.2f} s after the newest serial line "
              f"kept; {len(missing)} of {len(written)} lines lost (all from the last second); "
              f"{result.frames} frames replayed; checkpoint {len(ck)} of {len(fk)} voxels")
