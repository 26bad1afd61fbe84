"""Khepera III wire format and unit conversions: pure functions, no I/O.

Expected bytes are written out literally (from shared/design/khepera3-protocol.md), not
produced by the code under test, so that the driver and the emulator -- which share the
command table -- cannot agree on a mistake.
"""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import protocol, units
from drivers.errors import (
    KheperaArgumentError,
    KheperaCommandRejected,
    KheperaError,
    KheperaProtocolError,
)
from drivers.protocol import (
    COMMANDS,
    LineBuffer,
    encode_request,
    parse_ambient,
    parse_battery,
    parse_encoders,
    parse_proximity,
    parse_request,
    parse_speeds,
    parse_ultrasound,
    parse_version,
    split_reply,
)
from drivers.units import UNITS_V2, UNITS_V3, FirmwareVersion, units_for_firmware
from slam_core import khepera3

PAGE_G_EXAMPLE = b"g,1,27,2900,100000,0,0,0,0,0,0,0,0,0,0,0,0,1800"


# ---------------------------------------------------------------------- requests
@pytest.mark.parametrize(("letter", "args", "expected"), [
    ("D", (20000, 20000), b"D,l20000,l20000\n"),      # the page's example
    ("D", (-300, 0), b"D,l-300,l0\n"),
    ("B", (), b"B\n"),
    ("C", (0, 31), b"C,0,d31\n"),
    ("G", (3,), b"G,3\n"),
    ("H", (0, 620, 10, 3), b"H,d0,d620,d10,d3\n"),
    ("I", (0, -5), b"I,l0,l-5\n"),
    ("K", (1, 0), b"K,1,0\n"),
    ("V", (5,), b"V,5\n"),
    ("Z", (), b"Z\n"),
])
def test_encode_request_literal(letter, args, expected):
    assert encode_request(letter, *args) == expected


@pytest.mark.parametrize(("letter", "args"), [
    ("X", ()),                 # unknown command
    ("D", (1,)),               # too few arguments
    ("B", (1,)),               # too many
    ("D", (2**31, 0)),         # beyond 32 bits
    ("C", (256, 0)),           # beyond 8 bits
    ("C", (-1, 0)),            # 8-bit arguments are unsigned
    ("H", (0, 2**15, 0, 0)),   # beyond 16 bits
    ("G", (True,)),            # bool is not an integer here
    ("G", (3.0,)),
])
def test_encode_request_rejects_before_sending(letter, args):
    with pytest.raises(KheperaArgumentError) as info:
        encode_request(letter, *args)
    assert isinstance(info.value, ValueError)
    assert isinstance(info.value, KheperaError)


def _args_for(spec):
    ranges = {8: (0, 255), 16: (-(2**15), 2**15 - 1), 32: (-(2**31), 2**31 - 1)}
    return st.tuples(*(st.integers(*ranges[w]) for w in spec.args))


@given(st.sampled_from(sorted(COMMANDS)).flatmap(
    lambda letter: st.tuples(st.just(letter), _args_for(COMMANDS[letter]))))
def test_request_round_trip(letter_args):
    letter, args = letter_args
    line = encode_request(letter, *args)
    assert line.endswith(b"\n") and len(line) - 1 <= protocol.MAX_REQUEST_CHARS
    assert parse_request(line[:-1]) == (letter, args)


@pytest.mark.parametrize("line", [
    b"D,20000,20000",     # 32-bit arguments need the l prefix (kh3server strips one char)
    b"C,d0,d31",          # 8-bit index carries no prefix
    b"C,0,l31",           # wrong prefix
    b"G",                 # missing argument
    b"G,3,4",
    b"g,3",               # lower case is a reply, not a request
    b"Q",
    b"G,+3",
    b"G, 3",
    b"G,3x",
    b"D,l99999999999,l0",
    b"B,",
    b"I,l" + b"1" * 80,   # longer than 82 characters
])
def test_parse_request_rejects(line):
    with pytest.raises(KheperaProtocolError):
        parse_request(line)


