"""The serial link to the robot: every exchange of the daemon with the Khepera III.

:class:`RobotLink` wraps one :class:`drivers.khepera3.Khepera3`.  It never raises a
:class:`~drivers.errors.KheperaError`: failures (after the driver's own retries) are
counted and reported in the return values, and the next :meth:`RobotLink.bring_up`
starts again from a known state:

    bring_up()   open the driver if needed, *stop the wheels*, enable the ultrasound sensors
    sense()      R (encoders), then G,n per enabled sensor, then N (IR); stops at a failed R
    command()    D (wheel speeds)

After any failed call :attr:`RobotLink.needs_bring_up` is set, so the first command the
robot receives once it answers again is a stop.  Reading the encoders first and the
ultrasound after means the ranges are younger than the encoder reading: one read sequence
(about 24 ms at 115200 baud, ~1 mm at 0.05 m/s), more with retries or a loaded CPU, and a
time-scaled emulator multiplies it.  Each range carries the time of its exchange
(:attr:`Observation.ranges_at_s`); the loop moves the step's odometry on to their mean
time (``Daemon._to_range_time``).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from drivers.khepera3 import FirmwareVersion, Khepera3, KheperaError, LinkSettings, LinkStats
from firmware_bridge.daemon.config import SensorConfig, SerialConfig

log = logging.getLogger(__name__)

#: LinkStats fields (the driver's counters), summed over every driver instance.
DRIVER_COUNTERS = tuple(f.name for f in dataclasses.fields(LinkStats))


@dataclass(frozen=True)
class Observation:
    """What one period's reads returned."""

    counts: tuple[int, int] | None
    """Encoder counters (left, right); ``None`` when ``R`` failed (nothing else was read)."""
    ranges_m: np.ndarray = field(default_factory=lambda: np.full(5, np.nan))
    """(5,) first echo of US1..US5 (m); ``nan`` = no echo, sensor not enabled, or failed."""
    ir_m: tuple[float, ...] | None = None
    """IR0..IR8 distances (m, ``inf`` = nothing within 0.445 m); ``None`` when ``N`` failed."""
    failed_calls: int = 0
    io_s: float = 0.0
    """Time spent in the reads (s, loop clock)."""
    counts_at_s: float | None = None
    """Middle of the ``R`` exchange (s, loop clock): when the counts were read."""
    counts_window_s: float = 0.0
    """Duration of the ``R`` exchange: the counts were read at some instant inside it."""
    ranges_at_s: np.ndarray = field(default_factory=lambda: np.full(5, np.nan))
    """(5,) middle of each ``G,n`` exchange (s, loop clock); ``nan`` where not read."""
    later_echoes_m: np.ndarray = field(default_factory=lambda: np.full((5, 2), np.nan))
    """(5, 2) the 2nd and 3rd echo of US1..US5 (m, the same reply as the first); ``nan``
    = none."""


@dataclass(frozen=True)
class RobotIdentity:
    """What tells one robot from another behind the same device name: the firmware
    version (the only identity the Khepera III protocol offers: ``B`` answers version
    and revision, no serial number) and, for a USB serial adapter, its serial number
    (udev's ``ID_SERIAL_SHORT``, read from sysfs).  The configured name is resolved first
    (a ``/dev/serial/by-id/…`` or udev symlink to the ``ttyUSBn`` it points at now): the
    device node itself is no identity, an adapter that re-enumerates comes back as
    another ``ttyUSBn`` behind the same symlink.  URLs (``socket://``, ``k3emu://``),
    ptys and on-board UARTs have the firmware only (:attr:`basis` says so), so a
    different robot with the same firmware on a reused name is not detected there."""

    firmware: str
    usb_serial: str | None = None
    basis: str = field(default="", compare=False)
    """What the identity rests on, for the log (the device resolved, or why firmware only);
    an explanation, not part of the identity."""

    @classmethod
    def of(cls, url: str, firmware: str, sys_root: str = "/sys/class/tty") -> RobotIdentity:
        if "://" in url:
            return cls(firmware, None, f"firmware only: {url.split('://')[0]}:// URL, no "
                                       f"USB serial number")
        device = os.path.realpath(url)
        serial = _usb_serial(device, sys_root)
        shown = device if device == url else f"{url} -> {device}"
        if serial is None:
            return cls(firmware, None, f"firmware only: {shown} has no USB serial number "
                                       f"(not a USB adapter: a pty or UART?)")
        return cls(firmware, serial, f"USB serial of {shown}")

    def describe(self) -> str:
        return f"firmware {self.firmware}" + (f", USB serial {self.usb_serial}"
                                              if self.usb_serial else "")


