"""Khepera III driver: the K-Team serial protocol (``kh3server`` / dsPIC) in SI units.

>>> with Khepera3("/dev/ttyS1") as robot:              # doctest: +SKIP
...     robot.configure_ultrasound(0b11111)
...     robot.set_speed(0.05, 0.05)
...     odometry = robot.read_encoders()                 # EncoderReading, metres
...     front = robot.read_ultrasound(3)                 # UltrasoundReading, metres

The port is opened with :func:`serial.serial_for_url`, so any pyserial URL works:
``/dev/ttyS1``, ``socket://host:port``, ``rfc2217://...``, or the emulated robot
``k3emu://paper?robot=r1`` (:mod:`mock_hw.urlhandler`, registered on first use).

Link behaviour
--------------
* One command in flight at a time (a lock): before sending, input that is already waiting is
  read and dropped (stale replies of timed-out commands); then the request is written and
  reply lines are read until one starts with the command's lower-case letter (or is ``$``).
  Other lines are discarded and counted in :attr:`Khepera3.stats`.
* ``timeout_s`` is the longest wait for the reply to one transmission.  A timeout, a
  malformed reply or a failed port is retried ``retries`` times (every command of the
  table is idempotent), so a call blocks for at most ``(retries + 1) * timeout_s`` plus
  the time to reopen the port.  A ``$`` reply is not retried.
* After a port failure (hang-up) the port is closed and reopened on the next attempt.
* A reply that was delayed past the timeout may arrive while the retry of the *same*
  command waits; it is then taken as that reply (same request, values at most one timeout
  older).  Replies to other commands are never taken: their letter differs.

Exceptions (all from :mod:`drivers.errors`, re-exported here)::

    KheperaError
     ├── KheperaTimeout (TimeoutError)
     ├── KheperaProtocolError
     ├── KheperaCommandRejected
     ├── KheperaConnectionError (ConnectionError)
     └── KheperaArgumentError (ValueError)       raised before anything is sent

Traffic is logged at DEBUG level on the ``drivers.khepera3`` logger.
"""

from __future__ import annotations

import dataclasses
import importlib
import logging
import math
import os
import select
import threading
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

import serial

from drivers import protocol
from drivers.errors import (
    KheperaArgumentError,
    KheperaCommandRejected,
    KheperaConnectionError,
    KheperaError,
    KheperaProtocolError,
    KheperaTimeout,
)
from drivers.protocol import (
    AmbientReading,
    BatteryStatus,
    Echo,
    EncoderReading,
    ProximityReading,
    UltrasoundReading,
    WheelSpeeds,
)
from drivers.units import FirmwareVersion, UnitFactors, units_for_firmware

__all__ = [
    "AmbientReading", "BatteryStatus", "Echo", "EncoderReading", "FirmwareVersion",
    "Khepera3", "KheperaArgumentError", "KheperaCommandRejected", "KheperaConnectionError",
    "KheperaError", "KheperaProtocolError", "KheperaTimeout", "LinkSettings", "LinkStats",
    "ProximityReading", "UltrasoundReading", "UnitFactors", "WheelSpeeds",
]

log = logging.getLogger(__name__)
T = TypeVar("T")

_WIRE_MARGIN = 1.1
_WAKE_SLACK_S = 2e-4
"""A wait for bytes on the wire sleeps their time x ``_WIRE_MARGIN`` + ``_WAKE_SLACK_S``:
waking a little late costs latency only, waking before the line is complete costs a
second wake-up, and each wake-up runs the driver on a cold cache.  Measured on the paced
emulator (R, G1..G5, N, D; load 4): 14.2 voluntary context switches per cycle with no
margin, 9.0 with this one (8 is one per command), 8.9 with x 1.2 + 0.3 ms at 3.6 ms more
wall time per cycle."""

_EVERY_PERIOD = (("R", ()), ("N", ()), *(("G", (sensor,)) for sensor in range(1, 6)))

#: pyserial URL schemes served by polyslam's own handler packages, imported on first use.
URL_HANDLERS = {"k3emu": "mock_hw.urlhandler"}


