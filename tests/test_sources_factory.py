"""``open_sources``: live or file per config, a dive's file sources aligned on one clock, and the
shared source machinery (hand-over policies, errors, clean shutdown)."""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from evls.config import parse_config
from evls.divefiles import write_camera_csv, write_serial_log, write_sonar_bin
from evls.samples import Line
from evls.sources.base import Overflow, PlaybackClock, Source, SourceError, ThreadedSource
from evls.sources.camera import FileCamera, LiveCamera
from evls.sources.factory import open_sources
from evls.sources.serial import FileSerial, LiveSerial
from evls.sources.sonar import FileSonar, LiveSonar, switch_command

pytestmark = pytest.mark.timeout(30)


def _make_dive(dive: Path) -> dict[str, list[float]]:
    dive.mkdir()
    writer = cv2.VideoWriter(str(dive / "camera.avi"), cv2.VideoWriter.fourcc(*"MJPG"), 25.0,
                             (32, 24))
    for k in range(5):
        writer.write(np.full((24, 32, 3), 40 * k, np.uint8))
    writer.release()
    times = {
        "camera": [10.00 + 0.05 * k for k in range(5)],
        "serial": [10.02 + 0.03 * k for k in range(8)],
        "sonar": [10.01 + 0.04 * k for k in range(6)],
    }
    write_camera_csv(dive / "camera.csv", times["camera"])
    write_serial_log(dive / "serial.log", [(t, b"$LINE%d" % k)
                                           for k, t in enumerate(times["serial"])])
    write_sonar_bin(dive / "sonar.bin", [(t, b"IMX%d" % k) for k, t in enumerate(times["sonar"])])
    return times


