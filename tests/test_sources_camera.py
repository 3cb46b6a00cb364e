"""Camera sources over real video files: the file source at recorded pace, the live source
(OpenCV opens a file path like a device) latest-wins, faults and clean shutdown."""

from __future__ import annotations

import asyncio
import itertools
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from waiting import until

from evls.divefiles import write_camera_csv
from evls.samples import Frame
from evls.sources.base import SourceError
from evls.sources.camera import FileCamera, LiveCamera

pytestmark = pytest.mark.timeout(30)

W, H = 64, 48
SPACING_S = 0.04


def _level(k: int) -> int:
    return (k * 12) % 240 + 8


def _write_video(path: Path, n: int) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 25.0, (W, H))
    assert writer.isOpened()
    for k in range(n):
        writer.write(np.full((H, W, 3), _level(k), np.uint8))
    writer.release()


def _make_dive(tmp: Path, n: int = 12) -> tuple[Path, list[float]]:
    video = tmp / "camera.avi"
    _write_video(video, n)
    times = [2.0 + SPACING_S * k for k in range(n)]  # a dive clock that does not start at 0
    write_camera_csv(tmp / "camera.csv", times)
    return video, times


async def test_file_camera_yields_every_frame_in_order_at_recorded_pace(tmp_path: Path) -> None:
    video, times = _make_dive(tmp_path)
    threads = set(threading.enumerate())
    frames: list[Frame] = []
    arrived: list[float] = []
    async with FileCamera(video) as cam:
        async for frame in cam:
            frames.append(frame)
            arrived.append(time.monotonic())
        assert cam.status == "end of file"
        assert cam.counters == {"frames": len(times), "bad": 0}
    assert [f.index for f in frames] == list(range(len(times)))
    # Stamps are the recorded times shifted onto this run's clock: the spacing is the recorded one.
    offset = frames[0].t - times[0]
    assert [f.t - offset for f in frames] == pytest.approx(times, abs=1e-9)
    assert all(b > a for a, b in itertools.pairwise(arrived))
    assert arrived[-1] - arrived[0] >= 0.8 * (times[-1] - times[0])
    for k, f in enumerate(frames):
        assert f.image.shape == (H, W, 3) and f.image.dtype == np.uint8
        assert abs(float(f.image.mean()) - _level(k)) < 6  # MJPG is lossy, but not that lossy
    assert set(threading.enumerate()) == threads


async def test_file_camera_is_lossless_with_a_slow_consumer(tmp_path: Path) -> None:
    video, times = _make_dive(tmp_path, n=8)
    async with FileCamera(video, maxsize=2) as cam:
        got = []
        async for frame in cam:
            got.append(frame.index)
            await asyncio.sleep(0.1)  # much slower than the 25 Hz recording
        assert cam.pending == 0
    assert got == list(range(len(times)))


async def test_file_camera_reads_a_png_folder(tmp_path: Path) -> None:
    folder = tmp_path / "camera"
    folder.mkdir()
    for k in range(3):
        cv2.imwrite(str(folder / f"{k:06d}.png"), np.full((H, W, 3), _level(k), np.uint8))
    write_camera_csv(tmp_path / "camera.csv", [0.0, 0.01, 0.02])
    async with FileCamera(folder) as cam:
        frames = [f async for f in cam]
    assert [int(f.image.mean()) for f in frames] == [_level(k) for k in range(3)]  # PNG: exact


async def test_file_camera_counts_frames_the_video_lacks(tmp_path: Path) -> None:
    video = tmp_path / "camera.avi"
    _write_video(video, 3)
    write_camera_csv(tmp_path / "camera.csv", [0.0, 0.01, 0.02, 0.03, 0.04])
    async with FileCamera(video) as cam:
        frames = [f async for f in cam]
        assert cam.counters == {"frames": 3, "bad": 2}
        assert cam.status == "end of file"
    assert [f.index for f in frames] == [0, 1, 2]


def test_file_camera_missing_files_fail_at_once(tmp_path: Path) -> None:
    with pytest.raises(SourceError, match="not found"):
        FileCamera(tmp_path / "camera.avi")
    _write_video(tmp_path / "camera.avi", 1)
    with pytest.raises(SourceError, match=r"camera\.csv"):
        FileCamera(tmp_path / "camera.avi")


async def test_live_camera_drops_old_frames_for_a_slow_consumer(tmp_path: Path) -> None:
    video = tmp_path / "device.avi"
    _write_video(video, 200)
    threads = set(threading.enumerate())
    got: list[Frame] = []
    async with LiveCamera(str(video)) as cam:
        await until(lambda: cam.status == "connected")
        async for frame in cam:
            got.append(frame)
            if len(got) == 5:
                break
            await asyncio.sleep(0.05)  # OpenCV decodes this file far faster than that
        counters = dict(cam.counters)
    assert cam.status == "closed"
    assert cam.pending == 0
    assert set(threading.enumerate()) == threads
    indices = [f.index for f in got]
    assert indices == sorted(indices) and len(set(indices)) == 5
    assert all(b.t > a.t for a, b in itertools.pairwise(got))
    assert counters["dropped"] > 0
    # Every frame read was either seen, dropped, or still waiting when the source closed.
    assert counters["frames"] - 1 <= len(got) + counters["dropped"] <= counters["frames"]
    # Frames the consumer skipped are exactly the gaps in its indices (the file may have looped).
    assert indices[-1] - indices[0] + 1 - len(got) <= counters["dropped"]


async def test_live_camera_reopens_at_end_of_stream(tmp_path: Path) -> None:
    video = tmp_path / "device.avi"
    _write_video(video, 3)
    async with LiveCamera(str(video), reconnect_max_s=0.2) as cam:
        got = []
        async for frame in cam:
            got.append(frame.index)
            if len(got) == 5:
                break
        # The stream "failed" after frame 3 (end of the file), and the capture was reopened.
        assert cam.counters["read_failures"] >= 1
        assert cam.counters["reconnects"] >= 1
    assert got == sorted(got)


async def test_live_camera_without_a_device_reports_and_retries(tmp_path: Path) -> None:
    threads = set(threading.enumerate())
    cam = LiveCamera(str(tmp_path / "no-such-camera.avi"), reconnect_max_s=0.2)
    async with cam:
        await until(lambda: cam.counters["open_failures"] >= 2)
        assert cam.status.startswith("reconnecting in ")
        assert "cannot open" in cam.status
        assert cam.counters["frames"] == 0
    assert cam.status == "closed"
    assert [f async for f in cam] == []  # a closed source ends at once
    assert set(threading.enumerate()) == threads


async def test_closing_mid_stream_leaves_no_thread_and_an_empty_queue(tmp_path: Path) -> None:
    video, _ = _make_dive(tmp_path, n=12)
    threads = set(threading.enumerate())
    cam = FileCamera(video, maxsize=4)
    async with cam:
        first = await anext(cam)
        await asyncio.sleep(0.3)  # let the reader fill the queue and block on it
        assert cam.pending > 0
    assert first.index == 0
    assert cam.pending == 0
    assert set(threading.enumerate()) == threads
    with pytest.raises(StopAsyncIteration):
        await anext(cam)
