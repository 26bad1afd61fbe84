"""Every robot of a world on a simulated clock of its own, and their detections at common times.

``polyslam mock-world --sim-clock DIR``: each robot's emulator runs in lockstep with its own
daemon on a :class:`~mock_hw.clock.SharedClock` (one file per robot, as ``polyslam
mock-serial --sim-clock``), so what a robot physically does is a function of the bytes its
daemon sent, not of how fast the machine runs the daemon.  Robots do not touch each other
(:mod:`mock_hw.team_world`), so nothing else is needed for their paths; their detections of
each other need the two robots at one instant:

* each emulator keeps its robot's true pose at every multiple ``k * sample_period_s`` of its
  clock (:class:`SampledEmulator`; the motion is integrated up to each such instant on the
  way, so the instants where the integration is split are the same in every run);
* a robot's motion is decided up to its clock's time, or up to its daemon's sleep target
  (:attr:`~mock_hw.clock.SharedClock.target_s`) while the daemon sleeps: it sends nothing
  before then;
* :meth:`LockstepWorld.new_detections` gives, for every ordered pair, the detections of
  every sample instant both robots' motions are decided past, stamped with that instant
  (simulated seconds), the noise drawn from ``(seed, pair, instant)``: the same detections
  in every run, whenever they are asked for;
* :meth:`LockstepWorld.release` lets the clocks' sleeps move on (their limits) only to the
  earliest sleep target of all robots (a barrier: no robot starts a period before every
  robot has ended its previous one), and at most ``time_scale`` times as fast as the wall
  clock, which leaves the team link's messages (real time) that much wall time to arrive
  before the next period.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from mock_hw.clock import SharedClock
from mock_hw.detector import Detection, DetectorModel, detect
from mock_hw.emulator import EmulatorSettings
from mock_hw.team_world import SharedClockEmulator, robot_seed
from mock_hw.world import World


class SampledEmulator(SharedClockEmulator):
    """An emulator that keeps its robot's true pose at every ``k * sample_period_s`` of its
    clock (``samples[k]``, world frame ``[x_m, y_m, theta_rad]``)."""

    def __init__(self, world: World, robot_id: str, *, sample_period_s: float,
                 **kwargs: object) -> None:
        if not (math.isfinite(sample_period_s) and sample_period_s > 0.0):
            raise ValueError(f"sample_period_s must be > 0, got {sample_period_s!r}")
        self.sample_period_s = sample_period_s
        self.samples: dict[int, np.ndarray] = {}
        self._next_sample = 0
        super().__init__(world, robot_id, **kwargs)  # type: ignore[arg-type]
        with self._lock:
            self._next_sample = max(0, math.ceil(self._clock_at / sample_period_s))
            self._advance_world(self._clock_at)  # the start pose, if the clock is at an instant

    @property
    def sampled(self) -> int:
        """Samples taken so far: ``samples`` holds indices below this (the older ones until
        :meth:`forget_before`)."""
        return self._next_sample

    def _advance_world(self, clock_s: float) -> None:
        while (at := self._next_sample * self.sample_period_s) <= clock_s:
            super()._advance_world(at)
            self.samples[self._next_sample] = self.robot.pose.copy()
            self._next_sample += 1
        super()._advance_world(clock_s)

    def sample_up_to(self, clock_s: float) -> int:
        """Integrate the motion up to the last sample instant at or before ``clock_s`` (not
        beyond: the integration is split at sample instants and requests only); returns
        :attr:`sampled`."""
        with self._lock:
            k = math.floor(clock_s / self.sample_period_s)
            while (k + 1) * self.sample_period_s <= clock_s:
                k += 1
            while k >= 0 and k * self.sample_period_s > clock_s:
                k -= 1
            if k >= 0:
                self._advance_world(k * self.sample_period_s)
            return self._next_sample

    def forget_before(self, index: int) -> None:
        """Drop the samples below ``index`` (every pair has used them)."""
        with self._lock:
            for k in [k for k in self.samples if k < index]:
                del self.samples[k]


@dataclass(frozen=True)
class TimedDetection:
    """A detection of ``peer`` by ``robot`` at simulated time ``time_s``."""

    time_s: float
    robot: str
    peer: str
    detection: Detection


class LockstepWorld:
    """One emulator per robot of ``world``, each on its own clock in ``clocks``.

    Parameters
    ----------
    clocks
        A :class:`~mock_hw.clock.SharedClock` per robot id of ``world`` (mock-world creates
        them with limit 0: nobody moves before :meth:`release`).
    settings
        Emulator settings common to every robot (``time_scale`` must be 1: the clock is the
        emulated time).
    seed
        Seeds each robot's physics as :class:`~mock_hw.team_world.MultiRobotWorld` does, and
        the detection noise.
    sample_period_s
        Simulated time between two detection instants.
    time_scale
        Most simulated seconds the clocks may move per wall-clock second (:meth:`release`).
    """

    def __init__(self, world: World, clocks: Mapping[str, SharedClock], *,
                 settings: EmulatorSettings | None = None, seed: int = 0,
                 sample_period_s: float = 0.1, time_scale: float = 1.0,
                 detector: DetectorModel | None = None) -> None:
        ids = [spec.robot_id for spec in world.robots]
        if not ids:
            raise ValueError(f"{world.source}: the world has no robots")
        if set(clocks) != set(ids):
            raise ValueError(f"one clock per robot of the world ({', '.join(ids)}), got "
                             f"{', '.join(sorted(clocks))}")
        settings = settings or EmulatorSettings()
        if settings.time_scale != 1.0:
            raise ValueError("on simulated clocks the emulators run at time_scale 1, got "
                             f"{settings.time_scale}")
        if not (math.isfinite(time_scale) and time_scale > 0.0):
            raise ValueError(f"time_scale must be > 0, got {time_scale!r}")
        self.world = world
        self.clocks = dict(clocks)
        self.detector = detector or DetectorModel(range_m=world.detection_range_m)
        self.sample_period_s = sample_period_s
        self.time_scale = time_scale
        self.seed = seed
        self.emulators: dict[str, SampledEmulator] = {
            rid: SampledEmulator(world, rid, sample_period_s=sample_period_s,
                                 settings=settings, seed=robot_seed(seed, index),
                                 clock=self.clocks[rid])
            for index, rid in enumerate(ids)}
        self._index = {rid: index for index, rid in enumerate(ids)}
        self._pairs = list(itertools.permutations(ids, 2))
        self._next = dict.fromkeys(self._pairs, 0)  # next sample index to look at, per pair
        self.limit_s = min(clock.limit_s for clock in self.clocks.values())
        """The limit :meth:`release` last gave every clock."""
        self._released = {rid: -math.inf for rid in self.clocks}  # sleep target released

    def decided_s(self, robot: str) -> float:
        """Simulated time up to which ``robot``'s motion is decided: its clock's time, or
        its daemon's sleep target (it sends nothing before it); +inf once its daemon has
        left (:meth:`~mock_hw.clock.SharedClock.leave`)."""
        clock = self.clocks[robot]
        return max(clock.monotonic(), clock.target_s)

    def new_detections(self) -> list[TimedDetection]:
        """The detections not given yet of every sample instant both robots of a pair are
        decided past, in time order (then by pair).  A robot whose daemon has left is
        sampled as far as the furthest robot still driven."""
        decided = {rid: self.decided_s(rid) for rid in self.emulators}
        driven = [t for t in decided.values() if math.isfinite(t)]
        furthest = max(driven) if driven else -math.inf
        sampled = {rid: emu.sample_up_to(decided[rid] if math.isfinite(decided[rid])
                                         else max(furthest, emu.clock.monotonic()))
                   for rid, emu in self.emulators.items()}
        out: list[TimedDetection] = []
        for pair in self._pairs:
            j, l = pair
            first, end = self._next[pair], min(sampled[j], sampled[l])
            for k in range(first, end):
                rng = np.random.default_rng([self.seed, self._index[j], self._index[l], k])
                det = detect(self.world, self.detector, self.emulators[j].samples[k],
                             self.emulators[l].samples[k], rng)
                if det is not None:
                    out.append(TimedDetection(k * self.sample_period_s, j, l, det))
            self._next[pair] = max(first, end)
        if self._pairs:
            used = min(self._next.values())
            for emu in self.emulators.values():
                emu.forget_before(used)
        out.sort(key=lambda d: (d.time_s, self._index[d.robot], self._index[d.peer]))
        return out

    def release(self, wall_elapsed_s: float, wall_now_s: float) -> float:
        """Raise every clock's limit by ``time_scale * wall_elapsed_s``, at most to the
        earliest time some robot's motion is decided up to; returns the limit.  A clock whose
        sleep target the limit reaches now gets ``wall_now_s`` (:func:`time.monotonic`) as
        its :attr:`~mock_hw.clock.SharedClock.released_wall_s`: every robot had ended its
        periods before that target by then, and none can have begun one at or after it."""
        if not (math.isfinite(wall_elapsed_s) and wall_elapsed_s >= 0.0):
            raise ValueError(f"wall_elapsed_s must be >= 0, got {wall_elapsed_s!r}")
        barrier = min(self.decided_s(rid) for rid in self.clocks)
        limit = max(self.limit_s, min(self.limit_s + self.time_scale * wall_elapsed_s, barrier))
        if limit != self.limit_s:
            self.limit_s = limit
            for rid, clock in self.clocks.items():
                target = clock.target_s
                if self._released[rid] < target <= limit:
                    clock.note_released(wall_now_s)
                    self._released[rid] = target
                clock.set_limit(limit)
        return limit

    def release_all(self) -> None:
        """Take the limits away (+inf): the clients run on unheld (mock-world's exit)."""
        self.limit_s = math.inf
        for clock in self.clocks.values():
            clock.set_limit(math.inf)
