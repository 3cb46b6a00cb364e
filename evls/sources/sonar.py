"""Sonar sources: the IMAGENEX 831L head over TCP, or a recorded ``sonar.bin``.

* :class:`LiveSonar` — an asyncio TCP client (``asyncio.open_connection``; no thread). It sends
  the 27-byte switch command (built once, from :class:`~evls.config.SonarConfig`, by
  :func:`switch_command`), reads with ``reader.read(4096)`` and yields ``Chunk(t, data)`` for
  **every read**: those chunks are the raw stream the recorder stores and the pipeline parses.
  Its own :class:`~evls.wire.imagenex.ReturnStreamParser` serves flow control only: the head
  pings once per command, so the next command goes out when the previous reply is complete (or
  proved corrupt) — one request, one reply. Faults: no complete reply within ``timeout_s`` →
  count a timeout, close, reconnect; refused or lost connection → reconnect. Reconnection waits
  0.1 s, doubling up to ``reconnect_max_s``, reset by the next complete reply (so a head that
  accepts connections but never answers is polled ever more gently), and starts over with the
  command. Status ``"reconnecting in … s (…)"`` meanwhile.
* :class:`FileSonar` — a dive's ``sonar.bin``, every record as one chunk at its recorded time on
  a :class:`~evls.sources.base.PlaybackClock`, lossless; then status ``"end of file"``.

``Chunk.t`` is ``time.monotonic()`` right after the read returned (live), or the recorded time
shifted onto this run's clock (file).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from pathlib import Path

from evls.config import SonarConfig
from evls.divefiles import read_sonar_bin
from evls.samples import Chunk
from evls.sources.base import Backoff, Overflow, PlaybackClock, Source, SourceError, ThreadedSource
from evls.wire.imagenex import DEFAULT_OPTIONS, ProtocolOptions, ReturnStreamParser, SwitchCommand

__all__ = ["FileSonar", "LiveSonar", "parse_endpoint", "switch_command"]

logger = logging.getLogger(__name__)

READ_SIZE = 4096
_TRAIN_STEP_DEG = 3.0


def switch_command(cfg: SonarConfig) -> SwitchCommand:
    """The switch data command for a ``[sonar]`` section.

    The train angle sent is ``(train_angle_deg + train_angle_offset_deg) mod 360``, in the
    head's 3° units; an offset that is not a multiple of 3° is rounded to the nearest step (the
    head cannot do better) with a warning. ``pulse_unit_us`` says how ``pulse_us`` is encoded.

    Args:
        cfg: The sonar settings.

    Returns:
        The command (``to_bytes()`` gives the 27 wire bytes).

    Raises:
        SourceError: If a setting cannot be encoded (e.g. a pulse that is not a multiple of
            ``pulse_unit_us``), naming it.
    """
    wanted = cfg.train_angle_deg + cfg.train_angle_offset_deg
    steps = round(wanted / _TRAIN_STEP_DEG)
    if abs(steps * _TRAIN_STEP_DEG - wanted) > 1e-6:
        logger.warning("sonar: train angle %g° + offset %g° rounded to the head's 3° steps",
                       cfg.train_angle_deg, cfg.train_angle_offset_deg)
    train = (steps * _TRAIN_STEP_DEG) % 360.0
    try:
        return SwitchCommand.from_settings(
            range_m=cfg.range_m,
            start_gain_db=cfg.start_gain_db,
            absorption_db_m=cfg.absorption_db_m,
            train_angle_deg=train,
            sector_deg=cfg.sector_deg,
            step_deg=cfg.step_deg,
            pulse_us=cfg.pulse_us,
            profile_min_range_m=cfg.profile_min_range_m,
            frequency_khz=cfg.frequency_khz,
            profile=cfg.profile,
            pulse_unit_us=cfg.pulse_unit_us,
        )
    except ValueError as exc:
        raise SourceError(f"[sonar] {exc}") from None


def parse_endpoint(device: str, default_port: int = 4040) -> tuple[str, int]:
    """Split ``host:port`` (also ``tcp://host:port``, ``[::1]:port``, or a bare host).

    Args:
        device: The ``[sonar] device`` string.
        default_port: Port when none is given.

    Returns:
        ``(host, port)``.

    Raises:
        SourceError: If the port is not a number in 1..65535 or the host is empty.
    """
    text = device.removeprefix("tcp://").strip()
    host, sep, port_text = text.rpartition(":")
    if not sep or (host.count(":") and not host.startswith("[")):
        host, port_text = text, str(default_port)  # no port (or a bare IPv6 address)
    host = host.removeprefix("[").removesuffix("]")
    try:
        port = int(port_text)
    except ValueError:
        raise SourceError(
            f"[sonar] device {device!r}: expected host:port, the port {port_text!r} is not a number"
        ) from None
    if not host or not 0 < port < 65536:
        raise SourceError(f"[sonar] device {device!r}: expected host:port")
    return host, port


class _NoReply(Exception):
    """The head did not complete a reply in time."""


class LiveSonar(Source[Chunk]):
    """The 831L head's TCP server, polled one command at a time.

    Counters: ``chunks`` and ``bytes`` (socket reads and their bytes, all yielded), ``returns``
    (complete replies), ``bad_packets`` (replies that failed validation, including a partial
    reply dropped with its connection), ``timeouts`` (no complete reply within ``timeout_s``),
    ``commands`` (sent), ``connect_failures``, ``reconnects`` (successful connections after the
    first).
    """

    COUNTERS = ("chunks", "bytes", "returns", "bad_packets", "timeouts", "commands",
                "connect_failures", "reconnects")

    def __init__(
        self,
        device: str,
        command: SwitchCommand,
        *,
        options: ProtocolOptions = DEFAULT_OPTIONS,
        timeout_s: float = 1.0,
        reconnect_max_s: float = 5.0,
        maxsize: int = 256,
        name: str = "sonar",
    ) -> None:
        """Describe the head; nothing is connected until ``async with``.

        Args:
            device: ``host:port`` of the head.
            command: The switch command sent for every ping.
            options: Return-format options for the flow-control parser.
            timeout_s: Longest wait for a complete reply (and for a connection), s. Time the
                source spends waiting for a slow consumer does not count.
            reconnect_max_s: Longest wait between connection attempts, s (from 0.1 s, doubling).
            maxsize: Chunks queued ahead of the consumer; when full, the head is not polled.
            name: Name for logs and the panel.

        Raises:
            SourceError: If ``device`` is not ``host:port``.
        """
        super().__init__(name, overflow=Overflow.WAIT, maxsize=maxsize)
        self.host, self.port = parse_endpoint(device)
        self.command = command
        self.command_bytes = command.to_bytes()
        self.options = options
        self.timeout_s = timeout_s
        self.reconnect_max_s = reconnect_max_s
        self._parser = ReturnStreamParser(options)
        self._backoff = Backoff(0.1, reconnect_max_s)
        self._task: asyncio.Task[None] | None = None

    @classmethod
    def from_config(cls, cfg: SonarConfig) -> LiveSonar:
        """A live source for a ``[sonar]`` section (``device``, settings, timeouts).

        Raises:
            SourceError: If the device or a setting is invalid.
        """
        return cls(
            cfg.device,
            switch_command(cfg),
            options=ProtocolOptions(status_layout=cfg.status_layout,
                                    profile_unit_m=cfg.profile_unit_m),
            timeout_s=cfg.timeout_s,
            reconnect_max_s=cfg.reconnect_max_s,
        )

    @property
    def horizon(self) -> float:
        """Now: reads are stamped on the loop and queued in the same step (``_put`` pauses only
        when the queue is full, and then ``pending`` is not 0), so whatever is not queued yet
        will be stamped later than this moment."""
        return time.monotonic()

    async def _start(self) -> None:
        self._task = asyncio.create_task(self._run(), name=f"evls-{self.name}")

    async def _stop(self) -> None:
        task = self._task
        if task is None:
            return
        task.cancel()
        # wait() rather than "await task": the task's CancelledError is not ours to raise.
        await asyncio.wait({task})

    async def _run(self) -> None:
        try:
            await self._connect_forever()
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # a bug: hand it to the consumer rather than die silently
            logger.exception("%s: client failed", self.name)
            self._fail(exc)

    async def _connect_forever(self) -> None:
        where = f"{self.host}:{self.port}"
        connected_before = False
        self._set_status(f"connecting to {where}")
        while True:
            try:
                async with asyncio.timeout(self.timeout_s):
                    reader, writer = await asyncio.open_connection(self.host, self.port)
            except (OSError, TimeoutError) as exc:
                delay = self._backoff.next()
                why = exc.strerror if isinstance(exc, OSError) and exc.strerror else "timed out"
                # Status before counter, so whoever sees the count also sees why.
                self._set_status(f"reconnecting in {delay:.1f} s (cannot connect to {where}: "
                                 f"{why})")
                self.counters["connect_failures"] += 1
                await asyncio.sleep(delay)
                continue
            if connected_before:
                self.counters["reconnects"] += 1
            connected_before = True
            self._mark_connected()
            timed_out = False
            try:
                why = await self._session(reader, writer)
            except _NoReply as exc:
                why, timed_out = str(exc), True
            except OSError as exc:
                why = f"connection lost: {exc}"
            finally:
                writer.close()
                with contextlib.suppress(OSError, TimeoutError):
                    async with asyncio.timeout(self.timeout_s):
                        await writer.wait_closed()
                # A reply cut off by the disconnect will never be completed: drop (and count) it
                # so the next connection parses from a clean start.
                self._parser.reset()
                self.counters["bad_packets"] = self._parser.bad_packets
            delay = self._backoff.next()
            self._set_status(f"reconnecting in {delay:.1f} s ({why})")
            if timed_out:
                self.counters["timeouts"] += 1
            await asyncio.sleep(delay)

    async def _session(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> str:
        """Poll the head on one connection until it fails; returns why it ended."""
        loop = asyncio.get_running_loop()
        parser = self._parser
        while True:
            writer.write(self.command_bytes)
            await writer.drain()
            self.counters["commands"] += 1
            bad_before = parser.bad_packets
            deadline = loop.time() + self.timeout_s
            while True:
                try:
                    async with asyncio.timeout_at(deadline):
                        data = await reader.read(READ_SIZE)
                except TimeoutError:
                    raise _NoReply(f"no complete reply within {self.timeout_s:g} s") from None
                t = time.monotonic()  # the stamp: right after the read returned
                if not data:
                    return "connection closed by the head"
                self.counters["chunks"] += 1
                self.counters["bytes"] += len(data)
                completed = parser.feed(t, data)
                self.counters["bad_packets"] = parser.bad_packets
                waited_from = loop.time()
                await self._put(Chunk(t, data))
                deadline += loop.time() - waited_from  # a slow consumer is not a slow head
                if completed:
                    self.counters["returns"] += len(completed)
                    self._backoff.reset()
                    break
                if parser.bad_packets > bad_before and parser.pending == 0:
                    # The reply arrived but is corrupt; the head will not send another without
                    # a command, so poll again now instead of waiting out the timeout.
                    break


class FileSonar(ThreadedSource[Chunk]):
    """A ``sonar.bin`` played at its recorded pace, every record as one chunk.

    Counters: ``chunks`` and ``bytes`` (handed over), ``bad`` (a truncated or corrupt tail).
    """

    COUNTERS = ("chunks", "bytes", "bad")

    def __init__(
        self,
        path: Path | str,
        *,
        clock: PlaybackClock | None = None,
        maxsize: int = 256,
        name: str = "sonar",
    ) -> None:
        """Check that the file exists; it is read in the thread, after ``async with``.

        Args:
            path: The ``sonar.bin``.
            clock: Maps recorded times onto this run's clock; share one between the file
                sources of a dive. Default: a clock of its own.
            maxsize: Chunks handed over ahead of the consumer at most.
            name: Name for logs and the panel.

        Raises:
            SourceError: If the file does not exist.
        """
        super().__init__(name, overflow=Overflow.WAIT, maxsize=maxsize)
        self.path = Path(path)
        self.clock = clock if clock is not None else PlaybackClock()
        if not self.path.is_file():
            raise SourceError(f"{self.path}: sonar.bin not found")

    def _run(self) -> None:
        loaded = read_sonar_bin(self.path)
        self.counters["bad"] += loaded.bad
        if loaded.problem:
            logger.warning("%s: %s: %s", self.name, self.path, loaded.problem)
        self._set_status("playing")
        for t_rec, data in loaded.rows:
            t = self.clock.to_run(t_rec)
            self._advance(t)  # the next chunk is stamped t: nothing earlier is coming
            if self._sleep_until(t):
                return
            self.counters["chunks"] += 1
            self.counters["bytes"] += len(data)
            if not self._emit(Chunk(t, data)):
                return
        self._set_status("end of file")
