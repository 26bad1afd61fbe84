"""Time sources for the emulated hardware: the system's monotonic clock or a simulated one.

All have ``monotonic()`` (seconds, never decreasing) and ``sleep(seconds)``.  With a
:class:`ManualClock` nothing waits: ``sleep`` moves time forward, so tests that exercise
timeouts and delayed replies run instantly and give the same result every run.
:class:`SharedClock` is the same idea across processes (the emulator on a pseudo-terminal
and ``polyslam run``): simulated time in a small memory-mapped file, moved in lockstep, as
ROS nodes follow a simulator's ``/clock`` under ``use_sim_time``; a coordinator
(``polyslam mock-world --sim-clock``, one clock per robot) can hold each clock's sleeps back
(:attr:`SharedClock.limit_s`) to keep several robots' simulated times together.
"""

from __future__ import annotations

import math
import mmap
import os
import struct
import threading
import time
from pathlib import Path
from typing import Protocol

from slam_core.errors import InputFileError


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


class ClockFileError(InputFileError):
    """A shared clock file is missing, not a clock file, or holds no valid time."""


_CLOCK_MAGIC = b"polyslam-clock-2"
_CLOCK_TIME = struct.Struct("<d")  # seconds, after the magic
_LIMIT_AT = len(_CLOCK_MAGIC) + _CLOCK_TIME.size  # then the limit of sleeps, seconds
_TARGET_AT = _LIMIT_AT + _CLOCK_TIME.size  # then the target of the latest sleep, seconds
_RELEASED_AT = _TARGET_AT + _CLOCK_TIME.size  # then when it was released (wall), seconds
_CLOCK_SIZE = _RELEASED_AT + _CLOCK_TIME.size
#: Wall-clock poll of a sleep held back by the limit (s).
_HELD_POLL_S = 0.001