@dataclass(frozen=True)
class LinkSettings:
    """Serial link settings of a :class:`Khepera3`."""

    baudrate: int = 115_200
    """Line rate (8N1); the robot's serial connector and kh3server use 115200."""
    timeout_s: float = 0.2
    """Longest wait for the reply to one transmission (s); per call overridable."""
    retries: int = 2
    """Retransmissions after a timeout, a malformed reply or a port failure."""
    reconnect: bool = True
    """Reopen the port after a failure (hang-up); otherwise raise at once."""
    firmware: FirmwareVersion | None = None
    """Skip the ``B`` query on open and use these unit factors."""

    def __post_init__(self) -> None:
        if not (isinstance(self.baudrate, int) and self.baudrate > 0):
            raise ValueError(f"baudrate must be a positive integer, got {self.baudrate!r}")
        if not (math.isfinite(self.timeout_s) and self.timeout_s > 0):
            raise ValueError(f"timeout_s must be finite and > 0, got {self.timeout_s!r}")
        if not (isinstance(self.retries, int) and self.retries >= 0):
            raise ValueError(f"retries must be an integer >= 0, got {self.retries!r}")


@dataclass
class LinkStats:
    """Counters of one driver instance (read a snapshot with :meth:`Khepera3.stats_snapshot`)."""

    commands: int = 0
    """Calls that sent a request."""
    retries: int = 0
    timeouts: int = 0
    protocol_errors: int = 0
    """Reply lines with the right letter that did not parse."""
    discarded_lines: int = 0
    """Lines that did not start with the expected letter, and over-long lines."""
    stale_bytes: int = 0
    """Bytes waiting before a request was sent (flushed)."""
    rejected: int = 0
    """``$`` replies."""
    connection_errors: int = 0
    reconnects: int = 0


def _open_url(url: str, baudrate: int, timeout_s: float) -> serial.SerialBase:
    scheme = url.split("://", 1)[0].lower() if "://" in url else ""
    if scheme in URL_HANDLERS:
        importlib.import_module(URL_HANDLERS[scheme]).register_url_handler()
    try:
        return serial.serial_for_url(url, baudrate=baudrate, timeout=timeout_s,
                                     write_timeout=timeout_s)
    except (OSError, ValueError) as err:
        raise KheperaConnectionError(f"cannot open {url!r}: {err}") from err


