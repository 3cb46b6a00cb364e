"""Camera sources: a live OpenCV capture, or a recorded video played at its recorded pace.

* :class:`LiveCamera` — ``cv2.VideoCapture(index or URL)`` in its own reader thread. Live is
  **latest-frame-wins**: a consumer slower than the camera gets the newest frame, and each frame
  it never saw is counted in ``counters["dropped"]`` (a pose from an old frame is worse than no
  pose). Faults: the device cannot be opened, or a read fails (unplugged, stream cut) → status
  ``"reconnecting in … s (…)"`` and the capture is reopened with backoff, forever; no frame for
  more than ``stall_s`` while open → status ``"stalled: …"`` (computed, so it shows even while the
  thread is stuck inside ``read()``).
* :class:`FileCamera` — a dive's ``camera.avi|.mkv|.mp4`` or ``camera/`` PNG folder with the
  ``camera.csv`` beside it, **lossless** (the reader waits for the consumer), each frame handed
  over at its recorded time on a :class:`~evls.sources.base.PlaybackClock`. At the end: status
  ``"end of file"`` and the iterator ends — or, looping (``[camera] loop``, the demo), the video
  starts again one :func:`~evls.divefiles.loop_period_s` later, times and numbers running on.

Frame ``t`` is ``time.monotonic()`` right after ``read()`` returns (live), or the recorded time
shifted onto this run's clock (file). ``index`` counts frames read from the stream (live: across
reopens, so gaps in a consumer's indices are exactly its dropped frames) or is the frame number
of ``camera.csv`` (file).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Generator
from pathlib import Path
from typing import cast

import cv2
import numpy as np
import numpy.typing as npt

from evls.divefiles import read_camera_csv
from evls.samples import Frame
from evls.sources.base import Backoff, Overflow, PlaybackClock, SourceError, ThreadedSource
from evls.video import VideoReader

__all__ = ["FileCamera", "LiveCamera"]

logger = logging.getLogger(__name__)

# OpenCV's FFmpeg backend otherwise waits ~30 s on a network stream that does not answer, and a
# reader thread stuck that long would outlive the source's stop deadline.
_OPEN_TIMEOUT_MS = 5000
_READ_TIMEOUT_MS = 5000

Image = npt.NDArray[np.uint8]


class LiveCamera(ThreadedSource[Frame]):
    """A camera (index) or video URL read by OpenCV, latest frame wins.

    Counters: ``frames`` (read from the device), ``dropped`` (read but replaced by a newer one
    before the consumer took it), ``read_failures``, ``open_failures``, ``reconnects``
    (successful reopens after the first open), ``stalls`` (gaps longer than ``stall_s`` that
    ended).
    """

    COUNTERS = ("frames", "read_failures", "open_failures", "reconnects")

    def __init__(
        self,
        device: str,
        *,
        fps: float = 0.0,
        width: int = 0,
        height: int = 0,
        stall_s: float = 2.0,
        reconnect_max_s: float = 2.0,
        name: str = "camera",
    ) -> None:
        """Describe the camera; nothing is opened until ``async with``.

        Args:
            device: A camera index (``"0"``), a URL OpenCV opens (``rtsp://…``, ``http://…``) or
                a video file path (read as fast as it decodes, handy for tests).
            fps: Frame rate to ask for, Hz (0 = the device's default).
            width: Image width to ask for, px (0 = default).
            height: Image height to ask for, px (0 = default).
            stall_s: No frame for this long while open shows as ``"stalled"``, s.
            reconnect_max_s: Longest wait between reopen attempts, s (from 0.1 s, doubling).
            name: Name for logs and the panel.
        """
        super().__init__(name, overflow=Overflow.LATEST, stall_s=stall_s)
        self.device = device
        self.fps = fps
        self.width = width
        self.height = height
        self.reconnect_max_s = reconnect_max_s

    def _open(self) -> VideoReader:
        params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, _OPEN_TIMEOUT_MS,
                  cv2.CAP_PROP_READ_TIMEOUT_MSEC, _READ_TIMEOUT_MS]
        cap = VideoReader(int(self.device) if self.device.isdigit() else self.device, params)
        if cap.isOpened():
            # Requests, not guarantees: a device (or a file) may ignore them.
            if self.width > 0:
                cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
            if self.height > 0:
                cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
            if self.fps > 0:
                cap.set(cv2.CAP_PROP_FPS, self.fps)
        return cap

    def _run(self) -> None:
        backoff = Backoff(0.1, self.reconnect_max_s)
        index = 0
        opened_before = False
        self._set_status(f"opening {self.device}")
        while not self._stopping():
            cap = self._open()
            if not cap.isOpened():
                cap.release()
                delay = backoff.next()
                # Status before counter, so whoever sees the count also sees why.
                self._set_status(f"reconnecting in {delay:.1f} s (cannot open {self.device})")
                self.counters["open_failures"] += 1
                if self._sleep(delay):
                    return
                continue
            if opened_before:
                self.counters["reconnects"] += 1
            opened_before = True
            self._mark_connected()
            failed = False
            try:
                while not self._stopping():
                    image, jpeg = cap.read()
                    t = time.monotonic()  # the stamp: as close to the read as we can get
                    if image is None:
                        failed = True
                        break
                    backoff.reset()
                    self._mark_data(t)
                    self.counters["frames"] += 1
                    if not self._emit(Frame(t, index, image, jpeg)):
                        return
                    index += 1
            finally:
                cap.release()
            if self._stopping():
                return
            delay = backoff.next()
            self._set_status(f"reconnecting in {delay:.1f} s (read from {self.device} failed)")
            if failed:
                self.counters["read_failures"] += 1
            if self._sleep(delay):
                return


def _csv_for(video: Path) -> Path:
    # dive/camera.avi → dive/camera.csv, and dive/camera/ (PNG folder) → dive/camera.csv
    return video.with_name("camera.csv")


class FileCamera(ThreadedSource[Frame]):
    """A recorded video and its ``camera.csv``, at the recorded pace, every frame.

    The next frame is decoded ahead, then handed over when its time comes, so decoding does not
    delay delivery. The stream ends at whichever of the video and ``camera.csv`` ends first.

    Counters: ``frames`` (handed over), ``bad`` (unreadable ``camera.csv`` rows, plus frames
    the csv lists but the video does not have or cannot decode).
    """

    COUNTERS = ("frames", "bad")

    def __init__(
        self,
        video: Path | str,
        csv: Path | str | None = None,
        *,
        clock: PlaybackClock | None = None,
        maxsize: int = 8,
        loop_period_s: float | None = None,
        name: str = "camera",
    ) -> None:
        """Check that the files exist; nothing is read until ``async with``.

        Args:
            video: The video file, or a folder of PNGs (read in name order).
            csv: The ``camera.csv`` (``frame,t``); default: ``camera.csv`` beside ``video``.
            clock: Maps recorded times onto this run's clock; share one between the file
                sources of a dive. Default: a clock of its own.
            maxsize: Frames decoded ahead of the consumer at most.
            loop_period_s: Play the video again and again, pass k at its recorded times plus
                k times this (s; :func:`evls.divefiles.loop_period_s`, which the emulator's
                passes keep to as well), frame numbers running on; None plays it once.
            name: Name for logs and the panel.

        Raises:
            SourceError: If the video or the csv does not exist.
        """
        super().__init__(name, overflow=Overflow.WAIT, maxsize=maxsize)
        self.loop_period_s = loop_period_s
        self.video = Path(video)
        self.csv = Path(csv) if csv is not None else _csv_for(self.video)
        self.clock = clock if clock is not None else PlaybackClock()
        if not self.video.exists():
            raise SourceError(f"{self.video}: camera video not found")
        if not self.csv.is_file():
            raise SourceError(f"{self.csv}: camera.csv not found (frames cannot be timed)")

    def _images(self) -> Generator[tuple[Image | None, bytes | None], None, None]:
        """Decoded frames in order as ``(image, jpeg)``; image None for one that will not
        decode."""
        if self.video.is_dir():
            for path in sorted(self.video.glob("*.png")):
                yield cast(Image | None, cv2.imread(str(path), cv2.IMREAD_COLOR)), None
            return
        cap = VideoReader(str(self.video))
        if not cap.isOpened():
            cap.release()
            raise SourceError(f"{self.video}: OpenCV cannot open the video")
        try:
            yield from cap.frames()
        finally:
            cap.release()

    def _run(self) -> None:
        loaded = read_camera_csv(self.csv)
        self.counters["bad"] += loaded.bad
        if loaded.problem:
            logger.warning("%s: %s: %d unreadable rows (%s)", self.name, self.csv, loaded.bad,
                           loaded.problem)
        self._set_status("playing")
        n_numbers = max((number for number, _ in loaded.rows), default=-1) + 1
        rounds = 0
        while True:
            if not self._play(loaded.rows, rounds, n_numbers):
                return
            if self.loop_period_s is None or not loaded.rows:
                break
            rounds += 1
        self._set_status("end of file")

    def _play(self, rows: list[tuple[int, float]], k: int, n_numbers: int) -> bool:
        """Pass ``k`` over the video; False if the source is closing."""
        shift = k * (self.loop_period_s or 0.0)
        # Each frame is timed by its own row: an unreadable row loses that frame only.
        times = dict(rows)
        last = max(times, default=-1)
        images = self._images()
        try:
            for number in range(last + 1):
                image, jpeg = next(images, (None, None))
                t_rec = times.get(number)
                if t_rec is None:
                    continue  # no readable camera.csv row (counted above)
                if image is None:
                    # The video is shorter than the csv (or this frame will not decode).
                    self.counters["bad"] += 1
                    continue
                t = self.clock.to_run(t_rec + shift)
                self._advance(t)  # the next frame is stamped t: nothing earlier is coming
                if self._sleep_until(t):
                    return False
                self.counters["frames"] += 1
                if not self._emit(Frame(t, number + k * n_numbers, image, jpeg)):
                    return False
        except SourceError as exc:
            self._set_status(str(exc))
            return False
        finally:
            images.close()
        return True
