"""Tests of evls.wire.imagenex: packing vectors, switch command, return codec, stream parser, and
the shared framing checked against real bytes recorded by an IMAGENEX 852 head."""

from __future__ import annotations

import dataclasses
import random
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from evls.wire.imagenex import (
    ACCEL_LSB,
    IMX_LEN,
    IPX_LEN,
    RANGE_CODES,
    ImagenexError,
    ProtocolOptions,
    ReturnStreamParser,
    SonarReturn,
    SwitchCommand,
    decode_return,
    encode_return,
    pack_head,
    pack_i14,
    pack_u14,
    range_code_for,
    unpack_head,
    unpack_i14,
    unpack_u14,
)

DATA_852 = Path(__file__).parent / "data" / "imagenex852"

# protocols.md §1.3 example command and §5.1 example IMX header.
EXAMPLE_COMMAND = bytes.fromhex(
    "FE 44 00 14 00 00 00 00 14 00 11 78 78 03 0A 01 00 00 00 19 08 01 00 00 00 64 FD"
)
EXAMPLE_HEADER = bytes.fromhex(
    "49 4D 58 00 80 6E 45 14 25 13 7A 01 00 00 00 00 9C BF 28 80 00 80 00 90 "
    "00 00 00 00 00 00 00 00"
)


def _ret(**changes: object) -> SonarReturn:
    """The §5.1 example return (+45° CW, 2 m, profile 1.2345 m, roll −2.5°, pitch +1°, pitch
    accel ≈ 1000 units = raw 4096, which is what gives ``00 90``), with optional changes."""
    base = SonarReturn(
        kind="IMX",
        head_id=0,
        accepted=True,
        range_error=False,
        frequency_error=False,
        internal_error=False,
        calibration_error=False,
        head_angle_deg=45.0,
        clockwise=True,
        range_code=20,
        range_m=2.0,
        profile_range_m=1.2345,
        data_bytes=250,
        roll_deg=-2.5,
        pitch_deg=1.0,
        roll_accel=0.0,
        pitch_accel=4096 * ACCEL_LSB,
        echoes=bytes((7 * k) % 256 for k in range(250)),
    )
    return dataclasses.replace(base, **changes)  # type: ignore[arg-type]


def _ipx(**changes: object) -> SonarReturn:
    fields: dict[str, object] = {"kind": "IPX", "data_bytes": 0, "echoes": b""}
    fields.update(changes)
    return _ret(**fields)


# ---------------------------------------------------------------------------------- range table