# ---------------------------------------------------------------------- replies
def test_page_example_ultrasound_reply():
    reading = parse_ultrasound(PAGE_G_EXAMPLE, 3)
    assert reading.sensor == 3
    assert reading.ranges_m == (0.27,)
    assert reading.echoes[0].amplitude == 2900 and reading.echoes[0].timestamp == 100000
    assert reading.noise == 1800


def test_dollar_is_rejection_for_every_command():
    for letter in COMMANDS:
        with pytest.raises(KheperaCommandRejected):
            split_reply(b"$", letter)


@pytest.mark.parametrize(("line", "letter"), [
    (b"r,1", "R"),                     # too few fields
    (b"r,1,2,3", "R"),                 # too many
    (b"d,", "D"),                      # empty field
    (b"e,1,2", "R"),                   # another command's reply
    (b"R,1,2", "R"),                   # upper case
    (b"r,1, 2", "R"),
    (b"r,+1,2", "R"),
    (b"r,1_000,2", "R"),               # Python's int() would take it
    (b"r,\xd9\xa1,2", "R"),            # an Arabic-Indic digit, also taken by int()
    (b"r,2147483648,0", "R"),          # beyond signed 32 bits
    (b"r,1,2\x8f", "R"),
    (b"$$", "R"),
    (b"g,6," + b"0," * 15 + b"0", "G"),  # six echoes
    (b"n," + b"65536," * 11 + b"0", "N"),
    (b"v,7,10000", "V"),               # frac beyond 1e-4 units
])
def test_malformed_replies_raise(line, letter):
    with pytest.raises(KheperaProtocolError):
        if letter == "G":
            parse_ultrasound(line, 1)
        elif letter == "N":
            parse_proximity(line)
        elif letter == "V":
            parse_battery(line, 0)
        else:
            parse_encoders(line, UNITS_V3)
    # the messages quote the offending bytes
    with pytest.raises(KheperaError, match=r"b'"):
        parse_encoders(b"r,x,1", UNITS_V3)


def test_parse_values():
    assert parse_version(b"b,3,0") == FirmwareVersion(3, 0)
    enc = parse_encoders(b"r,1000,-2000", UNITS_V2)
    assert (enc.left_counts, enc.right_counts) == (1000, -2000)
    assert enc.left_m == pytest.approx(1000 * khepera3.METRES_PER_COUNT)
    assert parse_encoders(b"r,1000,0", UNITS_V3).left_m == pytest.approx(0.03068)
    speeds = parse_speeds(b"e,21872,-14401", UNITS_V3)
    assert speeds.left_mps == pytest.approx(0.1) and speeds.right_raw == -14401
    prox = parse_proximity(b"n,3983,3561,1945,1093,420,193,60,23,11,2000,2100,777")
    assert len(prox.raw) == 11 and len(prox.distances_m) == 9 and prox.timestamp == 777
    assert prox.distances_m[:5] == pytest.approx((0.0, 0.0135, 0.0225, 0.0315, 0.0495))
    amb = parse_ambient(b"o,1,2,3,4,5,6,7,8,9,10,11,12")
    assert amb.raw == tuple(range(1, 12)) and amb.timestamp == 12


@pytest.mark.parametrize(("line", "k", "value"), [
    (b"v,7,4000", 0, 7.4),
    (b"v,-0,3120", 1, -0.312),   # kh3server prints the sign on the integer part
    (b"v,-1,5", 2, -1.0005),
    (b"v,045", 3, 45.0),         # kh3server pads mAh to three digits
    (b"v,27,5000", 4, 27.5),
    (b"v,-5,2500", 4, -5.25),
    (b"v,88", 5, 88.0),
])
def test_parse_battery(line, k, value):
    assert parse_battery(line, k) == pytest.approx(value)


