"""Serial sources: the vehicle's depth + IMU line, live through pyserial or from a ``serial.log``.

* :class:`LiveSerial` — a reader thread over ``serial.serial_for_url(device, baudrate,
  timeout=0.005)``, so ``/dev/ttyUSB0``, a pty path, ``socket://host:port``, ``loop://`` and
  ``spy://…`` all work (the short timeout lets a quiet line advance the source's ``horizon``).
  Bytes → :class:`~evls.wire.nmea.LineSplitter` → ``Line(t, raw)``: whole
  lines, CR/LF stripped, anything else exactly as received (garbage and over-long lines included:
  judging them is the NMEA parser's job, and it counts them). Faults: the device cannot be
  opened, or vanishes mid-stream (pyserial raises ``SerialException``/``OSError``: USB adapter
  unplugged, pty closed, TCP peer gone) → status ``"reconnecting in … s (…)"``, the partial line
  is discarded and the port is reopened with backoff from 0.1 s doubling to ``reconnect_max_s``
  (1 s by default, so the source is reading again within about a second of the device coming
  back, well inside 2 s); no bytes for ``stall_s`` while open → status ``"stalled: …"``.
  **A lost pty is never reopened under the same name**: the kernel gives a closed pty's number
  (``/dev/pts/N``) to the next program that asks, so reopening it would read another program's
  terminal and steal its bytes. After a pty is lost, the source reopens the path only once it
  names something new — a symlink that was re-pointed (like udev's ``/dev/serial/by-id/…`` or
  ``evls emulate``'s stable link) or that resolves to another device; a raw ``/dev/pts/N`` path
  stays refused (status says why, counted as an open failure). A
  consumer that falls more than ``maxsize`` lines behind loses the newest lines, counted in
  ``dropped`` (a UART cannot be paused: blocking would only move the loss into the kernel).
* :class:`FileSerial` — a dive's ``serial.log``, every line at its recorded time on a
  :class:`~evls.sources.base.PlaybackClock`, lossless; then status ``"end of file"``.

``Line.t`` is ``time.monotonic()`` right after the read that delivered the line's LF returned
(live), or the recorded time shifted onto this run's clock (file).
"""

from __future__ import annotations

import contextlib
import logging
import os
import stat
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import serial

from evls.divefiles import read_serial_log
from evls.samples import Line
from evls.sources.base import (
    HEARTBEAT_S,
    Backoff,
    Overflow,
    PlaybackClock,
    SourceError,
    ThreadedSource,
)
from evls.wire.nmea import LineSplitter

__all__ = ["FileSerial", "LiveSerial"]

logger = logging.getLogger(__name__)

_WRITE_TIMEOUT_S = 1.0
_NO_DATA = "device reports readiness to read but returned no data"
_SPURIOUS_MAX = 20  # in a row, without data: then the device is taken for lost
_PTY_DIR = "/dev/pts/"


@dataclass(frozen=True)
class _DeviceName:
    """What a device path names at one moment: where it resolves, the link, and the node."""

    real: str  # the path with every symlink resolved
    link_id: tuple[int, int] | None  # (st_dev, st_ino) of the symlink, None if not a symlink
    # (st_rdev, st_ctime_ns) of the device node, None if absent. A pty keeps its ctime while
    # it lives (I/O moves only mtime/atime); a recycled number is a new node with a new ctime.
    node: tuple[int, int] | None

    @classmethod
    def of(cls, device: str) -> _DeviceName | None:
        """The name as it is now, or None if ``device`` is not a filesystem path (a URL)."""
        if "://" in device:
            return None
        link_id = node = None
        with contextlib.suppress(OSError):
            st = os.lstat(device)
            if stat.S_ISLNK(st.st_mode):
                link_id = (st.st_dev, st.st_ino)
        with contextlib.suppress(OSError):
            st = os.stat(device)
            node = (st.st_rdev, st.st_ctime_ns)
        return cls(os.path.realpath(device), link_id, node)

    @property
    def is_pty(self) -> bool:
        """A pseudo-terminal slave, whose number the kernel recycles once it closes."""
        return self.real.startswith(_PTY_DIR)


