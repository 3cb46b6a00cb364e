"""A network camera stand-in: a dive's video served as an HTTP MJPEG stream, with faults.

Cheap IP cameras and ``mjpg-streamer`` serve ``multipart/x-mixed-replace`` over HTTP; OpenCV (and
so :class:`~evls.sources.camera.LiveCamera`) opens ``http://host:port/…`` like a device. This
server plays a dive's ``camera.avi`` JPEG packets (unchanged) at their recorded pace on one clock,
as a live camera does: a client that connects late gets the current frame, not the first. For
fault tests and soak runs it can

* **stall** (:attr:`MjpegCamera.paused`): send nothing; the frames due meanwhile are skipped, as
  a frozen camera's world moves on;
* send **black frames** (:attr:`MjpegCamera.black`): a lens cap, the hall lights off;
* **disappear** (:meth:`MjpegCamera.unplug`): every connection cut and the port closed, until
  :meth:`MjpegCamera.replug` listens again on the same port;
* **end** (no ``loop``): after the last frame the connections close and nothing more is served.

Bound to 127.0.0.1 by default, port 0 = any free port (:attr:`MjpegCamera.url`).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from evls.divefiles import find_video, read_camera_csv
from evls.video import VideoReader, decode_jpeg, encode_jpeg

__all__ = ["CameraStats", "MjpegCamera"]

logger = logging.getLogger(__name__)

_BOUNDARY = b"evlsframe"


@dataclass
class CameraStats:
    """What the server did (checked by tests, printed by benchmarks)."""

    connections: int = 0
    frames_sent: int = 0
    black_sent: int = 0
    frames_skipped: int = 0  # due while paused or while no client was connected


class MjpegCamera:
    """JPEG frames served as ``multipart/x-mixed-replace`` at their recorded times."""

    def __init__(self, frames: list[bytes], times: list[float], *, host: str = "127.0.0.1",
                 port: int = 0, loop: bool = False) -> None:
        """Describe the stream; nothing listens until :meth:`start`.

        Args:
            frames: JPEG bytes of each frame, in order.
            times: Each frame's recorded time, s (increasing).
            host: Listen address.
            port: TCP port (0: any free one).
            loop: Start again after the last frame (the period is the dive's length plus one
                frame interval), instead of ending.

        Raises:
            ValueError: No frames, or ``times`` of another length.
        """
        if not frames or len(frames) != len(times):
            raise ValueError(f"need frames and their times, got {len(frames)} and {len(times)}")
        self.frames = frames
        self.times = [t - times[0] for t in times]
        gap = self.times[-1] / max(1, len(times) - 1) if len(times) > 1 else 1 / 15
        self.period_s = self.times[-1] + gap
        self.host = host
        self.port = port
        self.loop = loop
        self.paused = False
        self.black = False
        self.stats = CameraStats()
        first = decode_jpeg(frames[0])
        shape = first.shape if first is not None else (480, 640, 3)
        self._black = encode_jpeg(np.zeros(shape, np.uint8))
        self._server: asyncio.Server | None = None
        self._writers: set[asyncio.StreamWriter] = set()
        self._start = 0.0
        self._running = asyncio.Event()  # the stream's clock has started

    @classmethod
    def from_dive(cls, dive: Path, *, host: str = "127.0.0.1", port: int = 0,
                  loop: bool = False) -> MjpegCamera:
        """The camera of a dive folder (an MJPEG ``camera.avi`` and its ``camera.csv``).

        Raises:
            ValueError: The dive has no MJPEG video or no frame times.
        """
        video = find_video(dive)
        if video is None or video.is_dir():
            raise ValueError(f"{dive}: no MJPEG camera video")
        times = [t for _, t in read_camera_csv(dive / "camera.csv").rows]
        cap = VideoReader(str(video))
        frames: list[bytes] = []
        try:
            while len(frames) < len(times):
                _, jpeg = cap.read()
                if jpeg is None:
                    break
                frames.append(jpeg)
        finally:
            cap.release()
        if not frames:
            raise ValueError(f"{video}: no JPEG frames (not an MJPEG video?)")
        return cls(frames, times[: len(frames)], host=host, port=port, loop=loop)

    @property
    def url(self) -> str:
        """Where LiveCamera opens the stream."""
        return f"http://{self.host}:{self.port}/stream.mjpg"

    # ---------------------------------------------------------------- life cycle
    async def start(self) -> None:
        """Listen (if not yet), and start the stream's clock: frame 0 is due now."""
        await self.replug()
        self._start = time.monotonic()
        self._running.set()

    async def listen(self) -> None:
        """Open the port (so :attr:`url` is known) without starting the stream: a client that
        connects meanwhile gets its first frame once :meth:`start` is called."""
        await self.replug()

    async def replug(self) -> None:
        """Listen (again, on the same port after an :meth:`unplug`)."""
        if self._server is not None:
            return
        self._server = await asyncio.start_server(self._client, self.host, self.port,
                                                  reuse_address=True)
        self.port = self._server.sockets[0].getsockname()[1]

    async def unplug(self) -> None:
        """The camera disappears: every connection cut, the port closed."""
        server, self._server = self._server, None
        for w in list(self._writers):
            w.close()
        if server is not None:
            server.close()
            with contextlib.suppress(Exception):
                await server.wait_closed()

    async def stop(self) -> None:
        """Stop serving (idempotent)."""
        await self.unplug()

    # ---------------------------------------------------------------- serving
    def _due(self, k: int) -> float:
        """Monotonic time frame number ``k`` (counting across loops) is due, s."""
        lap, i = divmod(k, len(self.frames))
        return self._start + lap * self.period_s + self.times[i]

    def _current(self) -> int:
        """The frame number due most recently (across loops)."""
        now = time.monotonic() - self._start
        lap = int(now // self.period_s) if self.loop else 0
        into = now - lap * self.period_s
        i = max(0, int(np.searchsorted(self.times, into, side="right")) - 1)
        return lap * len(self.frames) + i

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.stats.connections += 1
        self._writers.add(writer)
        try:
            await reader.readuntil(b"\r\n\r\n")  # the request; any path is the stream
            writer.write(b"HTTP/1.0 200 OK\r\nCache-Control: no-cache\r\nConnection: close\r\n"
                         b"Content-Type: multipart/x-mixed-replace; boundary=" + _BOUNDARY
                         + b"\r\n\r\n")
            await self._running.wait()
            k = self._current()
            while self.loop or k < len(self.frames):
                wait = self._due(k) - time.monotonic()
                if wait > 0:
                    await asyncio.sleep(wait)
                if self.paused:
                    self.stats.frames_skipped += 1
                else:
                    jpeg = self._black if self.black else self.frames[k % len(self.frames)]
                    writer.write(b"--" + _BOUNDARY + b"\r\nContent-Type: image/jpeg\r\n"
                                 b"Content-Length: %d\r\n\r\n" % len(jpeg) + jpeg + b"\r\n")
                    await writer.drain()
                    self.stats.frames_sent += 1
                    self.stats.black_sent += self.black
                # A slow client skips to the frame due now rather than falling behind.
                k = max(k + 1, self._current())
        except (ConnectionError, asyncio.IncompleteReadError, asyncio.LimitOverrunError):
            pass
        finally:
            self._writers.discard(writer)
            writer.close()
            with contextlib.suppress(Exception):
                await writer.wait_closed()
