"""Sonar faults (issue 7, item 2): a real TCP head that splits, merges and garbles its replies,
drops the link mid-packet, stops answering, answers slowly — the client resyncs, times out and
reconnects, and every byte it read replays to exactly the good replies; plus the packet parser
fuzzed with 10,000 streams."""

from __future__ import annotations

import asyncio
import random

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from tcp_peer import LocalServer
from waiting import until

from evls.config import SonarConfig
from evls.samples import Chunk
from evls.sources.sonar import LiveSonar, switch_command
from evls.wire.imagenex import (
    IMX_LEN,
    ReturnStreamParser,
    SonarReturn,
    SwitchCommand,
    decode_return,
    encode_return,
)

pytestmark = pytest.mark.timeout(60)

CFG = SonarConfig()


def _ret(k: int, kind: str = "IMX") -> SonarReturn:
    imx = kind == "IMX"
    return SonarReturn(kind=kind, head_id=0, accepted=True, range_error=False,  # type: ignore[arg-type]
                       frequency_error=False, internal_error=False, calibration_error=False,
                       head_angle_deg=round(-180 + 0.9 * k, 1), clockwise=True, range_code=50,
                       range_m=5.0, profile_range_m=1.0 + 0.0005 * k,
                       data_bytes=250 if imx else 0, roll_deg=0.5, pitch_deg=-0.25,
                       roll_accel=0.0, pitch_accel=0.0,
                       echoes=bytes((k + i) % 200 for i in range(250)) if imx else b"")


RETURNS = [_ret(k, "IPX" if k % 5 == 4 else "IMX") for k in range(40)]
PACKETS = [encode_return(r) for r in RETURNS]
EXPECTED = [decode_return(p) for p in PACKETS]  # as quantised on the wire


class _ScriptedHead(LocalServer):
    """An 831L stand-in on a real socket that answers each command as its script says.

    Actions: ``ok`` (one write), ``split`` (several writes, 5 ms apart), ``merged`` (this reply
    and the next in one write), ``garbage`` (junk, then the reply), ``slow`` (trickled over
    ``slow_s``, inside the client's timeout), ``drop`` (half a reply, then the link is cut),
    ``silent`` (no answer at all). After the script the head goes quiet.
    """

    def __init__(self, script: list[str], slow_s: float) -> None:
        self.script = list(script)
        self.slow_s = slow_s
        self.next = 0  # index of the next reply to send
        self.complete: list[int] = []  # replies sent whole, in order
        self.connections = 0
        self.commands = 0
        super().__init__()

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.connections += 1
        rng = random.Random(self.connections)
        try:
            while True:
                SwitchCommand.parse(await reader.readexactly(27))  # malformed: fail loudly
                self.commands += 1
                action = self.script.pop(0) if self.script else "silent"
                packet = PACKETS[self.next]
                if action == "silent":
                    continue  # the head ignores this command
                if action == "drop":
                    writer.write(packet[: len(packet) // 2])
                    await writer.drain()
                    writer.close()
                    self.next += 1
                    return
                self.next += 1
                self.complete.append(self.next - 1)
                if action == "merged":
                    packet += PACKETS[self.next]
                    self.complete.append(self.next)
                    self.next += 1
                elif action == "garbage":
                    packet = b"\x00IM\xfcgarbage IPX\x01" + packet
                if action in ("split", "slow"):
                    cuts = sorted(rng.sample(range(1, len(packet)), 6))
                    pieces = [packet[a:b] for a, b in zip([0, *cuts], [*cuts, len(packet)],
                                                          strict=True)]
                    pause = 0.005 if action == "split" else self.slow_s / len(pieces)
                    for piece in pieces:
                        writer.write(piece)
                        await writer.drain()
                        await asyncio.sleep(pause)
                else:
                    writer.write(packet)
                    await writer.drain()
        except (asyncio.IncompleteReadError, ConnectionError):
            pass
        finally:
            writer.close()



async def test_a_misbehaving_head_is_survived_and_every_good_reply_recorded() -> None:
    script = ["ok", "split", "merged", "garbage", "slow", "drop", "ok", "silent", "split",
              "garbage", "merged", "drop", "slow", "ok", "silent", "ok"]
    whole = sum({"merged": 2, "drop": 0, "silent": 0}.get(a, 1) for a in script)
    head = _ScriptedHead(script, slow_s=0.3)
    await head.start()
    src = LiveSonar(f"127.0.0.1:{head.port}", switch_command(CFG), timeout_s=0.6,
                    reconnect_max_s=0.3)
    chunks: list[Chunk] = []
    try:
        async with src:
            async def collect() -> None:
                async for chunk in src:
                    chunks.append(chunk)
                    if src.counters["returns"] == whole:
                        break
            await asyncio.wait_for(collect(), 30)
            counters = dict(src.counters)
    finally:
        await head.stop()
    # Two drops and two silences: four reconnects; the silences are timeouts.
    assert head.connections == 5
    assert counters["reconnects"] == 4
    assert counters["timeouts"] == 2
    assert counters["bad_packets"] >= 2  # the two half replies
    assert counters["returns"] == len(head.complete) == whole
    # The recording (every chunk read) replays, through one parser as the pipeline runs it,
    # to exactly the replies that were sent whole.
    parser = ReturnStreamParser()
    replayed = [r for c in chunks for _, r in parser.feed(c.t, c.data)]
    assert replayed == [EXPECTED[i] for i in head.complete]


async def test_a_head_that_answers_slowly_but_in_time_is_not_timed_out() -> None:
    head = _ScriptedHead(["slow"] * 4, slow_s=0.25)
    await head.start()
    src = LiveSonar(f"127.0.0.1:{head.port}", switch_command(CFG), timeout_s=1.0)
    try:
        async with src:
            await until(lambda: src.counters["returns"] == 4)
            counters = dict(src.counters)
    finally:
        await head.stop()
    assert counters["timeouts"] == counters["reconnects"] == counters["bad_packets"] == 0
    assert head.connections == 1


# ----------------------------------------------------------------------- fuzzing the parser

# Junk without the byte 'I' cannot start a false packet, so around it every valid packet must
# come out whole and in order, however the stream is cut.
_junk = st.binary(max_size=40).map(lambda b: b.replace(b"I", b"i"))
_cases = st.lists(st.tuples(_junk, st.integers(0, len(PACKETS) - 1)), max_size=6)


@settings(max_examples=10_000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_cases, st.lists(st.integers(1, 7 * (40 + IMX_LEN)), max_size=8), st.binary(max_size=40))
def test_stream_parser_fuzz_valid_packets_round_trip(
        cases: list[tuple[bytes, int]], cuts: list[int], tail: bytes) -> None:
    stream = b"".join(junk + PACKETS[i] for junk, i in cases) + tail
    bounds = sorted({c for c in cuts if c < len(stream)})
    chunks = [stream[a:b] for a, b in zip([0, *bounds], [*bounds, len(stream)], strict=True)]
    parser = ReturnStreamParser()
    got = [r for k, c in enumerate(chunks) for _, r in parser.feed(float(k), c)]
    assert got == [EXPECTED[i] for _, i in cases]
    assert parser.packets_ok == len(cases)
    assert parser.pending < IMX_LEN
