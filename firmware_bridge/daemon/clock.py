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


class CountingCpuClock:
    """A stand-in for the loop thread's CPU time on a simulated clock: every reading is
    ``step_s`` later than the previous one.

    A budget of CPU time per period (the team link's ``integration_slice_s``) then becomes
    a count of readings, the same on any machine: with the default step (1 ms) a teammate's
    map is integrated as if every unit of the work took 1 ms (three units a period in the
    default 3 ms slice; a unit takes 1-20 ms on the development VM).  Real CPU time would
    make the period an integration ends in depend on the machine and its load.
    """

    def __init__(self, step_s: float = 0.001) -> None:
        self.step_s = step_s
        self._readings = 0

    def __call__(self) -> float:
        self._readings += 1
        return (self._readings - 1) * self.step_s
