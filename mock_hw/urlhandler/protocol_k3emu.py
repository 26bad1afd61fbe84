"""``k3emu://`` -- a pyserial port whose other end is an in-process emulated Khepera III.

URL form::

    k3emu://paper?robot=r1&seed=3&pace=0&clock=virtual&drop=0.1
    k3emu:///path/to/world.toml?robot=r2

The host part is a packaged world name; with an empty host the path is a world file
(default: ``paper``).  Options (each at most once):

================ ======================================================================
``robot``        robot id of the world (default: the first)
``seed``         integer seed of physics noise and faults (default 0)
``clock``        ``system`` (real time, default) or ``virtual``: a
                 :class:`~mock_hw.clock.ManualClock` that only advances while ``read``
                 waits, or when the test calls ``port.clock.advance(s)``
``pace``         ``1`` (default) / ``0``: 10 bits per byte at 115200 baud, or instant
``time_scale``   emulated seconds per clock second (default 1)
``firmware``     version reported by ``B``, e.g. ``2.0`` or ``3.0`` (default 3.0)
``processing_s`` firmware time before each reply (default 0)
faults           ``drop``, ``corrupt``, ``split``, ``delay``, ``garbage``, ``hangup``
                 (probabilities) and ``corrupt_bytes``, ``split_gap_s``, ``delay_s``,
                 ``hangup_s`` -- see :class:`mock_hw.emulator.FaultSettings`
================ ======================================================================

The port exposes ``port.emulator`` (the :class:`~mock_hw.emulator.Khepera3Emulator`, with
its ``log``) and ``port.clock``; pass ``clock=port.clock.monotonic`` to the driver when
``clock=virtual``.  The emulator survives ``close()``/``open()``, like a robot that stays
on while its cable is replugged.

After a hang-up fault ``read``, ``write`` and ``in_waiting`` raise ``SerialException``;
``open()`` raises it too until ``hangup_s`` has passed, then works again.  A ``read`` with
``timeout=None`` and no reply pending raises instead of blocking forever: in-process,
nothing else could ever produce a byte.
"""

from __future__ import annotations

import dataclasses
import numbers
from typing import Any
from urllib.parse import parse_qs, urlsplit

from serial.serialutil import PortNotOpenError, SerialBase, SerialException, to_bytes

from drivers.units import FirmwareVersion
from mock_hw.clock import Clock, ManualClock, SystemClock
from mock_hw.emulator import EmulatorSettings, FaultSettings, Khepera3Emulator
from mock_hw.world import load_world


def _flag(text: str) -> bool:
    low = text.lower()
    if low in ("1", "true", "yes", "on"):
        return True
    if low in ("0", "false", "no", "off"):
        return False
    raise ValueError(f"expected 0 or 1, got {text!r}")


_SETTINGS = {"pace": _flag, "time_scale": float, "firmware": FirmwareVersion.parse,
             "processing_s": float}
_FAULTS = {f.name: (int if f.name == "corrupt_bytes" else float)
           for f in dataclasses.fields(FaultSettings)}
_OTHER = ("robot", "seed", "clock")


