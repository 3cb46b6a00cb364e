"""``evls emulate DIVE``: a dive's devices, stood up as real endpoints on this machine.

* **Serial**: a pseudo-terminal, reached through a **stable symlink** (:class:`StablePty`, like
  udev's ``/dev/serial/by-id/…``): a client opens the link exactly like ``/dev/ttyUSB0``. The
  kernel hands a closed pty's number (``/dev/pts/N``) to the next program that asks, so a client
  that reopened a raw ``/dev/pts/N`` after the pty went away could open someone else's terminal;
  the link is removed *before* the pty closes and re-pointed only *after* a new one exists, so it
  never names a recycled pty (:meth:`DiveEmulator.unplug_serial`, :meth:`~DiveEmulator.
  replug_serial` simulate a cable pulled and put back). The dive's ``serial.log`` lines are
  written at their recorded pace, each with CRLF, garbage and damaged lines as recorded. Like a
  real UART, a line nobody reads in time (or sent while unplugged) is lost and counted.
* **Sonar**: a TCP server on ``127.0.0.1`` that speaks the IMAGENEX 831L protocol. It frames
  commands as the head would (``FE 44 … FD``, exactly 27 bytes), validates every field, and answers
  each valid command with the next return of the recording — not before that return's recorded
  time, so the head runs at the recorded pace. A malformed command gets no answer and is counted.
* **Camera**: the dive's video file and ``camera.csv`` (a file source reads it at recorded pace).

Stops cleanly on Ctrl-C / SIGTERM or when the dive ends. ``loop`` starts it again instead, every
:func:`~evls.divefiles.loop_period_s` (the dive's span plus a 0.5 s pause), on a fixed schedule
so a looping file camera (``[camera] loop``) stays aligned with it; the host stamps what it
receives, so a client's times keep increasing across passes.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import shutil
import signal
import sys
import tempfile
import time
import tty
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

from evls.divefiles import find_video, loop_period_s, read_serial_log, read_sonar_bin
from evls.wire.imagenex import ImagenexError, ReturnStreamParser, SwitchCommand, encode_return

logger = logging.getLogger(__name__)

COMMAND_LEN = 27
MAX_COMMAND_BUFFER = 4096  # a client that sends this much without a frame is sending garbage
SERIAL_WRITES_KEPT = 100_000  # DiveEmulator.serial_writes keeps this many of the newest lines


@dataclass
class EmulatorStats:
    """Counters of one emulator run (printed at the end, checked by tests)."""

    serial_lines: int = 0
    serial_dropped: int = 0
    sonar_commands: int = 0
    sonar_bad_commands: int = 0
    sonar_garbage_bytes: int = 0
    sonar_replies: int = 0
    sonar_mismatched: int = 0
    sonar_connections: int = 0
    recorded_bad_packets: int = 0
    last_bad_command: str | None = None


@dataclass(frozen=True)
class Endpoints:
    """Where the emulated devices are.

    Attributes:
        serial: The serial device to open: the stable link to the pty (see :class:`StablePty`).
        sonar: ``host:port`` of the 831L head.
        camera: The dive's video, or None.
        camera_csv: Its ``camera.csv``, or None.
        serial_pty: The pty the link points at now (``/dev/pts/N``; changes on a replug).
    """

    serial: str
    sonar: str
    camera: str | None
    camera_csv: str | None
    serial_pty: str = ""


class StablePty:
    """A pseudo-terminal behind a stable symlink, that can be unplugged and plugged back in.

    ``link`` always names either nothing or the live pty: :meth:`close` removes the link before
    it closes the pty (so nobody opens a recycled ``/dev/pts/N`` through it), :meth:`open`
    creates the new pty first and then points the link at it atomically (``os.replace``).

    Attributes:
        link: The stable path clients open.
        pty_path: The current pty slave (``/dev/pts/N``), ``""`` while unplugged.
    """

    def __init__(self, link: Path) -> None:
        """Describe the device; nothing exists until :meth:`open`.

        Args:
            link: Where the symlink goes (its folder must exist).
        """
        self.link = Path(link)
        self.pty_path = ""
        self._master = -1
        self._slave = -1

    @property
    def is_open(self) -> bool:
        """Whether the device is plugged in."""
        return self._master >= 0

    def open(self) -> str:
        """Plug in: a new raw, non-blocking pty, then the link to it.

        Returns:
            The new pty's slave path.
        """
        if self.is_open:
            return self.pty_path
        master, slave = os.openpty()
        tty.setraw(slave)  # bytes pass untouched: no echo, no CR/LF translation
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self.pty_path = os.ttyname(slave)
        tmp = self.link.with_name(f".{self.link.name}.{os.getpid()}.tmp")
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        os.symlink(self.pty_path, tmp)
        os.replace(tmp, self.link)  # atomic: the link never dangles or names an old pty
        return self.pty_path

    def close(self) -> None:
        """Unplug: remove the link, then close the pty (a reader sees EIO / end of device)."""
        with contextlib.suppress(FileNotFoundError):
            self.link.unlink()
        for fd in (self._master, self._slave):
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = -1
        self.pty_path = ""

    def write(self, data: bytes) -> bool:
        """Write to the pty without blocking.

        Returns:
            False if nobody can take the bytes now (unplugged, or the buffer is full: a UART
            overrun).
        """
        if not self.is_open:
            return False
        try:
            os.write(self._master, data)
        except (BlockingIOError, OSError):
            return False
        return True


@dataclass
class _Recording:
    serial: list[tuple[float, bytes]]
    replies: list[tuple[float, bytes, int]]  # (t, packet, range code)
    t0: float
    bad_packets: int = 0
    notes: list[str] = field(default_factory=list)


def load_recording(dive: Path) -> _Recording:
    """Read the dive's serial lines and sonar replies (tolerating damage, which is noted)."""
    notes: list[str] = []
    serial: list[tuple[float, bytes]] = []
    if (dive / "serial.log").exists():
        loaded = read_serial_log(dive / "serial.log")
        serial = loaded.rows
        if loaded.bad:
            notes.append(f"serial.log: {loaded.bad} unreadable rows ({loaded.problem})")
    replies: list[tuple[float, bytes, int]] = []
    bad = 0
    if (dive / "sonar.bin").exists():
        records = read_sonar_bin(dive / "sonar.bin")
        if records.bad:
            notes.append(f"sonar.bin: {records.problem}")
        parser = ReturnStreamParser()
        for t, chunk in records.rows:
            for t_done, ret in parser.feed(t, chunk):
                replies.append((t_done, encode_return(ret), ret.range_code))
        bad = parser.bad_packets
    firsts = [x[0][0] for x in (serial, replies) if x]
    return _Recording(serial, replies, min(firsts) if firsts else 0.0, bad, notes)


