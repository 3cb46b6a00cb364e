"""IMAGENEX 831L pipe-profiling sonar: switch command and return packets (INTERFACES.md §6).

Byte tables, sources and worked examples are in ``research/protocols.md`` §1 and §5.1. In short:

* The host sends a 27-byte *switch data command* ``FE 44 … FD`` (:class:`SwitchCommand`); no byte
  but the last may be 0xFD.
* The head answers each command with one *return*: ``IMX`` (283 bytes: 32-byte header, 250 echo
  bytes, ``FC``) or, in profile mode, ``IPX`` (33 bytes: header and ``FC``)
  (:class:`SonarReturn`, :func:`encode_return`, :func:`decode_return`).
* TCP delivers packets split and merged, so :class:`ReturnStreamParser` reads them by length and
  resynchronises on ``I?X`` after garbage.

The points the public sources disagree on (status bit order, profile-range unit) are
:class:`ProtocolOptions`, not constants. This module is a pure codec: no I/O, no clocks, no threads.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Final, Literal, NoReturn

import numpy as np
import numpy.typing as npt

__all__ = [
    "ACCEL_LSB",
    "ANGLE_LSB_DEG",
    "COMMAND_LEN",
    "DEFAULT_OPTIONS",
    "HEADER_LEN",
    "HEAD_STEP_DEG",
    "IMX_LEN",
    "IPX_LEN",
    "N_SAMPLES",
    "RANGE_CODES",
    "STEP_CODES",
    "TERMINATOR",
    "BytesLike",
    "ImagenexError",
    "ProtocolOptions",
    "ReturnKind",
    "ReturnStreamParser",
    "SonarReturn",
    "SwitchCommand",
    "decode_return",
    "encode_return",
    "pack_head",
    "pack_i14",
    "pack_u14",
    "range_code_for",
    "unpack_head",
    "unpack_i14",
    "unpack_u14",
]

#: Switch command length, bytes.
COMMAND_LEN: Final = 27
#: Return header length, bytes (``I?X`` … byte 31).
HEADER_LEN: Final = 32
#: Echo samples in an IMX return (command byte 19 = 25).
N_SAMPLES: Final = 250
#: IMX return length, bytes: header, 250 echo bytes, terminator.
IMX_LEN: Final = HEADER_LEN + N_SAMPLES + 1
#: IPX (profile-only) return length, bytes: header and terminator.
IPX_LEN: Final = HEADER_LEN + 1
#: Last byte of every return packet.
TERMINATOR: Final = 0xFC
#: Head position resolution, degrees per count (v = 600 is 0°).
HEAD_STEP_DEG: Final = 0.3
#: Roll/pitch resolution, degrees per LSB of the i14 field.
ANGLE_LSB_DEG: Final = 0.025
#: Roll/pitch acceleration per LSB (1000/4096 rounded, so probably mg; the unit is unconfirmed).
ACCEL_LSB: Final = 0.24414

#: Range code (command byte 3, return byte 7) → full-scale range, m.
RANGE_CODES: Final[dict[int, float]] = {
    2: 0.125,
    4: 0.25,
    6: 0.5,
    8: 0.75,
    10: 1.0,
    20: 2.0,
    30: 3.0,
    40: 4.0,
    50: 5.0,
    60: 6.0,
}

#: Step size, degrees → command byte 13 (units of 0.3°; 0 holds the head still).
STEP_CODES: Final[dict[float, int]] = {0.0: 0, 0.3: 1, 0.6: 2, 0.9: 3, 1.2: 4, 2.4: 8}

_COMMAND_HEADER: Final = b"\xfe\x44"
_COMMAND_END: Final = 0xFD
_HEAD_ZERO: Final = 600  # head count at 0°
_HEAD_MAX: Final = 1200  # +180°
_U14_MAX: Final = 0x3FFF
_I14_MIN: Final = -0x2000
_I14_MAX: Final = 0x1FFF
_FREQ_CENTER_KHZ: Final = 2250
_FREQ_BYTE_CENTER: Final = 100
_FREQ_STEP_KHZ: Final = 5
_SNAP: Final = 1e-6  # tolerance when a float setting must sit on a table grid

ReturnKind = Literal["IMX", "IPX"]
_MAGIC_LEN: Final[dict[bytes, int]] = {b"IMX": IMX_LEN, b"IPX": IPX_LEN}
# Sync pattern: 'I', then M (echo data) or P (profile only), then 'X'. IGX (the 500-point return of
# the 852/881 heads) is deliberately not a sync point: its length is not ours to know.
_SYNC_RE: Final = re.compile(rb"I[MP]X")

FloatArray = npt.NDArray[np.float64]
#: What the decoders accept (a ``bytearray`` slice of a receive buffer needs no copy to be passed).
BytesLike = bytes | bytearray | memoryview


class ImagenexError(ValueError):
    """A command or return that violates the 831L byte format.

    Attributes:
        field: Name of the offending field (``"length"``, ``"terminator"``, ``"range_code"``, …).
    """

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field


# --------------------------------------------------------------------------------------------------
# Range table


def range_code_for(range_m: float) -> int:
    """Range code for a full-scale range.

    Args:
        range_m: Full-scale range, m; one of 0.125, 0.25, 0.5, 0.75, 1, 2, 3, 4, 5, 6.

    Returns:
        The range code (2, 4, 6, 8, 10, 20, 30, 40, 50 or 60).

    Raises:
        ValueError: If ``range_m`` is not one of the ten ranges.
    """
    for code, metres in RANGE_CODES.items():
        if abs(range_m - metres) <= _SNAP:
            return code
    choices = ", ".join(f"{m:g}" for m in RANGE_CODES.values())
    raise ValueError(f"range {range_m} m is not an 831L range (one of {choices} m)")


# --------------------------------------------------------------------------------------------------
# 7-bit packing (protocols.md §1.6)


def pack_u14(value: int) -> bytes:
    """Pack an unsigned 14-bit value into the 7-bit ``LO, HI`` byte pair.

    Args:
        value: 0..16383.

    Returns:
        Two bytes, bit7 of each clear. E.g. 250 → ``7A 01``.

    Raises:
        ValueError: If ``value`` is outside 0..16383.
    """
    if not 0 <= value <= _U14_MAX:
        raise ValueError(f"u14 value {value} outside 0..{_U14_MAX}")
    return bytes((value & 0x7F, ((value >> 8) & 0x3F) << 1 | ((value >> 7) & 1)))


def unpack_u14(lo: int, hi: int) -> int:
    """Unpack a 7-bit ``LO, HI`` pair (the formula of I852, verbatim).

    Bit7 of both bytes is ignored here; :func:`decode_return` rejects packets where it is set.

    Args:
        lo: First byte (``b[n]``).
        hi: Second byte (``b[n+1]``).

    Returns:
        0..16383. (Equivalently ``(hi & 0x7F) << 7 | (lo & 0x7F)``.)
    """
    hi_part = (hi & 0x7E) >> 1
    lo_part = ((hi & 0x01) << 7) | (lo & 0x7F)
    return (hi_part << 8) | lo_part


def pack_head(angle_deg: float, clockwise: bool) -> bytes:
    """Pack the head position and direction (return bytes 5–6).

    Args:
        angle_deg: Head angle, degrees, −180..+180, rounded to the 0.3° grid
            (count ``v = round(angle / 0.3) + 600``).
        clockwise: Direction of rotation; sets bit6 of the second byte.

    Returns:
        Two bytes, e.g. +45° clockwise → ``6E 45``, −180° counter-clockwise → ``00 00``.

    Raises:
        ValueError: If the angle is not finite or rounds outside −180..+180.
    """
    if not math.isfinite(angle_deg):
        raise ValueError(f"head angle {angle_deg} is not finite")
    # angle * 10 / 3 rather than angle / 0.3: 0.3 is not exact in binary and the quotient of exact
    # multiples (45 → 150) should not land a hair below the integer.
    v = round(angle_deg * 10.0 / 3.0) + _HEAD_ZERO
    if not 0 <= v <= _HEAD_MAX:
        raise ValueError(f"head angle {angle_deg}° outside -180..+180°")
    b6 = ((v >> 8) & 0x1F) << 1 | ((v >> 7) & 1)
    if clockwise:
        b6 |= 0x40
    return bytes((v & 0x7F, b6))


def _head_count(b5: int, b6: int) -> int:
    hi_part = (b6 & 0x3E) >> 1
    lo_part = ((b6 & 0x01) << 7) | (b5 & 0x7F)
    return (hi_part << 8) | lo_part


def unpack_head(b5: int, b6: int) -> tuple[float, bool]:
    """Unpack the head position and direction (return bytes 5–6).

    Args:
        b5: Byte 5.
        b6: Byte 6 (bit6 = direction).

    Returns:
        ``(angle_deg, clockwise)``: angle = 0.3° · (v − 600), degrees (−180..+180 for valid
        counts 0..1200); clockwise = bit6 of ``b6``.
    """
    v = _head_count(b5, b6)
    return (v - _HEAD_ZERO) * 3 / 10, bool(b6 & 0x40)


def pack_i14(value: int, new_data: bool = True, *, error_alarm: bool = False) -> bytes:
    """Pack a signed 14-bit value with its two flags (roll, pitch and acceleration fields).

    Unlike the u14 fields this is 8 + 6 bits: the first byte carries the low 8 bits in full.

    Args:
        value: −8192..8191 (two's complement in 14 bits).
        new_data: Sets bit7 of the second byte ("new data").
        error_alarm: Sets bit6 of the second byte ("error alarm").

    Returns:
        Two bytes, e.g. −100 → ``9C BF``, 40 → ``28 80``.

    Raises:
        ValueError: If ``value`` is outside −8192..8191.
    """
    if not _I14_MIN <= value <= _I14_MAX:
        raise ValueError(f"i14 value {value} outside {_I14_MIN}..{_I14_MAX}")
    raw = value & 0x3FFF
    hi = raw >> 8
    if new_data:
        hi |= 0x80
    if error_alarm:
        hi |= 0x40
    return bytes((raw & 0xFF, hi))


def unpack_i14(b0: int, b1: int) -> tuple[int, bool, bool]:
    """Unpack a signed 14-bit value and its flags.

    Args:
        b0: First byte (low 8 bits).
        b1: Second byte (bits 0–5 = high value bits, bit6 = error alarm, bit7 = new data).

    Returns:
        ``(value, new_data, error_alarm)`` with value in −8192..8191 (raw LSBs).
    """
    raw = ((b1 & 0x3F) << 8) | b0
    if raw & 0x2000:
        raw -= 0x4000
    return raw, bool(b1 & 0x80), bool(b1 & 0x40)


# --------------------------------------------------------------------------------------------------
# Switch data command (host → head)


def _fail(field: str, message: str) -> NoReturn:
    raise ImagenexError(field, f"{field}: {message}")


def _require(field: str, ok: bool, message: str) -> None:
    if not ok:
        _fail(field, message)


def _snap_int(name: str, value: float, scale: float, unit: str) -> int:
    """``value / scale`` as an int, or ValueError if it is not on that grid."""
    if not math.isfinite(value):
        raise ValueError(f"{name} {value} is not finite")
    n = round(value / scale)
    if abs(n * scale - value) > _SNAP * max(1.0, abs(value)):
        raise ValueError(f"{name} {value} is not a multiple of {scale:g} {unit}")
    return n


@dataclass(frozen=True, slots=True)
class SwitchCommand:
    """The 27-byte switch data command, as raw byte values (protocols.md §1.3).

    Every field is validated on construction (:class:`ImagenexError` naming the field). The
    absorption byte 253 would read as the terminator 0xFD, so it is stored as 252, exactly as the
    Quattrini Li driver does; a pulse byte of 253 has no such precedent and is rejected.

    Attributes:
        range_code: Byte 3, a key of :data:`RANGE_CODES`.
        start_gain_db: Byte 8, start gain, dB, 0–40.
        absorption: Byte 10, absorption in 0.01 dB/m, 0–255 (253 stored as 252).
        train_angle: Byte 11, train angle in 3° units, 0–120 (zero reference is configuration).
        sector: Byte 12, sector width in 3° units, 0–120 (120 = 360°).
        step: Byte 13, step size in 0.3° units: 0 (hold), 1, 2, 3, 4 or 8.
        pulse: Byte 14, pulse length in the configured unit (10 µs by default), 1–255, not 253.
        profile_min_range_cm: Byte 15, profile minimum range, cm, 0–250.
        data_points: Byte 19, 25 (→ 250 samples) is the only value the 831L uses.
        data_bits: Byte 20, 8.
        pitch_roll: Byte 21, 1 = interrogate the pitch/roll sensor, 255 = calibrate it.
        profile: Byte 22, 0 = IMX replies with echoes, 1 = IPX profile-only replies.
        motor_calibrate: Byte 23, 0 = normal, 1 = home the head.
        frequency: Byte 25, 80–120 = 2150–2350 kHz in 5 kHz steps.
        reverse_direction: Byte 5 bit6, reverse the step direction (one-shot: send it once).
        profile_point_start: Byte 5 bit0, profile point at the start (not centre) of the pulse.
    """

    range_code: int
    start_gain_db: int
    absorption: int
    train_angle: int
    sector: int
    step: int
    pulse: int
    profile_min_range_cm: int
    data_points: int = 25
    data_bits: int = 8
    pitch_roll: int = 1
    profile: int = 0
    motor_calibrate: int = 0
    frequency: int = 100
    reverse_direction: bool = False
    profile_point_start: bool = False

    def __post_init__(self) -> None:
        _require("range_code", self.range_code in RANGE_CODES, f"{self.range_code} not in table")
        _require("start_gain_db", 0 <= self.start_gain_db <= 40, f"{self.start_gain_db} not 0..40")
        _require("absorption", 0 <= self.absorption <= 255, f"{self.absorption} not 0..255")
        if self.absorption == _COMMAND_END:
            object.__setattr__(self, "absorption", _COMMAND_END - 1)
        _require("train_angle", 0 <= self.train_angle <= 120, f"{self.train_angle} not 0..120")
        _require("sector", 0 <= self.sector <= 120, f"{self.sector} not 0..120")
        _require("step", self.step in STEP_CODES.values(), f"{self.step} not one of 0,1,2,3,4,8")
        _require("pulse", 1 <= self.pulse <= 255, f"{self.pulse} not 1..255")
        _require("pulse", self.pulse != _COMMAND_END, "253 (0xFD) is reserved for the terminator")
        _require(
            "profile_min_range_cm",
            0 <= self.profile_min_range_cm <= 250,
            f"{self.profile_min_range_cm} not 0..250",
        )
        _require("data_points", self.data_points == 25, f"{self.data_points} (the 831L needs 25)")
        _require("data_bits", self.data_bits == 8, f"{self.data_bits} (only 8 is supported)")
        _require("pitch_roll", self.pitch_roll in (1, 255), f"{self.pitch_roll} not 1 or 255")
        _require("profile", self.profile in (0, 1), f"{self.profile} not 0 or 1")
        _require("motor_calibrate", self.motor_calibrate in (0, 1), f"{self.motor_calibrate}")
        _require("frequency", 80 <= self.frequency <= 120, f"{self.frequency} not 80..120")

    @property
    def range_m(self) -> float:
        """Full-scale range, m."""
        return RANGE_CODES[self.range_code]

    @property
    def step_deg(self) -> float:
        """Step size, degrees (0 = hold)."""
        return self.step * 3 / 10

    @property
    def frequency_khz(self) -> int:
        """Operating frequency, kHz."""
        return _FREQ_CENTER_KHZ + (self.frequency - _FREQ_BYTE_CENTER) * _FREQ_STEP_KHZ

    @classmethod
    def from_settings(
        cls,
        *,
        range_m: float,
        start_gain_db: float,
        absorption_db_m: float,
        train_angle_deg: float,
        sector_deg: float,
        step_deg: float,
        pulse_us: float,
        profile_min_range_m: float,
        frequency_khz: float,
        profile: bool = False,
        pulse_unit_us: float = 10.0,
    ) -> SwitchCommand:
        """Build a command from physical settings.

        Discrete settings must sit exactly on their grid (no silent snapping of a mistyped value);
        the two continuous ones, absorption and profile minimum range, are rounded to their 0.01
        dB/m and 1 cm resolution.

        Args:
            range_m: Full-scale range, m: one of 0.125, 0.25, 0.5, 0.75, 1, 2, 3, 4, 5, 6.
            start_gain_db: Start gain, dB, whole number 0–40.
            absorption_db_m: Absorption, dB/m, 0–2.55 (rounded to 0.01; 2.53 is sent as 2.52).
            train_angle_deg: Train angle, degrees, 0–360 in multiples of 3 (byte = deg / 3, the
                zero reference is the head's own).
            sector_deg: Sector width, degrees, 0–360 in multiples of 3.
            step_deg: Step per ping, degrees: 0 (hold), 0.3, 0.6, 0.9, 1.2 or 2.4.
            pulse_us: Pulse length, µs: a multiple of ``pulse_unit_us``, 1–255 units (not 253).
            profile_min_range_m: Profile minimum range, m, 0–2.5 (rounded to 1 cm).
            frequency_khz: 2150–2350 kHz in 5 kHz steps (byte = 100 + (f − 2250) / 5).
            profile: True for profile-only (IPX) replies.
            pulse_unit_us: µs per pulse-byte count: 10 (default, fits the .31L headers) or 1 (Q).

        Returns:
            The command.

        Raises:
            ValueError: Naming the first setting that is outside its table or range.
        """
        code = range_code_for(range_m)
        gain = _snap_int("start gain", start_gain_db, 1.0, "dB")
        if not 0 <= gain <= 40:
            raise ValueError(f"start gain {start_gain_db} dB outside 0..40 dB")
        if not math.isfinite(absorption_db_m):
            raise ValueError(f"absorption {absorption_db_m} dB/m is not finite")
        absorption = round(absorption_db_m * 100.0)
        if not 0 <= absorption <= 255:
            raise ValueError(f"absorption {absorption_db_m} dB/m outside 0..2.55 dB/m")
        train = _snap_int("train angle", train_angle_deg, 3.0, "°")
        if not 0 <= train <= 120:
            raise ValueError(f"train angle {train_angle_deg}° outside 0..360°")
        sector = _snap_int("sector", sector_deg, 3.0, "°")
        if not 0 <= sector <= 120:
            raise ValueError(f"sector {sector_deg}° outside 0..360°")
        step = next((c for d, c in STEP_CODES.items() if abs(step_deg - d) <= _SNAP), None)
        if step is None:
            raise ValueError(f"step {step_deg}° is not one of 0, 0.3, 0.6, 0.9, 1.2, 2.4°")
        if not (math.isfinite(pulse_unit_us) and pulse_unit_us > 0):
            raise ValueError(f"pulse unit {pulse_unit_us} µs must be positive")
        pulse = _snap_int("pulse", pulse_us, pulse_unit_us, "µs")
        if not 1 <= pulse <= 255 or pulse == _COMMAND_END:
            raise ValueError(
                f"pulse {pulse_us} µs is {pulse} units of {pulse_unit_us:g} µs; "
                "allowed 1..255 units except 253"
            )
        if not math.isfinite(profile_min_range_m):
            raise ValueError(f"profile minimum range {profile_min_range_m} m is not finite")
        min_cm = round(profile_min_range_m * 100.0)
        if not 0 <= min_cm <= 250:
            raise ValueError(f"profile minimum range {profile_min_range_m} m outside 0..2.5 m")
        f_steps = _snap_int("frequency", frequency_khz - _FREQ_CENTER_KHZ, 5.0, "kHz offset")
        freq = _FREQ_BYTE_CENTER + f_steps
        if not 80 <= freq <= 120:
            raise ValueError(f"frequency {frequency_khz} kHz outside 2150..2350 kHz")
        return cls(
            range_code=code,
            start_gain_db=gain,
            absorption=absorption,
            train_angle=train,
            sector=sector,
            step=step,
            pulse=pulse,
            profile_min_range_cm=min_cm,
            profile=1 if profile else 0,
            frequency=freq,
        )

    def to_bytes(self) -> bytes:
        """Serialise to the 27 wire bytes ``FE 44 00 … FD`` (reserved bytes zero)."""
        out = bytearray(COMMAND_LEN)
        out[0:2] = _COMMAND_HEADER
        out[2] = 0x00  # head ID: 0 for the 831L (the 881A sends 0x10, the 852 0x11)
        out[3] = self.range_code
        out[5] = (0x40 if self.reverse_direction else 0) | (0x01 if self.profile_point_start else 0)
        out[8] = self.start_gain_db
        out[10] = self.absorption
        out[11] = self.train_angle
        out[12] = self.sector
        out[13] = self.step
        out[14] = self.pulse
        out[15] = self.profile_min_range_cm
        out[19] = self.data_points
        out[20] = self.data_bits
        out[21] = self.pitch_roll
        out[22] = self.profile
        out[23] = self.motor_calibrate
        out[25] = self.frequency
        out[26] = _COMMAND_END
        return bytes(out)

    @classmethod
    def parse(cls, data: BytesLike) -> SwitchCommand:
        """Parse and validate 27 command bytes (emulator side).

        Reserved bytes (2, 4, 6, 7, 9, 16–18, 24) and the unused bits of byte 5 are ignored: a real
        head's reaction to them is unknown, and tolerating them costs nothing.

        Args:
            data: Exactly one command, ``FE 44 … FD``.

        Returns:
            The command.

        Raises:
            ImagenexError: Naming the field: ``length``, ``header``, ``terminator``, ``0xFD`` (a
                0xFD before byte 26), or any field of the dataclass that is out of range.
        """
        data = bytes(data)
        _require("length", len(data) == COMMAND_LEN, f"{len(data)} bytes, expected {COMMAND_LEN}")
        _require("header", data[:2] == _COMMAND_HEADER, f"{data[:2].hex(' ')} is not FE 44")
        _require("terminator", data[-1] == _COMMAND_END, f"0x{data[-1]:02X} is not 0xFD")
        early = data.find(_COMMAND_END, 0, COMMAND_LEN - 1)
        _require("0xFD", early < 0, f"0xFD at byte {early} before the terminator")
        return cls(
            range_code=data[3],
            start_gain_db=data[8],
            absorption=data[10],
            train_angle=data[11],
            sector=data[12],
            step=data[13],
            pulse=data[14],
            profile_min_range_cm=data[15],
            data_points=data[19],
            data_bits=data[20],
            pitch_roll=data[21],
            profile=data[22],
            motor_calibrate=data[23],
            frequency=data[25],
            reverse_direction=bool(data[5] & 0x40),
            profile_point_start=bool(data[5] & 0x01),
        )


# --------------------------------------------------------------------------------------------------
# Return data (head → host)


@dataclass(frozen=True)
class ProtocolOptions:
    """The unconfirmed points of the 831L return format (protocols.md §6), as configuration.

    Attributes:
        status_layout: Bit order of the status byte 4. ``"q"`` (default, Quattrini Li): bit7 =
            switches accepted, bit0 range error, bit1 frequency error, bit2 internal sensor
            error, bit3 calibration error. ``"j"`` (johnlettman, mirrored): bit0 accepted, bit4
            calibration, bit5 internal, bit6 frequency, bit7 range error.
        profile_unit_m: Metres per count of the profile-range field: 0.0005 (default, the
            datasheet's 0.5 mm resolution) or 0.01 (Q's centimetres).
    """

    status_layout: Literal["q", "j"] = "q"
    profile_unit_m: float = 0.0005

    def __post_init__(self) -> None:
        if self.status_layout not in ("q", "j"):
            raise ValueError(f"status_layout must be 'q' or 'j', got {self.status_layout!r}")
        if not (math.isfinite(self.profile_unit_m) and self.profile_unit_m > 0):
            raise ValueError(f"profile_unit_m must be a positive number, got {self.profile_unit_m}")


#: The default options (frozen, so one shared instance is safe as a default argument).
DEFAULT_OPTIONS: Final = ProtocolOptions()

# Status bit masks per layout: accepted, range, frequency, internal, calibration.
_STATUS_BITS: Final[dict[str, tuple[int, int, int, int, int]]] = {
    "q": (0x80, 0x01, 0x02, 0x04, 0x08),
    "j": (0x01, 0x80, 0x40, 0x20, 0x10),
}


@dataclass(frozen=True, slots=True)
class SonarReturn:
    """One decoded 831L return (one ping).

    Attributes:
        kind: ``"IMX"`` (with 250 echo samples) or ``"IPX"`` (profile only).
        head_id: Byte 3 (0 = scanning head on the 831L; meaning unconfirmed, kept raw).
        accepted: Status: the head accepted the switch command.
        range_error: Status: range error.
        frequency_error: Status: frequency error.
        internal_error: Status: internal (pitch/roll) sensor error.
        calibration_error: Status: calibration error.
        head_angle_deg: Head angle, degrees, −180..+180 in 0.3° steps (0 = the head's zero).
        clockwise: The head was stepping clockwise.
        range_code: Range code, a key of :data:`RANGE_CODES`.
        range_m: Full-scale range of that code, m (derived; not encoded separately).
        profile_range_m: Range of the profile point, m (0 if none), in the configured unit.
        data_bytes: Echo bytes that follow the header: 250 (IMX) or 0 (IPX).
        roll_deg: The head's roll sensor, degrees (0.025°/LSB).
        pitch_deg: The head's pitch sensor, degrees (0.025°/LSB).
        roll_accel: Roll acceleration, raw × 0.24414 (probably mg).
        pitch_accel: Pitch acceleration, raw × 0.24414 (probably mg).
        echoes: 250 echo intensities (uint8, sample k centred at (k+1)·R/250 m) for IMX; ``b""``
            for IPX.
    """

    kind: ReturnKind
    head_id: int
    accepted: bool
    range_error: bool
    frequency_error: bool
    internal_error: bool
    calibration_error: bool
    head_angle_deg: float
    clockwise: bool
    range_code: int
    range_m: float
    profile_range_m: float
    data_bytes: int
    roll_deg: float
    pitch_deg: float
    roll_accel: float
    pitch_accel: float
    echoes: bytes = field(repr=False)

    def bin_ranges_m(self) -> FloatArray:
        """Centre range of each echo sample, m: ``(k+1)·R/250`` for k = 0..249.

        Returns:
            float64 array with one entry per echo byte (empty for IPX).
        """
        n = len(self.echoes)
        return np.arange(1, n + 1, dtype=np.float64) * self.range_m / N_SAMPLES


def _i14_field(name: str, value: float, lsb: float) -> bytes:
    if not math.isfinite(value):
        raise ImagenexError(name, f"{name}: {value} is not finite")
    raw = round(value / lsb)
    if not _I14_MIN <= raw <= _I14_MAX:
        raise ImagenexError(name, f"{name}: {value} outside the i14 range at {lsb:g}/LSB")
    return pack_i14(raw)


def encode_return(ret: SonarReturn, options: ProtocolOptions = DEFAULT_OPTIONS) -> bytes:
    """Serialise a return as the head sends it (protocols.md §5.1 "Reply, IMX").

    Reserved bytes are zero and the new-data flag is set on the four i14 fields. ``range_m`` is not
    written (the range code stands for it).

    Args:
        ret: The return. ``echoes`` must hold 250 bytes for IMX and none for IPX, and
            ``data_bytes`` must match.
        options: Status bit layout and profile-range unit.

    Returns:
        283 bytes (IMX) or 33 bytes (IPX).

    Raises:
        ImagenexError: Naming the field that cannot be encoded.
    """
    if ret.kind == "IMX":
        n_echo = N_SAMPLES
    elif ret.kind == "IPX":
        n_echo = 0
    else:
        raise ImagenexError("kind", f"kind: {ret.kind!r} is not 'IMX' or 'IPX'")
    _require("echoes", len(ret.echoes) == n_echo, f"{len(ret.echoes)} bytes for {ret.kind}")
    _require("data_bytes", ret.data_bytes == n_echo, f"{ret.data_bytes} for {ret.kind}")
    _require("head_id", 0 <= ret.head_id <= 255, f"{ret.head_id} not a byte")
    _require("range_code", ret.range_code in RANGE_CODES, f"{ret.range_code} not in table")
    acc, rng, frq, internal, cal = _STATUS_BITS[options.status_layout]
    status = (
        (acc if ret.accepted else 0)
        | (rng if ret.range_error else 0)
        | (frq if ret.frequency_error else 0)
        | (internal if ret.internal_error else 0)
        | (cal if ret.calibration_error else 0)
    )
    try:
        head = pack_head(ret.head_angle_deg, ret.clockwise)
    except ValueError as e:
        raise ImagenexError("head_angle_deg", f"head_angle_deg: {e}") from None
    if not math.isfinite(ret.profile_range_m):
        raise ImagenexError("profile_range_m", f"profile_range_m: {ret.profile_range_m}")
    count = round(ret.profile_range_m / options.profile_unit_m)
    _require("profile_range_m", 0 <= count <= _U14_MAX, f"{ret.profile_range_m} m not encodable")

    out = bytearray(HEADER_LEN)
    out[0:3] = ret.kind.encode("ascii")
    out[3] = ret.head_id
    out[4] = status
    out[5:7] = head
    out[7] = ret.range_code
    out[8:10] = pack_u14(count)
    out[10:12] = pack_u14(n_echo)
    out[16:18] = _i14_field("roll_deg", ret.roll_deg, ANGLE_LSB_DEG)
    out[18:20] = _i14_field("pitch_deg", ret.pitch_deg, ANGLE_LSB_DEG)
    out[20:22] = _i14_field("roll_accel", ret.roll_accel, ACCEL_LSB)
    out[22:24] = _i14_field("pitch_accel", ret.pitch_accel, ACCEL_LSB)
    out += ret.echoes
    out.append(TERMINATOR)
    return bytes(out)


#: Bytes of a return that :func:`_check_header` needs (magic … data bytes).
_CHECKED_PREFIX: Final = 12


def _check_header(p: bytes, expected: int) -> tuple[int, float, int]:
    """Validate bytes 5–11 of a return whose magic says it is ``expected`` bytes long.

    Needs only the first 12 bytes, so the stream parser can reject a false ``I?X`` in garbage as
    soon as they arrive, instead of waiting for 283 bytes the head may never send (it replies once
    per command). These checks run before the terminator check in :func:`decode_return` too, so a
    bad packet gets the same error message whether it is rejected early or complete.

    Returns:
        ``(head count v, range in m, data-byte count)``.
    """
    b5, b6 = p[5], p[6]
    if (b5 | b6) & 0x80:
        _fail("head_position", f"bit7 set in {b5:02X} {b6:02X}")
    v = _head_count(b5, b6)
    if v > _HEAD_MAX:
        _fail("head_position", f"count {v} > {_HEAD_MAX}")
    code = p[7]
    range_m = RANGE_CODES.get(code)
    if range_m is None:
        _fail("range_code", f"{code} not in table")
    if (p[8] | p[9]) & 0x80:
        _fail("profile_range", f"bit7 set in {p[8]:02X} {p[9]:02X}")
    if (p[10] | p[11]) & 0x80:
        _fail("data_bytes", f"bit7 set in {p[10]:02X} {p[11]:02X}")
    n_echo = unpack_u14(p[10], p[11])
    want = expected - HEADER_LEN - 1
    if n_echo != want:
        _fail("data_bytes", f"{n_echo}, {p[:3].decode()} needs {want}")
    return v, range_m, n_echo


def decode_return(packet: BytesLike, options: ProtocolOptions = DEFAULT_OPTIONS) -> SonarReturn:
    """Decode and validate one complete return packet.

    Args:
        packet: Exactly one packet: 283 bytes starting ``IMX`` or 33 bytes starting ``IPX``.
        options: Status bit layout and profile-range unit.

    Returns:
        The decoded return (angles in degrees, ranges in m).

    Raises:
        ImagenexError: Naming the first bad field, checked in this order: ``magic`` (incl.
            ``IGX``, the 852/881 500-point return), ``length``, ``head_position`` (bit7 set, or a
            count above 1200), ``range_code`` (not in the table), ``profile_range`` (bit7 set),
            ``data_bytes`` (bit7 set, or not 250/0), ``terminator`` (not 0xFC).
    """
    p = bytes(packet)
    magic = p[:3]
    expected = _MAGIC_LEN.get(magic)
    if expected is None:
        if magic == b"IGX":
            raise ImagenexError("magic", "magic: IGX is a 500-point 852/881 return, not 831L")
        raise ImagenexError("magic", f"magic: {magic!r} is not IMX or IPX")
    # Plain ifs rather than _require(): the messages are only formatted for bad packets.
    if len(p) != expected:
        _fail("length", f"{len(p)} bytes, {magic.decode()} needs {expected}")
    v, range_m, n_echo = _check_header(p, expected)
    if p[-1] != TERMINATOR:
        _fail("terminator", f"0x{p[-1]:02X} is not 0xFC")

    status = p[4]
    acc, rng, frq, internal, cal = _STATUS_BITS[options.status_layout]
    roll, _, _ = unpack_i14(p[16], p[17])
    pitch, _, _ = unpack_i14(p[18], p[19])
    roll_acc, _, _ = unpack_i14(p[20], p[21])
    pitch_acc, _, _ = unpack_i14(p[22], p[23])
    return SonarReturn(
        kind="IMX" if expected == IMX_LEN else "IPX",
        head_id=p[3],
        accepted=bool(status & acc),
        range_error=bool(status & rng),
        frequency_error=bool(status & frq),
        internal_error=bool(status & internal),
        calibration_error=bool(status & cal),
        head_angle_deg=(v - _HEAD_ZERO) * 3 / 10,
        clockwise=bool(p[6] & 0x40),
        range_code=p[7],
        range_m=range_m,
        profile_range_m=unpack_u14(p[8], p[9]) * options.profile_unit_m,
        data_bytes=n_echo,
        # /40 rather than *0.025: the quotient is correctly rounded, so -100 → exactly -2.5.
        roll_deg=roll / 40,
        pitch_deg=pitch / 40,
        roll_accel=roll_acc * ACCEL_LSB,
        pitch_accel=pitch_acc * ACCEL_LSB,
        echoes=p[HEADER_LEN : HEADER_LEN + n_echo],
    )


class ReturnStreamParser:
    """Incremental TCP byte stream → returns, by length, resynchronising on ``I?X``.

    Bytes that cannot start a packet are skipped until the next ``IMX``/``IPX``. At a magic the
    parser checks the 12-byte header prefix as soon as it is in, then waits for the packet's full
    length (283 or 33 bytes) and decodes it. A packet that fails validation (early or complete) is
    counted and the search resumes at its second byte, so a false ``I?X`` inside garbage neither
    swallows the real packet that follows nor delays it. Decisions are only taken once the bytes
    that decide them have arrived, so the output, the counters and ``last_error`` do not depend on
    how the stream is split into chunks. :meth:`feed` never raises.

    Invariant: ``bytes_in == sum of good packet lengths + bytes_skipped + pending``.

    Attributes:
        options: Status layout and profile-range unit used to decode.
        packets_ok: Packets decoded.
        bad_packets: Packets that started with ``I?X`` but failed validation, plus partial
            packets dropped by :meth:`reset`.
        bytes_skipped: Bytes discarded (garbage, bad packets, dropped partial packets).
        resyncs: Times the parser lost sync and had to hunt for the next magic (one per run of
            discarded bytes, however it is chunked).
        bytes_in: Total bytes fed.
        last_error: Message of the most recent bad packet, or None.
    """

    def __init__(self, options: ProtocolOptions = DEFAULT_OPTIONS) -> None:
        """Create a parser.

        Args:
            options: Status layout and profile-range unit used to decode.
        """
        self.options = options
        self.packets_ok = 0
        self.bad_packets = 0
        self.bytes_skipped = 0
        self.resyncs = 0
        self.bytes_in = 0
        self.last_error: str | None = None
        self._buf = bytearray()
        # True inside a run of discarded bytes, so that resyncs counts runs, not chunks.
        self._hunting = False

    @property
    def pending(self) -> int:
        """Bytes held back: a partial packet, or a tail that may be the start of a magic."""
        return len(self._buf)

    def _skip(self, n: int) -> None:
        if n <= 0:
            return
        self.bytes_skipped += n
        if not self._hunting:
            self._hunting = True
            self.resyncs += 1

    def reset(self) -> None:
        """Drop any partial packet (call on reconnect). Held-back bytes count as one bad packet."""
        if self._buf:
            self.bad_packets += 1
            self.last_error = f"stream reset with {len(self._buf)} bytes of a partial packet"
            self.bytes_skipped += len(self._buf)
            self._buf.clear()
        self._hunting = False

    def feed(self, t: float, data: BytesLike) -> list[tuple[float, SonarReturn]]:
        """Add one chunk of received bytes.

        Args:
            t: Host receive time of this chunk, s (monotonic clock).
            data: The bytes, any length.

        Returns:
            ``(t, return)`` for every packet this chunk completed, in order; ``t`` is this chunk's
            time even if the packet started in an earlier chunk.
        """
        out: list[tuple[float, SonarReturn]] = []
        buf = self._buf
        before = len(buf)
        buf += data
        self.bytes_in += len(buf) - before
        pos = 0
        n = len(buf)
        while pos < n:
            m = _SYNC_RE.search(buf, pos)
            if m is None:
                # No full magic left. Keep a tail that may still become one ("I", "IM", "IP").
                keep = 0
                if buf.endswith(b"I"):
                    keep = 1
                elif n - pos >= 2 and buf[n - 2] == 0x49 and buf[n - 1] in (0x4D, 0x50):
                    keep = 2
                keep = min(keep, n - pos)
                self._skip(n - keep - pos)
                pos = n - keep
                break
            start = m.start()
            self._skip(start - pos)
            pos = start
            length = IMX_LEN if buf[start + 1] == 0x4D else IPX_LEN
            try:
                if n - start < length:
                    if n - start < _CHECKED_PREFIX:
                        break  # wait for the header
                    _check_header(bytes(buf[start : start + _CHECKED_PREFIX]), length)
                    break  # plausible so far: wait for the rest of the packet
                ret = decode_return(buf[start : start + length], self.options)
            except ImagenexError as e:
                self.bad_packets += 1
                self.last_error = str(e)
                self._skip(1)  # resume at the byte after this false/corrupt packet's 'I'
                pos = start + 1
                continue
            out.append((t, ret))
            self.packets_ok += 1
            self._hunting = False
            pos = start + length
        del buf[:pos]
        return out


def ping_period_s(range_m: float, sound_speed_m_s: float = 1480.0) -> float:
    """Time from command to reply, s: ``max(1/190, 2R/c + 3 ms)`` (protocols.md §1.7).

    Args:
        range_m: Full-scale range, m.
        sound_speed_m_s: Speed of sound, m/s.

    Returns:
        The ping period, s (9.76 ms at 5 m and 1480 m/s).
    """
    return max(1.0 / 190.0, 2.0 * range_m / sound_speed_m_s + 0.003)
