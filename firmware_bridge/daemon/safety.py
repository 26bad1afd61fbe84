"""IR proximity override: the plan never drives the robot into what the IR sensors see.

:meth:`ProximityGuard.apply` looks at the IR sensors facing the direction of travel
(|heading - travel direction| < 90 deg).  When one reads below ``ir_stop_m`` the plan's
command is replaced by a rotation in place away from the nearer side (an obstacle on the
left, heading > 0, turns the robot right), until every such sensor reads beyond
``ir_clear_m`` (hysteresis, so it does not chatter).  Pure rotations pass unchanged: the
round body turning in place does not move towards anything.  When the IR read failed the
command is a stop: no motion without a working proximity check.
"""

from __future__ import annotations

import math

import numpy as np

from firmware_bridge.daemon.config import SafetyConfig
from firmware_bridge.daemon.motion import WheelCommand
from slam_core import khepera3

_TRANSLATION_EPS_MPS = 1e-4


class ProximityGuard:
    def __init__(self, cfg: SafetyConfig, ir_poses: tuple[tuple[float, float, float], ...],
                 wheelbase_m: float = khepera3.WHEELBASE_M) -> None:
        self.cfg, self.wheelbase_m = cfg, wheelbase_m
        self._heading = np.array([p[2] for p in ir_poses])
        self.active = False
        """The override is holding (stop and turn)."""
        self.overrides = 0
        """Times the override started."""
        self._turn = 1.0
        self.nearest_m = math.inf
        """Nearest IR distance in the travel direction at the last call (m)."""

    def apply(self, cmd: WheelCommand, ir_m: tuple[float, ...] | None) -> WheelCommand:
        """The command to send instead of ``cmd`` (``cmd`` itself when it is safe)."""
        if ir_m is None:
            return WheelCommand(0.0, 0.0, "ir-unavailable")
        forward = cmd.left_mps + cmd.right_mps
        if abs(forward) < _TRANSLATION_EPS_MPS:
            self.active = False
            self.nearest_m = math.inf
            return cmd
        d = np.asarray(ir_m[: len(self._heading)], float)
        ahead = np.cos(self._heading) * math.copysign(1.0, forward) > 0.0
        near = float(d[ahead].min()) if np.any(ahead) else math.inf
        self.nearest_m = near
        if not self.active and near < self.cfg.ir_stop_m:
            self.active = True
            self.overrides += 1
            # obstacle side: closeness-weighted mean of sin(heading) over the sensors ahead
            close = ahead & (d < self.cfg.ir_clear_m)
            weight = 1.0 / np.maximum(d[close], 1e-3)
            side = float(np.sum(weight * np.sin(self._heading[close])))
            self._turn = -1.0 if side > 0.0 else 1.0
        elif self.active and near > self.cfg.ir_clear_m:
            self.active = False
        if not self.active:
            return cmd
        return WheelCommand.from_velocity(0.0, self._turn * self.cfg.turn_rate_radps,
                                          "ir-override", self.wheelbase_m)