def test_range_table_and_inverse() -> None:
    assert RANGE_CODES == {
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
    for code, metres in RANGE_CODES.items():
        assert range_code_for(metres) == code
    assert range_code_for(2) == 20
    with pytest.raises(ValueError, match="not an 831L range"):
        range_code_for(1.5)


# ---------------------------------------------------------------------------------- 7-bit packing


@pytest.mark.parametrize(("value", "hexed"), [(250, "7A 01"), (1234, "52 09"), (16383, "7F 7F")])
def test_u14_vectors(value: int, hexed: str) -> None:
    packed = pack_u14(value)
    assert packed == bytes.fromhex(hexed)
    assert unpack_u14(*packed) == value


def test_u14_exhaustive() -> None:
    for v in range(16384):
        lo, hi = pack_u14(v)
        assert (lo | hi) & 0x80 == 0
        assert unpack_u14(lo, hi) == v
        assert (hi & 0x7F) << 7 | (lo & 0x7F) == v  # the packing is plain 7-bit big digits
    for bad in (-1, 16384):
        with pytest.raises(ValueError):
            pack_u14(bad)


@pytest.mark.parametrize(
    ("angle", "cw", "hexed"),
    [
        (45.0, True, "6E 45"),
        (-180.0, False, "00 00"),
        (180.0, False, "30 09"),
        (0.0, True, "58 44"),
    ],
)
def test_head_vectors(angle: float, cw: bool, hexed: str) -> None:
    packed = pack_head(angle, cw)
    assert packed == bytes.fromhex(hexed)
    assert unpack_head(*packed) == (angle, cw)


def test_head_exhaustive() -> None:
    for v in range(1201):
        angle = (v - 600) * 0.3
        for cw in (False, True):
            b5, b6 = pack_head(angle, cw)
            assert (b5 | b6) & 0x80 == 0
            got_angle, got_cw = unpack_head(b5, b6)
            assert got_cw is cw
            assert got_angle == pytest.approx(angle, abs=1e-9)
            assert round(got_angle / 0.3) + 600 == v
    assert pack_head(44.9, True) == pack_head(45.0, True)  # rounded to the 0.3° grid
    for bad in (-180.2, 180.2, float("nan"), float("inf")):
        with pytest.raises(ValueError):
            pack_head(bad, True)


@pytest.mark.parametrize(("value", "hexed"), [(-100, "9C BF"), (40, "28 80")])
def test_i14_vectors(value: int, hexed: str) -> None:
    # roll −2.5° = −100 LSB, pitch +1.0° = 40 LSB at 0.025°/LSB, both with the new-data flag.
    packed = pack_i14(value)
    assert packed == bytes.fromhex(hexed)
    assert unpack_i14(*packed) == (value, True, False)


def test_i14_exhaustive_and_flags() -> None:
    for v in range(-8192, 8192):
        for new, alarm in ((True, False), (False, True)):
            assert unpack_i14(*pack_i14(v, new, error_alarm=alarm)) == (v, new, alarm)
    assert pack_i14(0, False) == b"\x00\x00"
    assert pack_i14(-1, False) == b"\xff\x3f"
    for bad in (-8193, 8192):
        with pytest.raises(ValueError):
            pack_i14(bad)


# ------------------------------------------------------------------------------- switch command


def _example_settings(**changes: object) -> dict[str, object]:
    kwargs: dict[str, object] = dict(
        range_m=2.0,
        start_gain_db=20,
        absorption_db_m=0.17,
        train_angle_deg=360,
        sector_deg=360,
        step_deg=0.9,
        pulse_us=100,
        profile_min_range_m=0.01,
        frequency_khz=2250,
    )
    kwargs.update(changes)
    return kwargs


def test_switch_example_from_settings() -> None:
    cmd = SwitchCommand.from_settings(**_example_settings())  # type: ignore[arg-type]
    assert cmd.to_bytes() == EXAMPLE_COMMAND
    assert SwitchCommand.parse(EXAMPLE_COMMAND) == cmd
    assert (cmd.range_m, cmd.step_deg, cmd.frequency_khz) == (2.0, 0.9, 2250)


def test_switch_raw_fields() -> None:
    cmd = SwitchCommand.parse(EXAMPLE_COMMAND)
    assert cmd == SwitchCommand(
        range_code=20,
        start_gain_db=20,
        absorption=17,
        train_angle=120,
        sector=120,
        step=3,
        pulse=10,
        profile_min_range_cm=1,
    )
    flagged = dataclasses.replace(
        cmd, reverse_direction=True, profile_point_start=True, profile=1, motor_calibrate=1
    )
    raw = flagged.to_bytes()
    assert (raw[5], raw[22], raw[23]) == (0x41, 1, 1)
    assert SwitchCommand.parse(raw) == flagged


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"range_m": 1.5}, "range"),
        ({"start_gain_db": 41}, "start gain"),
        ({"start_gain_db": 20.5}, "start gain"),
        ({"absorption_db_m": 2.6}, "absorption"),
        ({"absorption_db_m": -0.01}, "absorption"),
        ({"train_angle_deg": 361}, "train angle"),
        ({"train_angle_deg": 100}, "train angle .* multiple of 3"),
        ({"train_angle_deg": -3}, "train angle"),
        ({"sector_deg": 400}, "sector"),
        ({"sector_deg": 1.5}, "sector"),
        ({"step_deg": 1.8}, "step"),
        ({"pulse_us": 0}, "pulse"),
        ({"pulse_us": 105}, "pulse .* multiple of 10"),
        ({"pulse_us": 2560}, "pulse"),
        ({"pulse_us": 2530}, "except 253"),
        ({"profile_min_range_m": 2.6}, "profile minimum range"),
        ({"frequency_khz": 2252}, "frequency"),
        ({"frequency_khz": 2400}, "frequency"),
        ({"frequency_khz": float("nan")}, "frequency"),
        ({"pulse_unit_us": 0}, "pulse unit"),
    ],
)
def test_switch_from_settings_rejects(change: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        SwitchCommand.from_settings(**_example_settings(**change))  # type: ignore[arg-type]


def test_switch_from_settings_grids() -> None:
    steps = {0: 0, 0.3: 1, 0.6: 2, 0.9: 3, 1.2: 4, 2.4: 8}
    for deg, byte in steps.items():
        assert SwitchCommand.from_settings(**_example_settings(step_deg=deg)).step == byte  # type: ignore[arg-type]
    for f_khz, byte in ((2150, 80), (2250, 100), (2350, 120), (2255, 101)):
        cmd = SwitchCommand.from_settings(**_example_settings(frequency_khz=f_khz))  # type: ignore[arg-type]
        assert cmd.frequency == byte
        assert cmd.frequency_khz == f_khz
    cmd = SwitchCommand.from_settings(**_example_settings(pulse_us=30, pulse_unit_us=1.0))  # type: ignore[arg-type]
    assert cmd.pulse == 30
    cmd = SwitchCommand.from_settings(**_example_settings(absorption_db_m=2.53, profile=True))  # type: ignore[arg-type]
    assert cmd.absorption == 252  # 253 would read as the 0xFD terminator (Q's clamp)
    assert cmd.profile == 1
    assert 0xFD not in cmd.to_bytes()[:-1]


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("range_code", 3),
        ("start_gain_db", 41),
        ("absorption", 256),
        ("train_angle", 121),
        ("sector", -1),
        ("step", 5),
        ("pulse", 0),
        ("pulse", 253),
        ("profile_min_range_cm", 251),
        ("data_points", 50),
        ("data_bits", 16),
        ("pitch_roll", 0),
        ("profile", 2),
        ("motor_calibrate", 2),
        ("frequency", 79),
    ],
)
def test_switch_field_validation(field: str, value: int) -> None:
    with pytest.raises(ImagenexError) as info:
        dataclasses.replace(SwitchCommand.parse(EXAMPLE_COMMAND), **{field: value})  # type: ignore[arg-type]
    assert info.value.field == field
    assert field in str(info.value)