def _usb_serial(device: str, sys_root: str = "/sys/class/tty") -> str | None:
    """The USB serial number of the adapter behind a tty (``/dev/ttyUSB0``), if any:
    the ``serial`` attribute of the nearest USB device above the tty's sysfs node."""
    node = os.path.join(sys_root, os.path.basename(device), "device")
    if not os.path.exists(node):  # ptys have no sysfs node
        return None
    path = os.path.realpath(node)
    for _ in range(6):  # from the tty's interface up to the USB device that has "serial"
        try:
            with open(os.path.join(path, "serial"), encoding="ascii",
                      errors="replace") as fh:
                return fh.read(128).strip() or None
        except OSError:
            parent = os.path.dirname(path)
            if parent == path or os.path.basename(parent).startswith("usb"):
                return None  # the bus itself: no USB device with a serial on the way
            path = parent
    return None


class RobotLink:
    """One robot on a serial link (see the module docstring).

    Parameters
    ----------
    serial, sensors
        Link settings and the sensors to read.
    clock
        Monotonic time (s) used to time the I/O; the loop's clock.
    open_driver
        Factory of the driver (tests hand in a prepared port); default: open
        ``serial.url`` with the configured :class:`~drivers.khepera3.LinkSettings`.
    sys_root
        Where the ttys' sysfs nodes are (the USB serial number of the adapter).
    """

    def __init__(self, serial: SerialConfig, sensors: SensorConfig, *,
                 clock: Callable[[], float] = time.monotonic,
                 open_driver: Callable[[], Khepera3] | None = None,
                 sys_root: str = "/sys/class/tty") -> None:
        self.serial, self.sensors, self._clock = serial, sensors, clock
        self.sys_root = sys_root
        settings = LinkSettings(baudrate=serial.baudrate, timeout_s=serial.timeout_s,
                                retries=serial.retries, firmware=serial.firmware)
        self._open = open_driver or (lambda: Khepera3(serial.url, settings))
        self.driver: Khepera3 | None = None
        self.needs_bring_up = True
        self._retired = LinkStats()
        self.failed_calls = 0
        """Calls that failed after all retries (or could not be made: no driver)."""
        self.bring_ups = 0
        self.open_failures = 0
        self.identity_mismatches = 0
        self.last_error = ""
        self.identity: RobotIdentity | None = None
        """Of the robot first brought up; every later connection must match it."""
        self._verified: tuple[int, int] | None = None
        """(driver number, its reconnect count) when the identity was last verified."""
        self._drivers_opened = 0
        self.last_reason = ""
        """``last_error`` in a few words (the OS's reason when there is one), for the log."""

    # ------------------------------------------------------------------ state
    @property
    def metres_per_count(self) -> float:
        if self.driver is None:
            raise RuntimeError("no driver yet: bring the link up first")
        return self.driver.units.metres_per_count

    @property
    def max_speed_mps(self) -> float:
        return self.driver.units.max_speed_mps if self.driver is not None else 0.0

    def counters(self) -> dict[str, int]:
        """Driver counters (all instances) plus the link's own."""
        current = self.driver.stats_snapshot() if self.driver is not None else LinkStats()
        out = {name: getattr(self._retired, name) + getattr(current, name)
               for name in DRIVER_COUNTERS}
        out.update(failed_calls=self.failed_calls, bring_ups=self.bring_ups,
                   open_failures=self.open_failures,
                   identity_mismatches=self.identity_mismatches)
        return out

    def _failed(self, what: str, err: Exception) -> None:
        self.failed_calls += 1
        self.needs_bring_up = True
        self.last_error = f"{what}: {err}"
        self.last_reason = f"{what}: {_os_reason(err)}"
        log.debug("%s failed: %s", what, err)

    # ------------------------------------------------------------------ calls
    def open(self) -> bool:
        """Create the driver if there is none (opens the port, asks the firmware version)."""
        if self.driver is None:
            try:
                self.driver = self._open()
                self._drivers_opened += 1
            except KheperaError as err:
                self.open_failures += 1
                self.last_error = f"open {self.serial.url}: {err}"
                self.last_reason = _os_reason(err)
                log.debug("cannot open %s: %s", self.serial.url, err)
                return False
        return True

    def bring_up(self) -> bool:
        """Open the driver if needed, stop the wheels, configure the ultrasound sensors."""
        if not self.open():
            return False
        assert self.driver is not None
        try:
            if not self._same_robot():
                return False
            self.driver.stop()
            self.driver.configure_ultrasound(self.sensors.ultrasound_mask)
        except KheperaError as err:
            self._failed("bring-up", err)
            return False
        self.bring_ups += 1
        self.needs_bring_up = False
        return True

    def _same_robot(self) -> bool:
        """After a new connection (a new driver, or the driver reopened its port), check
        that the device is still the robot first brought up: firmware version (asked
        again) and device identity.  A device that now has the name but is another robot
        gets no command at all: the link stays down and says why."""
        driver = self.driver
        assert driver is not None
        reopening = not driver.port.is_open  # closed after a failure: the next call reopens
        connection = (self._drivers_opened, driver.stats.reconnects)
        if connection == self._verified and not reopening:
            return True
        if self.serial.firmware is None and self._verified is not None \
                and connection[0] == self._verified[0]:
            # the same driver on a reopened port: the version query is the first request
            # there (KheperaError: a failed bring-up like any other); a new driver asked
            # when it opened
            driver.version()
            connection = (self._drivers_opened, driver.stats.reconnects)
        seen = RobotIdentity.of(self.serial.url, str(driver.firmware), self.sys_root)
        if self.identity is None:
            self.identity = seen
            log.info("robot on %s: %s (%s); every reconnection must match it",
                     self.serial.url, seen.describe(), seen.basis)
        elif seen != self.identity:
            self.identity_mismatches += 1
            error = (f"not the same robot on {self.serial.url}: {seen.describe()}, was "
                     f"{self.identity.describe()}; no command sent")
            if error != self.last_error:
                log.error("%s", error)
            self.last_error = error
            self.close()
            return False
        self._verified = connection
        return True

    def sense(self) -> Observation:
        """Encoders, then the enabled ultrasound sensors, then IR (see the module docstring)."""
        t0 = self._clock()
        driver = self.driver
        if driver is None:
            self.failed_calls += 1
            return Observation(None)
        try:
            enc = driver.read_encoders()
        except KheperaError as err:
            self._failed("R", err)
            return Observation(None, failed_calls=1, io_s=self._clock() - t0)
        t_counts = self._clock()
        failed = 0
        ranges = np.full(5, np.nan)
        ranges_at = np.full(5, np.nan)
        later = np.full((5, 2), np.nan)
        for sensor in self.sensors.ultrasound:
            t_asked = self._clock()
            try:
                echoes = driver.read_ultrasound(sensor).echoes
            except KheperaError as err:
                self._failed(f"G,{sensor}", err)
                failed += 1
                continue
            if echoes:
                ranges[sensor - 1] = echoes[0].distance_m
                ranges_at[sensor - 1] = 0.5 * (t_asked + self._clock())
                for j, echo in enumerate(echoes[1:3]):
                    later[sensor - 1, j] = echo.distance_m
        ir: tuple[float, ...] | None = None
        try:
            ir = driver.read_proximity().distances_m
        except KheperaError as err:
            self._failed("N", err)
            failed += 1
        return Observation((enc.left_counts, enc.right_counts), ranges, ir, failed,
                           self._clock() - t0, counts_at_s=0.5 * (t0 + t_counts),
                           counts_window_s=t_counts - t0, ranges_at_s=ranges_at,
                           later_echoes_m=later)

    def command(self, left_mps: float, right_mps: float) -> bool:
        """Set the wheel speeds (clipped to the device maximum); False when it failed."""
        if self.driver is None:
            self.failed_calls += 1
            return False
        vmax = self.driver.units.max_speed_mps
        left = math.copysign(min(abs(left_mps), vmax), left_mps)
        right = math.copysign(min(abs(right_mps), vmax), right_mps)
        try:
            self.driver.set_speed(left, right)
        except KheperaError as err:
            self._failed("D", err)
            return False
        return True

    def stop(self) -> bool:
        """Stop the wheels (one call, with the driver's retries); False when it failed."""
        if self.driver is None:
            return False
        try:
            self.driver.stop()
        except KheperaError as err:
            self._failed("stop", err)
            return False
        return True

    def close(self) -> None:
        """Close the driver (idempotent).  Does not stop the wheels: call :meth:`stop`."""
        if self.driver is not None:
            stats = self.driver.stats_snapshot()
            for name in DRIVER_COUNTERS:
                setattr(self._retired, name, getattr(self._retired, name) + getattr(stats, name))
            self.driver.close()
            self.driver = None
        self.needs_bring_up = True


