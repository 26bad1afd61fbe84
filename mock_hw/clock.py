"""Time sources for the emulated hardware: the system's monotonic clock or a manual one.

Both have ``monotonic()`` (seconds, never decreasing) and ``sleep(seconds)``.  With a
:class:`ManualClock` nothing waits: ``sleep`` moves time forward, so tests that exercise
timeouts and delayed replies run instantly and give the same result every run.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Protocol


class Clock(Protocol):
    def monotonic(self) -> float: ...

    def sleep(self, seconds: float) -> None: ...


class SystemClock:
    """Real time: :func:`time.monotonic` and :func:`time.sleep`."""

    def monotonic(self) -> float:
        return time.monotonic()

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds)

    def __repr__(self) -> str:
        return "SystemClock()"


class ManualClock:
    """Emulated time that only moves when told to (``sleep`` or ``advance``)."""

    def __init__(self, start_s: float = 0.0) -> None:
        self._now = float(start_s)
        self._lock = threading.Lock()

    def monotonic(self) -> float:
        return self._now

    def advance(self, seconds: float) -> None:
        """Move time forward by ``seconds`` (>= 0)."""
        if not (math.isfinite(seconds) and seconds >= 0):
            raise ValueError(f"can only advance by a finite amount >= 0, got {seconds!r}")
        with self._lock:
            self._now += seconds

    def sleep(self, seconds: float) -> None:
        self.advance(max(0.0, seconds))

    def __repr__(self) -> str:
        return f"ManualClock(now={self._now:.6f})"