async def test_file_sources_of_a_dive_stay_aligned(tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    times = _make_dive(tmp_path / "dive")
    monkeypatch.chdir(tmp_path)  # relative paths are used as given
    cfg = parse_config({
        "camera": {"source": "file", "file": "dive/camera.avi"},
        "serial": {"source": "file", "file": "dive/serial.log"},
        "sonar": {"source": "file", "file": "dive/sonar.bin"},
    })
    camera, serial, sonar = open_sources(cfg)
    assert isinstance(camera, FileCamera)
    assert isinstance(serial, FileSerial)
    assert isinstance(sonar, FileSonar)
    threads = set(threading.enumerate())
    async with camera, serial, sonar:

        async def drain(src: Source[Any]) -> list[float]:
            return [s.t async for s in src]

        got = await asyncio.gather(drain(camera), drain(serial), drain(sonar))
    assert set(threading.enumerate()) == threads
    # One shared clock: every stream is shifted by the same offset, so the dive's alignment holds.
    offsets = [t - rec for name, ts in zip(("camera", "serial", "sonar"), got, strict=True)
               for t, rec in zip(ts, times[name], strict=True)]
    assert [len(g) for g in got] == [5, 8, 6]
    assert max(offsets) - min(offsets) < 1e-9


def test_live_sources_from_config() -> None:
    cfg = parse_config({
        "camera": {"device": "rtsp://cam.local/stream", "fps": 30, "width": 1280},
        "serial": {"device": "socket://127.0.0.1:7000", "baudrate": 57600},
        "sonar": {"device": "10.0.0.5:4040", "timeout_s": 0.5, "reconnect_max_s": 3,
                  "train_angle_offset_deg": 90, "status_layout": "j"},
    })
    camera, serial, sonar = open_sources(cfg)
    assert isinstance(camera, LiveCamera) and camera.device == "rtsp://cam.local/stream"
    assert (camera.fps, camera.width, camera.height) == (30, 1280, 0)
    assert isinstance(serial, LiveSerial)
    assert (serial.device, serial.baudrate) == ("socket://127.0.0.1:7000", 57600)
    assert isinstance(sonar, LiveSonar)
    assert (sonar.host, sonar.port, sonar.timeout_s, sonar.reconnect_max_s) == (
        "10.0.0.5", 4040, 0.5, 3)
    assert sonar.command_bytes == switch_command(cfg.sonar).to_bytes()
    assert sonar.command_bytes[11] == 30  # (0 + 90) / 3
    assert sonar.options.status_layout == "j"


@pytest.mark.parametrize("section", ["camera", "serial", "sonar"])
def test_file_source_problems_name_the_section_or_file(tmp_path: Path, section: str) -> None:
    with pytest.raises(SourceError, match=rf"\[{section}\] source = \"file\" needs file"):
        open_sources(parse_config({section: {"source": "file"}}))
    with pytest.raises(SourceError, match="not found"):
        open_sources(parse_config({section: {"source": "file", "file": str(tmp_path / "x")}}))


def test_bad_sonar_device_is_a_source_error() -> None:
    with pytest.raises(SourceError, match="host:port"):
        open_sources(parse_config({"sonar": {"device": "sonar:port"}}))


async def test_live_sources_with_nothing_attached_shut_down_cleanly(tmp_path: Path) -> None:
    probe = await asyncio.start_server(lambda r, w: None, "127.0.0.1", 0)
    port = probe.sockets[0].getsockname()[1]
    probe.close()
    await probe.wait_closed()
    cfg = parse_config({
        "camera": {"device": str(tmp_path / "nocam.avi")},
        "serial": {"device": str(tmp_path / "ttyUSB0")},
        "sonar": {"device": f"127.0.0.1:{port}"},
    })
    threads = set(threading.enumerate())
    tasks = asyncio.all_tasks()
    sources = open_sources(cfg)
    async with contextlib.AsyncExitStack() as stack:
        for src in sources:
            await stack.enter_async_context(src)
        deadline = time.monotonic() + 5
        while not all(s.status.startswith("reconnecting") for s in sources):
            assert time.monotonic() < deadline, [s.status for s in sources]
            await asyncio.sleep(0.01)
        assert len(threading.enumerate()) == len(threads) + 2  # camera and serial readers
    assert set(threading.enumerate()) == threads
    assert asyncio.all_tasks() == tasks
    assert all(s.status == "closed" and s.pending == 0 for s in sources)


# ---------------------------------------------------------------- the shared machinery


class _Burst(ThreadedSource[Line]):
    """A reader thread that emits ``n`` lines as fast as it can, then ends (or fails)."""

    def __init__(self, n: int, overflow: Overflow, maxsize: int, fail: bool = False) -> None:
        super().__init__("burst", overflow=overflow, maxsize=maxsize)
        self.n = n
        self.fail = fail
        self.emitted = threading.Event()

    def _run(self) -> None:
        for k in range(self.n):
            if not self._emit(Line(time.monotonic(), b"%d" % k)):
                return
        self.emitted.set()
        if self.fail:
            raise OSError("reader blew up")


async def _wait_thread_done(src: _Burst) -> None:
    deadline = time.monotonic() + 5
    while not src.emitted.is_set():
        assert time.monotonic() < deadline
        await asyncio.sleep(0.01)
    await asyncio.sleep(0.05)  # let the loop run the hand-over callbacks


@pytest.mark.parametrize(("overflow", "expect"), [
    (Overflow.WAIT, list(range(100))),
    (Overflow.DROP_NEW, list(range(10))),
    (Overflow.LATEST, [99]),
])
async def test_overflow_policies(overflow: Overflow, expect: list[int]) -> None:
    src = _Burst(100, overflow, maxsize=10)
    async with src:
        if overflow is not Overflow.WAIT:  # WAIT would block the reader until we consume
            await _wait_thread_done(src)
        got = [int(line.raw) async for line in src]
    assert got == expect
    assert src.counters.get("dropped", 0) == 100 - len(expect)


async def test_a_reader_thread_bug_reaches_the_consumer() -> None:
    async with _Burst(3, Overflow.WAIT, maxsize=10, fail=True) as src:
        got = []
        with pytest.raises(OSError, match="reader blew up"):
            async for line in src:
                got.append(line.raw)
        assert got == [b"0", b"1", b"2"]  # the samples before the failure are delivered first
        assert [x async for x in src] == []


async def test_a_source_is_entered_once_and_iterated_only_inside() -> None:
    src = _Burst(1, Overflow.WAIT, maxsize=1)
    with pytest.raises(RuntimeError, match="async with"):
        await anext(src)
    async with src:
        with pytest.raises(RuntimeError, match="only once"):
            await src.__aenter__()
    await src.aclose()  # idempotent


def test_playback_clock_shifts_every_stream_by_the_same_offset() -> None:
    clock = PlaybackClock()
    before = time.monotonic()
    first = clock.to_run(100.0)
    assert before <= first <= time.monotonic()
    assert clock.to_run(100.5) - first == pytest.approx(0.5)
    assert clock.to_run(99.0) - first == pytest.approx(-1.0)  # an earlier stream starts in the past