class DiveEmulator:
    """The emulated devices of one dive; use :meth:`run` inside an asyncio loop."""

    def __init__(self, dive: Path, sonar_host: str = "127.0.0.1", sonar_port: int = 4040,
                 loop: bool = False) -> None:
        self.dive = Path(dive)
        self.rec = load_recording(self.dive)
        self.sonar_host = sonar_host
        self.sonar_port = sonar_port
        self.loop = loop
        self.period_s = loop_period_s(self.dive)
        """One pass of the dive, s (the loop's schedule)."""
        self.stats = EmulatorStats(recorded_bad_packets=self.rec.bad_packets)
        #: The newest serial lines as written to the pty: (time.monotonic() of the write,
        #: line). A busy process writes them later than the recorded pace says.
        self.serial_writes: deque[tuple[float, bytes]] = deque(maxlen=SERIAL_WRITES_KEPT)
        self._start = 0.0
        self._pass = asyncio.Event()  # set (and replaced) when a new pass starts
        self._next_reply = 0
        # The serial device; its link lives in a private temp folder made by run().
        self.serial = StablePty(Path(tempfile.gettempdir()) / "evls-emulate-unset" / "serial")
        self._server: asyncio.Server | None = None
        self.endpoints: Endpoints | None = None

    # ---------------------------------------------------------------- pacing
    def _due(self, t_rec: float) -> float:
        """Seconds until recorded time ``t_rec`` comes round on this run's clock."""
        return self._start + (t_rec - self.rec.t0) - time.monotonic()

    # ---------------------------------------------------------------- serial
    async def _serial_task(self) -> None:
        for t, raw in self.rec.serial:
            wait = self._due(t)
            if wait > 0:
                await asyncio.sleep(wait)
            if self.serial.write(raw + b"\r\n"):
                self.stats.serial_lines += 1
                self.serial_writes.append((time.monotonic(), raw))
            else:
                self.stats.serial_dropped += 1  # unplugged, or nobody reads: the UART overruns

    def unplug_serial(self) -> None:
        """Pull the serial cable: the link goes, the pty closes (a reader gets an I/O error)."""
        self.serial.close()

    def replug_serial(self) -> str:
        """Put it back: a new pty behind the same link. Returns the new pty's path."""
        return self.serial.open()

    # ---------------------------------------------------------------- sonar
    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.stats.sonar_connections += 1
        buf = bytearray()
        try:
            while True:
                data = await reader.read(4096)
                if not data:
                    return
                buf += data
                for frame in self._frames(buf):
                    await self._answer(frame, writer)
        except (ConnectionError, asyncio.IncompleteReadError):
            return
        finally:
            writer.close()
            with contextlib.suppress(Exception):
                await writer.wait_closed()

    def _frames(self, buf: bytearray) -> list[bytes]:
        """Cut complete ``FE 44 … FD`` frames out of ``buf`` (garbage before them is dropped)."""
        out: list[bytes] = []
        while True:
            start = buf.find(b"\xfe\x44")
            if start < 0:
                keep = 1 if buf.endswith(b"\xfe") else 0
                self.stats.sonar_garbage_bytes += len(buf) - keep
                del buf[: len(buf) - keep]
                return out
            if start:
                self.stats.sonar_garbage_bytes += start
                del buf[:start]
            end = buf.find(b"\xfd")
            if end < 0:
                if len(buf) > MAX_COMMAND_BUFFER:
                    self._bad(f"no terminator in {len(buf)} bytes")
                    buf.clear()
                return out
            out.append(bytes(buf[: end + 1]))
            del buf[: end + 1]

    def _bad(self, why: str) -> None:
        self.stats.sonar_bad_commands += 1
        self.stats.last_bad_command = why
        logger.warning("sonar emulator: malformed command ignored: %s", why)

    async def _answer(self, frame: bytes, writer: asyncio.StreamWriter) -> None:
        if len(frame) != COMMAND_LEN:
            self._bad(f"frame of {len(frame)} bytes, not {COMMAND_LEN}")
            return
        try:
            cmd = SwitchCommand.parse(frame)
        except ImagenexError as exc:
            self._bad(str(exc))
            return
        self.stats.sonar_commands += 1
        while self._next_reply >= len(self.rec.replies):
            if not self.loop:
                return  # the recording has run out: the head says nothing more
            await self._pass.wait()  # a head keeps pinging: answer from the next pass
        t, packet, code = self.rec.replies[self._next_reply]
        self._next_reply += 1
        if code != cmd.range_code:
            if not self.stats.sonar_mismatched:
                logger.warning("sonar emulator: command asks for range code %d, the recording "
                               "has %d; answering with the recording", cmd.range_code, code)
            self.stats.sonar_mismatched += 1
        wait = self._due(t)
        if wait > 0:
            await asyncio.sleep(wait)
        writer.write(packet)
        await writer.drain()
        self.stats.sonar_replies += 1

    # ---------------------------------------------------------------- run
    async def run(self, ready: Callable[[Endpoints], None] | None = None,
                  stop: asyncio.Event | None = None,
                  start: asyncio.Event | None = None) -> EmulatorStats:
        """Serve until the dive ends (or forever with ``loop``) or ``stop`` is set.

        The endpoints stand up at once and ``ready`` is called with them; the dive's clock starts
        when ``start`` is set (at once if it is None), so a client can open its ports first.
        """
        stop = stop or asyncio.Event()
        self._server = await asyncio.start_server(self._handle, self.sonar_host, self.sonar_port)
        link_dir = Path(tempfile.mkdtemp(prefix="evls-emulate-"))
        self.serial = StablePty(link_dir / "serial")
        self.serial.open()
        port = self._server.sockets[0].getsockname()[1]
        video = find_video(self.dive)
        csv = self.dive / "camera.csv"
        self.endpoints = Endpoints(
            serial=str(self.serial.link),
            sonar=f"{self.sonar_host}:{port}",
            camera=str(video) if video else None,
            camera_csv=str(csv) if csv.exists() else None,
            serial_pty=self.serial.pty_path,
        )
        if ready is not None:
            ready(self.endpoints)
        stopper = asyncio.ensure_future(stop.wait())
        try:
            if start is not None:
                starter = asyncio.ensure_future(start.wait())
                await asyncio.wait({stopper, starter}, return_when=asyncio.FIRST_COMPLETED)
                starter.cancel()
            origin = time.monotonic()
            k = 0
            while not stop.is_set():
                # A fixed schedule (not "when the last pass ended"), so passes never drift.
                self._start = origin + k * self.period_s
                k += 1
                self._next_reply = 0
                self._pass.set()
                self._pass = asyncio.Event()
                serial = asyncio.ensure_future(self._serial_task())
                end = asyncio.ensure_future(
                    asyncio.sleep(max(0.0, self._start + self.period_s - time.monotonic())))
                done, _ = await asyncio.wait({stopper, end}, return_when=asyncio.FIRST_COMPLETED)
                serial.cancel()
                end.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await serial
                if stopper in done or not self.loop:
                    break
        finally:
            stopper.cancel()
            self._server.close()
            await self._server.wait_closed()
            self.serial.close()
            shutil.rmtree(link_dir, ignore_errors=True)
        return self.stats


def run_emulator(dive: Path, sonar_host: str = "127.0.0.1", sonar_port: int = 4040,
                 loop: bool = False) -> int:
    """The ``evls emulate`` command: print the endpoints, serve, print the counters."""
    emu = DiveEmulator(dive, sonar_host, sonar_port, loop)
    for note in emu.rec.notes:
        print(f"note: {note}")

    def ready(ep: Endpoints) -> None:
        print(f"serial: {ep.serial}  (-> {ep.serial_pty})")
        print(f"sonar:  {ep.sonar}")
        print(f"camera: {ep.camera or '(no video in this dive)'}")
        print(json.dumps({"endpoints": asdict(ep)}), flush=True)

    async def main() -> EmulatorStats:
        stop = asyncio.Event()
        loop_ = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop_.add_signal_handler(sig, stop.set)
        return await emu.run(ready, stop)

    try:
        stats = asyncio.run(main())
    except OSError as exc:
        sys.stderr.write(f"evls emulate: error: cannot listen on {sonar_host}:{sonar_port} "
                         f"({exc.strerror})\n")
        return 2
    print(json.dumps({"stats": asdict(stats)}), flush=True)
    return 0