def build_emulator(url: str) -> tuple[Khepera3Emulator, Clock]:
    """The emulator and clock that a ``k3emu://`` URL describes; raises ``SerialException``."""
    parts = urlsplit(url)
    if parts.scheme.lower() != "k3emu":
        raise SerialException(f"expected a k3emu:// URL, got {url!r}")
    if parts.netloc and parts.path not in ("", "/"):
        raise SerialException(f"{url!r}: give a world name (k3emu://paper) "
                              f"or a path (k3emu:///dir/world.toml), not both")
    world_ref = parts.netloc or parts.path or "paper"
    options: dict[str, Any] = {}
    settings: dict[str, Any] = {}
    faults: dict[str, Any] = {}
    try:
        for key, values in parse_qs(parts.query, keep_blank_values=True).items():
            if len(values) != 1:
                raise ValueError(f"option {key!r} given {len(values)} times")
            value = values[0]
            if key in _SETTINGS:
                settings[key] = _SETTINGS[key](value)
            elif key in _FAULTS:
                faults[key] = _FAULTS[key](value)
            elif key in _OTHER:
                options[key] = value
            else:
                known = ", ".join(sorted([*_SETTINGS, *_FAULTS, *_OTHER]))
                raise ValueError(f"unknown option {key!r} (known: {known})")
        clock_name = options.get("clock", "system")
        if clock_name not in ("system", "virtual"):
            raise ValueError(f"clock must be 'system' or 'virtual', got {clock_name!r}")
        clock: Clock = ManualClock() if clock_name == "virtual" else SystemClock()
        world = load_world(world_ref)
        emulator = Khepera3Emulator(
            world, options.get("robot"), settings=EmulatorSettings(**settings),
            faults=FaultSettings(**faults), seed=int(options.get("seed", 0)), clock=clock)
    except ValueError as err:  # includes mock_hw.world.WorldError
        raise SerialException(f"{url!r}: {err}") from err
    return emulator, clock


class Serial(SerialBase):
    """pyserial port backed by a :class:`~mock_hw.emulator.Khepera3Emulator`."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.emulator: Khepera3Emulator | None = None
        self.clock: Clock | None = None
        self._built_for: str | None = None
        super().__init__(*args, **kwargs)

    # ------------------------------------------------------------------ open / close
    def open(self) -> None:
        if self.is_open:
            raise SerialException("Port is already open.")
        if self._port is None:
            raise SerialException("Port must be configured before it can be used.")
        if self.emulator is None or self._built_for != self._port:
            self.emulator, self.clock = build_emulator(self._port)
            self._built_for = self._port
        if not self.emulator.reconnect():
            raise SerialException(
                f"{self._port}: device not present (hung up; back at clock time "
                f"{self.emulator.back_at:.3f} s)")
        self._reconfigure_port()
        self.is_open = True

    def close(self) -> None:
        self.is_open = False

    def _reconfigure_port(self) -> None:
        if not isinstance(self._baudrate, numbers.Integral) or not 0 < self._baudrate < 2**32:
            raise ValueError(f"invalid baudrate: {self._baudrate!r}")

    # ------------------------------------------------------------------ data
    def _device(self) -> Khepera3Emulator:
        if not self.is_open or self.emulator is None:
            raise PortNotOpenError()
        if self.emulator.hung_up:
            raise SerialException(f"{self._port}: device hung up")
        return self.emulator

    @property
    def in_waiting(self) -> int:
        return self._device().output_waiting()

    def read(self, size: int = 1) -> bytes:
        emulator = self._device()
        clock = self.clock
        deadline = None if self._timeout is None else clock.monotonic() + self._timeout
        data = bytearray()
        while len(data) < size:
            data += emulator.take_output(size - len(data))
            if len(data) >= size:
                break
            now = clock.monotonic()
            if deadline is not None and now >= deadline:
                break
            wake = emulator.next_output_time()
            if wake is None and deadline is None:
                raise SerialException(f"{self._port}: read() without timeout would block "
                                      f"forever: no reply is pending")
            wake = deadline if wake is None else (wake if deadline is None else min(wake, deadline))
            clock.sleep(wake - now)
            emulator = self._device()
        return bytes(data)

    def write(self, data: bytes) -> int:
        emulator = self._device()
        payload = to_bytes(data)
        emulator.receive(payload)
        return len(payload)

    def reset_input_buffer(self) -> None:
        self._device().take_output()

    def reset_output_buffer(self) -> None:
        self._device()  # requests reach the emulator at once: nothing to discard

    @property
    def out_waiting(self) -> int:
        self._device()
        return 0

    # ------------------------------------------------------------------ modem lines
    def _update_break_state(self) -> None:
        pass

    def _update_rts_state(self) -> None:
        pass

    def _update_dtr_state(self) -> None:
        pass

    @property
    def cts(self) -> bool:
        return True

    @property
    def dsr(self) -> bool:
        return True

    @property
    def ri(self) -> bool:
        return False

    @property
    def cd(self) -> bool:
        return True
