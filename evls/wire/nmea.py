"""NMEA-0183-framed depth and attitude sentences of the vehicle's serial line (INTERFACES.md §5).

Two proprietary sentences, one per line, each at most 82 characters including ``$`` and CRLF::

    $PAVXD,<seq>,<t_ms>,<p_mbar>,<temp_C>,<depth_m>,<status>*hh
    $PAVXA,<seq>,<t_ms>,<roll_deg>,<pitch_deg>,<yaw_deg>,<p>,<q>,<r>,<status>*hh

The ``*hh`` checksum is mandatory here (it is optional in NMEA 0183): the XOR of every byte strictly
between ``$`` and ``*``, written as two hex digits.

This module is a pure codec: no I/O, no clocks, no threads. :func:`parse_line` is meant to be fed
untrusted bytes straight off a UART and raises nothing but :class:`NmeaError`, so the caller can
count and drop bad lines with a single ``except``. :class:`LineSplitter` turns the raw byte stream
into lines.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from functools import reduce
from operator import xor
from typing import Final, Literal

__all__ = [
    "MAX_LINE_CHARS",
    "AttitudeSentence",
    "BytesLike",
    "DepthSentence",
    "LineSplitter",
    "NmeaError",
    "NmeaErrorReason",
    "checksum",
    "format_attitude",
    "format_depth",
    "frame",
    "parse_line",
]

#: Longest sentence without its CR/LF: NMEA 0183 allows 82 characters *including* ``$`` and CRLF.
MAX_LINE_CHARS: Final = 80

NmeaErrorReason = Literal["framing", "checksum", "fields", "value", "length", "unknown"]

#: What the parsers accept.
BytesLike = bytes | bytearray | memoryview

_DEPTH_ID: Final = "PAVXD"
_ATTITUDE_ID: Final = "PAVXA"
_DEPTH_FIELDS: Final = 6
_ATTITUDE_FIELDS: Final = 9
_SEQ_MAX: Final = 0xFFFF
_T_MS_MAX: Final = 0xFFFF_FFFF
_STATUS_MAX: Final = 0xFF

# Bytes 0x20..0x7E. ``bytes.translate(None, _PRINTABLE)`` deletes them, so whatever is left over is
# a non-printable byte; that is one C-level pass instead of a Python loop over the line.
_PRINTABLE: Final = bytes(range(0x20, 0x7F))
_HEX_DIGITS: Final = frozenset("0123456789abcdefABCDEF")
# Strict on purpose: int() and float() also accept "+1", " 1", "1_0", "0x1F", "1e3", "nan" and
# "inf", none of which the vehicle ever sends, so a line containing them is corrupt.
_UINT_RE: Final = re.compile(r"[0-9]+")
_DECIMAL_RE: Final = re.compile(r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)")


class NmeaError(ValueError):
    """A line that is not a valid PAVXD/PAVXA sentence.

    Attributes:
        reason: Short machine-readable category, for per-cause counters: ``"framing"`` (no ``$``,
            no or malformed ``*hh``, non-printable bytes, empty line), ``"checksum"`` (``hh`` does
            not match), ``"fields"`` (wrong number of fields for the sentence id), ``"value"`` (a
            field does not parse or is out of range), ``"length"`` (longer than 80 characters
            without CR/LF), ``"unknown"`` (a sentence id other than PAVXD/PAVXA).
    """

    def __init__(self, reason: NmeaErrorReason, message: str) -> None:
        super().__init__(message)
        self.reason: NmeaErrorReason = reason


@dataclass(frozen=True, slots=True)
class DepthSentence:
    """One ``$PAVXD`` depth sentence, as sent by the vehicle.

    Attributes:
        seq: Per-sentence counter, 0..65535, wraps (gaps reveal dropped lines).
        t_ms: Vehicle clock, milliseconds since boot, 0..2^32-1, wraps.
        p_mbar: Absolute pressure, mbar. EVLS derives depth from this, not from ``depth_m``.
        temp_c: Water temperature, °C.
        depth_m: The vehicle's own depth estimate, m, positive down (display and cross-check only).
        status: Bit field 0..0xFF, 0 = OK; bit0 sensor fault, bit1 stale, bit2 not calibrated.
    """

    seq: int
    t_ms: int
    p_mbar: float
    temp_c: float
    depth_m: float
    status: int


@dataclass(frozen=True, slots=True)
class AttitudeSentence:
    """One ``$PAVXA`` attitude sentence, in the vehicle's FRD/NED convention, as received.

    The values are kept exactly as received: roll positive starboard down, pitch positive bow up,
    yaw clockwise from north (0..360°), body rates about the forward-right-down axes. Conversion to
    REP-103 (``roll_flu = roll``, ``pitch_flu = -pitch``, ``yaw_flu = -yaw + offset``) is the
    consumer's job, not the codec's.

    Attributes:
        seq: Per-sentence counter, 0..65535, wraps.
        t_ms: Vehicle clock, milliseconds since boot, 0..2^32-1, wraps.
        roll_deg: Roll, degrees, positive starboard down (FRD).
        pitch_deg: Pitch, degrees, positive bow up (FRD).
        yaw_deg: Yaw/heading, degrees, clockwise from north (NED), nominally 0..360.
        p_rad_s: Roll rate about body forward, rad/s.
        q_rad_s: Pitch rate about body right, rad/s.
        r_rad_s: Yaw rate about body down, rad/s.
        status: Bit field 0..0xFF, 0 = OK; bit0 sensor fault, bit1 stale, bit2 not calibrated.
    """

    seq: int
    t_ms: int
    roll_deg: float
    pitch_deg: float
    yaw_deg: float
    p_rad_s: float
    q_rad_s: float
    r_rad_s: float
    status: int


def checksum(body: bytes) -> int:
    """NMEA checksum of a sentence body.

    Args:
        body: The bytes strictly between ``$`` and ``*`` (neither delimiter included).

    Returns:
        The 8-bit XOR of all bytes of ``body``, 0..255.
    """
    return reduce(xor, body, 0)


def frame(body: str) -> str:
    """Wrap a sentence body into ``$<body>*HH``.

    Args:
        body: Printable ASCII text without ``$``, ``*``, CR or LF, e.g. ``"PAVXD,000123,..."``.

    Returns:
        ``"$" + body + "*HH"`` with ``HH`` the checksum in uppercase hex. No CR/LF is appended:
        line endings belong to the transport.

    Raises:
        ValueError: If ``body`` is not printable ASCII or contains ``$`` or ``*``.
    """
    raw = body.encode("ascii")  # UnicodeEncodeError is a ValueError
    if raw.translate(None, _PRINTABLE) or b"$" in raw or b"*" in raw:
        raise ValueError(f"NMEA body must be printable ASCII without '$' or '*': {body!r}")
    return f"${body}*{checksum(raw):02X}"


def _check_uint(name: str, value: int, maximum: int) -> None:
    if not 0 <= value <= maximum:
        raise ValueError(f"{name} = {value} is outside 0..{maximum}")


def _check_finite(name: str, value: float) -> None:
    if not math.isfinite(value):
        raise ValueError(f"{name} = {value} is not finite")


def _finish(body: str) -> str:
    line = frame(body)
    # Refuse to emit what parse_line would reject, so every formatted line round-trips.
    if len(line) > MAX_LINE_CHARS:
        raise ValueError(f"sentence is {len(line)} characters, maximum is {MAX_LINE_CHARS}: {line}")
    return line


def format_depth(s: DepthSentence) -> str:
    """Format a depth sentence exactly as INTERFACES.md §5 prescribes.

    ``seq`` is ``%06d``, ``t_ms`` ``%09d``, pressure (mbar) and temperature (°C) ``%.2f``, depth (m)
    ``%.4f``, status ``%X``.

    Args:
        s: The sentence to format.

    Returns:
        ``$PAVXD,...*HH`` without CR/LF, e.g. ``$PAVXD,000123,000456789,1113.25,18.42,1.0234,0*4A``.

    Raises:
        ValueError: If an integer field is out of range, a float is not finite, or the line would be
            longer than 80 characters.
    """
    _check_uint("seq", s.seq, _SEQ_MAX)
    _check_uint("t_ms", s.t_ms, _T_MS_MAX)
    _check_uint("status", s.status, _STATUS_MAX)
    for name, value in (("p_mbar", s.p_mbar), ("temp_c", s.temp_c), ("depth_m", s.depth_m)):
        _check_finite(name, value)
    return _finish(
        f"{_DEPTH_ID},{s.seq:06d},{s.t_ms:09d},{s.p_mbar:.2f},{s.temp_c:.2f},{s.depth_m:.4f},"
        f"{s.status:X}"
    )


def format_attitude(s: AttitudeSentence) -> str:
    """Format an attitude sentence exactly as INTERFACES.md §5 prescribes.

    ``seq`` is ``%06d``, ``t_ms`` ``%09d``, angles (degrees) ``%.2f``, rates (rad/s) ``%.3f``,
    status ``%X``.

    Args:
        s: The sentence to format (FRD/NED values, as the vehicle reports them).

    Returns:
        ``$PAVXA,...*HH`` without CR/LF.

    Raises:
        ValueError: If an integer field is out of range, a float is not finite, or the line would be
            longer than 80 characters.
    """
    _check_uint("seq", s.seq, _SEQ_MAX)
    _check_uint("t_ms", s.t_ms, _T_MS_MAX)
    _check_uint("status", s.status, _STATUS_MAX)
    for name, value in (
        ("roll_deg", s.roll_deg),
        ("pitch_deg", s.pitch_deg),
        ("yaw_deg", s.yaw_deg),
        ("p_rad_s", s.p_rad_s),
        ("q_rad_s", s.q_rad_s),
        ("r_rad_s", s.r_rad_s),
    ):
        _check_finite(name, value)
    return _finish(
        f"{_ATTITUDE_ID},{s.seq:06d},{s.t_ms:09d},"
        f"{s.roll_deg:.2f},{s.pitch_deg:.2f},{s.yaw_deg:.2f},"
        f"{s.p_rad_s:.3f},{s.q_rad_s:.3f},{s.r_rad_s:.3f},{s.status:X}"
    )


def _parse_uint(name: str, text: str, maximum: int) -> int:
    if not _UINT_RE.fullmatch(text):
        raise NmeaError("value", f"{name} {text!r} is not a decimal integer")
    value = int(text)
    if value > maximum:
        raise NmeaError("value", f"{name} {text!r} is outside 0..{maximum}")
    return value


def _parse_status(text: str) -> int:
    if not text or not _HEX_DIGITS.issuperset(text):
        raise NmeaError("value", f"status {text!r} is not a hex number")
    value = int(text, 16)
    if value > _STATUS_MAX:
        raise NmeaError("value", f"status {text!r} is outside 0..{_STATUS_MAX:X}")
    return value


def _parse_float(name: str, text: str) -> float:
    if not _DECIMAL_RE.fullmatch(text):
        raise NmeaError("value", f"{name} {text!r} is not a decimal number")
    value = float(text)
    # Cannot trigger within 80 characters, but it keeps the "floats finite" promise unconditional.
    if not math.isfinite(value):
        raise NmeaError("value", f"{name} {text!r} is not finite")
    return value


_DEPTH_FLOATS: Final = ("p_mbar", "temp_c", "depth_m")
_ATTITUDE_FLOATS: Final = ("roll_deg", "pitch_deg", "yaw_deg", "p_rad_s", "q_rad_s", "r_rad_s")


def parse_line(raw: BytesLike) -> DepthSentence | AttitudeSentence:
    """Parse one received line into a sentence.

    Checks, in this order: not empty; at most 80 characters once trailing CR/LF are stripped
    (NMEA's 82 including CRLF); printable ASCII only; leading ``$``; exactly one ``*``, followed by
    exactly two hex digits (either case); checksum; sentence id PAVXD or PAVXA; field count (6 or 9
    data fields); every field: seq 0..65535, t_ms 0..2^32-1 (decimal digits only), floats plain
    decimals (no exponent, nan or inf), status hex 0..FF.

    Args:
        raw: One line as received, with or without its trailing CR/LF. Any bytes are accepted.

    Returns:
        A :class:`DepthSentence` or :class:`AttitudeSentence` with the values as sent (units as on
        the wire: mbar, °C, m, degrees, rad/s).

    Raises:
        NmeaError: For any line that is not a valid sentence; ``reason`` tells why. Nothing else is
            ever raised for a ``bytes`` input.
    """
    line = bytes(raw).rstrip(b"\r\n")
    if not line:
        raise NmeaError("framing", "empty line")
    if len(line) > MAX_LINE_CHARS:
        raise NmeaError(
            "length", f"line is {len(line)} characters, maximum is {MAX_LINE_CHARS} without CR/LF"
        )
    bad = line.translate(None, _PRINTABLE)
    if bad:
        col = line.index(bad[:1])
        raise NmeaError("framing", f"non-printable byte 0x{bad[0]:02X} at column {col}")
    text = line.decode("ascii")  # cannot fail: printable ASCII was checked above
    if text[0] != "$":
        raise NmeaError("framing", f"line does not start with '$': {text[:12]!r}")
    stars = text.count("*")
    if stars != 1:
        what = "no '*' before the checksum" if stars == 0 else f"{stars} '*' characters, expected 1"
        raise NmeaError("framing", what)
    star = text.index("*")
    given = text[star + 1 :]
    if len(given) != 2 or not _HEX_DIGITS.issuperset(given):
        raise NmeaError("framing", f"'*' must be followed by exactly two hex digits, got {given!r}")
    body = text[1:star]
    if "$" in body:
        raise NmeaError("framing", "'$' inside the sentence (two sentences run together?)")
    computed = checksum(line[1:star])
    if int(given, 16) != computed:
        raise NmeaError(
            "checksum", f"checksum mismatch: got {given.upper()}, computed {computed:02X}"
        )

    fields = body.split(",")
    sid, data = fields[0], fields[1:]
    if sid == _DEPTH_ID:
        expected = _DEPTH_FIELDS
    elif sid == _ATTITUDE_ID:
        expected = _ATTITUDE_FIELDS
    else:
        raise NmeaError("unknown", f"unknown sentence id {sid!r} (expected PAVXD or PAVXA)")
    if len(data) != expected:
        raise NmeaError("fields", f"{sid} needs {expected} data fields, got {len(data)}")

    seq = _parse_uint("seq", data[0], _SEQ_MAX)
    t_ms = _parse_uint("t_ms", data[1], _T_MS_MAX)
    status = _parse_status(data[-1])
    if sid == _DEPTH_ID:
        p, temp, depth = (
            _parse_float(n, v) for n, v in zip(_DEPTH_FLOATS, data[2:-1], strict=True)
        )
        return DepthSentence(seq, t_ms, p, temp, depth, status)
    roll, pitch, yaw, p_rate, q_rate, r_rate = (
        _parse_float(n, v) for n, v in zip(_ATTITUDE_FLOATS, data[2:-1], strict=True)
    )
    return AttitudeSentence(seq, t_ms, roll, pitch, yaw, p_rate, q_rate, r_rate, status)


class LineSplitter:
    """Incremental byte stream → lines, robust to a stream with no line endings.

    Lines end at LF; one CR right before the LF is dropped (CRLF and bare LF both work). Empty lines
    are skipped. A line whose bytes before the LF (CR included) exceed ``max_len`` is not buffered
    without bound: as soon as it passes ``max_len`` its first ``max_len + 1`` bytes are returned as
    one over-long line, so the caller's parser rejects and counts it, and everything up to the next
    LF is discarded. The output does not depend on how the stream is split into chunks.

    Attributes:
        max_len: Longest line, bytes, kept whole. Should be ≥ 82 so that valid sentences fit;
            returned over-long lines are ``max_len + 1`` bytes long.
        counters: ``{"lines": n, "overlong": n}``: complete non-empty lines returned, and how many
            of them were cut for being over-long.
    """

    def __init__(self, max_len: int = 256) -> None:
        """Create a splitter.

        Args:
            max_len: Longest line kept whole, bytes (≥ 1).

        Raises:
            ValueError: If ``max_len`` < 1.
        """
        if max_len < 1:
            raise ValueError(f"max_len must be >= 1, got {max_len}")
        self.max_len = max_len
        self.counters: dict[str, int] = {"lines": 0, "overlong": 0}
        self._buf = bytearray()
        self._discarding = False

    def reset(self) -> None:
        """Forget a partial line (e.g. after the port was reopened). Counters are kept."""
        self._buf.clear()
        self._discarding = False

    def feed(self, data: BytesLike) -> list[bytes]:
        """Add received bytes and return the lines they complete.

        Args:
            data: The next chunk of the stream, any length.

        Returns:
            Complete lines in order, without CR/LF, empty lines skipped; an over-long line appears
            as its first ``max_len + 1`` bytes.
        """
        if isinstance(data, memoryview):
            data = data.tobytes()  # memoryview has no find()
        out: list[bytes] = []
        pos, n = 0, len(data)
        buf = self._buf
        while pos < n:
            lf = data.find(b"\n", pos)
            if self._discarding:
                if lf < 0:
                    return out
                self._discarding = False
                pos = lf + 1
                continue
            end = n if lf < 0 else lf
            room = self.max_len + 1 - len(buf)  # bytes that would make the line over-long
            if end - pos >= room:
                # Cut at the first byte past max_len, so the result is the same whether the LF
                # is in this chunk or has not arrived yet (chunking must not change the output).
                buf += data[pos : pos + room]
                out.append(bytes(buf))
                buf.clear()
                self.counters["lines"] += 1
                self.counters["overlong"] += 1
                self._discarding = True
                pos += room
                continue
            buf += data[pos:end]
            if lf < 0:
                return out
            line = bytes(buf)
            buf.clear()
            pos = lf + 1
            if line.endswith(b"\r"):
                line = line[:-1]
            if line:
                out.append(line)
                self.counters["lines"] += 1
        return out
