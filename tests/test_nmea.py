"""Tests of evls.wire.nmea: framing, exact formats, every rejection reason, fuzzing, splitting."""

from __future__ import annotations

import contextlib
import dataclasses

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from evls.wire.nmea import (
    MAX_LINE_CHARS,
    AttitudeSentence,
    DepthSentence,
    LineSplitter,
    NmeaError,
    checksum,
    format_attitude,
    format_depth,
    frame,
    parse_line,
)

# INTERFACES.md §5, verbatim.
DEPTH_LINE = "$PAVXD,000123,000456789,1113.25,18.42,1.0234,0*4A"
ATTITUDE_LINE = "$PAVXA,000123,000456790,-2.50,1.00,123.45,0.012,-0.003,0.150,0*48"
DEPTH = DepthSentence(seq=123, t_ms=456789, p_mbar=1113.25, temp_c=18.42, depth_m=1.0234, status=0)
ATTITUDE = AttitudeSentence(
    seq=123,
    t_ms=456790,
    roll_deg=-2.5,
    pitch_deg=1.0,
    yaw_deg=123.45,
    p_rad_s=0.012,
    q_rad_s=-0.003,
    r_rad_s=0.150,
    status=0,
)


def _sentence(body: str) -> bytes:
    """A correctly checksummed line around an arbitrary body."""
    return (f"${body}*{checksum(body.encode()):02X}").encode()


# ------------------------------------------------------------------------------------ checksum


@pytest.mark.parametrize(
    ("line", "expected"),
    [
        ("$GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,*47", 0x47),
        ("$INDPT,2.3,0.0*46", 0x46),
        ("$GPHDT,61.7,T*05", 0x05),
        (DEPTH_LINE, 0x4A),
        (ATTITUDE_LINE, 0x48),
    ],
)
def test_checksum_vectors(line: str, expected: int) -> None:
    body = line[1 : line.index("*")]
    assert checksum(body.encode("ascii")) == expected
    assert frame(body) == line


def test_checksum_empty_body_is_zero() -> None:
    assert checksum(b"") == 0


def test_frame_uppercase_hex_no_crlf() -> None:
    assert frame("GPHDT,61.7,T") == "$GPHDT,61.7,T*05"
    line = frame("PAVXD,1")
    assert line[-2:] == line[-2:].upper()
    assert not line.endswith("\n")


@pytest.mark.parametrize("body", ["A*B", "A$B", "A\r", "é"])
def test_frame_rejects_bad_body(body: str) -> None:
    with pytest.raises(ValueError):
        frame(body)


# --------------------------------------------------------------------------- exact formats


def test_interfaces_examples_format_byte_for_byte() -> None:
    assert format_depth(DEPTH) == DEPTH_LINE
    assert format_attitude(ATTITUDE) == ATTITUDE_LINE


def test_interfaces_examples_parse() -> None:
    assert parse_line(DEPTH_LINE.encode() + b"\r\n") == DEPTH
    assert parse_line(ATTITUDE_LINE.encode() + b"\r\n") == ATTITUDE
    assert parse_line(DEPTH_LINE.encode()) == DEPTH  # without CR/LF
    assert parse_line(bytearray(DEPTH_LINE.encode() + b"\n")) == DEPTH


def test_format_zero_padding_and_hex_status() -> None:
    s = DepthSentence(seq=7, t_ms=42, p_mbar=0.0, temp_c=-1.005, depth_m=-0.00001, status=0xAB)
    line = format_depth(s)
    assert line.startswith("$PAVXD,000007,000000042,0.00,")
    assert ",AB*" in line
    # Ten-digit t_ms (above 10^9) and 5-digit seq still fit the fixed formats.
    big = dataclasses.replace(ATTITUDE, seq=65535, t_ms=2**32 - 1, status=0xFF)
    assert ",065535,4294967295," in format_attitude(big)


def test_lowercase_checksum_accepted() -> None:
    assert parse_line(DEPTH_LINE[:-2].encode() + b"4a") == DEPTH


@pytest.mark.parametrize(
    "bad",
    [
        dataclasses.replace(DEPTH, seq=-1),
        dataclasses.replace(DEPTH, seq=65536),
        dataclasses.replace(DEPTH, t_ms=2**32),
        dataclasses.replace(DEPTH, status=256),
        dataclasses.replace(DEPTH, p_mbar=float("nan")),
        dataclasses.replace(DEPTH, depth_m=float("inf")),
        dataclasses.replace(DEPTH, p_mbar=1e70),  # longer than 80 characters
    ],
)
def test_format_refuses_what_parse_would_reject(bad: DepthSentence) -> None:
    with pytest.raises(ValueError):
        format_depth(bad)