class SharedClock:
    """Simulated time shared by processes through a memory-mapped file (lockstep).

    ``polyslam mock-serial --sim-clock FILE`` creates the file, ``polyslam run --sim-clock
    FILE`` opens it.  Time moves only when a process moves it: the daemon's ``sleep`` (the
    wait for the next period) and the emulator's replies (to the instant the reply's last
    byte arrives, see :class:`~mock_hw.pty_server.PtyServer`).  The serial protocol is
    strictly request then reply, so exactly one side moves the clock at any moment: the
    daemon between exchanges, the emulator while the daemon waits for its reply.  What the
    robot does is then a function of the bytes exchanged alone, not of how fast the machine
    runs them: a run is the same on a loaded machine as on an idle one.

    What this clock cannot model: a serial timeout of the daemon still waits on the wall
    clock (pyserial's), and moves no simulated time.  Use it for fault-free runs.

    The limit (:attr:`limit_s`, default +inf): :meth:`sleep` does not move the time past it
    but waits on the wall clock until it is raised (or :meth:`wake`).  Every sleep first
    writes its target (:attr:`target_s`): a sleeping client has promised to send nothing
    before it, so the robot's motion up to it is already decided.  ``polyslam mock-world
    --sim-clock`` gives each robot a clock of its own and raises every robot's limit only to
    the earliest target of all (a barrier), at most ``--time-scale`` times as fast as the
    wall clock, and notes when the limit reached each sleep's target
    (:attr:`released_wall_s`).  Replies (:meth:`advance_to`) are never held back.
    """

    def __init__(self, path: str | Path, _map: mmap.mmap) -> None:
        self.path = Path(path)
        self._map = _map
        self._woken = False

    @classmethod
    def create(cls, path: str | Path, start_s: float = 0.0,
               limit_s: float = math.inf) -> SharedClock:
        """A new clock file at ``path`` (replacing what is there) reading ``start_s``, its
        sleeps held back at ``limit_s``."""
        if not math.isfinite(start_s):
            raise ValueError(f"start time must be finite, got {start_s!r}")
        if math.isnan(limit_s):
            raise ValueError("the limit must be a time or +inf, got nan")
        path = Path(path)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_bytes(_CLOCK_MAGIC + _CLOCK_TIME.pack(start_s) + _CLOCK_TIME.pack(limit_s)
                        + _CLOCK_TIME.pack(start_s) + _CLOCK_TIME.pack(math.inf))
        os.replace(tmp, path)  # a reader never sees a half-written file
        return cls.open(path)

    @classmethod
    def open(cls, path: str | Path) -> SharedClock:
        """Map the clock file at ``path``; :class:`ClockFileError` if it is not one."""
        path = Path(path)
        try:
            fd = os.open(path, os.O_RDWR)
        except OSError as err:
            raise ClockFileError(f"{path}: cannot open the clock file: "
                                 f"{err.strerror or err}") from None
        try:
            if os.fstat(fd).st_size != _CLOCK_SIZE:
                raise ClockFileError(f"{path}: not a polyslam clock file "
                                     f"(size {os.fstat(fd).st_size}, expected {_CLOCK_SIZE})")
            mapped = mmap.mmap(fd, _CLOCK_SIZE)
        finally:
            os.close(fd)
        if mapped[:len(_CLOCK_MAGIC)] != _CLOCK_MAGIC:
            mapped.close()
            raise ClockFileError(f"{path}: not a polyslam clock file (bad magic)")
        clock = cls(path, mapped)
        now = clock.monotonic()
        if not math.isfinite(now):
            mapped.close()
            raise ClockFileError(f"{path}: the clock reads {now!r}, not a finite time")
        if math.isnan(clock.limit_s) or math.isnan(clock.target_s):
            mapped.close()
            raise ClockFileError(f"{path}: the clock's limit or target is nan, not a time")
        return clock

    def monotonic(self) -> float:
        return _CLOCK_TIME.unpack_from(self._map, len(_CLOCK_MAGIC))[0]

    def advance_to(self, time_s: float) -> None:
        """Move the time to ``time_s``; an earlier time leaves it where it is."""
        if not math.isfinite(time_s):
            raise ValueError(f"can only move to a finite time, got {time_s!r}")
        if time_s > self.monotonic():
            _CLOCK_TIME.pack_into(self._map, len(_CLOCK_MAGIC), time_s)

    def advance(self, seconds: float) -> None:
        """Move time forward by ``seconds`` (>= 0)."""
        if not (math.isfinite(seconds) and seconds >= 0):
            raise ValueError(f"can only advance by a finite amount >= 0, got {seconds!r}")
        self.advance_to(self.monotonic() + seconds)

    @property
    def limit_s(self) -> float:
        """The time :meth:`sleep` may move the clock to now (+inf: no limit)."""
        return _CLOCK_TIME.unpack_from(self._map, _LIMIT_AT)[0]

    @property
    def target_s(self) -> float:
        """Where the latest :meth:`sleep` moves (or moved) the time to."""
        return _CLOCK_TIME.unpack_from(self._map, _TARGET_AT)[0]

    @property
    def released_wall_s(self) -> float:
        """When (:func:`time.monotonic`, the same in every process of the machine) the limit
        reached the latest sleep's target, as the coordinator noted it; +inf when none did."""
        return _CLOCK_TIME.unpack_from(self._map, _RELEASED_AT)[0]

    def note_released(self, wall_s: float) -> None:
        """Note that the limit reaches the latest sleep's target at ``wall_s`` (before
        :meth:`set_limit`, so that the sleeper reads it once woken)."""
        _CLOCK_TIME.pack_into(self._map, _RELEASED_AT, wall_s)

    def set_limit(self, limit_s: float) -> None:
        """Let sleeps move the time up to ``limit_s`` (+inf: without a limit)."""
        if math.isnan(limit_s):
            raise ValueError("the limit must be a time or +inf, got nan")
        _CLOCK_TIME.pack_into(self._map, _LIMIT_AT, limit_s)

    def sleep(self, seconds: float) -> None:
        """Move the time on by ``seconds``; while that is past :attr:`limit_s`, first wait
        (wall clock) for the limit to be raised.  :meth:`wake` ends the wait, the time
        unmoved."""
        target = self.monotonic() + max(0.0, seconds)
        self.set_target(target)
        while target > self.limit_s:
            if self._woken:
                self._woken = False
                return
            time.sleep(_HELD_POLL_S)
        self._woken = False
        self.advance_to(target)

    def set_target(self, target_s: float) -> None:
        """Promise to send nothing before ``target_s`` (what :meth:`sleep` does first)."""
        if not math.isfinite(target_s):
            raise ValueError(f"a sleep's target must be finite, got {target_s!r}")
        _CLOCK_TIME.pack_into(self._map, _TARGET_AT, target_s)

    def leave(self) -> None:
        """Say that this client sends nothing more (target +inf): a coordinator's barrier
        stops waiting for it.  ``polyslam run --sim-clock`` leaves when it exits."""
        _CLOCK_TIME.pack_into(self._map, _TARGET_AT, math.inf)

    def wake(self) -> None:
        """End the current (or next) held :meth:`sleep` early.  Async-signal safe."""
        self._woken = True

    def close(self) -> None:
        if not self._map.closed:
            self._map.close()

    def __enter__(self) -> SharedClock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        now = "closed" if self._map.closed else f"now={self.monotonic():.6f}"
        return f"SharedClock({str(self.path)!r}, {now})"