class LiveSerial(ThreadedSource[Line]):
    """A serial device or pyserial URL, read line by line in one thread.

    Counters: ``lines`` (complete lines read), ``bytes``, ``dropped`` (lines that found the
    queue full), ``open_failures``, ``disconnects`` (the device vanished while open),
    ``spurious_wakeups`` (readable, then nothing: a pty quirk, not a disconnect),
    ``reconnects`` (successful opens after the first), ``stalls`` (quiet gaps longer than
    ``stall_s`` that ended).
    """

    COUNTERS = ("lines", "bytes", "open_failures", "disconnects", "reconnects",
                "spurious_wakeups")

    def __init__(
        self,
        device: str,
        baudrate: int = 115200,
        *,
        stall_s: float = 2.0,
        reconnect_max_s: float = 1.0,
        maxsize: int = 4096,
        max_line: int = 256,
        name: str = "serial",
    ) -> None:
        """Describe the port; nothing is opened until ``async with``.

        Args:
            device: A device path or pyserial URL.
            baudrate: Line speed, baud (8N1).
            stall_s: No bytes for this long while open shows as ``"stalled"``, s.
            reconnect_max_s: Longest wait between open attempts, s (from 0.1 s, doubling).
            maxsize: Lines queued for a slow consumer before new ones are dropped.
            max_line: Longest line kept whole, bytes (see :class:`LineSplitter`).
            name: Name for logs and the panel.
        """
        super().__init__(name, overflow=Overflow.DROP_NEW, maxsize=maxsize, stall_s=stall_s)
        self.device = device
        self.baudrate = baudrate
        self.reconnect_max_s = reconnect_max_s
        self.max_line = max_line
        self._port: serial.SerialBase | None = None
        self._port_lock = threading.Lock()
        self._lost_pty: _DeviceName | None = None  # the pty that went away, never to reopen

    def _refusal(self) -> str | None:
        """Why the device must not be opened now (a lost pty's recycled name), or None."""
        lost = self._lost_pty
        if lost is None:
            return None
        now = _DeviceName.of(self.device)
        if now is None or (now.real, now.link_id) != (lost.real, lost.link_id):
            return None  # re-pointed (a new link) or resolving elsewhere: a new device
        if now.node is None or now.node == lost.node:
            return None  # gone (the open fails), or the very same pty still there (a glitch)
        return (f"{lost.real} was a pty that closed; the kernel gives its number to other "
                f"programs, so it is not reopened — give [serial] device as a stable link")

    def write(self, data: bytes) -> bool:
        """Send bytes to the device, if it is open (commands to a vehicle; ``loop://`` tests).

        Called from the loop; blocks at most ~1 s (the write timeout) if the device does not
        take the bytes, so keep writes small.

        Args:
            data: The bytes, sent as they are.

        Returns:
            True if the device took them, False if it is not open or the write failed.
        """
        with self._port_lock:
            port = self._port
            if port is None:
                return False
            try:
                port.write(data)
            except (serial.SerialException, OSError) as exc:
                logger.debug("%s: write failed: %s", self.name, exc)
                return False
        return True

    def _run(self) -> None:
        backoff = Backoff(0.1, self.reconnect_max_s)
        splitter = LineSplitter(self.max_line)
        opened_before = False
        self._set_status(f"opening {self.device}")
        while not self._stopping():
            refused = self._refusal()
            try:
                if refused is not None:
                    raise OSError(refused)
                name = _DeviceName.of(self.device)
                port = serial.serial_for_url(self.device, self.baudrate, timeout=HEARTBEAT_S,
                                             write_timeout=_WRITE_TIMEOUT_S)
            except (serial.SerialException, OSError, ValueError) as exc:
                # ValueError is a malformed URL: retrying will not fix it, but a live source never
                # gives up; the status says why, and the operator can fix the config.
                delay = backoff.next()
                # Status before counter, so whoever sees the count also sees why.
                self._set_status(f"reconnecting in {delay:.1f} s (cannot open {self.device}: "
                                 f"{exc})")
                self.counters["open_failures"] += 1
                if self._sleep(delay):
                    return
                continue
            if opened_before:
                self.counters["reconnects"] += 1
            opened_before = True
            self._lost_pty = None
            splitter.reset()  # a partial line from before the outage is not a line
            backoff.reset()
            with self._port_lock:
                self._port = port
            self._mark_connected()
            why = "closed"
            lost = False
            try:
                spurious = 0
                while not self._stopping():
                    # Block for the first byte (≤ 5 ms), then take whatever else is waiting, so
                    # the stamp is taken as soon as the line's last byte is in.
                    try:
                        data = port.read(port.in_waiting or 1)
                    except serial.SerialException as exc:
                        # A pty (the emulator's, a socat link) may report itself readable and
                        # then return nothing: pyserial calls that a lost device. A device that
                        # is really gone says so every time (or fails with EIO); a wake-up
                        # that is followed by data again was spurious.
                        if not str(exc).startswith(_NO_DATA) or spurious >= _SPURIOUS_MAX:
                            raise
                        spurious += 1
                        self.counters["spurious_wakeups"] += 1
                        continue
                    t = time.monotonic()
                    if not data:
                        # Nothing came: any line still to come is stamped later than t. Said
                        # every 5 ms, so a silent vehicle does not hold the camera's frames
                        # back in the daemon's reorder buffer.
                        self._advance(t)
                        continue
                    spurious = 0
                    self._mark_data(t)
                    self.counters["bytes"] += len(data)
                    for raw in splitter.feed(data):
                        self.counters["lines"] += 1
                        if not self._emit(Line(t, raw)):
                            return
                    self._advance(t)  # also after a partial line: its stamp will be later
            except (serial.SerialException, OSError) as exc:
                lost = True
                why = f"device lost: {exc}"
                if name is not None and name.is_pty:
                    self._lost_pty = name
            finally:
                with self._port_lock:
                    self._port = None
                # Closing a vanished device may fail too; it is gone either way.
                with contextlib.suppress(serial.SerialException, OSError):
                    port.close()
            if self._stopping():
                return
            delay = backoff.next()
            self._set_status(f"reconnecting in {delay:.1f} s ({why})")
            if lost:
                self.counters["disconnects"] += 1
            if self._sleep(delay):
                return