# ----------------------------------------------------------------------- rejection reasons


@pytest.mark.parametrize(
    ("raw", "reason", "match"),
    [
        (b"", "framing", "empty"),
        (b"\r\n", "framing", "empty"),
        (DEPTH_LINE[1:].encode(), "framing", "start with"),
        (DEPTH_LINE[:-3].encode(), "framing", "no '\\*'"),
        (DEPTH_LINE.encode() + b"*4A", "framing", "'\\*' characters"),
        (DEPTH_LINE[:-1].encode(), "framing", "two hex digits"),
        (DEPTH_LINE[:-2].encode() + b"G0", "framing", "two hex digits"),
        (DEPTH_LINE.encode() + b"0", "framing", "two hex digits"),
        (DEPTH_LINE.replace("1113", "11\x0713").encode(), "framing", "non-printable byte 0x07"),
        (DEPTH_LINE.replace("1113", "11\xff13", 1).encode("latin-1"), "framing", "0xFF"),
        (_sentence("PAVXD,1,2$PAVXD,3"), "framing", "'\\$' inside"),
        (DEPTH_LINE[:-2].encode() + b"4B", "checksum", "checksum mismatch: got 4B, computed 4A"),
        (DEPTH_LINE[:-2].encode() + b"4b", "checksum", "got 4B, computed 4A"),
        (_sentence("GPHDT,61.7,T"), "unknown", "GPHDT"),
        (_sentence("PAVXZ,1,2"), "unknown", "PAVXZ"),
        (_sentence("PAVXD,1,2,3.0,4.0,5.0"), "fields", "PAVXD needs 6 data fields, got 5"),
        (_sentence("PAVXD,1,2,3.0,4.0,5.0,0,0"), "fields", "got 7"),
        (_sentence("PAVXA,1,2,3,4,5,6,7,8"), "fields", "PAVXA needs 9 data fields, got 8"),
        (_sentence("PAVXD"), "fields", "got 0"),
        (b"$" + b"A" * 80 + b"*00", "length", "84 characters"),
        (_sentence("PAVXD,65536,2,3.0,4.0,5.0,0"), "value", "seq"),
        (_sentence("PAVXD,-1,2,3.0,4.0,5.0,0"), "value", "seq"),
        (_sentence("PAVXD,,2,3.0,4.0,5.0,0"), "value", "seq"),
        (_sentence("PAVXD,1_0,2,3.0,4.0,5.0,0"), "value", "seq"),
        (_sentence("PAVXD,1,4294967296,3.0,4.0,5.0,0"), "value", "t_ms"),
        (_sentence("PAVXD,1, 2,3.0,4.0,5.0,0"), "value", "t_ms"),
        (_sentence("PAVXD,1,2,abc,4.0,5.0,0"), "value", "p_mbar"),
        (_sentence("PAVXD,1,2,nan,4.0,5.0,0"), "value", "p_mbar"),
        (_sentence("PAVXD,1,2,3.0,inf,5.0,0"), "value", "temp_c"),
        (_sentence("PAVXD,1,2,3.0,4.0,1e3,0"), "value", "depth_m"),
        (_sentence("PAVXD,1,2,3.0,4.0,,0"), "value", "depth_m"),
        (_sentence("PAVXD,1,2,3.0,4.0,5.0,100"), "value", "status"),
        (_sentence("PAVXD,1,2,3.0,4.0,5.0,0x1"), "value", "status"),
        (_sentence("PAVXD,1,2,3.0,4.0,5.0,"), "value", "status"),
        (_sentence("PAVXA,1,2,3,4,5,6,7,--8,0"), "value", "r_rad_s"),
    ],
)
def test_rejection_reasons(raw: bytes, reason: str, match: str) -> None:
    with pytest.raises(NmeaError, match=match) as info:
        parse_line(raw)
    assert info.value.reason == reason
    assert isinstance(info.value, ValueError)