def test_switch_absorption_253_clamped() -> None:
    cmd = dataclasses.replace(SwitchCommand.parse(EXAMPLE_COMMAND), absorption=253)
    assert cmd.absorption == 252


def _with(raw: bytes, index: int, value: int) -> bytes:
    b = bytearray(raw)
    b[index] = value
    return bytes(b)


@pytest.mark.parametrize(
    ("raw", "field"),
    [
        (EXAMPLE_COMMAND[:-1], "length"),
        (EXAMPLE_COMMAND + b"\x00", "length"),
        (b"", "length"),
        (_with(EXAMPLE_COMMAND, 0, 0xFF), "header"),
        (_with(EXAMPLE_COMMAND, 1, 0x45), "header"),
        (_with(EXAMPLE_COMMAND, 26, 0xFC), "terminator"),
        (_with(EXAMPLE_COMMAND, 10, 0xFD), "0xFD"),
        (_with(EXAMPLE_COMMAND, 3, 0x05), "range_code"),
        (_with(EXAMPLE_COMMAND, 13, 0x05), "step"),
        (_with(EXAMPLE_COMMAND, 19, 0x32), "data_points"),
        (_with(EXAMPLE_COMMAND, 25, 0x79), "frequency"),
    ],
)
def test_switch_parse_rejects(raw: bytes, field: str) -> None:
    with pytest.raises(ImagenexError) as info:
        SwitchCommand.parse(raw)
    assert info.value.field == field


def test_switch_parse_ignores_reserved_bytes() -> None:
    raw = _with(_with(EXAMPLE_COMMAND, 2, 0x10), 24, 0x07)
    assert SwitchCommand.parse(raw) == SwitchCommand.parse(EXAMPLE_COMMAND)


_commands = st.builds(
    SwitchCommand,
    range_code=st.sampled_from(sorted(RANGE_CODES)),
    start_gain_db=st.integers(0, 40),
    absorption=st.integers(0, 255),
    train_angle=st.integers(0, 120),
    sector=st.integers(0, 120),
    step=st.sampled_from([0, 1, 2, 3, 4, 8]),
    pulse=st.integers(1, 255).filter(lambda p: p != 253),
    profile_min_range_cm=st.integers(0, 250),
    pitch_roll=st.sampled_from([1, 255]),
    profile=st.integers(0, 1),
    motor_calibrate=st.integers(0, 1),
    frequency=st.integers(80, 120),
    reverse_direction=st.booleans(),
    profile_point_start=st.booleans(),
)


@settings(max_examples=500, deadline=None)
@given(_commands)
def test_switch_round_trip(cmd: SwitchCommand) -> None:
    raw = cmd.to_bytes()
    assert len(raw) == 27
    assert raw[:3] == b"\xfe\x44\x00"
    assert raw[-1] == 0xFD
    assert 0xFD not in raw[:-1]
    assert SwitchCommand.parse(raw) == cmd


@settings(max_examples=1000, deadline=None)
@given(st.binary(min_size=0, max_size=30))
def test_switch_parse_random_bytes(raw: bytes) -> None:
    try:
        cmd = SwitchCommand.parse(b"\xfe\x44" + raw)
    except ImagenexError:
        return
    assert SwitchCommand.parse(cmd.to_bytes()) == cmd


# --------------------------------------------------------------------------------- return codec


def test_example_imx_header_byte_for_byte() -> None:
    packet = encode_return(_ret())
    assert len(packet) == IMX_LEN == 283
    assert packet[:32] == EXAMPLE_HEADER
    assert packet[32:282] == _ret().echoes
    assert packet[282] == 0xFC
    # "pitch accel ≈ 1000 units": 1000 / 0.24414 rounds to raw 4096 as well.
    assert encode_return(_ret(pitch_accel=1000.0))[:32] == EXAMPLE_HEADER


def test_example_decodes() -> None:
    ret = decode_return(EXAMPLE_HEADER + _ret().echoes + b"\xfc")
    assert ret == _ret(profile_range_m=2469 * 0.0005)
    assert ret.profile_range_m == pytest.approx(1.2345)
    assert ret.pitch_accel == pytest.approx(1000.0, abs=0.01)
    assert (ret.head_angle_deg, ret.roll_deg, ret.pitch_deg) == (45.0, -2.5, 1.0)


