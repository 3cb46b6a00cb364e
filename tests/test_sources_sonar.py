"""The sonar client against real TCP servers: the dive emulator's 831L head, and a head that goes
silent mid-packet; plus the switch command from config and ``sonar.bin`` at recorded pace."""

from __future__ import annotations

import asyncio
import itertools
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from tcp_peer import LocalServer
from waiting import until

from evls.config import SonarConfig
from evls.divefiles import write_sonar_bin
from evls.samples import Chunk
from evls.sim.emulate import DiveEmulator, Endpoints
from evls.sources.base import SourceError
from evls.sources.sonar import FileSonar, LiveSonar, parse_endpoint, switch_command
from evls.wire.imagenex import SonarReturn, SwitchCommand, encode_return

pytestmark = pytest.mark.timeout(30)

CFG = SonarConfig()  # 5 m, the range the recordings below were made at


def _ret(k: int) -> SonarReturn:
    return SonarReturn(kind="IMX", head_id=0, accepted=True, range_error=False,
                       frequency_error=False, internal_error=False, calibration_error=False,
                       head_angle_deg=round(-180 + 0.9 * k, 1), clockwise=True, range_code=50,
                       range_m=5.0, profile_range_m=1.0 + 0.01 * k, data_bytes=250, roll_deg=0.5,
                       pitch_deg=-0.25, roll_accel=0.0, pitch_accel=0.0,
                       echoes=bytes((k + i) % 200 for i in range(250)))


PACKETS = [encode_return(_ret(k)) for k in range(12)]


def _make_dive(tmp: Path) -> None:
    records: list[tuple[float, bytes]] = []
    for k, p in enumerate(PACKETS):  # recorded split, as TCP delivers it
        records += [(0.1 + 0.01 * k, p[:100]), (0.1005 + 0.01 * k, p[100:])]
    write_sonar_bin(tmp / "sonar.bin", records)


async def _collect(src: LiveSonar, until: Callable[[], bool], timeout: float = 10.0,
                   check: Callable[[], None] | None = None) -> list[Chunk]:
    async def run() -> list[Chunk]:
        out: list[Chunk] = []
        async for chunk in src:
            out.append(chunk)
            if check is not None:
                check()
            if until():
                break
        return out

    return await asyncio.wait_for(run(), timeout)


async def test_against_the_emulator_one_reply_per_command_and_every_byte(tmp_path: Path) -> None:
    _make_dive(tmp_path)
    emu = DiveEmulator(tmp_path, sonar_port=0)
    got: asyncio.Future[Endpoints] = asyncio.get_running_loop().create_future()
    stop = asyncio.Event()
    task = asyncio.create_task(emu.run(got.set_result, stop))
    ep = await asyncio.wait_for(got, 5)
    src = LiveSonar.from_config(CFG.model_copy(update={"device": ep.sonar}))

    def one_outstanding() -> None:  # never a second command before the reply to the first
        assert src.counters["commands"] <= src.counters["returns"] + 1

    try:
        async with src:
            chunks = await _collect(src, lambda: src.counters["returns"] == len(PACKETS),
                                    check=one_outstanding)
            # The next command goes out at once; the recording has no reply left for it.
            await until(lambda: emu.stats.sonar_commands == len(PACKETS) + 1)
            counters = dict(src.counters)
    finally:
        stop.set()
        stats = await task
    assert b"".join(c.data for c in chunks) == b"".join(PACKETS)
    assert all(b.t >= a.t for a, b in itertools.pairwise(chunks))
    assert stats.sonar_bad_commands == 0 and stats.sonar_mismatched == 0
    assert stats.sonar_replies == len(PACKETS)
    assert counters["returns"] == len(PACKETS)
    assert counters["commands"] == len(PACKETS) + 1
    assert counters["chunks"] == len(chunks)
    assert counters["bytes"] == sum(len(p) for p in PACKETS)
    assert counters["bad_packets"] == counters["timeouts"] == counters["reconnects"] == 0
    assert src.status == "closed"


class _FlakyHead(LocalServer):
    """An 831L stand-in: on its first connection it sends half a reply and goes silent; after
    that it answers ``answers`` commands with whole replies, then stays silent."""

    def __init__(self, answers: int) -> None:
        self.answers = answers
        self.connections = 0
        self.commands: list[bytes] = []
        self.sent = bytearray()
        super().__init__()

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.connections += 1
        first = self.connections == 1
        replies = iter(PACKETS)
        answered = 0
        try:
            while True:
                cmd = await reader.readexactly(27)
                SwitchCommand.parse(cmd)  # a malformed command fails the test loudly
                self.commands.append(cmd)
                if first:
                    half = PACKETS[0][:100]
                    writer.write(half)
                    self.sent += half
                elif answered < self.answers:
                    packet = next(replies)
                    writer.write(packet)
                    self.sent += packet
                    answered += 1
                await writer.drain()
        except (asyncio.IncompleteReadError, ConnectionError):
            pass
        finally:
            writer.close()