def test_longest_legal_line_is_accepted() -> None:
    # 80 characters without CRLF (82 with) is the NMEA limit.
    s = AttitudeSentence(65535, 2**32 - 1, -1234.56, -89.99, 359.99, -100.0, -100.0, -100.0, 0xFF)
    line = format_attitude(s)
    assert len(line) == MAX_LINE_CHARS
    assert parse_line(line.encode() + b"\r\n") == s
    with pytest.raises(ValueError, match="81 characters"):
        format_attitude(dataclasses.replace(s, roll_deg=-12345.67))
    longer = line.replace("-1234.56", "-12345.60")  # 81 characters: rejected even if well formed
    body = longer[1 : longer.index("*")]
    with pytest.raises(NmeaError) as info:
        parse_line(frame(body).encode())
    assert info.value.reason == "length"


def test_lenient_number_forms() -> None:
    # Widths are not enforced on input and decimals may omit digits on one side of the point.
    s = parse_line(_sentence("PAVXD,5,17,+1013.,.5,-0.25,a"))
    assert s == DepthSentence(5, 17, 1013.0, 0.5, -0.25, 0xA)


# -------------------------------------------------------------------------------- round trip

_u16 = st.integers(0, 0xFFFF)
_u32 = st.integers(0, 2**32 - 1)
_status = st.integers(0, 0xFF)