def test_ipx() -> None:
    packet = encode_return(_ipx())
    assert len(packet) == IPX_LEN == 33
    assert packet[:3] == b"IPX"
    assert packet[10:12] == b"\x00\x00"
    assert packet[3:10] == EXAMPLE_HEADER[3:10]
    assert packet[12:32] == EXAMPLE_HEADER[12:32]
    assert packet[32] == 0xFC
    ret = decode_return(packet)
    assert ret.kind == "IPX"
    assert ret.echoes == b""
    assert ret.data_bytes == 0
    assert ret.bin_ranges_m().shape == (0,)


def test_bin_ranges() -> None:
    r = _ret(range_code=10, range_m=1.0).bin_ranges_m()
    assert r.dtype == np.float64
    assert r.shape == (250,)
    assert r[0] == pytest.approx(0.004)
    assert r[-1] == pytest.approx(1.0)
    np.testing.assert_allclose(np.diff(r), 0.004)


@pytest.mark.parametrize(
    ("layout", "flags", "byte"),
    [
        ("q", {"accepted": True}, 0x80),
        ("q", {"range_error": True}, 0x01),
        ("q", {"frequency_error": True}, 0x02),
        ("q", {"internal_error": True}, 0x04),
        ("q", {"calibration_error": True}, 0x08),
        ("j", {"accepted": True}, 0x01),
        ("j", {"calibration_error": True}, 0x10),
        ("j", {"internal_error": True}, 0x20),
        ("j", {"frequency_error": True}, 0x40),
        ("j", {"range_error": True}, 0x80),
    ],
)
def test_status_layouts(layout: str, flags: dict[str, bool], byte: int) -> None:
    options = ProtocolOptions(status_layout=layout)  # type: ignore[arg-type]
    ret = _ret(**{"accepted": False, **flags})
    packet = encode_return(ret, options)
    assert packet[4] == byte
    assert decode_return(packet, options) == ret


def test_status_layouts_mirror_on_the_same_byte() -> None:
    # The ambiguity of protocols.md §1.5: 0x80 is "accepted" for Q and "range error" for J.
    packet = encode_return(_ret())
    assert decode_return(packet, ProtocolOptions(status_layout="j")).range_error
    assert not decode_return(packet, ProtocolOptions(status_layout="j")).accepted


def test_profile_unit_option() -> None:
    cm = ProtocolOptions(profile_unit_m=0.01)
    packet = encode_return(_ret(profile_range_m=4.48), cm)
    assert unpack_u14(packet[8], packet[9]) == 448
    assert decode_return(packet, cm).profile_range_m == pytest.approx(4.48)
    assert decode_return(packet).profile_range_m == pytest.approx(0.224)  # same bytes, 0.5 mm


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"status_layout": "x"}, "status_layout"),
        ({"profile_unit_m": 0.0}, "profile_unit_m"),
        ({"profile_unit_m": float("nan")}, "profile_unit_m"),
    ],
)
def test_options_validation(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        ProtocolOptions(**kwargs)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("ret", "field"),
    [
        (_ret(kind="IGX"), "kind"),
        (_ret(echoes=b"\x00" * 249), "echoes"),
        (_ret(data_bytes=0), "data_bytes"),
        (_ipx(echoes=b"\x00"), "echoes"),
        (_ret(head_id=256), "head_id"),
        (_ret(range_code=3), "range_code"),
        (_ret(head_angle_deg=181.0), "head_angle_deg"),
        (_ret(profile_range_m=8.2), "profile_range_m"),
        (_ret(profile_range_m=-0.01), "profile_range_m"),
        (_ret(profile_range_m=float("nan")), "profile_range_m"),
        (_ret(roll_deg=205.0), "roll_deg"),
        (_ret(pitch_deg=float("inf")), "pitch_deg"),
        (_ret(roll_accel=2001.0), "roll_accel"),
        (_ret(pitch_accel=-2001.0), "pitch_accel"),
    ],
)
def test_encode_rejects(ret: SonarReturn, field: str) -> None:
    with pytest.raises(ImagenexError) as info:
        encode_return(ret)
    assert info.value.field == field


GOOD = encode_return(_ret())
GOOD_IPX = encode_return(_ipx())