class FileSerial(ThreadedSource[Line]):
    """A ``serial.log`` played at its recorded pace, every line.

    Counters: ``lines`` (handed over), ``bad`` (rows without a valid time stamp).
    """

    COUNTERS = ("lines", "bad")

    def __init__(
        self,
        path: Path | str,
        *,
        clock: PlaybackClock | None = None,
        maxsize: int = 256,
        name: str = "serial",
    ) -> None:
        """Check that the file exists; it is read in the thread, after ``async with``.

        Args:
            path: The ``serial.log``.
            clock: Maps recorded times onto this run's clock; share one between the file
                sources of a dive. Default: a clock of its own.
            maxsize: Lines handed over ahead of the consumer at most.
            name: Name for logs and the panel.

        Raises:
            SourceError: If the file does not exist.
        """
        super().__init__(name, overflow=Overflow.WAIT, maxsize=maxsize)
        self.path = Path(path)
        self.clock = clock if clock is not None else PlaybackClock()
        if not self.path.is_file():
            raise SourceError(f"{self.path}: serial.log not found")

    def _run(self) -> None:
        loaded = read_serial_log(self.path)
        self.counters["bad"] += loaded.bad
        if loaded.problem:
            logger.warning("%s: %s: %d unreadable rows (%s)", self.name, self.path, loaded.bad,
                           loaded.problem)
        self._set_status("playing")
        for t_rec, raw in loaded.rows:
            t = self.clock.to_run(t_rec)
            self._advance(t)  # the next line is stamped t: nothing earlier is coming
            if self._sleep_until(t):
                return
            self.counters["lines"] += 1
            if not self._emit(Line(t, raw)):
                return
        self._set_status("end of file")
