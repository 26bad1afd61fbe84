"""The control loop's clock: ``monotonic()`` and a ``sleep()`` that a signal cuts short.

The loop takes any object with ``monotonic() -> float`` and ``sleep(seconds)``
(:class:`mock_hw.clock.Clock`): tests pass a :class:`mock_hw.clock.ManualClock`, shared
with an in-process emulated robot, and run hours of robot time in milliseconds.

:class:`WakeableClock` is the real one.  Its ``sleep`` waits in ``select`` on a pipe;
:meth:`WakeableClock.wake` (safe from a signal handler: one non-blocking ``write``) ends
the wait at once, so SIGTERM stops the wheels within milliseconds, not at the end of the
period.  The handler itself only sets a flag and wakes the clock: it never interrupts a
filter step or a serial exchange half-way.
"""

from __future__ import annotations

import contextlib
import os
import select
import time


class WakeableClock:
    def __init__(self) -> None:
        self._r, self._w = os.pipe()
        os.set_blocking(self._r, False)
        os.set_blocking(self._w, False)
        self._closed = False

    def monotonic(self) -> float:
        return time.monotonic()

    def sleep(self, seconds: float) -> None:
        """Wait ``seconds`` or until :meth:`wake`, whichever comes first."""
        if self._closed or seconds <= 0:
            return
        readable, _, _ = select.select([self._r], [], [], seconds)
        if readable:
            with contextlib.suppress(BlockingIOError):
                while os.read(self._r, 64):
                    pass

    def wake(self) -> None:
        """End the current (or next) :meth:`sleep` early.  Async-signal safe."""
        with contextlib.suppress(BlockingIOError, OSError):
            os.write(self._w, b"x")

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            for fd in (self._r, self._w):
                with contextlib.suppress(OSError):
                    os.close(fd)