async def test_a_head_that_stalls_mid_packet_is_timed_out_and_reconnected() -> None:
    head = _FlakyHead(answers=3)
    await head.start()
    src = LiveSonar(f"127.0.0.1:{head.port}", switch_command(CFG), timeout_s=0.3,
                    reconnect_max_s=0.5)
    try:
        async with src:
            chunks = await _collect(src, lambda: src.counters["returns"] == 3)
            # Reply 3 is in; command 4 goes out and is not answered.
            await until(lambda: len(head.commands) == 5)
            counters = dict(src.counters)
    finally:
        await head.stop()
    assert head.connections == 2
    assert b"".join(c.data for c in chunks) == bytes(head.sent)
    assert bytes(head.sent) == PACKETS[0][:100] + b"".join(PACKETS[:3])
    assert all(cmd == switch_command(CFG).to_bytes() for cmd in head.commands)
    assert counters["timeouts"] == 1
    assert counters["reconnects"] == 1
    assert counters["bad_packets"] == 1  # the half reply, dropped with its connection
    assert counters["returns"] == 3
    assert counters["commands"] == 5  # 1 on the first connection, 4 on the second
    assert counters["chunks"] == len(chunks)
    assert counters["bytes"] == len(head.sent)
    assert counters["connect_failures"] == 0


async def test_no_head_reports_and_retries() -> None:
    probe = await asyncio.start_server(lambda r, w: None, "127.0.0.1", 0)
    port = probe.sockets[0].getsockname()[1]
    probe.close()
    await probe.wait_closed()  # nothing listens on this port now
    async with LiveSonar(f"127.0.0.1:{port}", switch_command(CFG), reconnect_max_s=0.2) as src:
        await until(lambda: src.counters["connect_failures"] >= 3)
        assert src.status.startswith("reconnecting in ")
        assert "cannot connect" in src.status
        assert src.counters["commands"] == 0
    assert src.status == "closed"
    assert [c async for c in src] == []
    assert src._task is not None and src._task.done()  # no task left behind


def test_switch_command_applies_the_train_angle_offset_and_pulse_unit() -> None:
    def byte(i: int, **kw: float) -> int:
        return switch_command(SonarConfig.model_validate(kw)).to_bytes()[i]

    assert byte(11, train_angle_deg=90, train_angle_offset_deg=30) == 40
    assert byte(11, train_angle_deg=90, train_angle_offset_deg=-120) == 110  # -30 mod 360 = 330
    assert byte(11, train_angle_deg=270, train_angle_offset_deg=90) == 0  # 360 wraps to 0
    assert byte(11, train_angle_deg=0, train_angle_offset_deg=4.4) == 1  # nearest 3° step
    assert byte(14, pulse_us=100, pulse_unit_us=10.0) == 10
    assert byte(14, pulse_us=100, pulse_unit_us=1.0) == 100
    cmd = switch_command(CFG).to_bytes()
    assert len(cmd) == 27 and cmd[:2] == b"\xfe\x44" and cmd[-1] == 0xFD
    assert 0xFD not in cmd[:-1]
    with pytest.raises(SourceError, match=r"\[sonar\] pulse"):
        switch_command(SonarConfig(pulse_us=105))  # not a multiple of 10 µs


def test_parse_endpoint() -> None:
    assert parse_endpoint("127.0.0.1:4040") == ("127.0.0.1", 4040)
    assert parse_endpoint("tcp://sonar.local:5000") == ("sonar.local", 5000)
    assert parse_endpoint("[::1]:4041") == ("::1", 4041)
    assert parse_endpoint("sonar.local") == ("sonar.local", 4040)
    for bad in ("host:port", ":4040", "host:70000"):
        with pytest.raises(SourceError):
            parse_endpoint(bad)


async def test_file_sonar_plays_every_record_at_recorded_pace(tmp_path: Path) -> None:
    _make_dive(tmp_path)
    with (tmp_path / "sonar.bin").open("ab") as f:
        f.write(b"\x00\x01\x02")  # a truncated record at the end, as after a crash
    arrived = []
    async with FileSonar(tmp_path / "sonar.bin") as src:
        chunks = []
        async for chunk in src:
            chunks.append(chunk)
            arrived.append(time.monotonic())
        assert src.status == "end of file"
        assert src.counters == {"chunks": 24, "bytes": sum(map(len, PACKETS)), "bad": 1}
    assert b"".join(c.data for c in chunks) == b"".join(PACKETS)
    rec = [0.1 + 0.01 * k + d for k in range(12) for d in (0.0, 0.0005)]
    offset = chunks[0].t - rec[0]
    assert [c.t - offset for c in chunks] == pytest.approx(rec, abs=1e-9)
    assert arrived[-1] - arrived[0] >= 0.8 * (rec[-1] - rec[0])


def test_file_sonar_missing_file(tmp_path: Path) -> None:
    with pytest.raises(SourceError, match=r"sonar\.bin not found"):
        FileSonar(tmp_path / "sonar.bin")
