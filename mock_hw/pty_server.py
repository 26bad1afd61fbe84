"""Serve a :class:`~mock_hw.emulator.Khepera3Emulator` on a pseudo-terminal.

Any program that can open a serial device can then talk to the emulated robot::

    with PtyServer(emulator) as server:      # opens /dev/pts/N in raw mode
        print(server.device_path)
        server.serve_forever()               # until server.stop() (thread- and signal-safe)

The server keeps its own descriptor of the terminal's slave side open, so clients may come
and go.  On a hang-up fault it closes the pseudo-terminal (clients get ``EIO``), waits
``hangup_s`` and opens a new one -- possibly under a new path (Linux reuses free
``/dev/pts`` numbers), announced through ``on_device``; with
``link`` set, a symbolic link is pointed at the current device (atomically), so a client
that reopens the link path reconnects.

The emulator's clock is real time (:class:`~mock_hw.clock.SystemClock`) or a
:class:`~mock_hw.clock.SharedClock` that the client follows too (lockstep): the server then
does not wait for a reply to be due, it moves the shared time on to the instant the reply's
last byte arrives and writes it at once.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import select
import threading
import tty
from collections.abc import Callable
from pathlib import Path

from mock_hw.clock import ManualClock, SharedClock
from mock_hw.emulator import Khepera3Emulator

log = logging.getLogger(__name__)


class PtyServer:
    """A pseudo-terminal whose far end is ``emulator``.

    Parameters
    ----------
    emulator
        The device; its clock is real time or a :class:`~mock_hw.clock.SharedClock` (not a
        :class:`~mock_hw.clock.ManualClock`: no other process could follow it).
    link
        Optional path of a symbolic link kept pointing at the current device.
    on_device
        Called with the device path each time a (new) pseudo-terminal is opened.
    poll_s
        Longest sleep of the loop when no reply is pending (s).
    powered
        When given, the robot is off until it is set: bytes written to the terminal before
        are discarded unanswered (counted in :attr:`unpowered_bytes`).  ``mock-world`` uses
        it to switch every robot on at the same instant.
    """

    def __init__(self, emulator: Khepera3Emulator, *, link: str | Path | None = None,
                 on_device: Callable[[str], None] | None = None, poll_s: float = 0.05,
                 powered: threading.Event | None = None) -> None:
        if isinstance(emulator.clock, ManualClock):
            raise ValueError("a pseudo-terminal's client cannot follow a ManualClock: give the "
                             "emulator a SystemClock or a SharedClock")
        self.emulator = emulator
        self.link = Path(link) if link is not None else None
        self.on_device = on_device
        self.poll_s = poll_s
        self.device_path: str | None = None
        self.opened = 0
        """Pseudo-terminals opened so far (1 + hang-ups once served)."""
        self.hangups = 0
        self.powered = powered
        self.unpowered_bytes = 0
        """Bytes the host wrote while the robot was off (see ``powered``)."""
        self._master: int | None = None
        self._slave: int | None = None
        self._stop_r, self._stop_w = os.pipe()
        os.set_blocking(self._stop_r, False)
        os.set_blocking(self._stop_w, False)
        self._closed = False

    # ------------------------------------------------------------------ lifetime
    def open(self) -> str:
        """Open a new pseudo-terminal (raw mode); return its device path."""
        if self._closed:
            raise ValueError("PtyServer is closed")
        self._close_pty()
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self.device_path = os.ttyname(slave)
        self.opened += 1
        if self.link is not None:
            tmp = self.link.with_name(f".{self.link.name}.{os.getpid()}.tmp")
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            try:
                tmp.symlink_to(self.device_path)
                os.replace(tmp, self.link)
            except OSError:
                with contextlib.suppress(OSError):
                    tmp.unlink()  # no stray .tmp link beside a path that failed
                raise
        log.info("emulated Khepera III on %s", self.device_path)
        if self.on_device is not None:
            self.on_device(self.device_path)
        return self.device_path

    def stop(self) -> None:
        """Make :meth:`serve_forever` return soon.  Safe from threads and signal handlers."""
        with contextlib.suppress(BlockingIOError, OSError):
            os.write(self._stop_w, b"x")

    def close(self) -> None:
        """Close the pseudo-terminal and remove the link.  Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._close_pty()
        if self.link is not None and self.link.is_symlink():
            with contextlib.suppress(OSError):
                self.link.unlink()
        for fd in (self._stop_r, self._stop_w):
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self) -> PtyServer:
        if self._master is None:
            self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _close_pty(self) -> None:
        for fd in (self._master, self._slave):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = None

    # ------------------------------------------------------------------ the loop
    def serve_forever(self) -> None:
        """Relay bytes between the terminal and the emulator until :meth:`stop`."""
        if self._master is None:
            self.open()
        clock = self.emulator.clock
        lockstep = isinstance(clock, SharedClock)
        pending = bytearray()  # due reply bytes the terminal did not take yet
        while True:
            if self.emulator.hung_up:
                pending.clear()
                if not self._hang_up():
                    return
            master = self._master
            pending += self.emulator.take_output()
            if lockstep:
                pending += self._take_output_in_lockstep(clock)
            if pending:
                try:
                    del pending[:os.write(master, pending)]
                except BlockingIOError:
                    pass
            due = self.emulator.next_output_time()
            timeout = self.poll_s if due is None else min(self.poll_s, due - clock.monotonic())
            readable, _, _ = select.select([master, self._stop_r], [master] if pending else [],
                                           [], max(0.0, timeout))
            if self._stop_r in readable:
                with contextlib.suppress(BlockingIOError):
                    os.read(self._stop_r, 64)
                return
            if master in readable:
                try:
                    data = os.read(master, 4096)
                except BlockingIOError:
                    continue
                except OSError as err:  # no slave side open: cannot happen while we hold one
                    if err.errno != errno.EIO:
                        raise
                    continue
                if self.powered is not None and not self.powered.is_set():
                    self.unpowered_bytes += len(data)
                    continue
                self.emulator.receive(data)

    def _take_output_in_lockstep(self, clock: SharedClock) -> bytes:
        """All pending reply bytes, the shared time moved on to the last one's arrival.

        The client is blocked reading this reply, so nobody else moves the clock now."""
        out = bytearray()
        while (due := self.emulator.next_output_time()) is not None:
            clock.advance_to(due)
            chunk = self.emulator.take_output()
            if not chunk:  # nothing came due (cannot happen; never spin on it)
                break
            out += chunk
        return bytes(out)

    def _hang_up(self) -> bool:
        """Close the terminal, wait for the device to come back, open a new one."""
        self.hangups += 1
        old = self.device_path
        self._close_pty()
        log.info("hang-up: closed %s", old)
        clock = self.emulator.clock
        while not self.emulator.reconnect():
            wait = max(0.0, min(self.poll_s, self.emulator.back_at - clock.monotonic()))
            readable, _, _ = select.select([self._stop_r], [], [], wait)
            if readable:
                return False
        self.open()
        return True