def _fl(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


# Ranges chosen so the widest case still fits 80 characters (see test_longest_legal_line...).
_depths = st.builds(
    DepthSentence, _u16, _u32, _fl(0, 40000), _fl(-40, 100), _fl(-100, 400), _status
)
_attitudes = st.builds(
    AttitudeSentence,
    _u16,
    _u32,
    _fl(-180, 180),
    _fl(-90, 90),
    _fl(0, 360),
    _fl(-100, 100),
    _fl(-100, 100),
    _fl(-100, 100),
    _status,
)


def _as_printed(s: DepthSentence | AttitudeSentence) -> DepthSentence | AttitudeSentence:
    """The sentence with every float rounded to the precision it is printed with."""
    if isinstance(s, DepthSentence):
        return dataclasses.replace(
            s,
            p_mbar=float(f"{s.p_mbar:.2f}"),
            temp_c=float(f"{s.temp_c:.2f}"),
            depth_m=float(f"{s.depth_m:.4f}"),
        )
    return dataclasses.replace(
        s,
        roll_deg=float(f"{s.roll_deg:.2f}"),
        pitch_deg=float(f"{s.pitch_deg:.2f}"),
        yaw_deg=float(f"{s.yaw_deg:.2f}"),
        p_rad_s=float(f"{s.p_rad_s:.3f}"),
        q_rad_s=float(f"{s.q_rad_s:.3f}"),
        r_rad_s=float(f"{s.r_rad_s:.3f}"),
    )


@settings(max_examples=10000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.one_of(_depths, _attitudes), st.sampled_from([b"", b"\n", b"\r\n"]))
def test_round_trip(s: DepthSentence | AttitudeSentence, ending: bytes) -> None:
    line = format_depth(s) if isinstance(s, DepthSentence) else format_attitude(s)
    assert len(line) <= MAX_LINE_CHARS
    assert parse_line(line.encode("ascii") + ending) == _as_printed(s)


@settings(max_examples=10000, deadline=None)
@given(st.binary(max_size=120))
def test_random_bytes_only_raise_nmea_error(raw: bytes) -> None:
    try:
        parse_line(raw)
    except NmeaError as e:
        assert e.reason in {"framing", "checksum", "fields", "value", "length", "unknown"}


_ALPHABET = "$*,.-+0123456789ABCDEFabcdefPAVXDnix \r\n\x00\x7f"


@settings(max_examples=2000, deadline=None)
@given(st.text(alphabet=_ALPHABET, max_size=90), st.booleans())
def test_near_miss_text_only_raises_nmea_error(body: str, fix_checksum: bool) -> None:
    # Random bodies are almost never valid; with a correct checksum they get past framing and
    # exercise the field parsers, which is where a stray exception would hide.
    raw = body.encode("latin-1")
    if fix_checksum:
        inner = raw.replace(b"*", b"")
        raw = b"$" + inner + b"*" + f"{checksum(inner):02X}".encode()
    with contextlib.suppress(NmeaError):
        parse_line(raw)


@pytest.mark.parametrize("line", [DEPTH_LINE, ATTITUDE_LINE])
def test_every_single_byte_corruption_detected_or_harmless(line: str) -> None:
    # Exhaustive: every position x every other byte value (about 17,000 lines per sentence).
    original = line.encode()
    accepted = []
    for i in range(len(original)):
        for value in range(256):
            if value == original[i]:
                continue
            raw = original[:i] + bytes([value]) + original[i + 1 :]
            try:
                parse_line(raw)
            except NmeaError:
                continue
            accepted.append((i, value))
    # The only single-byte change that still parses is a checksum letter written in lower case
    # (the XOR checksum catches every single-byte change of the body).
    assert all(i >= len(original) - 2 and chr(v).upper() == line[i] for i, v in accepted)
    assert len(accepted) == sum(c in "ABCDEF" for c in line[-2:])


# ------------------------------------------------------------------------------- LineSplitter


def test_splitter_basic() -> None:
    sp = LineSplitter()
    assert sp.feed(b"$A*00\r\n$B") == [b"$A*00"]
    assert sp.feed(b"*01\n\r\n\n$C*02\r") == [b"$B*01"]
    assert sp.feed(b"\n") == [b"$C*02"]
    assert sp.counters == {"lines": 3, "overlong": 0}


def test_splitter_overlong_cut_and_rest_discarded() -> None:
    sp = LineSplitter(max_len=10)
    out = sp.feed(b"0123456789ABCDEF")
    assert out == [b"0123456789A"]  # max_len + 1 bytes: visibly over-long
    assert sp.feed(b"GHIJ\r\nok\n") == [b"ok"]
    assert sp.counters["overlong"] == 1
    # Exactly max_len bytes is fine; max_len + 1 (the CR counts) is not.
    assert sp.feed(b"0123456789\n") == [b"0123456789"]
    assert sp.feed(b"0123456789\r\n") == [b"0123456789\r"]
    assert sp.counters["overlong"] == 2


def test_splitter_overlong_line_is_rejected_by_parser() -> None:
    sp = LineSplitter()
    (line,) = sp.feed(b"$" + b"7" * 1000 + b"\r\n")
    assert len(line) == sp.max_len + 1
    with pytest.raises(NmeaError) as info:
        parse_line(line)
    assert info.value.reason == "length"


def test_splitter_reset_drops_partial() -> None:
    sp = LineSplitter()
    sp.feed(b"$PAVXD,00")
    sp.reset()
    assert sp.feed(b"$X*58\n") == [b"$X*58"]


def test_splitter_rejects_bad_max_len() -> None:
    with pytest.raises(ValueError):
        LineSplitter(max_len=0)


_stream_parts = st.lists(
    st.one_of(
        st.sampled_from([DEPTH_LINE.encode(), ATTITUDE_LINE.encode(), b"", b"\r", b"\n", b"\r\n"]),
        st.binary(max_size=40),
        st.just(b"x" * 300),
    ),
    max_size=30,
)


@settings(max_examples=500, deadline=None)
@given(_stream_parts, st.data())
def test_splitter_independent_of_chunking(parts: list[bytes], data: st.DataObject) -> None:
    stream = b"".join(parts)
    whole = LineSplitter(max_len=100)
    expected = whole.feed(stream)
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=20)))
    chunked = LineSplitter(max_len=100)
    got: list[bytes] = []
    for a, b in zip([0, *cuts], [*cuts, len(stream)], strict=True):
        got += chunked.feed(stream[a:b])
    assert got == expected
    assert chunked.counters == whole.counters
    bytewise = LineSplitter(max_len=100)
    got = [line for i in range(len(stream)) for line in bytewise.feed(stream[i : i + 1])]
    assert got == expected
    # Reference: split on LF, drop one CR, skip empties, cut over-long lines at max_len + 1.
    segments = stream.split(b"\n")
    ref = []
    for seg in segments[:-1]:
        if len(seg) > 100:
            ref.append(seg[:101])
        elif seg.removesuffix(b"\r"):
            ref.append(seg.removesuffix(b"\r"))
    if len(segments[-1]) > 100:  # unterminated, but already over-long
        ref.append(segments[-1][:101])
    assert expected == ref


def test_splitter_feeds_parser_end_to_end() -> None:
    stream = (DEPTH_LINE + "\r\n" + "garbage\r\n" + ATTITUDE_LINE + "\r\n").encode()
    sp = LineSplitter()
    ok, bad = [], 0
    for i in range(0, len(stream), 7):
        for line in sp.feed(stream[i : i + 7]):
            try:
                ok.append(parse_line(line))
            except NmeaError:
                bad += 1
    assert ok == [DEPTH, ATTITUDE]
    assert bad == 1