class Khepera3:
    """One Khepera III on a serial link.

    Parameters
    ----------
    port
        A pyserial URL or device path, or an already created pyserial port (the driver
        takes ownership and closes it).
    settings
        Link settings; defaults to :class:`LinkSettings` ``()``.
    clock
        Monotonic time source (s) for the timeouts.  ``None``: the port's own clock when it
        has one (``port.clock.monotonic``: the emulator's, which is virtual with
        ``k3emu://...&clock=virtual``), else :func:`time.monotonic`.

    Raises
    ------
    KheperaConnectionError
        The port cannot be opened.
    KheperaError
        The ``B`` (firmware version) query failed.
    """

    def __init__(self, port: str | serial.SerialBase, settings: LinkSettings | None = None, *,
                 clock: Callable[[], float] | None = None) -> None:
        self._closed = True
        self.settings = settings or LinkSettings()
        self._lock = threading.Lock()
        self._lines = protocol.LineBuffer(b"\n", protocol.MAX_REPLY_CHARS)
        self.stats = LinkStats()
        if isinstance(port, str):
            self._port = _open_url(port, self.settings.baudrate, self.settings.timeout_s)
        else:
            self._port = port
        self.name = str(self._port.port)
        # a tty or pty: wait for bytes in select() rather than through pyserial's timeout
        # (each new timeout value is a tcsetattr), and once a reply has begun, sleep about
        # as long as the rest of it takes on the wire instead of waking for every byte
        self._selectable = os.name == "posix" and isinstance(self._port, serial.Serial)
        self._byte_s = 10 / self.settings.baudrate
        self._requests = {(letter, args): protocol.encode_request(letter, *args)
                          for letter, args in _EVERY_PERIOD}
        """The request lines of the sensor reads made every period, encoded once."""
        self._reply_bytes: dict[str, int] = {}
        """Length of the last reply to each command letter (bytes, with the terminator)."""
        port_clock = getattr(self._port, "clock", None)
        self._clock = clock or (port_clock.monotonic if port_clock is not None else time.monotonic)
        if not self._port.is_open:
            try:
                self._port.open()
            except (OSError, ValueError) as err:
                raise KheperaConnectionError(f"cannot open {self.name!r}: {err}") from err
        self._closed = False
        self.firmware = self.settings.firmware or FirmwareVersion(0, 0)
        self.units: UnitFactors = units_for_firmware(self.firmware)
        if self.settings.firmware is None:
            try:
                self.version()
            except BaseException:
                self.close()
                raise

    # ------------------------------------------------------------------ lifetime
    def close(self) -> None:
        """Close the port.  Idempotent; the wheels are *not* stopped (call :meth:`stop`)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._port.close()
            except OSError as err:  # closing a hung-up port may fail; nothing to recover
                log.debug("%s: close failed: %s", self.name, err)

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def port(self) -> serial.SerialBase:
        """The pyserial port (for ``k3emu://``: ``port.emulator``, ``port.clock``)."""
        return self._port

    def __enter__(self) -> Khepera3:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        if not getattr(self, "_closed", True):
            warnings.warn(f"Khepera3 {self.name!r} was not closed", ResourceWarning,
                          stacklevel=2)
            self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else f"firmware {self.firmware}"
        return f"<Khepera3 {self.name!r} {state}>"

    def stats_snapshot(self) -> LinkStats:
        """A copy of :attr:`stats`, consistent across fields."""
        with self._lock:
            return dataclasses.replace(self.stats)

    # ------------------------------------------------------------------ commands
    def version(self, timeout_s: float | None = None) -> FirmwareVersion:
        """Firmware version (``B``); also selects the unit factors (:attr:`units`)."""
        firmware = self._call("B", (), protocol.parse_version, timeout_s)
        self.firmware, self.units = firmware, units_for_firmware(firmware)
        return firmware

    def configure_ultrasound(self, mask: int, timeout_s: float | None = None) -> None:
        """Enable ultrasonic sensors (``C,0,d<mask>``): bit ``i`` enables US(i+1).

        The firmware default is ``0b00100`` (front only); ``0b11111`` enables all five.
        Reading a disabled sensor returns no echoes.
        """
        if isinstance(mask, bool) or not isinstance(mask, int) or not 0 <= mask <= 0b11111:
            raise KheperaArgumentError(f"ultrasound mask must be in 0..31, got {mask!r}")
        self._call("C", (0, mask), lambda line: protocol.parse_ack(line, "C"), timeout_s)

    def set_speed(self, left_mps: float, right_mps: float, timeout_s: float | None = None) -> None:
        """Set the wheel speeds (m/s, closed loop, ``D``).

        Raises :class:`KheperaArgumentError` (a ``ValueError``) beyond
        ``units.max_speed_mps`` before anything is sent.
        """
        args = (self.units.speed_to_units(left_mps), self.units.speed_to_units(right_mps))
        self._call("D", args, lambda line: protocol.parse_ack(line, "D"), timeout_s)

    def stop(self, timeout_s: float | None = None) -> None:
        """Stop both wheels (``D,l0,l0``)."""
        self.set_speed(0.0, 0.0, timeout_s)

    def read_speed(self, timeout_s: float | None = None) -> WheelSpeeds:
        """Measured wheel speeds (``E``), m/s."""
        return self._call("E", (), lambda line: protocol.parse_speeds(line, self.units),
                          timeout_s)

    def read_encoders(self, timeout_s: float | None = None) -> EncoderReading:
        """Encoder counters (``R``) and wheel travel in metres."""
        return self._call("R", (), lambda line: protocol.parse_encoders(line, self.units),
                          timeout_s)

    def set_encoders(self, left_counts: int = 0, right_counts: int = 0,
                     timeout_s: float | None = None) -> None:
        """Set the 32-bit encoder counters (``I``), in counts; ``set_encoders()`` zeroes them."""
        self._call("I", (left_counts, right_counts), lambda line: protocol.parse_ack(line, "I"),
                   timeout_s)

    def read_proximity(self, timeout_s: float | None = None) -> ProximityReading:
        """IR proximity (``N``): 11 raw values and IR0..IR8 distances in metres."""
        return self._call("N", (), protocol.parse_proximity, timeout_s)

    def read_ambient(self, timeout_s: float | None = None) -> AmbientReading:
        """IR ambient light (``O``): 11 raw values."""
        return self._call("O", (), protocol.parse_ambient, timeout_s)

    def read_ultrasound(self, sensor: int, timeout_s: float | None = None) -> UltrasoundReading:
        """Echoes of ultrasonic sensor ``sensor`` (1 left, 2 front-left, 3 front, 4, 5 right).

        Distances in metres, nearest first.  Raises :class:`KheperaArgumentError` for a
        sensor outside 1..5.
        """
        if isinstance(sensor, bool) or not isinstance(sensor, int) or not 1 <= sensor <= 5:
            raise KheperaArgumentError(f"ultrasound sensor must be 1..5, got {sensor!r}")
        return self._call("G", (sensor,), lambda line: protocol.parse_ultrasound(line, sensor),
                          timeout_s)

    def battery(self, timeout_s: float | None = None) -> BatteryStatus:
        """Battery gauge: six ``V,k`` queries (V, A, A, mAh, degC, %)."""
        values = [self._call("V", (k,), lambda line, k=k: protocol.parse_battery(line, k),
                             timeout_s) for k in range(6)]
        return BatteryStatus(voltage_v=values[0], current_a=values[1],
                             average_current_a=values[2], remaining_mah=int(values[3]),
                             temperature_c=values[4], remaining_pct=int(values[5]))

    def reset_timestamp(self, timeout_s: float | None = None) -> None:
        """Reset the device's relative timestamp (``Z``)."""
        self._call("Z", (), lambda line: protocol.parse_ack(line, "Z"), timeout_s)

    # ------------------------------------------------------------------ the exchange
    def _call(self, letter: str, args: tuple[int, ...], parse: Callable[[bytes], T],
              timeout_s: float | None) -> T:
        request = self._requests.get((letter, args)) or protocol.encode_request(letter, *args)
        timeout = self.settings.timeout_s if timeout_s is None else timeout_s
        if not (math.isfinite(timeout) and timeout > 0):
            raise KheperaArgumentError(f"timeout_s must be finite and > 0, got {timeout_s!r}")
        attempts = self.settings.retries + 1
        with self._lock:
            if self._closed:
                raise KheperaConnectionError(f"{self.name}: driver is closed")
            self.stats.commands += 1
            error: KheperaError | None = None
            for attempt in range(attempts):
                if attempt:
                    self.stats.retries += 1
                    log.debug("%s: retry %d of %r after: %s", self.name, attempt, request, error)
                try:
                    return parse(self._exchange(request, letter, timeout))
                except KheperaCommandRejected:
                    self.stats.rejected += 1
                    raise
                except KheperaTimeout as err:
                    self.stats.timeouts += 1
                    error = err
                except KheperaProtocolError as err:
                    self.stats.protocol_errors += 1
                    error = err
                except KheperaConnectionError as err:
                    self.stats.connection_errors += 1
                    error = err
                    self._close_port()
                    if not self.settings.reconnect:
                        raise
            assert error is not None  # the loop ran at least once and did not return
            raise type(error)(f"{error} (gave up after {attempts} attempts)") from error

    def _exchange(self, request: bytes, letter: str, timeout_s: float) -> bytes:
        """Send ``request``; return the first reply line for ``letter`` (or ``$``)."""
        port = self._ensure_open()
        expected = letter.lower().encode("ascii")
        try:
            waiting = port.in_waiting
            stale = self._lines.pending + (port.read(waiting) if waiting else b"")
            self._lines.clear()
            if stale:
                self.stats.stale_bytes += len(stale)
                log.debug("%s: flushed stale input %r", self.name, stale)
            log.debug("%s: -> %r", self.name, request)
            self._write(port, request)
        except serial.SerialTimeoutException as err:
            raise KheperaTimeout(f"{self.name}: writing {request!r} timed out") from err
        except OSError as err:  # serial.SerialException is an OSError
            raise KheperaConnectionError(f"{self.name}: writing {request!r} failed: {err}") from err
        deadline = self._clock() + timeout_s
        received = bytearray()
        overflows = self._lines.overflows
        # bytes still on the wire before the reply can be complete: the request and a reply
        # as long as the last one to this letter (none known: wait for the first byte)
        reply_bytes = self._reply_bytes.get(letter, 0)
        to_come = len(request) + reply_bytes if reply_bytes else 0
        while True:
            remaining = deadline - self._clock()
            if remaining <= 0:
                tail = f"; received {bytes(received[-160:])!r}" if received else ""
                raise KheperaTimeout(
                    f"{self.name}: no reply to {request!r} within {timeout_s:.3f} s{tail}")
            chunk = self._read_some(port, remaining, request, to_come)
            # a begun reply: the rest of a line as long as the last one (at least 4 bytes);
            # nothing yet (a slow answer): wait for its first byte
            to_come = max((reply_bytes or 16) - len(received) - len(chunk), 4) \
                if received or chunk else 0
            received += chunk
            for line in self._lines.feed(chunk):
                if line.startswith(expected) or line == protocol.REJECTED:
                    log.debug("%s: <- %r", self.name, line)
                    self._reply_bytes[letter] = len(line) + 2
                    return line
                if line:
                    self.stats.discarded_lines += 1
                    log.debug("%s: discarded %r", self.name, line)
            self.stats.discarded_lines += self._lines.overflows - overflows
            overflows = self._lines.overflows

    def _read_some(self, port: serial.SerialBase, remaining_s: float, request: bytes,
                   to_come: int = 0) -> bytes:
        """What is waiting, or else what arrives within ``remaining_s`` (``to_come``: bytes
        of a begun reply still on their way, expected)."""
        try:
            if self._selectable:
                return self._read_tty(port.fileno(), remaining_s, to_come)
            waiting = port.in_waiting
            if waiting:
                return port.read(waiting)
            port.timeout = remaining_s
            return port.read(1)
        except OSError as err:
            raise KheperaConnectionError(
                f"{self.name}: reading the reply to {request!r} failed: {err}") from err

    def _read_tty(self, fd: int, remaining_s: float, to_come: int) -> bytes:
        if to_come:
            # the rest is on the wire: sleep until it should be here and read it at once,
            # one wake-up (not one per byte, nor a select before a read that would not wait)
            pause = min(to_come * self._byte_s * _WIRE_MARGIN + _WAKE_SLACK_S, remaining_s)
            time.sleep(pause)
            remaining_s -= pause
            try:
                # non-blocking, and with VMIN = 0 a tty with nothing to read returns b""
                # (a hang-up too: the select below tells them apart)
                data = os.read(fd, 4096)
            except BlockingIOError:
                data = b""
            if data:
                return data
        if not select.select([fd], [], [], max(remaining_s, 0.0))[0]:
            return b""
        try:
            data = os.read(fd, 4096)
        except BlockingIOError:
            return b""
        if not data:
            raise OSError("the device hung up (readable, but no data)")
        return data

    def _write(self, port: serial.SerialBase, request: bytes) -> None:
        """Send ``request``.  On a tty straight to the (non-blocking) descriptor: a request
        fits the output buffer, so pyserial's wait for writability after every write (a
        select per command) is only needed for what did not fit."""
        if self._selectable:
            try:
                sent = os.write(port.fileno(), request)
            except BlockingIOError:
                sent = 0
            if sent == len(request):
                return
            request = request[sent:]
        port.write(request)

    def _ensure_open(self) -> serial.SerialBase:
        port = self._port
        if not port.is_open:
            try:
                port.open()
            except (OSError, ValueError) as err:
                raise KheperaConnectionError(f"{self.name}: cannot reopen: {err}") from err
            self.stats.reconnects += 1
            self._lines.clear()
            log.info("%s: port reopened", self.name)
        return port

    def _close_port(self) -> None:
        try:
            self._port.close()
        except OSError as err:
            log.debug("%s: close after failure: %s", self.name, err)