def test_parse_battery_field_count_depends_on_k():
    with pytest.raises(KheperaProtocolError):
        parse_battery(b"v,45", 0)
    with pytest.raises(KheperaProtocolError):
        parse_battery(b"v,7,4000", 3)


_PARSERS = [
    lambda line: parse_encoders(line, UNITS_V2),
    lambda line: parse_speeds(line, UNITS_V3),
    lambda line: parse_ultrasound(line, 2),
    parse_proximity,
    parse_ambient,
    parse_version,
    lambda line: parse_battery(line, 0),
    lambda line: parse_battery(line, 3),
    lambda line: protocol.parse_ack(line, "D"),
]

_reply_like = st.one_of(
    st.binary(max_size=120),
    st.lists(st.one_of(st.integers(-(2**33), 2**33).map(lambda v: str(v).encode()),
                       st.sampled_from([b"", b"-", b"+1", b"007", b"-0", b" 1", b"\xff"])),
             max_size=20).flatmap(
        lambda fields: st.sampled_from([b"r", b"e", b"g", b"n", b"o", b"b", b"v", b"d", b"$"])
        .map(lambda head: b",".join([head, *fields]))),
)


def _check_valid(value):
    """A returned value is whole: right sizes, integers in range, finite SI values."""
    if value is None:
        return
    if isinstance(value, float):
        assert math.isfinite(value)
    elif isinstance(value, protocol.EncoderReading):
        assert -(2**31) <= value.left_counts < 2**31 and -(2**31) <= value.right_counts < 2**31
        assert math.isfinite(value.left_m) and math.isfinite(value.right_m)
    elif isinstance(value, protocol.WheelSpeeds):
        assert math.isfinite(value.left_mps) and math.isfinite(value.right_mps)
    elif isinstance(value, protocol.UltrasoundReading):
        assert len(value.echoes) <= 5
        assert all(0 <= e.distance_m <= 655.35 and 0 <= e.amplitude <= 0xFFFF
                   for e in value.echoes)
    elif isinstance(value, protocol.ProximityReading):
        assert len(value.raw) == 11 and len(value.distances_m) == 9
        assert all(0 <= r <= 0xFFFF for r in value.raw)
        assert all(d >= 0 for d in value.distances_m)
    elif isinstance(value, protocol.AmbientReading):
        assert len(value.raw) == 11
    elif isinstance(value, FirmwareVersion):
        assert 0 <= value.version <= 0xFFFF
    else:  # pragma: no cover - a parser returned something unexpected
        raise AssertionError(f"unexpected value {value!r}")


@settings(max_examples=300, deadline=None)
@given(_reply_like, st.sampled_from(range(len(_PARSERS))))
def test_fuzz_parsers_return_whole_values_or_typed_errors(line, which):
    try:
        value = _PARSERS[which](line)
    except (KheperaProtocolError, KheperaCommandRejected) as err:
        assert repr(line) in str(err)  # the message quotes the offending bytes
        return
    _check_valid(value)


# ---------------------------------------------------------------------- framing
def test_line_buffer_strips_crlf_and_keeps_partial():
    buf = LineBuffer(b"\n")
    assert buf.feed(b"r,1,") == []
    assert buf.pending == b"r,1,"
    assert buf.feed(b"2\r\nd\r\nz") == [b"r,1,2", b"d"]
    assert buf.pending == b"z"
    buf.clear()
    assert buf.feed(b"\r\n") == [b""]


def test_line_buffer_request_terminators():
    buf = LineBuffer(b"\r\n", 82)
    assert buf.feed(b"B\rR\nZ\r\n") == [b"B", b"R", b"Z", b""]


def test_line_buffer_drops_overlong_lines():
    buf = LineBuffer(b"\n", 10)
    assert buf.feed(b"x" * 25) == []
    assert len(buf.pending) <= 10 and buf.overflows == 1
    assert buf.feed(b"yyy\nd\n") == [b"d"]  # the rest of the long line is dropped too
    assert buf.feed(b"0123456789A\n") == [] and buf.overflows == 2