@pytest.mark.parametrize(
    ("packet", "field", "match"),
    [
        (b"", "magic", "not IMX or IPX"),
        (b"IM", "magic", "not IMX or IPX"),
        (b"IGX" + GOOD[3:], "magic", "IGX"),
        (b"XMI" + GOOD[3:], "magic", "not IMX or IPX"),
        (GOOD[:-1], "length", "282 bytes"),
        (GOOD + b"\xfc", "length", "284 bytes"),
        (b"IMX" + GOOD_IPX[3:], "length", "33 bytes, IMX needs 283"),
        (b"IPX" + GOOD[3:], "length", "283 bytes, IPX needs 33"),
        (_with(GOOD, 282, 0xFD), "terminator", "0xFD"),
        (_with(GOOD_IPX, 32, 0x00), "terminator", "0x00"),
        (_with(GOOD, 5, 0xEE), "head_position", "bit7"),
        (_with(GOOD, 6, 0xC5), "head_position", "bit7"),
        (_with(GOOD, 6, 0x0B), "head_position", "count 1518"),
        (_with(GOOD, 7, 0x03), "range_code", "3"),
        (_with(GOOD, 8, 0xA5), "profile_range", "bit7"),
        (_with(GOOD, 9, 0x93), "profile_range", "bit7"),
        (_with(GOOD, 10, 0xFA), "data_bytes", "bit7"),
        (_with(GOOD, 10, 0x79), "data_bytes", "249, IMX needs 250"),
        (_with(GOOD_IPX, 10, 0x01), "data_bytes", "1, IPX needs 0"),
    ],
)
def test_decode_rejects(packet: bytes, field: str, match: str) -> None:
    with pytest.raises(ImagenexError, match=match) as info:
        decode_return(packet)
    assert info.value.field == field


def test_decode_tolerates_unknown_bits_and_reserved_bytes() -> None:
    # Undefined status bits, reserved bytes and i14 flags are not ours to reject.
    packet = bytearray(GOOD)
    packet[4] |= 0x70
    packet[12:16] = b"\x01\x02\x03\x04"
    packet[17] |= 0x40  # roll error alarm
    packet[24:32] = b"\xff" * 8
    assert decode_return(bytes(packet)) == decode_return(GOOD)
    assert decode_return(memoryview(GOOD)) == decode_return(GOOD)


_i14 = st.integers(-8192, 8191)
_options = st.builds(
    ProtocolOptions,
    status_layout=st.sampled_from(["q", "j"]),
    profile_unit_m=st.sampled_from([0.0005, 0.01, 0.001]),
)


@st.composite
def _returns(draw: st.DrawFn, options: ProtocolOptions) -> SonarReturn:
    """A random valid return whose values lie on the wire's grids, so round trips are exact."""
    imx = draw(st.booleans())
    code = draw(st.sampled_from(sorted(RANGE_CODES)))
    return SonarReturn(
        kind="IMX" if imx else "IPX",
        head_id=draw(st.integers(0, 255)),
        accepted=draw(st.booleans()),
        range_error=draw(st.booleans()),
        frequency_error=draw(st.booleans()),
        internal_error=draw(st.booleans()),
        calibration_error=draw(st.booleans()),
        head_angle_deg=(draw(st.integers(0, 1200)) - 600) * 3 / 10,
        clockwise=draw(st.booleans()),
        range_code=code,
        range_m=RANGE_CODES[code],
        profile_range_m=draw(st.integers(0, 16383)) * options.profile_unit_m,
        data_bytes=250 if imx else 0,
        roll_deg=draw(_i14) / 40,
        pitch_deg=draw(_i14) / 40,
        roll_accel=draw(_i14) * ACCEL_LSB,
        pitch_accel=draw(_i14) * ACCEL_LSB,
        echoes=draw(st.binary(min_size=250, max_size=250)) if imx else b"",
    )


