"""The Khepera III serial protocol as pure functions: no I/O, no clock, no state but a buffer.

Wire format (``shared/design/khepera3-protocol.md``):

* request: an upper-case letter, comma-separated arguments, ``\\n`` (``\\r`` accepted too),
  at most :data:`MAX_REQUEST_CHARS` characters before the terminator.  Arguments wider than
  8 bits carry a type prefix: ``d`` 16-bit, ``l`` 32-bit (``D,l20000,l20000``);
* reply: the command letter in lower case, comma-separated decimal fields, ``\\r\\n``;
  ``$\\r\\n`` for an unknown command or wrong arguments.

:data:`COMMANDS` is the command table; both the driver (:mod:`drivers.khepera3`) and the
emulator (:mod:`mock_hw.emulator`) read argument widths and reply sizes from it.  The
``parse_*`` functions turn one reply line into a frozen dataclass in SI units, or raise
:class:`~drivers.errors.KheperaProtocolError` / :class:`~drivers.errors.KheperaCommandRejected`
quoting the line -- never a half-parsed value.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

from drivers.errors import KheperaArgumentError, KheperaCommandRejected, KheperaProtocolError
from drivers.units import FirmwareVersion, UnitFactors, ir_distances_from_raw

#: Longest request the firmware reads before its terminator (kh3server: 83-byte buffer).
MAX_REQUEST_CHARS = 82
#: Longest reply line the driver accepts; a full five-echo ``g`` line exceeds 82 characters.
MAX_REPLY_CHARS = 128
REJECTED = b"$"
N_ULTRASOUND = 5
N_IR = 11
N_IR_RANGE = 9
"""IR0..IR8 look sideways and get distances; IR9/IR10 look at the ground."""

_PREFIX = {8: "", 16: "d", 32: "l"}
_RANGE = {8: (0, 255), 16: (-(2**15), 2**15 - 1), 32: (-(2**31), 2**31 - 1)}
_FIELD = re.compile(rb"-?[0-9]{1,10}")
_FIELDS = re.compile(rb"(?:,-?[0-9]{1,10})*")
_ARG = re.compile(rb"([dl]?)(-?[0-9]{1,10})")


@dataclass(frozen=True)
class CommandSpec:
    """One row of the command table."""

    letter: str
    args: tuple[int, ...]
    """Bit width of each request argument: 8 (no prefix), 16 (``d``), 32 (``l``)."""
    reply_fields: tuple[int, ...]
    """Allowed numbers of reply fields after the letter."""
    meaning: str


COMMANDS: dict[str, CommandSpec] = {spec.letter: spec for spec in (
    CommandSpec("A", (8,), (0,), "Braitenberg demo: 0 on IR, 1 on US, 2 stop"),
    CommandSpec("B", (), (2,), "firmware version and revision"),
    CommandSpec("C", (8, 16), (0,), "configure: index, value"),
    CommandSpec("D", (32, 32), (0,), "set wheel speeds, closed loop"),
    CommandSpec("E", (), (2,), "measured wheel speeds"),
    CommandSpec("F", (32, 32), (0,), "go to encoder position with speed profile"),
    CommandSpec("G", (8,), (1 + 3 * N_ULTRASOUND + 1,), "ultrasonic sensor 1..5"),
    CommandSpec("H", (16, 16, 16, 16), (0,), "PID gains: loop, Kp, Ki, Kd"),
    CommandSpec("I", (32, 32), (0,), "set the encoder counters"),
    CommandSpec("J", (32, 32), (0,), "speed profile: max speed, acceleration"),
    CommandSpec("K", (8, 8), (0,), "LED: index, state"),
    CommandSpec("L", (32, 32), (0,), "open-loop PWM"),
    CommandSpec("M", (), (0,), "re-initialise the motor controllers"),
    CommandSpec("N", (), (N_IR + 1,), "IR proximity values and timestamp"),
    CommandSpec("O", (), (N_IR + 1,), "IR ambient values and timestamp"),
    CommandSpec("P", (32, 32), (0,), "go to encoder position, no profile"),
    CommandSpec("R", (), (2,), "encoder counters"),
    CommandSpec("V", (8,), (1, 2), "battery: 0 V, 1 I, 2 mean I, 3 mAh, 4 degC, 5 %"),
    CommandSpec("Z", (), (0,), "reset the relative timestamp"),
)}


# ---------------------------------------------------------------------- requests
def encode_request(letter: str, *args: int) -> bytes:
    """Request line for ``letter`` with integer ``args``, e.g. ``b"D,l100,l-100\\n"``.

    Raises :class:`~drivers.errors.KheperaArgumentError` (a ``ValueError``) for an unknown
    letter, a wrong argument count or a value that does not fit its width.
    """
    spec = COMMANDS.get(letter)
    if spec is None:
        raise KheperaArgumentError(f"unknown command letter {letter!r}")
    if len(args) != len(spec.args):
        raise KheperaArgumentError(
            f"command {letter} takes {len(spec.args)} arguments, got {len(args)}")
    parts = [letter]
    for value, width in zip(args, spec.args, strict=True):
        lo, hi = _RANGE[width]
        if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
            raise KheperaArgumentError(
                f"command {letter}: argument {value!r} is not an integer in [{lo}, {hi}]")
        parts.append(f"{_PREFIX[width]}{value}")
    line = ",".join(parts).encode("ascii")
    if len(line) > MAX_REQUEST_CHARS:  # cannot happen with the table above; kept as a guard
        raise KheperaArgumentError(f"request {line!r} exceeds {MAX_REQUEST_CHARS} characters")
    return line + b"\n"


def parse_request(line: bytes) -> tuple[str, tuple[int, ...]]:
    """Letter and arguments of one request line (no terminator), as the device reads it.

    Strict: every argument must carry the prefix of its width and fit it.  Raises
    :class:`~drivers.errors.KheperaProtocolError`; the emulator answers ``$`` then.
    """
    if len(line) > MAX_REQUEST_CHARS:
        raise KheperaProtocolError(f"request longer than {MAX_REQUEST_CHARS} characters: {line!r}")
    parts = line.split(b",")
    letter = parts[0].decode("ascii", "replace")
    spec = COMMANDS.get(letter)
    if spec is None:
        raise KheperaProtocolError(f"unknown command {line!r}")
    if len(parts) - 1 != len(spec.args):
        raise KheperaProtocolError(
            f"command {letter} takes {len(spec.args)} arguments: {line!r}")
    values = []
    for raw, width in zip(parts[1:], spec.args, strict=True):
        match = _ARG.fullmatch(raw)
        lo, hi = _RANGE[width]
        if match is None or match.group(1).decode() != _PREFIX[width]:
            raise KheperaProtocolError(f"bad argument {raw!r} (width {width}) in {line!r}")
        value = int(match.group(2))
        if not lo <= value <= hi:
            raise KheperaProtocolError(f"argument {raw!r} out of range in {line!r}")
        values.append(value)
    return letter, tuple(values)


# ---------------------------------------------------------------------- framing
class LineBuffer:
    """Split a byte stream into lines.

    Parameters
    ----------
    terminators
        Bytes that end a line: ``b"\\n"`` for replies (a trailing ``\\r`` is stripped),
        ``b"\\r\\n"`` for requests (either ends a line; the empty line between a ``\\r\\n``
        pair is returned as ``b""``).
    max_chars
        A line longer than this is dropped up to its terminator and counted in
        :attr:`overflows`, so garbage without terminators cannot grow the buffer.
    """

    def __init__(self, terminators: bytes = b"\n", max_chars: int = MAX_REPLY_CHARS) -> None:
        self._pattern = re.compile(b"[" + re.escape(terminators) + b"]")
        self._strip_cr = b"\r" not in terminators
        self.max_chars = max_chars
        self._buf = bytearray()
        self._discarding = False
        self.overflows = 0

    def feed(self, data: bytes) -> list[bytes]:
        """Add ``data``; return the lines it completed (without terminators)."""
        self._buf += data
        lines: list[bytes] = []
        while True:
            match = self._pattern.search(self._buf)
            if match is None:
                break
            end = match.start()
            line = bytes(self._buf[:end])
            del self._buf[:end + 1]
            if self._strip_cr and line.endswith(b"\r"):
                line = line[:-1]
            if self._discarding:
                self._discarding = False
            elif len(line) > self.max_chars:
                self.overflows += 1
            else:
                lines.append(line)
        if len(self._buf) > self.max_chars:
            if not self._discarding:
                self.overflows += 1
            self._discarding = True
            self._buf.clear()
        return lines

    @property
    def pending(self) -> bytes:
        """Bytes of the incomplete last line."""
        return bytes(self._buf)

    def clear(self) -> None:
        """Forget the incomplete line (the next bytes start a new one)."""
        self._buf.clear()
        self._discarding = False


# ---------------------------------------------------------------------- replies
@dataclass(frozen=True)
class EncoderReading:
    """Encoder counters (``R``) and the wheel travel they stand for."""

    left_m: float
    right_m: float
    left_counts: int
    right_counts: int


@dataclass(frozen=True)
class WheelSpeeds:
    """Measured wheel speeds (``E``)."""

    left_mps: float
    right_mps: float
    left_raw: int
    right_raw: int


@dataclass(frozen=True)
class Echo:
    """One ultrasound echo."""

    distance_m: float
    amplitude: int
    """Echo amplitude, device units."""
    timestamp: int
    """Device timestamp of the echo (units not documented)."""


@dataclass(frozen=True)
class UltrasoundReading:
    """One ultrasonic sensor (``G,n``): echoes nearest first, and the noise level."""

    sensor: int
    """Sensor number 1..5 (US1 left ... US5 right)."""
    echoes: tuple[Echo, ...]
    noise: int

    @property
    def ranges_m(self) -> tuple[float, ...]:
        return tuple(e.distance_m for e in self.echoes)


@dataclass(frozen=True)
class ProximityReading:
    """IR proximity (``N``): 11 raw values and the distances they imply."""

    raw: tuple[int, ...]
    """IR0..IR10 raw values (0..4095 on 12-bit firmware)."""
    distances_m: tuple[float, ...]
    """IR0..IR8 distance to a white obstacle from the calibration table; ``inf`` = none."""
    timestamp: int


@dataclass(frozen=True)
class AmbientReading:
    """IR ambient light (``O``): 11 raw values."""

    raw: tuple[int, ...]
    timestamp: int


@dataclass(frozen=True)
class BatteryStatus:
    """Battery gauge (``V,0`` .. ``V,5``)."""

    voltage_v: float
    current_a: float
    """Instantaneous current; negative while discharging *(inferred)*."""
    average_current_a: float
    remaining_mah: int
    temperature_c: float
    remaining_pct: int


def split_reply(line: bytes, letter: str) -> tuple[bytes, ...]:
    """Fields of a reply ``line`` (no terminator) to command ``letter``.

    Checks the letter, the field syntax (``-?digits``) and the field count of the command
    table.  Raises :class:`~drivers.errors.KheperaCommandRejected` for ``$`` and
    :class:`~drivers.errors.KheperaProtocolError` otherwise.
    """
    if line == REJECTED:
        raise KheperaCommandRejected(f"device rejected command {letter}: {line!r}")
    parts = line.split(b",")
    if parts[0] != letter.lower().encode("ascii"):
        raise KheperaProtocolError(f"reply to {letter} must start with {letter.lower()!r}: {line!r}")
    fields = tuple(parts[1:])
    # one match for the whole line (a reply is read every few ms); per field only to say
    # which one is bad
    if _FIELDS.fullmatch(line, len(parts[0])) is None:
        for field in fields:
            if _FIELD.fullmatch(field) is None:
                raise KheperaProtocolError(f"bad field {field!r} in reply to {letter}: {line!r}")
    allowed = COMMANDS[letter].reply_fields
    if len(fields) not in allowed:
        raise KheperaProtocolError(
            f"reply to {letter} needs {' or '.join(map(str, allowed))} fields, "
            f"got {len(fields)}: {line!r}")
    return fields


def _ints(fields: Sequence[bytes], lo: int, hi: int, line: bytes) -> tuple[int, ...]:
    values = tuple(map(int, fields))
    _in_range(values, lo, hi, line)
    return values


def _in_range(values: Sequence[int], lo: int, hi: int, line: bytes) -> None:
    """Raise naming the first of ``values`` outside [lo, hi], if any."""
    if values and (min(values) < lo or max(values) > hi):
        bad = next(v for v in values if not lo <= v <= hi)
        raise KheperaProtocolError(f"value {bad} outside [{lo}, {hi}] in {line!r}")


_U16 = (0, 0xFFFF)
_U32 = (0, 0xFFFF_FFFF)
_I32 = (-(2**31), 2**31 - 1)


def parse_ack(line: bytes, letter: str) -> None:
    """A field-less acknowledgement such as ``d``."""
    split_reply(line, letter)


def parse_version(line: bytes) -> FirmwareVersion:
    """``b,<version>,<revision>``."""
    version, revision = _ints(split_reply(line, "B"), *_U16, line)
    return FirmwareVersion(version, revision)


def parse_encoders(line: bytes, units: UnitFactors) -> EncoderReading:
    """``r,<left>,<right>``: signed 32-bit counts."""
    left, right = _ints(split_reply(line, "R"), *_I32, line)
    return EncoderReading(units.counts_to_metres(left), units.counts_to_metres(right),
                          left, right)


def parse_speeds(line: bytes, units: UnitFactors) -> WheelSpeeds:
    """``e,<left>,<right>`` in speed units."""
    left, right = _ints(split_reply(line, "E"), *_I32, line)
    return WheelSpeeds(units.units_to_speed(left), units.units_to_speed(right), left, right)


def parse_ultrasound(line: bytes, sensor: int) -> UltrasoundReading:
    """``g,<n>,(<dist_cm>,<ampl>,<time>)x5,<noise>``; only the first ``n`` slots are echoes."""
    values = list(map(int, split_reply(line, "G")))  # all -?digits: int() cannot fail
    count = values[0]
    if 0 <= min(values) and max(values) <= 0xFFFF and count <= N_ULTRASOUND:
        # every field within its range (u16 is inside i32): the usual reply, no field checks
        return UltrasoundReading(sensor, tuple(
            Echo(values[1 + 3 * i] / 100.0, values[2 + 3 * i], values[3 + 3 * i])
            for i in range(count)), values[-1])
    _in_range(values[:1], 0, N_ULTRASOUND, line)
    echoes = []
    for i in range(count):
        dist_cm, ampl, stamp = values[1 + 3 * i: 4 + 3 * i]
        _in_range((dist_cm, ampl), *_U16, line)
        _in_range((stamp,), *_I32, line)
        echoes.append(Echo(dist_cm / 100.0, ampl, stamp))
    _in_range(values[1 + 3 * count: -1], *_I32, line)  # unused slots: numbers in range too
    noise = values[-1]
    _in_range((noise,), *_U16, line)
    return UltrasoundReading(sensor, tuple(echoes), noise)


def parse_proximity(line: bytes) -> ProximityReading:
    """``n,<s0>,...,<s10>,<timestamp>``."""
    fields = split_reply(line, "N")
    raw = _ints(fields[:N_IR], *_U16, line)
    (stamp,) = _ints(fields[N_IR:], *_U32, line)
    return ProximityReading(raw, ir_distances_from_raw(raw[:N_IR_RANGE]), stamp)


def parse_ambient(line: bytes) -> AmbientReading:
    """``o,<s0>,...,<s10>,<timestamp>``."""
    fields = split_reply(line, "O")
    raw = _ints(fields[:N_IR], *_U16, line)
    (stamp,) = _ints(fields[N_IR:], *_U32, line)
    return AmbientReading(raw, stamp)


#: Number of reply fields of ``V,k`` for k = 0..5.
BATTERY_FIELDS = (2, 2, 2, 1, 2, 1)


def parse_battery(line: bytes, k: int) -> float:
    """``v,...`` for ``V,k``: ``<int>,<frac>`` (frac in 1e-4, sign on int) or ``<n>``.

    The sign is read from the text so that ``v,-0,3120`` is -0.312.
    """
    fields = split_reply(line, "V")
    if len(fields) != BATTERY_FIELDS[k]:
        raise KheperaProtocolError(
            f"reply to V,{k} needs {BATTERY_FIELDS[k]} fields, got {len(fields)}: {line!r}")
    if len(fields) == 1:
        (value,) = _ints(fields, *_U16, line)
        return float(value)
    whole, frac = fields
    (magnitude,) = _ints([whole.lstrip(b"-")], *_U16, line)
    (tenths_of_milli,) = _ints([frac], 0, 9999, line)
    sign = -1.0 if whole.startswith(b"-") else 1.0
    return sign * (magnitude + tenths_of_milli / 10_000.0)