@given(st.binary(max_size=300), st.lists(st.integers(1, 40), max_size=30))
def test_line_buffer_chunking_does_not_matter(stream, cuts):
    whole = LineBuffer(b"\n", 64)
    expected = whole.feed(stream)
    chunked = LineBuffer(b"\n", 64)
    got, pos = [], 0
    for n in cuts:
        got += chunked.feed(stream[pos:pos + n])
        pos += n
    got += chunked.feed(stream[pos:])
    assert got == expected
    assert chunked.overflows == whole.overflows
    assert all(len(line) <= 64 and b"\n" not in line for line in got)


# ---------------------------------------------------------------------- units
def test_unit_factors_follow_firmware_version():
    assert units_for_firmware(FirmwareVersion(2, 9)) is UNITS_V2
    assert units_for_firmware(FirmwareVersion(3, 0)) is UNITS_V3
    assert UNITS_V2.metres_per_count == khepera3.METRES_PER_COUNT
    assert UNITS_V2.metres_per_count * 1e3 == pytest.approx(0.0466, abs=5e-5)
    assert UNITS_V3.metres_per_count * 1e3 == pytest.approx(0.03068)
    assert UNITS_V2.speed_to_units(0.1) == 14401          # mm/s = value / 144.01
    assert UNITS_V3.speed_to_units(0.1) == 21872          # value = mm/s x 218.72
    assert UNITS_V2.max_speed_mps == pytest.approx(43000 / 144010)
    assert UNITS_V3.max_speed_mps == pytest.approx(khepera3.MAX_WHEEL_SPEED_MPS, abs=1e-5)


@pytest.mark.parametrize("factors", [UNITS_V2, UNITS_V3])
@pytest.mark.parametrize("speed", [0.31, -0.31, math.nan, math.inf])
def test_speed_beyond_device_maximum_is_rejected(factors, speed):
    with pytest.raises(KheperaArgumentError):
        factors.speed_to_units(speed)


@given(st.sampled_from([UNITS_V2, UNITS_V3]), st.floats(-0.298, 0.298))
def test_speed_round_trip(factors, speed):
    value = factors.speed_to_units(speed)
    assert abs(factors.units_to_speed(value) - speed) <= 0.5 / factors.speed_units_per_mps + 1e-12
    assert factors.speed_to_units(factors.units_to_speed(value)) == value


@given(st.sampled_from([UNITS_V2, UNITS_V3]), st.integers(-(2**31), 2**31 - 1))
def test_count_round_trip(factors, counts):
    assert factors.metres_to_counts(factors.counts_to_metres(counts)) == counts


@given(st.floats(0.0, 0.445))
def test_ir_calibration_round_trip(distance):
    raw = units.ir_raw_from_distance(distance)
    assert 7 <= raw <= 3983
    assert units.ir_distance_from_raw(raw) == pytest.approx(distance, abs=1e-9)


@given(st.lists(st.integers(0, 4095), min_size=1, max_size=11))
def test_all_ir_distances_at_once_are_each_ones(raws):
    assert units.ir_distances_from_raw(raws) == tuple(map(units.ir_distance_from_raw, raws))


def test_ir_calibration_ends():
    assert units.ir_distance_from_raw(4095) == 0.0
    assert units.ir_distance_from_raw(6) == math.inf
    assert units.ir_raw_from_distance(1.0) == 7.0
    raws = [units.ir_raw_from_distance(d / 100) for d in range(45)]
    assert all(a >= b for a, b in zip(raws, raws[1:], strict=False))


def test_firmware_version_parse():
    assert FirmwareVersion.parse("3.0") == FirmwareVersion(3, 0)
    assert FirmwareVersion.parse("2") == FirmwareVersion(2, 0)
    assert str(FirmwareVersion(3, 1)) == "3.1"
    with pytest.raises(ValueError):
        FirmwareVersion.parse("three")