@settings(max_examples=2500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_return_round_trip(data: st.DataObject) -> None:
    options = data.draw(_options)
    ret = data.draw(_returns(options))
    packet = encode_return(ret, options)
    assert len(packet) == (IMX_LEN if ret.kind == "IMX" else IPX_LEN)
    assert packet[-1] == 0xFC
    assert decode_return(packet, options) == ret


@settings(max_examples=500, deadline=None)
@given(
    angle=st.floats(-180, 180),
    roll=st.floats(-204, 204),
    accel=st.floats(-1999, 1999),
    profile=st.floats(0, 8.19),
)
def test_return_quantisation(angle: float, roll: float, accel: float, profile: float) -> None:
    ret = _ret(
        head_angle_deg=angle,
        roll_deg=roll,
        pitch_deg=-roll,
        roll_accel=accel,
        profile_range_m=profile,
    )
    got = decode_return(encode_return(ret))
    assert got.head_angle_deg == pytest.approx(angle, abs=0.15 + 1e-9)
    assert got.roll_deg == pytest.approx(roll, abs=0.0125 + 1e-9)
    assert got.pitch_deg == pytest.approx(-roll, abs=0.0125 + 1e-9)
    assert got.roll_accel == pytest.approx(accel, abs=ACCEL_LSB / 2 + 1e-9)
    assert got.profile_range_m == pytest.approx(profile, abs=0.00025 + 1e-9)


@st.composite
def _packet_like(draw: st.DrawFn) -> bytes:
    """Random bytes shaped like a packet (right magic and length, often right terminator and
    clear bit7s) so that decoding gets past the first checks."""
    magic = draw(st.sampled_from([b"IMX", b"IPX", b"IGX"]))
    length = IPX_LEN if magic == b"IPX" else IMX_LEN
    body = bytearray(draw(st.binary(min_size=length - 3, max_size=length - 3)))
    packet = bytearray(magic) + body
    if draw(st.booleans()):
        packet[-1] = 0xFC
    if draw(st.booleans()):
        for i in (5, 6, 8, 9, 10, 11):
            packet[i] &= 0x7F
    if draw(st.booleans()):
        packet[7] = draw(st.sampled_from(sorted(RANGE_CODES)))
    if draw(st.booleans()):
        packet[10:12] = pack_u14(250 if magic == b"IMX" else 0)
    return bytes(packet)


@settings(max_examples=2000, deadline=None)
@given(_packet_like())
def test_decode_random_packets_only_raise_imagenex_error(packet: bytes) -> None:
    try:
        ret = decode_return(packet)
    except ImagenexError:
        return
    assert decode_return(encode_return(ret)) == ret


# ------------------------------------------------------------------------------- stream parser


def _stream_returns(n: int) -> list[SonarReturn]:
    out = []
    for i in range(n):
        angle = (i * 3 - 600) * 3 / 10
        if i % 4 == 3:
            out.append(_ipx(head_angle_deg=angle, profile_range_m=i * 0.0005))
        else:
            out.append(_ret(head_angle_deg=angle, echoes=bytes((i + k) % 73 for k in range(250))))
    return out


RETURNS = _stream_returns(24)
PACKETS = [encode_return(r) for r in RETURNS]
STREAM = b"".join(PACKETS)


class _Fed(NamedTuple):
    out: list[tuple[float, SonarReturn]]
    parser: ReturnStreamParser


def _feed(chunks: list[bytes]) -> _Fed:
    parser = ReturnStreamParser()
    out: list[tuple[float, SonarReturn]] = []
    for i, chunk in enumerate(chunks):
        out += parser.feed(float(i), chunk)
    return _Fed(out, parser)


def _counters(p: ReturnStreamParser) -> tuple[int, ...]:
    return (p.packets_ok, p.bad_packets, p.bytes_skipped, p.resyncs, p.bytes_in, p.pending)


def _check_invariant(p: ReturnStreamParser, good: list[SonarReturn]) -> None:
    good_bytes = sum(IMX_LEN if r.kind == "IMX" else IPX_LEN for r in good)
    assert p.bytes_in == good_bytes + p.bytes_skipped + p.pending


def test_stream_blob_bytewise_and_random_splits_agree() -> None:
    blob = _feed([STREAM])
    assert [r for _, r in blob.out] == RETURNS
    assert _counters(blob.parser) == (24, 0, 0, 0, len(STREAM), 0)
    assert blob.parser.last_error is None

    bytewise = _feed([STREAM[i : i + 1] for i in range(len(STREAM))])
    assert [r for _, r in bytewise.out] == RETURNS
    assert _counters(bytewise.parser) == _counters(blob.parser)

    rng = random.Random(1234)
    for _ in range(20):
        cuts = sorted(rng.sample(range(1, len(STREAM)), rng.randint(1, 60)))
        chunks = [STREAM[a:b] for a, b in zip([0, *cuts], [*cuts, len(STREAM)], strict=True)]
        fed = _feed(chunks)
        assert [r for _, r in fed.out] == RETURNS
        assert _counters(fed.parser) == _counters(blob.parser)


def test_stream_time_is_that_of_the_completing_chunk() -> None:
    parser = ReturnStreamParser()
    p0, p1 = PACKETS[0], PACKETS[1]
    assert parser.feed(10.0, p0[:100]) == []
    assert parser.feed(11.0, p0[100:] + p1[:5]) == [(11.0, RETURNS[0])]
    assert parser.feed(12.0, p1[5:]) == [(12.0, RETURNS[1])]


def test_stream_garbage_prefix_and_between() -> None:
    prefix = b"\x00\xffI\x49MZ junk IP"  # contains near-magics, but no full I?X
    between = b"\xfc\xfcII"
    stream = prefix + PACKETS[0] + between + PACKETS[1] + PACKETS[2] + b"garbage" + PACKETS[3]
    for chunks in ([stream], [stream[i : i + 1] for i in range(len(stream))]):
        fed = _feed(chunks)
        assert [r for _, r in fed.out] == RETURNS[:4]
        p = fed.parser
        assert (p.packets_ok, p.bad_packets) == (4, 0)
        assert p.bytes_skipped == len(prefix) + len(between) + len(b"garbage")
        assert p.resyncs == 3
        _check_invariant(p, RETURNS[:4])


def test_stream_false_magic_in_garbage_costs_one_bad_packet() -> None:
    stream = b"xxIMXyy" + PACKETS[0] + PACKETS[1]
    fed = _feed([stream])
    assert [r for _, r in fed.out] == RETURNS[:2]
    assert fed.parser.bad_packets == 1
    assert fed.parser.bytes_skipped == 7
    assert fed.parser.resyncs == 1
    assert fed.parser.last_error is not None


def test_stream_false_magic_does_not_delay_the_reply() -> None:
    # The head answers once per command: if a false I?X in garbage made the parser wait for 283
    # bytes, the real reply would sit in the buffer until the next one. The header prefix check
    # rejects the false magic as soon as its 12 bytes are in.
    parser = ReturnStreamParser()
    assert [r for _, r in parser.feed(0.0, b"xxIMXyy" + PACKETS[0])] == RETURNS[:1]
    assert parser.feed(1.0, b"\x00IPX\x00\x80") == []  # too short to judge: held back
    assert parser.pending == 5
    assert [r for _, r in parser.feed(2.0, PACKETS[1])] == RETURNS[1:2]
    assert parser.bad_packets == 2


@pytest.mark.parametrize(
    ("index", "value", "field"),
    [(282, 0x00, "terminator"), (7, 0x03, "range_code"), (10, 0x79, "data_bytes")],
)
def test_stream_bad_packet_counted_and_skipped(index: int, value: int, field: str) -> None:
    bad = _with(PACKETS[0], index, value)
    stream = bad + b"".join(PACKETS[1:])
    for chunks in ([stream], [stream[i : i + 7] for i in range(0, len(stream), 7)]):
        fed = _feed(chunks)
        assert [r for _, r in fed.out] == RETURNS[1:]
        p = fed.parser
        assert (p.packets_ok, p.bad_packets, p.bytes_skipped, p.resyncs) == (23, 1, IMX_LEN, 1)
        assert p.last_error is not None
        assert field in p.last_error
        _check_invariant(p, RETURNS[1:])


def test_stream_bad_packet_in_the_middle() -> None:
    bad = _with(PACKETS[5], 282, 0xFD)
    stream = b"".join(PACKETS[:5]) + bad + b"".join(PACKETS[6:])
    fed = _feed([stream])
    assert [r for _, r in fed.out] == RETURNS[:5] + RETURNS[6:]
    assert (fed.parser.bad_packets, fed.parser.resyncs) == (1, 1)


def test_stream_truncated_packet_then_good_ones() -> None:
    # A packet cut short (e.g. the head reset mid-reply) swallows the next packet's start into
    # its 283-byte window; it fails validation and the parser finds the packet after.
    stream = PACKETS[0][:150] + b"".join(PACKETS[1:])
    fed = _feed([stream])
    got = [r for _, r in fed.out]
    assert got == RETURNS[1:]
    assert fed.parser.bad_packets >= 1
    _check_invariant(fed.parser, got)


def test_stream_ignores_852_style_igx() -> None:
    igx = b"IGX\x11\x45" + b"\x00" * 100
    fed = _feed([igx + PACKETS[0]])
    assert [r for _, r in fed.out] == RETURNS[:1]
    assert fed.parser.bytes_skipped == len(igx)


def test_stream_reset() -> None:
    parser = ReturnStreamParser()
    assert parser.feed(0.0, PACKETS[0][:50]) == []
    parser.reset()
    assert (parser.bad_packets, parser.bytes_skipped, parser.pending) == (1, 50, 0)
    assert parser.last_error is not None
    parser.reset()  # nothing pending: nothing counted
    assert parser.bad_packets == 1
    assert [r for _, r in parser.feed(1.0, PACKETS[1])] == [RETURNS[1]]
    _check_invariant(parser, [RETURNS[1]])


def test_stream_options_are_used() -> None:
    options = ProtocolOptions(status_layout="j", profile_unit_m=0.01)
    parser = ReturnStreamParser(options)
    ((_, ret),) = parser.feed(0.0, PACKETS[0])
    assert ret == decode_return(PACKETS[0], options)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.integers(1, len(STREAM) - 1), max_size=40, unique=True))
