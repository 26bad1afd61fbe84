"""Motion plans: what the wheels should do in the next period.

A plan maps (step index, latest observation) to a :class:`WheelCommand`; it holds no I/O.

* :class:`SchedulePlan` -- a control schedule, one (v, omega) per step, as in the
  simulated worlds (``mock_hw/worlds/paper.toml``); step k of the map uses row k, so a
  resumed daemon continues where its snapshot left off.
* :class:`ExplorePlan` -- a reactive wall follower on the five ultrasound ranges: turn left
  in place when the front is blocked, otherwise keep the wall on the right at
  ``wall_distance_m`` (turn rate from the wall's distance and angle, seen by US4 and US5),
  and go straight when no wall is in range on the right (until the front sees one).
  Simple by design; the IR override (:mod:`.safety`) protects it.
* :class:`IdlePlan` -- stand still (map what is in view).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from firmware_bridge.daemon.config import MotionConfig
from slam_core import khepera3


@dataclass(frozen=True)
class WheelCommand:
    """Wheel speeds (m/s) and who asked for them."""

    left_mps: float
    right_mps: float
    source: str = "plan"
    """``plan``, ``ir-override``, ``ir-unavailable``, ``stop`` or ``end``."""

    @classmethod
    def from_velocity(cls, v_mps: float, omega_radps: float, source: str = "plan",
                      wheelbase_m: float = khepera3.WHEELBASE_M) -> WheelCommand:
        """Differential drive: v -/+ omega b / 2."""
        half = 0.5 * omega_radps * wheelbase_m
        return cls(v_mps - half, v_mps + half, source)

    @property
    def is_stop(self) -> bool:
        return self.left_mps == 0.0 and self.right_mps == 0.0


STOP = WheelCommand(0.0, 0.0, "stop")


class MotionPlan(Protocol):
    def command(self, step: int, ranges_m: np.ndarray) -> WheelCommand:
        """Command for step ``step`` (0-based: the step about to be taken)."""

    def finished(self, step: int) -> bool:
        """True once the plan has nothing left for step ``step``."""


class SchedulePlan:
    def __init__(self, rows: tuple[tuple[float, float], ...], wheelbase_m: float) -> None:
        self.rows, self.wheelbase_m = rows, wheelbase_m

    def command(self, step: int, ranges_m: np.ndarray) -> WheelCommand:
        if self.finished(step):
            return WheelCommand(0.0, 0.0, "end")
        v, omega = self.rows[step]
        return WheelCommand.from_velocity(v, omega, "plan", self.wheelbase_m)

    def finished(self, step: int) -> bool:
        return step >= len(self.rows)


class ExplorePlan:
    """Right-hand wall following (see the module docstring).

    With echoes on US4 (front right) and US5 (right) the wall is the line through their
    two hit points (body frame): its angle alpha to the heading and its distance d to the
    axle centre give omega = k_d (wall_distance - d) + k_a alpha; with US5 only, the angle
    term is dropped.  k_d = turn_rate / wall_distance, k_a = 0.5 /s.
    """

    ANGLE_GAIN_PER_S = 0.5

    def __init__(self, cfg: MotionConfig, wheelbase_m: float,
                 sensor_poses: tuple[tuple[float, float, float], ...]) -> None:
        self.cfg, self.wheelbase_m = cfg, wheelbase_m
        self._xy = np.array([p[:2] for p in sensor_poses])
        self._dir = np.array([(math.cos(p[2]), math.sin(p[2])) for p in sensor_poses])

    def _hit(self, sensor: int, range_m: float) -> np.ndarray:
        return self._xy[sensor] + range_m * self._dir[sensor]

    def command(self, step: int, ranges_m: np.ndarray) -> WheelCommand:
        cfg = self.cfg
        r = np.where(np.isfinite(ranges_m), ranges_m, math.inf)  # US1 left .. US5 right
        front, front_left, front_right, right = r[2], r[1], r[3], r[4]
        diagonal = cfg.front_clearance_m / math.sqrt(2.0)
        if front < cfg.front_clearance_m or min(front_left, front_right) < diagonal:
            return WheelCommand.from_velocity(0.0, cfg.turn_rate_radps, "plan", self.wheelbase_m)
        near = 2.5 * cfg.wall_distance_m
        if right > near:
            return WheelCommand.from_velocity(cfg.speed_mps, 0.0, "plan", self.wheelbase_m)
        k_d = cfg.turn_rate_radps / cfg.wall_distance_m  # rad/s per m of distance error
        p5 = self._hit(4, right)
        if front_right <= near * math.sqrt(2.0):
            dx, dy = self._hit(3, front_right) - p5
            alpha = math.atan2(dy, dx)  # > 0: the wall closes in ahead
            distance = abs(p5[0] * dy - p5[1] * dx) / math.hypot(dx, dy)
            omega = k_d * (cfg.wall_distance_m - distance) + self.ANGLE_GAIN_PER_S * alpha
        else:
            omega = k_d * (cfg.wall_distance_m + p5[1])  # p5[1] = -distance to the right
        omega = float(np.clip(omega, -cfg.turn_rate_radps, cfg.turn_rate_radps))
        return WheelCommand.from_velocity(cfg.speed_mps, omega, "plan", self.wheelbase_m)

    def finished(self, step: int) -> bool:
        return False


class IdlePlan:
    def command(self, step: int, ranges_m: np.ndarray) -> WheelCommand:
        return WheelCommand(0.0, 0.0, "plan")

    def finished(self, step: int) -> bool:
        return False


def make_plan(cfg: MotionConfig, wheelbase_m: float,
              sensor_poses: tuple[tuple[float, float, float], ...]) -> MotionPlan:
    """The plan ``cfg.plan``; ``sensor_poses`` are the ultrasound mounts US1..US5."""
    if cfg.plan == "schedule":
        return SchedulePlan(cfg.schedule, wheelbase_m)
    if cfg.plan == "explore":
        return ExplorePlan(cfg, wheelbase_m, sensor_poses)
    return IdlePlan()
