"""`evls emulate` over real endpoints: pyserial reads the pty, a TCP client talks to the head."""

from __future__ import annotations

import asyncio
import contextlib
import threading
from pathlib import Path

import serial

from evls.divefiles import write_serial_log, write_sonar_bin
from evls.sim.emulate import DiveEmulator, Endpoints
from evls.wire.imagenex import SonarReturn, SwitchCommand, decode_return, encode_return
from evls.wire.nmea import DepthSentence, format_depth

CMD = SwitchCommand.from_settings(range_m=5.0, start_gain_db=20, absorption_db_m=0.17,
                                  train_angle_deg=0, sector_deg=360, step_deg=0.9, pulse_us=100,
                                  profile_min_range_m=0.1, frequency_khz=2250).to_bytes()


def _ret(k: int) -> SonarReturn:
    return SonarReturn(kind="IMX", head_id=0, accepted=True, range_error=False,
                       frequency_error=False, internal_error=False, calibration_error=False,
                       head_angle_deg=round(-180 + 0.9 * k, 1), clockwise=True, range_code=50,
                       range_m=5.0, profile_range_m=1.0 + 0.01 * k, data_bytes=250, roll_deg=0.5,
                       pitch_deg=-0.25, roll_accel=0.0, pitch_accel=0.0,
                       echoes=bytes((k + i) % 200 for i in range(250)))


def _make_dive(tmp: Path, n_lines: int = 20, n_pings: int = 12) -> tuple[list[bytes], list[bytes]]:
    lines = [format_depth(DepthSentence(k, 1000 + 50 * k, 1013.0 + k, 18.0, 0.01 * k, 0)).encode()
             for k in range(n_lines)]
    lines.insert(5, b"\x00\x93garbage\xff")  # recorded garbage is replayed as received
    write_serial_log(tmp / "serial.log", [(0.1 + 0.02 * k, raw) for k, raw in enumerate(lines)])
    packets = [encode_return(_ret(k)) for k in range(n_pings)]
    records: list[tuple[float, bytes]] = []
    for k, p in enumerate(packets):  # split like TCP does
        records += [(0.1 + 0.01 * k, p[:100]), (0.1005 + 0.01 * k, p[100:])]
    write_sonar_bin(tmp / "sonar.bin", records)
    return lines, packets


async def _start(
    emu: DiveEmulator, start: asyncio.Event | None = None
) -> tuple[asyncio.Task, asyncio.Event, Endpoints]:
    got: asyncio.Future[Endpoints] = asyncio.get_running_loop().create_future()
    stop = asyncio.Event()
    task = asyncio.create_task(emu.run(got.set_result, stop, start))
    return task, stop, await asyncio.wait_for(got, 5)


async def test_pyserial_reads_the_pty_at_recorded_pace(tmp_path: Path) -> None:
    lines, _ = _make_dive(tmp_path)
    emu = DiveEmulator(tmp_path, sonar_port=0)
    go = asyncio.Event()
    task, stop, ep = await _start(emu, go)
    received: list[bytes] = []
    opened = threading.Event()

    def read() -> None:
        with serial.Serial(ep.serial, 115200, timeout=2.0) as port:
            opened.set()
            while len(received) < len(lines):
                raw = port.readline()
                if not raw:
                    break
                received.append(raw)

    reader = threading.Thread(target=read)
    reader.start()
    # The port is open before the dive's clock starts, as a daemon's would be.
    await asyncio.to_thread(opened.wait, 5)
    go.set()
    await asyncio.to_thread(reader.join, 10)
    stop.set()
    stats = await task
    assert [r.rstrip(b"\r\n") for r in received] == lines
    assert all(r.endswith(b"\r\n") for r in received)
    assert stats.serial_lines == len(lines)


async def test_sonar_head_answers_valid_commands_only(tmp_path: Path) -> None:
    _, packets = _make_dive(tmp_path)
    emu = DiveEmulator(tmp_path, sonar_port=0)
    task, stop, ep = await _start(emu)
    host, port = ep.sonar.rsplit(":", 1)
    reader, writer = await asyncio.open_connection(host, int(port))
    try:
        writer.write(CMD)
        first = await asyncio.wait_for(reader.readexactly(283), 5)
        assert first == packets[0]
        assert decode_return(first).head_angle_deg == -180.0

        bad_range = bytearray(CMD)
        bad_range[3] = 7  # not a range code
        short = CMD[:10] + CMD[11:]  # 26 bytes
        writer.write(bytes(bad_range) + short + b"\x01\x02junk" + CMD)
        second = await asyncio.wait_for(reader.readexactly(283), 5)
        assert second == packets[1]  # the malformed commands were not answered
        # Nothing more is on the way: one valid command, one reply.
        with contextlib.suppress(TimeoutError):
            extra = await asyncio.wait_for(reader.read(1), 0.3)
            assert extra == b""
    finally:
        writer.close()
        stop.set()
        stats = await task
    assert stats.sonar_replies == 2
    assert stats.sonar_commands == 2
    assert stats.sonar_bad_commands == 2
    assert stats.sonar_garbage_bytes == 6