def test_stream_hypothesis_splits(cuts: list[int]) -> None:
    cuts.sort()
    chunks = [STREAM[a:b] for a, b in zip([0, *cuts], [*cuts, len(STREAM)], strict=True)]
    fed = _feed(chunks)
    assert [r for _, r in fed.out] == RETURNS
    # Each return carries the time of the chunk holding its last byte.
    ends = np.cumsum([len(p) for p in PACKETS]) - 1
    expected_t = [
        float(np.searchsorted(np.array([*cuts, len(STREAM)]), e, side="right")) for e in ends
    ]
    assert [t for t, _ in fed.out] == expected_t


_noise = st.lists(
    st.one_of(
        st.binary(max_size=50),
        st.sampled_from([b"IMX", b"IPX", b"IGX", b"I", b"IM", b"\xfc", *PACKETS[:4]]),
        st.builds(lambda p, i: p[:i], st.sampled_from(PACKETS[:4]), st.integers(0, 282)),
    ),
    max_size=25,
)


@settings(max_examples=10_000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_noise, st.data())
def test_stream_random_bytes_never_raise(parts: list[bytes], data: st.DataObject) -> None:
    stream = b"".join(parts)
    whole = _feed([stream])
    _check_invariant(whole.parser, [r for _, r in whole.out])
    assert whole.parser.pending < IMX_LEN
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=10)))
    chunks = [stream[a:b] for a, b in zip([0, *cuts], [*cuts, len(stream)], strict=True)]
    split = _feed(chunks)
    assert [r for _, r in split.out] == [r for _, r in whole.out]
    assert _counters(split.parser) == _counters(whole.parser)
    assert split.parser.last_error == whole.parser.last_error
    split.parser.reset()
    assert split.parser.pending == 0