def stop_robot(serial: SerialConfig, attempts: int = 3) -> tuple[bool, str]:
    """Send the stop command to the robot on ``serial`` once, on a fresh connection.

    For the ways out that leave no daemon to do it (a failed start, a kill by the watchdog
    or the OOM killer: ``polyslam stop``, the unit's ``ExecStopPost=``).  The firmware is
    not asked first (a stop needs no unit factors), so a robot that answers ``D`` at all
    is stopped.  Up to ``attempts`` connections, each with the driver's retries.

    Returns (stopped, last error).
    """
    settings = LinkSettings(baudrate=serial.baudrate, timeout_s=serial.timeout_s,
                            retries=serial.retries,
                            firmware=serial.firmware or FirmwareVersion(3, 0))
    error = ""
    for _ in range(max(attempts, 1)):
        try:
            driver = Khepera3(serial.url, settings)
        except KheperaError as err:
            error = f"open {serial.url}: {err}"
            continue
        try:
            driver.stop()
            return True, ""
        except KheperaError as err:
            error = f"stop: {err}"
        finally:
            driver.close()
    return False, error


def _os_reason(err: BaseException) -> str:
    """The operating system's words for ``err`` when an OSError with an errno caused it
    ("No such file or directory"), else the error's own message."""
    cause: BaseException | None = err
    while cause is not None:
        if isinstance(cause, OSError) and cause.errno:
            return os.strerror(cause.errno)
        cause = cause.__cause__ or cause.__context__
    return str(err)
