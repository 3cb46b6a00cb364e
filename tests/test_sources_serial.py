"""Serial sources over real transports: a pty, ``loop://``, and a TCP server (``socket://``) that
goes away and comes back; plus ``serial.log`` at recorded pace."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import os
import threading
import time
import tty
from collections.abc import Iterator
from pathlib import Path

import pytest
from waiting import take, until

from evls.divefiles import write_serial_log
from evls.sources.base import SourceError
from evls.sources.serial import FileSerial, LiveSerial
from evls.wire.nmea import DepthSentence, format_depth

pytestmark = pytest.mark.timeout(30)


def _sentence(k: int) -> bytes:
    return format_depth(DepthSentence(k, 1000 + 50 * k, 1013.0 + k, 18.0, 0.01 * k, 0)).encode()


@pytest.fixture
def pty_pair() -> Iterator[tuple[int, str]]:
    master, slave = os.openpty()
    tty.setraw(slave)  # bytes pass untouched, like a UART: no echo, no CR/LF translation
    yield master, os.ttyname(slave)
    with contextlib.suppress(OSError):
        os.close(master)
    os.close(slave)


async def test_pty_lines_come_out_whole_stamped_and_as_received(pty_pair: tuple[int, str]) -> None:
    master, path = pty_pair
    threads = set(threading.enumerate())
    garbage = b"\x00\x93garbage\xff"
    overlong = b"$" + b"A" * 300
    async with LiveSerial(path, stall_s=10.0) as src:
        # pyserial flushes the input buffer when it opens the port, so write only after that.
        await until(lambda: src.status == "connected")
        sent = [_sentence(k) for k in range(5)]
        before = time.monotonic()
        os.write(master, sent[0] + b"\r\n" + sent[1][:10])  # a line split across writes
        await asyncio.sleep(0.05)
        os.write(master, sent[1][10:] + b"\r\n" + sent[2] + b"\n" + garbage + b"\r\n")
        os.write(master, overlong + b"\r\n" + b"\r\n" + sent[3] + b"\r\n" + sent[4] + b"\r\n")
        lines = await take(src, 7)
        after = time.monotonic()
        assert src.counters["lines"] == 7
        assert src.counters["bytes"] > 300
    assert [ln.raw for ln in lines] == [*sent[:3], garbage, overlong[:257], sent[3], sent[4]]
    assert all(before <= ln.t <= after for ln in lines)
    assert all(b.t >= a.t for a, b in itertools.pairwise(lines))
    assert lines[1].t > lines[0].t  # line 1 was completed by the second write, 50 ms later
    assert src.pending == 0
    assert set(threading.enumerate()) == threads


async def test_loop_url_lines(tmp_path: Path) -> None:
    async with LiveSerial("loop://") as src:
        await until(lambda: src.status == "connected")
        assert src.write(b"$A*00\r\nhalf")
        assert src.write(b" a line\n\r\n$B*00\r\n")
        lines = await take(src, 3)
    assert [ln.raw for ln in lines] == [b"$A*00", b"half a line", b"$B*00"]
    assert not src.write(b"closed")  # the port is gone after the source closed


async def test_stall_shows_and_is_counted(pty_pair: tuple[int, str]) -> None:
    master, path = pty_pair
    async with LiveSerial(path, stall_s=0.2) as src:
        await until(lambda: src.status == "connected")
        await until(lambda: src.status.startswith("stalled"))
        assert src.counters["stalls"] == 0  # counted when the gap ends
        os.write(master, _sentence(0) + b"\r\n")
        await take(src, 1)
        assert src.status == "connected"
        assert src.counters["stalls"] == 1


async def test_vanished_pty_reports_reconnecting(pty_pair: tuple[int, str]) -> None:
    master, path = pty_pair
    async with LiveSerial(path) as src:
        await until(lambda: src.status == "connected")
        os.write(master, _sentence(0) + b"\r\n" + b"$PAVXD,partial")
        assert (await take(src, 1))[0].raw == _sentence(0)
        os.close(master)  # the device goes away mid-line
        await until(lambda: src.counters["disconnects"] == 1)
        assert src.status.startswith("reconnecting in ")
        # The pty is gone for good (a new one would have a new path): the source keeps trying.
        await until(lambda: src.counters["open_failures"] >= 1)
        assert src.status.startswith("reconnecting in ")
    assert src.counters["lines"] == 1  # the partial line was discarded, not passed on


class _LineServer:
    """A TCP server that sends lines to whoever connects, and can be stopped and restarted."""

    def __init__(self) -> None:
        self.port = 0
        self.server: asyncio.Server | None = None
        self.writers: list[asyncio.StreamWriter] = []
        self.connections = 0

    async def _client(self, _r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
        self.connections += 1
        self.writers.append(w)

    async def start(self) -> None:
        self.server = await asyncio.start_server(self._client, "127.0.0.1", self.port,
                                                 reuse_address=True)
        self.port = self.server.sockets[0].getsockname()[1]

    async def send(self, data: bytes) -> None:
        for w in self.writers:
            w.write(data)
            await w.drain()

    async def stop(self) -> None:
        assert self.server is not None
        self.server.close()
        for w in self.writers:
            w.close()
        self.writers.clear()
        await self.server.wait_closed()


async def test_socket_device_that_returns_is_reconnected() -> None:
    server = _LineServer()
    await server.start()
    threads = set(threading.enumerate())
    src = LiveSerial(f"socket://127.0.0.1:{server.port}")
    try:
        async with src:
            await until(lambda: server.connections == 1 and src.status == "connected")
            await server.send(_sentence(0) + b"\r\n" + _sentence(1) + b"\r\n")
            first = await take(src, 2)
            await server.stop()  # the device vanishes
            await until(lambda: src.counters["disconnects"] == 1)
            assert src.status.startswith("reconnecting in ")
            # Refused while it is down, long enough for the backoff to reach its 1 s cap.
            await until(lambda: src.counters["open_failures"] >= 5)
            await server.start()  # ... and comes back on the same port
            back = time.monotonic()
            await until(lambda: server.connections == 2 and src.status == "connected")
            assert time.monotonic() - back < 2.0  # the cap bounds how late we notice
            assert src.counters["reconnects"] == 1
            await server.send(_sentence(2) + b"\r\n")
            second = await take(src, 1)
    finally:
        await server.stop()
    assert [ln.raw for ln in first + second] == [_sentence(k) for k in range(3)]
    assert set(threading.enumerate()) == threads


async def test_unopenable_device_retries_without_crashing(tmp_path: Path) -> None:
    async with LiveSerial(str(tmp_path / "ttyUSB9"), reconnect_max_s=0.2) as src:
        await until(lambda: src.counters["open_failures"] >= 3)
        assert src.status.startswith("reconnecting in ")
        assert "cannot open" in src.status


async def test_file_serial_plays_every_line_at_recorded_pace(tmp_path: Path) -> None:
    rows = [(5.0 + 0.03 * k, _sentence(k)) for k in range(10)]
    rows.insert(4, (5.1, b"\x00\x93garbage\xff"))
    write_serial_log(tmp_path / "serial.log", rows)
    with (tmp_path / "serial.log").open("ab") as f:
        f.write(b"not-a-time $PAVXD\n")
    arrived = []
    async with FileSerial(tmp_path / "serial.log") as src:
        lines = []
        async for line in src:
            lines.append(line)
            arrived.append(time.monotonic())
        assert src.status == "end of file"
        assert src.counters == {"lines": len(rows), "bad": 1}
    assert [ln.raw for ln in lines] == [raw for _, raw in rows]
    offset = lines[0].t - rows[0][0]
    assert [ln.t - offset for ln in lines] == pytest.approx([t for t, _ in rows], abs=1e-9)
    assert arrived[-1] - arrived[0] >= 0.8 * (rows[-1][0] - rows[0][0])


def test_file_serial_missing_file(tmp_path: Path) -> None:
    with pytest.raises(SourceError, match=r"serial\.log not found"):
        FileSerial(tmp_path / "serial.log")
