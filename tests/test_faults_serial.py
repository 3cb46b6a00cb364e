"""Serial faults over a real pty (issue 7, item 1): garbage, bad checksums, over-long and
truncated lines, and a device that vanishes and returns — counted, shown, reconnected, never a
crash; and a recycled ``/dev/pts/N`` that belongs to someone else is never read."""

from __future__ import annotations

import contextlib
import os
import time
import tty
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import pytest
from waiting import take, until

from evls.samples import Line
from evls.sim.emulate import StablePty
from evls.sources.serial import LiveSerial
from evls.wire.nmea import DepthSentence, NmeaError, format_depth, parse_line

pytestmark = pytest.mark.timeout(60)


def sentence(k: int) -> bytes:
    return format_depth(DepthSentence(k, 1000 + 50 * k, 1013.0 + k, 18.0, 0.01 * k, 0)).encode()


def _reasons(lines: list[Line]) -> Counter[str]:
    """What the pipeline's parser makes of the lines: 'ok' or the rejection reason."""
    out: Counter[str] = Counter()
    for ln in lines:
        try:
            parse_line(ln.raw)
        except NmeaError as exc:
            out[exc.reason] += 1
        else:
            out["ok"] += 1
    return out


@contextlib.contextmanager
def _decoy_ptys() -> Iterator[list[tuple[int, int, str]]]:
    """Other programs' terminals (master, slave, path), closed at the end."""
    made: list[tuple[int, int, str]] = []
    try:
        yield made
    finally:
        for master, slave, _ in made:
            for fd in (master, slave):
                with contextlib.suppress(OSError):
                    os.close(fd)


def _open_decoy(made: list[tuple[int, int, str]]) -> str:
    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    path = os.ttyname(slave)
    made.append((master, slave, path))
    return path


# A damaged stream, as a glitching UART delivers it: every fault the parser must count.
GOOD = [sentence(k) for k in range(6)]
BAD_CHECKSUM = GOOD[0][:-2] + (b"00" if GOOD[0][-2:] != b"00" else b"11")
FAULTS = [
    (b"\x00\x93\xffgarbage\x7f", "framing"),
    (BAD_CHECKSUM, "checksum"),
    (b"$" + b"PAVXD,1," * 20, "length"),  # over-long: cut by the splitter, refused by the parser
    (GOOD[1][:25], "framing"),  # truncated: the rest of the line never came
]


async def test_a_device_that_vanishes_and_returns_through_its_stable_link(tmp_path: Path,
                                                                          capsys) -> None:
    dev = StablePty(tmp_path / "serial")
    dev.open()
    first_pty = dev.pty_path
    src = LiveSerial(str(dev.link), stall_s=30.0, reconnect_max_s=1.0)
    with _decoy_ptys() as decoys:
        try:
            async with src:
                await until(lambda: src.status == "connected")
                stream = b""
                for k, (raw, _) in enumerate(FAULTS):
                    stream += GOOD[k] + b"\r\n" + raw + b"\r\n"
                assert dev.write(stream)
                before = await take(src, 2 * len(FAULTS))
                assert dev.write(GOOD[5] + b"\r\n" + b"$PAVXD,0001")  # then a line cut off

                # The cable is pulled mid-line.
                assert [ln.raw for ln in await take(src, 1)] == [GOOD[5]]
                dev.close()
                await until(lambda: src.counters["disconnects"] == 1)
                assert src.status.startswith("reconnecting in ")
                # Meanwhile another program opens a terminal: the kernel gives it the freed
                # number, and it has bytes waiting that are not ours.
                decoy = _open_decoy(decoys)
                os.write(decoys[-1][0], b"$STOLEN*00\r\n" * 50)
                # Absent long enough for the backoff to reach its 1 s cap.
                await until(lambda: src.counters["open_failures"] >= 5)
                assert src.status.startswith("reconnecting in ")

                # ... and it comes back: a new pty behind the same link.
                second_pty = dev.open()
                back = time.monotonic()
                await until(lambda: src.status == "connected")
                reconnect_s = time.monotonic() - back
                assert dev.write(b"".join(g + b"\r\n" for g in GOOD[:3]))
                after = await take(src, 3)
                counters = dict(src.counters)
        finally:
            dev.close()
    assert src.status == "closed"
    got = [ln.raw for ln in before]
    assert got == [x for k, (raw, _) in enumerate(FAULTS) for x in (GOOD[k], raw[:257])]
    assert [ln.raw for ln in after] == GOOD[:3]
    # Every fault is counted by its reason; the partial line at the pull was discarded.
    reasons = _reasons(before + after)
    assert reasons == Counter({"ok": len(FAULTS) + 3, "framing": 2, "checksum": 1, "length": 1})
    assert counters["disconnects"] == 1 and counters["reconnects"] == 1
    assert counters["lines"] == len(before) + 1 + len(after)
    assert counters["dropped"] == 0
    # Not one byte of the other program's terminal was read.
    assert all(b"STOLEN" not in ln.raw for ln in before + after)
    with capsys.disabled():
        print(f"\nserial: {first_pty} vanished, {decoy} taken by another program, back as "
              f"{second_pty}: reading again {reconnect_s * 1000:.0f} ms after "
              f"it returned")


async def test_a_raw_pty_path_is_not_reopened_once_its_number_is_recycled() -> None:
    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    src = LiveSerial(path, reconnect_max_s=0.2)
    with _decoy_ptys() as decoys:
        async with src:
            await until(lambda: src.status == "connected")
            os.write(master, GOOD[0] + b"\r\n")
            assert [ln.raw for ln in await take(src, 1)] == [GOOD[0]]
            os.close(master)
            os.close(slave)
            await until(lambda: src.counters["disconnects"] == 1)
            # Another program's terminals appear; the kernel hands out the lowest free number,
            # so one of them gets ours back.
            for _ in range(4):
                if _open_decoy(decoys) == path:
                    break
            else:
                pytest.skip(f"{path} was not recycled here (another process took it)")
            for decoy_master, _, _ in decoys:
                os.write(decoy_master, b"$STOLEN*00\r\n" * 20)
            failures = src.counters["open_failures"]
            await until(lambda: src.counters["open_failures"] >= failures + 3)
            status = src.status
            counters = dict(src.counters)
    assert "not reopened" in status and "stable link" in status, status
    assert counters["lines"] == 1 and counters["reconnects"] == 0
