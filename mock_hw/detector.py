"""Simulated robot-robot detector (the paper's camera): range and bearing of a teammate.

Robot j detects robot l when l's centre is within ``range_m`` and no boundary crosses the
line between them.  The reading is the true range and the true bearing of l in j's body
frame plus Gaussian noise.  Not modelled: field of view limits, occlusion by other robots,
missed detections, wrong identities.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mock_hw.world import World
from slam_core.geometry import compose, inverse, wrap_angle


@dataclass(frozen=True)
class DetectorModel:
    range_m: float = 1.5
    range_std_m: float = 0.02
    bearing_std_rad: float = math.radians(1.0)

    def covariance(self) -> np.ndarray:
        """(3, 3) covariance of (d, alpha_jl, alpha_lj) for one mutual detection."""
        return np.diag([self.range_std_m**2, self.bearing_std_rad**2, self.bearing_std_rad**2])


@dataclass(frozen=True)
class Detection:
    range_m: float
    bearing_rad: float
    """Bearing of the detected robot in the detector's body frame."""


def detect(world: World, model: DetectorModel, pose_j: np.ndarray, pose_l: np.ndarray,
           rng: np.random.Generator) -> Detection | None:
    """What j's detector reports about l (true world poses in), or None."""
    d = math.hypot(pose_l[0] - pose_j[0], pose_l[1] - pose_j[1])
    if d > model.range_m or d == 0.0 or not world.line_of_sight(pose_j, pose_l):
        return None
    rel = compose(inverse(np.asarray(pose_j, float)), np.asarray(pose_l, float))
    bearing = math.atan2(rel[1], rel[0])
    return Detection(range_m=d + model.range_std_m * float(rng.standard_normal()),
                     bearing_rad=wrap_angle(bearing + model.bearing_std_rad
                                            * float(rng.standard_normal())))