def test_stream_fast_enough() -> None:
    # Hot path: hundreds of packets per second are needed; this should take a few ms.
    blob = STREAM * 40  # 960 packets
    t0 = time.perf_counter()
    fed = _feed([blob[i : i + 1460] for i in range(0, len(blob), 1460)])  # TCP-segment chunks
    elapsed = time.perf_counter() - t0
    assert len(fed.out) == 960
    assert elapsed < 1.0, f"{elapsed:.3f} s for 960 packets"


# ----------------------------------------------------------------- real bytes: IMAGENEX 852 files

RECORD_852 = 640
RETURN_OFFSET_852 = 100


class Header852(NamedTuple):
    magic: bytes
    head_id: int
    status: int
    head_count: int
    range_m: int
    profile_range_cm: int
    data_bytes: int


def unpack_852_header(ret: bytes) -> Header852:
    """The 12-byte return header of an 852 head, using the codec's 7-bit unpackers.

    Layout (I852): ``'I', 'G'|'M'|'P', 'X', head ID, status, head position LO/HI, range (m),
    profile range LO/HI (cm), data bytes LO/HI``.
    """
    angle_831, _ = unpack_head(ret[5], ret[6])
    return Header852(
        magic=ret[:3],
        head_id=ret[3],
        status=ret[4],
        head_count=round(angle_831 * 10 / 3) + 600,  # back to the raw count v
        range_m=ret[7],
        profile_range_cm=unpack_u14(ret[8], ret[9]),
        data_bytes=unpack_u14(ret[10], ret[11]),
    )


FILES_852 = {"19_26_51-2016_11_18-sonar.852": 917, "hydroball.852": 177}


@pytest.mark.parametrize(("name", "n_records"), sorted(FILES_852.items()))
def test_real_852_files(name: str, n_records: int) -> None:
    data = (DATA_852 / name).read_bytes()
    assert len(data) == n_records * RECORD_852
    for i in range(n_records):
        rec = data[i * RECORD_852 : (i + 1) * RECORD_852]
        assert rec[:3] == b"852"
        assert int.from_bytes(rec[4:6], "big") == 640
        assert int.from_bytes(rec[6:8], "big") == 513  # 12 + 500 + 1 bytes to read
        ret = rec[RETURN_OFFSET_852:]
        h = unpack_852_header(ret)
        assert h.magic == b"IGX", i
        assert (h.head_id, h.status) == (0x11, 0x45)
        assert h.data_bytes == 500
        assert all(b & 0x80 == 0 for b in ret[5:12])  # 7-bit packed bytes, as we validate
        assert ret[12 + 500] == 0xFC
        assert not any(rec[RETURN_OFFSET_852 + 12 + 500 + 1 :])  # zero fill to 640
        assert h.profile_range_cm <= h.range_m * 100
        assert h.head_count == 1400  # 0° on the 852's 0.15° scale
        # Our 831L decoder must refuse the 852's 500-point return by its magic.
        with pytest.raises(ImagenexError) as info:
            decode_return(ret[:513])
        assert info.value.field == "magic"


def test_real_852_first_record() -> None:
    data = (DATA_852 / "19_26_51-2016_11_18-sonar.852").read_bytes()
    ret = data[RETURN_OFFSET_852 : RETURN_OFFSET_852 + 513]
    assert ret[:12] == bytes.fromhex("49 47 58 11 45 78 0A 0A 40 03 74 03")
    h = unpack_852_header(ret)
    assert h.range_m == 10
    assert h.profile_range_cm == 448
    assert data[8:20] == b"18-Nov-2016\x00"


def test_real_852_through_stream_parser() -> None:
    # Real IGX bytes are not 831L packets: the parser must skip them (without raising) and
    # still find an 831L packet spliced in between two records.
    data = (DATA_852 / "hydroball.852").read_bytes()
    stream = data[: 3 * RECORD_852] + PACKETS[0] + data[3 * RECORD_852 :]
    fed = _feed([stream[i : i + 4096] for i in range(0, len(stream), 4096)])
    # Echo bytes could in principle contain a false I?X; the good packet must come out anyway.
    assert RETURNS[0] in [r for _, r in fed.out]
    _check_invariant(fed.parser, [r for _, r in fed.out])
