"""Several emulated Khepera IIIs in one world, on one clock, and what their cameras see.

:class:`~mock_hw.emulator.Khepera3Emulator` integrates its robot lazily, when a request
arrives.  To look at all robots at one instant (for robot-robot detections),
:class:`MultiRobotWorld` gives every emulator the same world and the same clock and brings
each robot's true pose up to "now" before reading it (:meth:`SharedClockEmulator.advance_to`,
under the emulator's own lock, so it is safe beside the pseudo-terminal threads).

:meth:`MultiRobotWorld.snapshot` reads every robot's true pose at one clock instant (all
emulators locked together, so a serial request cannot move one robot past it meanwhile)
and returns that instant with the detections: a detection's time is the time of the poses
it was computed from, not when it was published.

Robots do not collide with each other or occlude each other's sensors (as in
:mod:`mock_hw.detector`, which produces the detections); each emulator's noise is seeded
from ``(seed, robot index)``.
"""

from __future__ import annotations

import contextlib
import itertools
from dataclasses import dataclass

import numpy as np

from mock_hw.clock import Clock, SystemClock
from mock_hw.detector import Detection, DetectorModel, detect
from mock_hw.emulator import EmulatorSettings, Khepera3Emulator
from mock_hw.world import World


def robot_seed(seed: int, index: int) -> int:
    """The physics seed of the world's robot number ``index`` (from 0) under ``seed``."""
    return int(np.random.SeedSequence([seed, index]).generate_state(1)[0])


class SharedClockEmulator(Khepera3Emulator):
    """An emulator whose robot can be brought to the current time from outside."""

    def advance_to(self, clock_s: float) -> None:
        """Integrate the robot's motion up to clock time ``clock_s`` (no-op if earlier)."""
        with self._lock:
            self._advance_world(clock_s)

    @property
    def clock_at(self) -> float:
        """Clock time the robot has been integrated up to."""
        with self._lock:
            return self._clock_at

    @property
    def lock(self) -> contextlib.AbstractContextManager:
        """The emulator's own lock (held while a serial request is answered)."""
        return self._lock

    def true_pose(self) -> np.ndarray:
        """True pose ``[x_m, y_m, theta_rad]`` in the world frame (a copy)."""
        with self._lock:
            return self.robot.pose.copy()


class MultiRobotWorld:
    """One emulator per robot of ``world``, sharing ``clock``; detections between them.

    Parameters
    ----------
    world
        Must have at least one robot.
    settings
        Emulator settings (time scale, pacing, firmware) common to every robot.
    seed
        Seeds each robot's physics (``(seed, index)``) and the detection noise.
    detector
        Detection model; default: ``world.detection_range_m`` and the default noise.
    """

    def __init__(self, world: World, *, settings: EmulatorSettings | None = None,
                 seed: int = 0, clock: Clock | None = None,
                 detector: DetectorModel | None = None) -> None:
        if not world.robots:
            raise ValueError(f"{world.source}: the world has no robots")
        self.world = world
        self.clock: Clock = clock or SystemClock()
        self.detector = detector or DetectorModel(range_m=world.detection_range_m)
        self.emulators: dict[str, SharedClockEmulator] = {}
        for index, spec in enumerate(world.robots):
            self.emulators[spec.robot_id] = SharedClockEmulator(
                world, spec.robot_id, settings=settings, seed=robot_seed(seed, index),
                clock=self.clock)
        self._rng = np.random.default_rng([seed, len(world.robots), 7])

    def poses(self) -> tuple[float, dict[str, np.ndarray]]:
        """The clock time now and every robot's true pose at that time."""
        with contextlib.ExitStack() as stack:
            for emulator in self.emulators.values():  # always in the same order
                stack.enter_context(emulator.lock)
            # no robot is past this instant (a paced request may have advanced one to its
            # bytes' arrival, a little ahead of the clock), and none moves until released
            now = max(self.clock.monotonic(), *(e.clock_at for e in self.emulators.values()))
            out = {}
            for rid, emulator in self.emulators.items():
                emulator.advance_to(now)
                out[rid] = emulator.true_pose()
        return now, out

    def snapshot(self) -> WorldSnapshot:
        """Every ordered pair the geometry allows now, at one clock instant."""
        now, poses = self.poses()
        out = []
        for j, l in itertools.permutations(self.emulators, 2):
            det = detect(self.world, self.detector, poses[j], poses[l], self._rng)
            if det is not None:
                out.append((j, l, det))
        return WorldSnapshot(clock_s=now, poses=poses, detections=tuple(out))


@dataclass(frozen=True)
class WorldSnapshot:
    """The robots at one instant of the shared clock."""

    clock_s: float
    """The clock's ``monotonic()`` at that instant (s)."""
    poses: dict[str, np.ndarray]
    """Every robot's true pose then."""
    detections: tuple[tuple[str, str, Detection], ...]
    """``(observer, seen, detection)`` for every ordered pair in range and line of sight."""
